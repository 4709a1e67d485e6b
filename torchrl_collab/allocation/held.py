"""``HeldAllocator``: keep each proposal for ``period`` iterations, and learn from their mean F.

The effect of a budget split on the team is slow: it acts through the per-agent
multipliers, which integrate the constraint residual over many iterations, while ``F``
of a single iteration is noisy. An allocator that proposes new shares every iteration
then scores each proposal by an iteration that mostly reflects the splits before it.
Holding each proposal for ``period`` iterations and reporting the mean objective over
them gives the inner allocator (EI) fewer, less noisy and more attributable
observations: the mean of ``period`` values has ``1 / sqrt(period)`` of one value's noise.

Holding alone does not make the observations attributable when the lag is longer than the
hold: the objective of a block then reflects the shares of the blocks before it. With
``lag = tau > 1`` the wrapper reports each block's mean F at the shares the multipliers
have actually reached, the proposals filtered by a first-order lag of ``tau`` iterations,
so that the inner allocator models F as a function of the state it steers, not of the
command it gave last.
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
    (and ``lag = 1``) it behaves as the inner allocator whenever every iteration observes
    an objective. The objective weights and the share bounds are the inner allocator's.

    With ``lag = tau``, every observed iteration ``i`` also moves the *filtered* shares
    ``s_bar_i = s_bar_{i-1} + (s_i - s_bar_{i-1}) / tau`` (``s_bar_0`` uniform,
    ``s_i`` the shares held at ``i``), and the inner allocator is told the block's mean
    ``s_bar`` in place of the shares it proposed: ``inner.observe(mean s_bar, mean F)``.
    ``tau = 1`` is ``s_bar_i = s_i``, the plain hold.

    Args:
        inner: the allocator whose proposals are held (an :class:`EIAllocator`, say).
        period: observations per proposal (an integer ``>= 1``).
        lag: ``tau``, in iterations (a finite number ``>= 1``): how slowly the team
            follows a new split. On the cart team the multipliers' lag is 30 to 45
            iterations (``benchmarks/allocation_surrogate.py``).

    Example:
        >>> from torchrl_collab.allocation import FixedAllocator
        >>> held = HeldAllocator(FixedAllocator([0.3, 0.7]), period=2)
        >>> shares = held.propose()
        >>> held.observe(shares, 1.0); held.propose() is not None
        True
        >>> held.observe(shares, 3.0); _ = held.propose()  # forwards the mean, F = 2
        >>> held.inner_observations
        [2.0]

        With a lag of 2 iterations from the uniform split, holding ``[0.9, 0.1]`` moves
        ``s_bar`` to 0.7 and then 0.8; the inner allocator is told their mean, 0.75:

        >>> lagged = HeldAllocator(FixedAllocator([0.9, 0.1]), period=2, lag=2.0)
        >>> for _ in range(2):
        ...     lagged.observe(lagged.propose(), 1.0)
        >>> _ = lagged.propose()
        >>> [round(v, 6) for v in lagged.inner_shares[-1].tolist()]
        [0.75, 0.25]
    """

    config_names = ("n_agents", "min_share", "period", "lag")

    def __init__(self, inner: BudgetAllocator, period: int, lag: float = 1.0) -> None:
        if not isinstance(inner, BudgetAllocator):
            raise TypeError(f"inner must be a BudgetAllocator, got {type(inner).__name__}")
        if isinstance(period, bool) or not isinstance(period, int) or period < 1:
            raise ValueError(f"period must be an integer >= 1, got {period!r}")
        if (
            isinstance(lag, bool)
            or not isinstance(lag, (int, float))
            or not math.isfinite(lag)
            or lag < 1
        ):
            raise ValueError(f"lag must be a finite number >= 1 (iterations), got {lag!r}")
        super().__init__(
            inner.n_agents,
            min_share=inner.min_share,
            reward_weight=inner.reward_weight,
            cost_weight=inner.cost_weight,
        )
        self.inner, self.period, self.lag = inner, period, float(lag)
        self._held: torch.Tensor | None = None
        self._sum, self._count = 0.0, 0
        # the filtered shares s_bar (from the uniform split) and their sum over the block
        self._level = torch.full((inner.n_agents,), 1.0 / inner.n_agents, dtype=torch.float64)
        self._level_sum = torch.zeros(inner.n_agents, dtype=torch.float64)
        #: the mean objectives forwarded to the inner allocator, in order
        self.inner_observations: list[float] = []
        #: the shares they were forwarded at (the held shares; the mean ``s_bar`` with a lag)
        self.inner_shares: list[torch.Tensor] = []

    def _propose(self) -> torch.Tensor:
        if self._held is None or self._count >= self.period:
            if self._held is not None and self._count:
                mean = self._sum / self._count
                shares = self._held if self.lag == 1.0 else self._level_sum / self._count
                self.inner.observe(shares, mean)
                self.inner_observations.append(mean)
                self.inner_shares.append(shares.clone())
            self._held = self.inner.propose().to(torch.float64)
            self._sum, self._count = 0.0, 0
            self._level_sum = torch.zeros_like(self._level_sum)
        return self._held.clone()

    def _record(self, shares: torch.Tensor, objective: float) -> None:
        if self._held is None or not torch.allclose(shares, self._held, atol=1e-6):
            raise ValueError(
                f"HeldAllocator observes the shares it holds ({self._held}), got {shares}"
            )
        self._sum += objective
        self._count += 1
        self._level = self._level + (self._held - self._level) / self.lag
        self._level_sum = self._level_sum + self._level

    def diagnostics(self) -> dict[str, float]:
        out = self.inner.diagnostics()
        out["held_observations"] = float(self._count)
        out["period"] = float(self.period)
        out["lag"] = self.lag
        if self.lag != 1.0:  # the split the team has reached, s_bar
            out.update({f"filtered_share_{i}": float(v) for i, v in enumerate(self._level)})
        return out

    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "inner": self.inner.state_dict(),
            "held": None if self._held is None else self._held.clone(),
            "held_sum": self._sum,
            "held_count": self._count,
            "inner_observations": list(self.inner_observations),
            "inner_shares": [v.clone() for v in self.inner_shares],
            "level": self._level.clone(),
            "level_sum": self._level_sum.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        held_sum = float(state["held_sum"])
        if not math.isfinite(held_sum):  # checked before anything is overwritten
            raise ValueError(f"state_dict has a non-finite held_sum {held_sum}")
        state = {"lag": 1.0, **state}  # saved before the lag existed: the plain hold
        super().load_state_dict(state)
        self.inner.load_state_dict(state["inner"])
        held = state["held"]
        self._held = None if held is None else torch.as_tensor(held, dtype=torch.float64).clone()
        self._sum, self._count = held_sum, int(state["held_count"])
        self.inner_observations = [float(v) for v in state["inner_observations"]]
        # checkpoints from before the lag existed carry no level: the uniform split
        if "level" in state:
            self.inner_shares = [
                torch.as_tensor(v, dtype=torch.float64).clone() for v in state["inner_shares"]
            ]
            self._level = torch.as_tensor(state["level"], dtype=torch.float64).clone()
            self._level_sum = torch.as_tensor(state["level_sum"], dtype=torch.float64).clone()

    def __repr__(self) -> str:
        lag = "" if self.lag == 1.0 else f", lag={self.lag:g}"
        return f"HeldAllocator({self.inner!r}, period={self.period}{lag})"
