"""The guarded optimiser step and the diagnostics mean shared by the updates."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase


def guarded_step(
    optimizer: torch.optim.Optimizer,
    params: Sequence[torch.Tensor],
    loss: torch.Tensor,
    max_grad_norm: float | None,
) -> torch.Tensor | None:
    """One optimiser step on ``loss``, skipped if the loss or the gradient norm is non-finite.

    Backpropagates ``loss``, clips the gradient norm of ``params`` at
    ``max_grad_norm`` (``None`` or 0: measured, not clipped) and steps. Returns
    the (pre-clip) gradient norm, detached, or ``None`` when the step was skipped:
    a non-finite loss is never backpropagated, and a non-finite gradient norm
    leaves the gradients cleared and the parameters untouched.

    Example:
        >>> w = torch.nn.Parameter(torch.tensor([3.0, 4.0]))
        >>> opt = torch.optim.SGD([w], lr=0.1)
        >>> guarded_step(opt, [w], (w ** 2).sum() / 2, max_grad_norm=1.0)  # |grad| = 5
        tensor(5.)
        >>> w.data  # the step was clipped to norm 1: w - 0.1 * grad / 5
        tensor([2.9400, 3.9200])
        >>> guarded_step(opt, [w], w.sum() * float("nan"), max_grad_norm=1.0) is None
        True
        >>> w.data  # a skipped step leaves the parameters as they were
        tensor([2.9400, 3.9200])
    """
    if not bool(torch.isfinite(loss)):
        return None
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(
        params, max_grad_norm if max_grad_norm else float("inf")
    )
    if not bool(torch.isfinite(grad_norm)):
        optimizer.zero_grad(set_to_none=True)
        return None
    optimizer.step()
    return grad_norm.detach()


def adam(params, lr: float) -> torch.optim.Adam:
    """The updates' Adam: ``eps = 1e-5`` (the PPO implementations' value), fused.

    Fused, one kernel steps every tensor of the module (on the CPU about 3 times faster
    a step than Adam's default per-tensor loop for the recipes' 128 x 128 networks);
    the arithmetic is Adam's.

    Example:
        >>> w = torch.nn.Parameter(torch.ones(2))
        >>> opt = adam([w], lr=0.1)
        >>> w.sum().backward(); opt.step()  # a first step moves lr * g / (|g| + eps)
        >>> w.data
        tensor([0.9000, 0.9000])
    """
    return torch.optim.Adam(params, lr=lr, eps=1e-5, fused=True)


def mean_diagnostics(stats: Sequence[TensorDictBase]) -> dict[str, torch.Tensor]:
    """The mean over steps of each entry of the per-step diagnostics (``float``, 0-d)."""
    return {k: torch.stack([s.get(k) for s in stats]).float().mean() for k in stats[0].keys()}
