"""Common API of budget allocators, and the fixed / uniform (UCA) baselines.

An allocator splits a team cost budget ``d = u - J_C`` between agents: every training
iteration ``propose()`` returns ``n_agents`` shares (each ``>= min_share``, summing to 1),
``budgets(d)`` turns them into per-agent budgets summing to ``d``, and
``observe(shares, objective(J_R, J_C))`` reports how the team did.

Allocators work with *shares* of ``d``, not with budgets: ``d`` moves every iteration as
the cost estimate changes, and shares keep observations of different iterations
comparable (and keep the search space fixed).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

import torch

from torchrl_collab.allocation.simplex import check_share_config, validate_shares

__all__ = ["BudgetAllocator", "FixedAllocator", "UniformAllocator"]


def _check_weight(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be >= 0 (the weights are non-negative), got {value}")
    return float(value)


def _as_scalar(value: Any, name: str) -> float:
    """A python float from a number or a one-element tensor / array."""
    try:
        tensor = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name} must be a number or a 0-d tensor, got {value!r}") from err
    if tensor.numel() != 1:
        raise ValueError(
            f"{name} must be a number or a 0-d tensor, got shape {tuple(tensor.shape)}"
        )
    return float(tensor.reshape(()))


class BudgetAllocator(ABC):
    """Base class of the allocators: validation, budgets, objective, counters, state.

    Subclasses implement :meth:`_propose` (float64 shares on the truncated simplex) and,
    when they learn from observations, :meth:`_record`.

    Args:
        n_agents: number of agents sharing the budget (``>= 1``).

    Keyword Args:
        min_share: lower bound on every share, in ``[0, 1 / n_agents]``.
        reward_weight: ``w1 >= 0`` of the objective ``F = w1 J_R - w2 J_C``.
        cost_weight: ``w2 >= 0`` of the objective.
    """

    #: Diagnostic counters; subclasses extend the tuple with their fallback reasons.
    counter_names: tuple[str, ...] = ("non_finite_objective_dropped",)
    #: Attributes a state_dict must agree on to be loaded (same search space / search).
    config_names: tuple[str, ...] = ("n_agents", "min_share")

    def __init__(
        self,
        n_agents: int,
        *,
        min_share: float = 0.0,
        reward_weight: float = 1.0,
        cost_weight: float = 1.0,
    ) -> None:
        check_share_config(n_agents, min_share)
        self.n_agents = n_agents
        self.min_share = float(min_share)
        self.reward_weight = _check_weight(reward_weight, "reward_weight")
        self.cost_weight = _check_weight(cost_weight, "cost_weight")
        if self.reward_weight == 0 and self.cost_weight == 0:
            raise ValueError(
                "reward_weight and cost_weight must not both be 0 (F would be constant)"
            )
        self._last_shares: torch.Tensor | None = None
        self._counters = dict.fromkeys(self.counter_names, 0)
        self._rounds = 0
        self._observations = 0

    # ----------------------------------------------------------------- public API
    def propose(self) -> torch.Tensor:
        """Shares for the next iteration: ``n_agents`` floats ``>= min_share`` summing to 1."""
        shares = self._propose()
        self._last_shares = shares
        self._rounds += 1
        return shares.to(torch.get_default_dtype())

    def observe(
        self, shares: torch.Tensor | Sequence[float], objective: float | torch.Tensor
    ) -> None:
        """Record that ``shares`` gave the team objective ``objective`` (``F``).

        Non-finite objectives (a diverged iteration) are dropped and counted under
        ``"non_finite_objective_dropped"``, so one bad iteration cannot poison the model.

        Raises:
            ValueError: ``shares`` has the wrong length, does not sum to 1 or has an entry
                below ``min_share``; ``objective`` is not a scalar.
        """
        x = validate_shares(shares, n_agents=self.n_agents, min_share=self.min_share)
        y = _as_scalar(objective, "objective")
        if not math.isfinite(y):
            self._counters["non_finite_objective_dropped"] += 1
            return
        self._observations += 1
        self._record(x, y)

    def budgets(self, d: float | torch.Tensor) -> torch.Tensor:
        """Per-agent budgets ``last_shares * d``; they sum to ``d`` for any sign of ``d``.

        Raises:
            RuntimeError: nothing was proposed yet.
            ValueError: ``d`` is not a finite scalar.
        """
        if self._last_shares is None:
            raise RuntimeError(f"{type(self).__name__}.budgets() needs a propose() call first")
        d_value = _as_scalar(d, "d")
        if not math.isfinite(d_value):
            raise ValueError(f"d must be finite, got {d_value}")
        return (self._last_shares * d_value).to(torch.get_default_dtype())

    def objective(
        self, J_R: float | torch.Tensor, J_C: float | torch.Tensor
    ) -> float | torch.Tensor:
        """The paper's team objective ``F = reward_weight * J_R - cost_weight * J_C``."""
        return self.reward_weight * J_R - self.cost_weight * J_C

    @property
    def last_shares(self) -> torch.Tensor | None:
        """The shares of the last :meth:`propose` call (``None`` before the first)."""
        if self._last_shares is None:
            return None
        return self._last_shares.to(torch.get_default_dtype())

    def diagnostics(self) -> dict[str, float]:
        """Counters and last values, all floats, ready for a logger."""
        out = {"rounds": float(self._rounds), "observations": float(self._observations)}
        out.update({name: float(count) for name, count in self._counters.items()})
        if self._last_shares is not None:
            out.update({f"share_{i}": float(s) for i, s in enumerate(self._last_shares)})
        return out

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume the same search (tensors, numbers and strings only)."""
        return {
            "allocator": type(self).__name__,
            **{name: getattr(self, name) for name in self.config_names},
            "rounds": self._rounds,
            "observations": self._observations,
            "counters": dict(self._counters),
            "last_shares": None if self._last_shares is None else self._last_shares.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output; the allocator configuration must match."""
        expected = {"allocator": type(self).__name__}
        expected |= {name: getattr(self, name) for name in self.config_names}
        for key, mine in expected.items():
            if state.get(key) != mine:
                raise ValueError(
                    f"state_dict was saved with {key}={state.get(key)!r}, "
                    f"this allocator has {key}={mine!r}"
                )
        self._rounds = int(state["rounds"])
        self._observations = int(state["observations"])
        self._counters = dict.fromkeys(self.counter_names, 0) | {
            k: int(v) for k, v in state["counters"].items()
        }
        last = state["last_shares"]
        self._last_shares = (
            None if last is None else torch.as_tensor(last, dtype=torch.float64).clone()
        )

    # ------------------------------------------------------------ subclass hooks
    @abstractmethod
    def _propose(self) -> torch.Tensor:
        """Float64 shares of shape ``(n_agents,)`` on the truncated simplex."""

    def _record(self, shares: torch.Tensor, objective: float) -> None:  # noqa: B027
        """Learn from one validated, finite observation (no-op for static allocators)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_agents={self.n_agents}, min_share={self.min_share})"


class FixedAllocator(BudgetAllocator):
    """Always proposes the same shares (a hand-tuned split, or an ablation).

    Args:
        shares: ``n_agents`` shares, each ``>= min_share``, summing to 1.

    Keyword Args:
        min_share: lower bound the shares are checked against.
        reward_weight: ``w1`` of :meth:`objective`.
        cost_weight: ``w2`` of :meth:`objective`.

    Examples:
        >>> alloc = FixedAllocator([0.7, 0.3])
        >>> alloc.propose()
        tensor([0.7000, 0.3000])
        >>> alloc.budgets(-2.0)  # an over-spent team shares the deficit
        tensor([-1.4000, -0.6000])
        >>> alloc.observe([0.7, 0.3], alloc.objective(J_R=5.0, J_C=1.0))
        >>> alloc.diagnostics()["observations"]
        1.0
    """

    def __init__(
        self,
        shares: torch.Tensor | Sequence[float],
        *,
        min_share: float = 0.0,
        reward_weight: float = 1.0,
        cost_weight: float = 1.0,
    ) -> None:
        n_agents = int(torch.as_tensor(shares).numel())
        super().__init__(
            n_agents, min_share=min_share, reward_weight=reward_weight, cost_weight=cost_weight
        )
        self._shares = validate_shares(shares, n_agents=n_agents, min_share=self.min_share)
        self._last_shares = self._shares.clone()  # budgets() works before the first propose()

    def _propose(self) -> torch.Tensor:
        return self._shares.clone()


class UniformAllocator(FixedAllocator):
    """Equal shares ``1 / n_agents``: the paper's UCA baseline.

    Args:
        n_agents: number of agents.

    Keyword Args:
        reward_weight: ``w1`` of :meth:`objective`.
        cost_weight: ``w2`` of :meth:`objective`.

    Examples:
        >>> alloc = UniformAllocator(4)
        >>> alloc.propose()
        tensor([0.2500, 0.2500, 0.2500, 0.2500])
        >>> alloc.budgets(torch.tensor(2.0)).sum()
        tensor(2.)
    """

    def __init__(
        self, n_agents: int, *, reward_weight: float = 1.0, cost_weight: float = 1.0
    ) -> None:
        check_share_config(n_agents, 0.0)
        super().__init__(
            torch.full((n_agents,), 1.0 / n_agents, dtype=torch.float64),
            reward_weight=reward_weight,
            cost_weight=cost_weight,
        )

    def __repr__(self) -> str:
        return f"UniformAllocator(n_agents={self.n_agents})"
