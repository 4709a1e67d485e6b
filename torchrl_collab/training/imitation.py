"""Imitation before reinforcement: the actors learn a scripted expert's actions first (DAgger).

A forest policy trained from scratch never finds the way round a narrow junction, although
a planner that sees the layout does (README, *A team that knows the way passes every
layout*). :func:`dagger` distils such an expert into the actors, on their own observations,
by dataset aggregation (Ross, Gordon and Bagnell, AISTATS 2011): at each iteration the envs
run a mixture, each env following the expert with probability ``beta_k = beta ** k`` for the
iteration and the actors' mean otherwise, every visited
observation is labelled with the expert's action, and the actors' means are fitted to all
labels so far by least squares in units of the action bounds,

``L = mean_(t, i, d) ((mu_i(o_t,i)_d - clip(a*_t,i,d)) / high_d)^2``,

so that the student is trained on the states it visits itself, not only the expert's. The
actors' standard deviations are left as they are; reinforcement learning then starts from
the distilled means (``TrainConfig.imitation_iterations``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type


def imitation_loss(action: torch.Tensor, label: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """The mean squared error of the actors' means ``action`` against the expert's
    ``label`` clipped to ``[-high, high]``, both divided by ``high``.

    Examples:
        >>> high = torch.tensor([1.0, 0.5, 2.0])
        >>> loss = imitation_loss(torch.tensor([[0.5, 0.0, 0.0]]), torch.tensor([[3.0, 0.0, 0.0]]), high)
        >>> round(float(loss), 6)  # ((0.5 - 1) / 1)^2 / 3: the label clipped to the bound 1
        0.083333
    """
    clipped = torch.maximum(torch.minimum(label, high), -high)
    return ((action - clipped) / high).square().mean()


def dagger(
    policy,
    env,
    expert: Callable[[TensorDictBase], TensorDictBase],
    *,
    iterations: int = 8,
    steps: int = 200,
    beta: float = 0.5,
    epochs: int = 4,
    batch_size: int = 4096,
    lr: float = 1e-3,
    generator: torch.Generator | None = None,
) -> list[dict]:
    """Fit ``policy``'s means to ``expert`` on ``env`` by DAgger (see the module).

    Args:
        policy: the actors (a :class:`~torchrl_collab.modules.MultiAgentPolicy`); trained
            in place.
        env: the env they act in (``("agents", "observation")`` in, ``("agents", "action")``
            out, a batch of envs).
        expert: writes the expert's ``("agents", "action")`` into a tensordict of ``env``.

    Keyword Args:
        iterations: rounds of collection and fitting (>= 1); the first follows the expert
            everywhere.
        steps: env steps collected per round.
        beta: the share of envs following the expert decays as ``beta ** k`` after round 0.
        epochs, batch_size, lr: the least-squares fit after each round (Adam).
        generator: draws which envs follow the expert.

    Returns:
        one record per round: ``beta``, the samples so far, the fit's last loss, and the
        share of the round's episodes that ended at the destination and that touched.
    """
    if iterations < 1 or steps < 1:
        raise ValueError(f"dagger: iterations and steps must be >= 1, got {iterations}, {steps}")
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"dagger: beta must be in [0, 1], got {beta}")
    generator = generator or torch.Generator().manual_seed(0)
    high = env.action_spec["agents", "action"].space.high
    high = high.reshape(-1, *high.shape[-2:])[0]  # [n, 3]
    B = env.batch_size[0]
    params = [p for p in policy.parameters() if p.requires_grad]
    optimiser = torch.optim.Adam(params, lr=lr)
    observations, labels, records = [], [], []
    td = env.reset()
    for k in range(iterations):
        share = 1.0 if k == 0 else beta**k
        follow = torch.rand(B, generator=generator) < share
        ended = arrived = touched = 0
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(steps):
                label = expert(td.clone())["agents", "action"]
                acted = policy(td.clone())["agents", "action"]
                observations.append(td["agents", "observation"].clone())
                labels.append(label)
                td.set(("agents", "action"), torch.where(follow[:, None, None], label, acted))
                out, td = env.step_and_maybe_reset(td)
                done = out["next", "done"].reshape(B)
                if bool(done.any()):
                    episode = out["next", "episode"][done]
                    ended += int(done.sum())
                    arrived += int(episode["arrived"].sum())
                    touched += int(episode["collided"].sum())
                    # a new episode draws afresh whether the expert drives it
                    redraw = torch.rand(B, generator=generator) < share
                    follow = torch.where(done, redraw, follow)
        data = TensorDict(
            {"observation": torch.cat(observations), "label": torch.cat(labels)},
            batch_size=[len(observations) * B],
        )
        loss = _fit(policy, data, high, optimiser, epochs, batch_size, generator)
        records.append(
            {
                "iteration": k,
                "beta": share,
                "samples": data.batch_size[0],
                "loss": loss,
                "episodes": ended,
                "arrived": arrived / ended if ended else math.nan,
                "collided": touched / ended if ended else math.nan,
            }
        )
    return records


def _fit(policy, data, high, optimiser, epochs, batch_size, generator) -> float:
    """Least squares of the actors' means on the aggregated ``data``; the last batch's loss."""
    loss = torch.tensor(math.nan)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(epochs):
            order = torch.randperm(data.batch_size[0], generator=generator)
            for index in order.split(batch_size):
                batch = data[index]
                inputs = TensorDict({("agents", "observation"): batch["observation"]}, [len(index)])
                action = policy(inputs)["agents", "action"]
                loss = imitation_loss(action, batch["label"], high)
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
    return float(loss.detach())
