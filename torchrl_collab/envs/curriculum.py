"""Layout ramp: widen a scene family's ranges from its middle variant over training.

A scene family (:func:`~torchrl_collab.envs.scenes.gate_family`,
:func:`~torchrl_collab.envs.scenes.corridor_family`) draws each of its dimensions as
``low + u (high - low)`` with ``u ~ U(0, 1)``. Drawn over the whole range from the first
step, the corridor family's sharpest corners make every early episode collide; the cost
multipliers then climb before any episode has arrived, and the team learns to stop in the
first corridor (README, *Sensing policies on unseen gates*). :class:`LayoutRamp` draws
``u = 1/2 + s (u' - 1/2)`` instead, with the *spread* ``s`` growing from ``start`` to 1 over
``steps`` control steps of each env: training starts on the family's middle variant, which
the team learns to pass as it does the fixed scene, and meets the harder ones as it goes.

The spread is a function of the control steps each env has taken, ``t``: every collector
backend steps each of its envs as often as the direct backend's envs are stepped, so the
ramp is the same on all of them. A training-time curriculum only: evaluations build their
envs without it and draw over the full ranges.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class LayoutRamp:
    """Settings of the layout ramp of a training env on a scene family.

    ``spread(t) = start + (1 - start) * min(1, t / steps)`` after ``t`` control steps of each
    env.

    Args:
        steps: control steps of each env over which the spread reaches 1 (``>= 1``); a run
            of ``F`` frames on ``N`` envs takes ``F / N`` of them.
        start: the spread at the first step, in ``[0, 1]`` (0: only the middle variant).

    Examples:
        >>> ramp = LayoutRamp(steps=100)
        >>> [ramp.spread(t) for t in (0, 50, 100, 400)]
        [0.0, 0.5, 1.0, 1.0]
        >>> round(LayoutRamp(steps=100, start=0.2).spread(50), 6)  # 0.2 + 0.8 * 0.5
        0.6
        >>> LayoutRamp(steps=0)
        Traceback (most recent call last):
        ...
        ValueError: LayoutRamp: steps must be an integer >= 1, got 0
    """

    steps: int
    start: float = 0.0

    def __post_init__(self):
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ValueError(f"LayoutRamp: steps must be an integer >= 1, got {self.steps!r}")
        if not 0.0 <= self.start <= 1.0:
            raise ValueError(f"LayoutRamp: start must lie in [0, 1], got {self.start}")

    def spread(self, steps_taken: int) -> float:
        """The spread after ``steps_taken`` control steps of each env (``>= 0``)."""
        if steps_taken < 0:
            raise ValueError(f"LayoutRamp: steps_taken must be >= 0, got {steps_taken}")
        return self.start + (1.0 - self.start) * min(1.0, steps_taken / self.steps)


def spread_uniform(n: int, d: int, generator: torch.Generator, spread: float = 1.0) -> torch.Tensor:
    """``[n, d]`` float64 draws of ``1/2 + spread (u - 1/2)``, ``u ~ U(0, 1)``: uniform on the
    middle ``spread`` of the unit interval.

    Examples:
        >>> u = spread_uniform(1000, 2, torch.Generator().manual_seed(0), spread=0.5)
        >>> 0.25 <= float(u.min()) and float(u.max()) <= 0.75
        True
        >>> spread_uniform(4, 1, torch.Generator(), spread=0.0).flatten().tolist()
        [0.5, 0.5, 0.5, 0.5]
        >>> spread_uniform(4, 1, torch.Generator(), spread=1.5)
        Traceback (most recent call last):
        ...
        ValueError: spread must lie in [0, 1], got 1.5
    """
    if not 0.0 <= spread <= 1.0:
        raise ValueError(f"spread must lie in [0, 1], got {spread}")
    u = torch.rand(n, d, generator=generator, dtype=torch.float64)
    return u.sub_(0.5).mul_(spread).add_(0.5)
