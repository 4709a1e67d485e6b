"""Shares of a team budget: validation, bounds, sampling and projection.

A vector of ``n`` shares lives on the truncated simplex
``{s : s_i >= min_share, sum_i s_i = 1}``. Writing ``s = min_share + free * y`` with
``free = 1 - n * min_share`` maps it onto the standard simplex ``{y >= 0, sum y = 1}``,
which is how sampling and projection are done here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

#: Absolute tolerance on ``sum(shares) == 1`` and ``shares >= min_share`` when users pass
#: shares in (float32 proposals round-trip through it).
SHARE_ATOL = 1e-5


def check_share_config(n_agents: int, min_share: float) -> None:
    """Raise ``ValueError`` unless ``n_agents >= 1`` and ``0 <= min_share <= 1 / n_agents``.

    Examples:
        >>> check_share_config(2, 0.1)
        >>> check_share_config(3, 0.4)
        Traceback (most recent call last):
        ...
        ValueError: min_share * n_agents must be <= 1 (got min_share=0.4, n_agents=3)...
    """
    if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
        raise ValueError(f"n_agents must be an integer >= 1, got {n_agents!r}")
    if not (isinstance(min_share, (int, float)) and math.isfinite(min_share)) or min_share < 0:
        raise ValueError(f"min_share must be a finite number >= 0, got {min_share!r}")
    if min_share * n_agents > 1 + 1e-12:
        raise ValueError(
            f"min_share * n_agents must be <= 1 (got min_share={min_share}, "
            f"n_agents={n_agents}); allowed range of min_share: [0, {1 / n_agents:.6g}]"
        )


def share_bounds(n_agents: int, min_share: float) -> tuple[float, float]:
    """Per-agent share bounds ``(min_share, 1 - (n_agents - 1) * min_share)``.

    Examples:
        >>> share_bounds(3, 0.1)
        (0.1, 0.8)
    """
    return float(min_share), 1.0 - (n_agents - 1) * float(min_share)


def validate_shares(
    shares: torch.Tensor | Sequence[float],
    *,
    n_agents: int,
    min_share: float,
    name: str = "shares",
) -> torch.Tensor:
    """Check user-given shares and return them, exactly on the simplex, as float64.

    Args:
        shares: ``n_agents`` numbers, each ``>= min_share``, summing to 1 (within
            :data:`SHARE_ATOL`).
        n_agents: expected length.
        min_share: lower bound of every share.
        name: argument name used in error messages.

    Returns:
        A float64 tensor of shape ``(n_agents,)``, projected onto the truncated simplex
        to remove the tolerated rounding.

    Examples:
        >>> validate_shares([0.25, 0.75], n_agents=2, min_share=0.0)
        tensor([0.2500, 0.7500], dtype=torch.float64)
        >>> validate_shares([0.5, 0.6], n_agents=2, min_share=0.0)
        Traceback (most recent call last):
        ...
        ValueError: shares must sum to 1, got sum 1.1 for [0.5, 0.6]
    """
    try:
        values = torch.as_tensor(shares, dtype=torch.float64).detach().cpu().reshape(-1)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(
            f"{name} must be a sequence of {n_agents} numbers, got {shares!r}"
        ) from err
    listed = [round(v, 6) for v in values.tolist()]
    if values.numel() != n_agents:
        raise ValueError(f"{name} must have length n_agents={n_agents}, got {values.numel()}")
    if not torch.isfinite(values).all():
        raise ValueError(f"{name} must be finite, got {listed}")
    total = float(values.sum())
    if abs(total - 1.0) > SHARE_ATOL:
        raise ValueError(f"{name} must sum to 1, got sum {total:.6g} for {listed}")
    if float(values.min()) < min_share - SHARE_ATOL:
        raise ValueError(f"{name} must each be >= min_share={min_share}, got {listed}")
    return project_to_shares(values, min_share=min_share)


def project_to_shares(x: torch.Tensor, *, min_share: float) -> torch.Tensor:
    """Euclidean projection of ``x`` (``(..., n)``) onto the truncated simplex.

    Used to repair optimiser output (SLSQP satisfies the constraints only to its
    tolerance) and jittered points. Sort-based algorithm of Duchi et al. (2008) applied
    to ``y = (x - min_share) / free``.

    Examples:
        >>> project_to_shares(torch.tensor([0.7, 0.5], dtype=torch.float64), min_share=0.0)
        tensor([0.6000, 0.4000], dtype=torch.float64)
        >>> project_to_shares(torch.tensor([1.2, -0.3, 0.1]), min_share=0.1)
        tensor([0.8000, 0.1000, 0.1000])
    """
    n = x.shape[-1]
    free = 1.0 - n * min_share
    if free <= 0:  # the feasible set is the single point 1/n
        return torch.full_like(x, 1.0 / n)
    y = (x - min_share) / free
    mu, _ = torch.sort(y, dim=-1, descending=True)
    cumsum = mu.cumsum(-1) - 1.0
    ranks = torch.arange(1, n + 1, dtype=x.dtype, device=x.device)
    active = (mu - cumsum / ranks) > 0
    rho = active.to(x.dtype).cumsum(-1).argmax(-1, keepdim=True)  # last active index
    theta = cumsum.gather(-1, rho) / (rho + 1).to(x.dtype)
    y = (y - theta).clamp_min(0.0)
    y = y / y.sum(-1, keepdim=True)  # remove rounding so the sum is 1 to eps
    return min_share + free * y


def sample_shares(
    count: int, *, n_agents: int, min_share: float, generator: torch.Generator
) -> torch.Tensor:
    """``count`` float64 share vectors drawn uniformly on the truncated simplex.

    Uniform on the simplex is Dirichlet(1, ..., 1), drawn as normalised exponentials so
    the private ``generator`` drives it (``torch.distributions`` takes no generator).

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> s = sample_shares(4, n_agents=3, min_share=0.1, generator=g)
        >>> s.shape, bool((s >= 0.1).all()), torch.allclose(s.sum(-1), torch.ones(4, dtype=s.dtype))
        (torch.Size([4, 3]), True, True)
    """
    u = torch.rand(count, n_agents, generator=generator, dtype=torch.float64)
    e = -torch.log1p(-u)  # Exp(1); log1p(-u) is finite for u in [0, 1)
    y = e / e.sum(-1, keepdim=True)
    return min_share + (1.0 - n_agents * min_share) * y
