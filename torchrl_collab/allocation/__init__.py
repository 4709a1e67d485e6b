"""Per-agent cost-budget allocation (the paper's "constraint allocation").

The team budget ``d = u - J_C`` is split into shares, one per agent, that sum to 1:

- :class:`EIAllocator`: Bayesian optimisation of the shares (SingleTaskGP on a sliding
  window, Expected Improvement / LogEI / qLogNEI), two agents or more.
- :class:`UniformAllocator`: equal shares (the paper's UCA baseline).
- :class:`FixedAllocator`: constant, user-given shares.
- :class:`HeldAllocator`: wraps one of them, holding each proposal for ``period``
  iterations and reporting their mean objective.

All share the :class:`BudgetAllocator` API: ``propose()``, ``observe(shares, F)``,
``budgets(d)``, ``objective(J_R, J_C)``, ``diagnostics()``, ``state_dict()`` /
``load_state_dict()``.

Examples:
    >>> from torchrl_collab.allocation import UniformAllocator
    >>> alloc = UniformAllocator(2)
    >>> alloc.budgets(alloc.objective(J_R=0.0, J_C=-1.0))  # any scalar d works
    tensor([0.5000, 0.5000])
"""

from torchrl_collab.allocation.acquisition import ACQUISITIONS, expected_improvement
from torchrl_collab.allocation.base import BudgetAllocator, FixedAllocator, UniformAllocator
from torchrl_collab.allocation.ei import EIAllocator
from torchrl_collab.allocation.held import HeldAllocator

__all__ = [
    "ACQUISITIONS",
    "BudgetAllocator",
    "EIAllocator",
    "FixedAllocator",
    "HeldAllocator",
    "UniformAllocator",
    "expected_improvement",
]
