"""``HeldAllocator``: keep each proposal for ``period`` iterations, and learn from their mean F.

The effect of a budget split on the team is slow: it acts through the per-agent
multipliers, which integrate the constraint residual over many iterations, while ``F``
of a single iteration is noisy. An allocator that proposes new shares every iteration
then scores each proposal by an iteration that mostly reflects the splits before it.
Holding each proposal for ``period`` iterations and reporting the mean objective over
them gives the inner allocator (EI) fewer, less noisy and more attributable
observations: the mean of ``period`` values has ``1 / sqrt(period)`` of one value's noise.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from torchrl_collab.allocation.base import BudgetAllocator

__all__ = ["HeldAllocator"]


class HeldAllocator(BudgetAllocator):
    """Wraps an allocator: its proposals are held for ``period`` observations each.

    ``propose()`` returns the held shares until ``period`` objectives were observed for
    them; the next ``propose()`` reports their mean to the inner allocator
    (``inner.observe(shares, mean F)``) and asks it for new shares. With ``period = 1``
    it behaves as the inner allocator whenever every iteration observes an objective.
    The objective weights and the share bounds are the inner allocator's.

    Args:
        inner: the allocator whose proposals are held (an :class:`EIAllocator`, say).
        period: observations per proposal (an integer ``>= 1``).

    Example:
        >>> from torchrl_collab.allocation import FixedAllocator
        >>> held = HeldAllocator(FixedAllocator([0.3, 0.7]), period=2)
        >>> shares = held.propose()
        >>> held.observe(shares, 1.0); held.propose() is not None
        True
        >>> held.observe(shares, 3.0); _ = held.propose()  # forwards the mean, F = 2
        >>> held.inner_observations
        [2.0]
    """

    config_names = ("n_agents", "min_share", "period")

    def __init__(self, inner: BudgetAllocator, period: int) -> None:
        if not isinstance(inner, BudgetAllocator):
            raise TypeError(f"inner must be a BudgetAllocator, got {type(inner).__name__}")
        if isinstance(period, bool) or not isinstance(period, int) or period < 1:
            raise ValueError(f"period must be an integer >= 1, got {period!r}")
        super().__init__(
            inner.n_agents,
            min_share=inner.min_share,
            reward_weight=inner.reward_weight,
            cost_weight=inner.cost_weight,
        )
        self.inner, self.period = inner, period
        self._held: torch.Tensor | None = None
        self._sum, self._count = 0.0, 0
        #: the mean objectives forwarded to the inner allocator, in order
        self.inner_observations: list[float] = []

    def _propose(self) -> torch.Tensor:
        if self._held is None or self._count >= self.period:
            if self._held is not None and self._count:
                mean = self._sum / self._count
                self.inner.observe(self._held, mean)
                self.inner_observations.append(mean)
            self._held = self.inner.propose().to(torch.float64)
            self._sum, self._count = 0.0, 0
        return self._held.clone()

    def _record(self, shares: torch.Tensor, objective: float) -> None:
        if self._held is None or not torch.allclose(shares, self._held, atol=1e-6):
            raise ValueError(
                f"HeldAllocator observes the shares it holds ({self._held}), got {shares}"
            )
        self._sum += objective
        self._count += 1

    def diagnostics(self) -> dict[str, float]:
        out = self.inner.diagnostics()
        out["held_observations"] = float(self._count)
        out["period"] = float(self.period)
        return out

    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "inner": self.inner.state_dict(),
            "held": None if self._held is None else self._held.clone(),
            "held_sum": self._sum,
            "held_count": self._count,
            "inner_observations": list(self.inner_observations),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        held_sum = float(state["held_sum"])
        if not math.isfinite(held_sum):  # checked before anything is overwritten
            raise ValueError(f"state_dict has a non-finite held_sum {held_sum}")
        super().load_state_dict(state)
        self.inner.load_state_dict(state["inner"])
        held = state["held"]
        self._held = None if held is None else torch.as_tensor(held, dtype=torch.float64).clone()
        self._sum, self._count = held_sum, int(state["held_count"])
        self.inner_observations = [float(v) for v in state["inner_observations"]]

    def __repr__(self) -> str:
        return f"HeldAllocator({self.inner!r}, period={self.period})"
