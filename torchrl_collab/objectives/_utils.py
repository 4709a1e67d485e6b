"""Masked reductions and argument checks shared by the objectives."""

from __future__ import annotations

import math

import torch

# float32 resolution: the floor TorchRL's advantage standardisation uses, so
# that HAPPOLoss and ClipPPOLoss agree exactly on unmasked data.
_STD_EPS = torch.finfo(torch.float32).resolution


def expand_mask(mask: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor | None:
    """Broadcast a ``[*B]`` or ``[*B, 1]`` validity mask to ``like``'s shape."""
    if mask is None:
        return None
    while mask.ndim > like.ndim and mask.shape[-1] == 1:
        mask = mask.squeeze(-1)
    while mask.ndim < like.ndim:
        mask = mask.unsqueeze(-1)
    return mask.expand_as(like)


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over the valid entries; 0 (not NaN) when none is valid.

    Uses a select rather than a multiply, so non-finite values at masked
    positions never leak into the result or its gradient.
    """
    if mask is None:
        if x.numel() == 0:
            return x.new_zeros(())
        return x.mean()
    mask = expand_mask(mask, x)
    return torch.where(
        mask, x, torch.zeros((), dtype=x.dtype, device=x.device)
    ).sum() / mask.sum().clamp_min(1)


def masked_standardize(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``(x - mean) / std`` over the valid entries (unbiased std, floored); invalid entries -> 0."""
    if mask is None:
        if x.numel() <= 1:
            return x - x.mean() if x.numel() else x
        return (x - x.mean()) / x.std().clamp_min(_STD_EPS)
    mask = expand_mask(mask, x)
    zero = torch.zeros((), dtype=x.dtype, device=x.device)
    count = mask.sum()
    loc = torch.where(mask, x, zero).sum() / count.clamp_min(1)
    var = torch.where(mask, (x - loc).pow(2), zero).sum() / (count - 1).clamp_min(1)
    return torch.where(mask, (x - loc) / var.sqrt().clamp_min(_STD_EPS), zero)


def masked_minmax(
    x: torch.Tensor, mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    if mask is not None:
        mask = expand_mask(mask, x)
        x = x[mask]
    if x.numel() == 0:
        z = x.new_zeros(())
        return z, z
    return x.min(), x.max()


def explained_variance(
    prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None
):
    """``1 - Var[target - prediction] / Var[target]`` over the valid entries."""
    resid = target - prediction
    var_t = masked_mean((target - masked_mean(target, mask)).pow(2), mask)
    var_r = masked_mean((resid - masked_mean(resid, mask)).pow(2), mask)
    return 1.0 - var_r / (var_t + torch.finfo(target.dtype).eps)


def check_positive(name: str, value, *, allow_zero: bool = False, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if not ok:
        allowed = ">= 0" if allow_zero else "> 0"
        raise ValueError(
            f"{name} must be a finite number {allowed}"
            + (" or None" if allow_none else "")
            + f", got {value!r}."
        )


def check_int(name: str, value, *, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}.")


def check_unit_interval(name: str, value, *, closed_right: bool) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = ok and 0.0 <= value and (value <= 1.0 if closed_right else value < 1.0)
    if not ok:
        raise ValueError(f"{name} must be in [0, 1{']' if closed_right else ')'}, got {value!r}.")
