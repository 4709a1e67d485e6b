"""Training of centralised critics on normalised value targets (HARL's critic update)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.modules.value_norm import ValueNorm

from torchrl_collab.objectives._utils import explained_variance, masked_mean

__all__ = ["CRITIC_LOSSES", "clipped_value_loss", "minibatch_indices"]

CRITIC_LOSSES = ("huber", "mse")


def clipped_value_loss(
    prediction: torch.Tensor,
    old_prediction: torch.Tensor | None,
    target: torch.Tensor,
    *,
    clip_value: float | None = 0.2,
    loss_type: str = "huber",
    huber_delta: float = 10.0,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """PPO-style clipped value loss: ``mean(max(l(target - v), l(target - v_clipped)))``.

    ``v_clipped = v_old + clamp(v - v_old, -clip_value, clip_value)`` keeps
    the critic near the predictions the advantages were computed with; ``l``
    is the Huber loss (``huber_delta``, HARL's 10) or half the squared error.
    Masked entries are excluded; an empty mask gives 0.
    """

    def dist(pred):
        if loss_type == "huber":
            return F.huber_loss(pred, target, reduction="none", delta=huber_delta)
        return 0.5 * (pred - target).pow(2)

    loss = dist(prediction)
    if clip_value is not None and old_prediction is not None:
        clipped = old_prediction + (prediction - old_prediction).clamp(-clip_value, clip_value)
        loss = torch.maximum(loss, dist(clipped))
    return masked_mean(loss, mask)


def minibatch_indices(
    num_samples: int, num_minibatches: int, generator: torch.Generator
) -> Iterator[torch.Tensor | None]:
    """Shuffled minibatch indices; ``None`` (the whole batch, no copy) for one minibatch."""
    if num_minibatches == 1:
        yield None
        return
    perm = torch.randperm(num_samples, generator=generator)
    yield from perm.tensor_split(num_minibatches)


@dataclass
class CriticFit:
    """One critic to fit: its network, normaliser, optimiser and this batch's targets."""

    name: str
    critic: TensorDictModule
    value_key: NestedKey
    value_norm: ValueNorm | None
    optimizer: torch.optim.Optimizer
    target: torch.Tensor  # raw units, [N, 1]
    old_prediction: torch.Tensor  # the critic's output the advantages used, [N, 1]


def fit_critics(
    fits: list[CriticFit],
    data: TensorDictBase,
    *,
    mask: torch.Tensor | None,
    num_epochs: int,
    num_minibatches: int,
    generator: torch.Generator,
    max_grad_norm: float | None,
    clip_value: float | None,
    loss_type: str,
    huber_delta: float,
) -> dict[str, torch.Tensor]:
    """Fit every critic in ``fits`` on ``data`` ``[N]``; one backward per minibatch for all of them.

    Each critic keeps its own normaliser (updated once, on this batch's raw
    targets, before the epochs, so repeated epochs do not re-weight the
    statistics) and its own optimiser and gradient clipping. Old
    predictions are re-expressed in the updated normalisation so the value
    clip compares like with like. A non-finite loss or gradient norm skips
    that critic's step and is counted.
    """
    diag: dict[str, torch.Tensor] = {}
    prepared = []
    for fit in fits:
        old = fit.old_prediction.detach()
        old_raw = fit.value_norm.denormalize(old) if fit.value_norm is not None else old
        diag[f"explained_variance_{fit.name}"] = explained_variance(old_raw, fit.target, mask)
        target = fit.target
        if fit.value_norm is not None:
            # only finite, valid targets: one NaN must not poison the running statistics
            keep = (
                torch.isfinite(target).squeeze(-1)
                if mask is None
                else mask & torch.isfinite(target).squeeze(-1)
            )
            valid = target[keep]
            if valid.numel():
                fit.value_norm.update(valid)
            target = fit.value_norm.normalize(target)
            old = fit.value_norm.normalize(old_raw)
        params = [p for p in fit.critic.parameters() if p.requires_grad]
        prepared.append((fit, params, target, old))

    losses = {fit.name: [] for fit in fits}
    skipped = 0
    for _ in range(num_epochs):
        for idx in minibatch_indices(data.batch_size.numel(), num_minibatches, generator):
            mb = data if idx is None else data[idx]
            mb_mask = None if mask is None else (mask if idx is None else mask[idx])
            if mb_mask is not None and not bool(mb_mask.any()):
                skipped += len(fits)
                continue
            total, stepping = 0.0, []
            for fit, params, target, old in prepared:
                pred = fit.critic(mb.select(*fit.critic.in_keys)).get(fit.value_key)
                t, o = (target, old) if idx is None else (target[idx], old[idx])
                loss = clipped_value_loss(
                    pred,
                    o,
                    t,
                    clip_value=clip_value,
                    loss_type=loss_type,
                    huber_delta=huber_delta,
                    mask=mb_mask,
                )
                if not bool(torch.isfinite(loss)):
                    skipped += 1
                    continue
                total = total + loss
                stepping.append((fit, params))
                losses[fit.name].append(loss.detach())
            if not stepping:
                continue
            for fit, _ in stepping:
                fit.optimizer.zero_grad(set_to_none=True)
            total.backward()
            for fit, params in stepping:
                norm = torch.nn.utils.clip_grad_norm_(
                    params, max_grad_norm if max_grad_norm else float("inf")
                )
                if not bool(torch.isfinite(norm)):
                    skipped += 1
                    fit.optimizer.zero_grad(set_to_none=True)
                    continue
                fit.optimizer.step()
    for fit in fits:
        values = losses[fit.name]
        diag[f"loss_{fit.name}_critic"] = torch.stack(values).mean() if values else torch.zeros(())
    diag["skipped_steps"] = torch.tensor(skipped)
    return diag
