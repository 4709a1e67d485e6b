r"""Several constraints in one update: naming, budgets table, per-constraint diagnostics.

The paper has one team cost ``C`` with limit ``u``. A new task often adds
another constraint with its own limit (keep the robots' spacing, a speed
limit, a corridor centre line). Each constraint ``k`` is then its own
Lagrangian term: its own cost critic ``V_{C_k}`` and value normaliser, its own
advantage ``A_{C_k}``, and per agent its own budget ``c_{i,k}`` (the agents'
budgets of constraint ``k`` sum to ``d_k = u_k - J_{C_k}``) and multiplier
``lambda_{i,k} >= 0``. Agent ``i`` maximises the hybrid advantage

.. math::

    A = \frac{\hat A_R - \sum_k \lambda_{i,k} \hat A_{C_k}}{1 + \sum_k \lambda_{i,k}},

and each ``lambda_{i,k}`` moves with its own residual
``L_{C_k}^i - c_{i,k} / H``, ``H`` the budget horizon (``(1 - gamma^L) / (1 - gamma)``
at the mean episode length ``L``, ``1 / (1 - gamma)`` for endless episodes; see
:mod:`torchrl_collab.objectives.lagrangian` for the units, which are the same
for every constraint).

Naming: the paper's constraint is called ``"cost"`` and keeps every key it has
in the single-constraint API (``("agents", "cost")``, ``"cost_value"``,
``("agents", "cost_advantage")``, diagnostics ``"lagrange_multiplier"``...).
An extra constraint ``name`` uses the same keys with ``"_<name>"`` appended to
their last element: ``("agents", "cost_spacing")`` (the per-step cost the env
writes), ``("agents", "cost_advantage_spacing")``,
``("agents", "cost_value_target_spacing")``, diagnostics
``"lagrange_multiplier_spacing"``, ``"budget_spacing"``,
``"cost_surrogate_spacing"``. :func:`constraint_key` is that rule.

Budgets of a multi-constraint update are a ``[n_agents, n_constraints]``
table (column ``0`` the paper's ``"cost"``, then the extra constraints in the
order they were given) or a mapping ``{name: [n_agents]}``; see
:func:`budget_table`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import NestedKey, unravel_key

__all__ = ["PRIMARY_COST", "budget_table", "check_extra_cost_names", "constraint_key"]

#: The name of the paper's constraint, whose keys carry no suffix.
PRIMARY_COST = "cost"


def constraint_key(key: NestedKey, name: str) -> NestedKey:
    """The key of constraint ``name`` derived from the paper's constraint's ``key``.

    Example:
        >>> constraint_key(("agents", "cost_advantage"), "spacing")
        ('agents', 'cost_advantage_spacing')
        >>> constraint_key("lagrange_multiplier", "spacing")
        'lagrange_multiplier_spacing'
        >>> constraint_key(("agents", "cost"), "cost")  # the paper's constraint: unchanged
        ('agents', 'cost')
    """
    key = unravel_key(key)
    if name == PRIMARY_COST:
        return key
    if isinstance(key, str):
        return f"{key}_{name}"
    return (*key[:-1], f"{key[-1]}_{name}")


def check_extra_cost_names(names: Sequence[str], *, argument: str) -> tuple[str, ...]:
    """Validate the names of extra constraints: distinct identifiers, none named ``"cost"``."""
    names = tuple(names)
    for name in names:
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(
                f"{argument}: constraint names must be identifiers such as 'spacing', got {name!r}."
            )
        if name == PRIMARY_COST:
            raise ValueError(
                f"{argument}: {PRIMARY_COST!r} is the paper's constraint (the cost_critic); "
                "name the extra constraints after what they bound, e.g. 'spacing'."
            )
    if len(set(names)) != len(names):
        raise ValueError(f"{argument}: constraint names must be distinct, got {list(names)}.")
    return names


def budget_table(budgets, *, n_agents: int, constraint_names: Sequence[str]) -> torch.Tensor:
    """Budgets of several constraints as a finite ``[n_agents, n_constraints]`` tensor.

    Args:
        budgets: a ``[n_agents, n_constraints]`` tensor (columns in the order
            of ``constraint_names``) or a mapping ``{name: [n_agents]}`` with
            exactly ``constraint_names`` as keys; each column holds the
            agents' budgets of one constraint (discounted-episode-cost units,
            summing to that constraint's ``d_k = u_k - J_{C_k}``).

    Example:
        >>> budget_table({"cost": [0.8, 0.2], "spacing": [1.0, 1.0]}, n_agents=2,
        ...              constraint_names=("cost", "spacing"))
        tensor([[0.8000, 1.0000],
                [0.2000, 1.0000]])
    """
    names = tuple(constraint_names)
    shape = [n_agents, len(names)]
    if isinstance(budgets, Mapping):
        if set(budgets) != set(names):
            raise ValueError(
                f"budgets must have one entry per constraint {list(names)}, got {sorted(budgets)}."
            )
        columns = []
        for name in names:
            column = torch.as_tensor(budgets[name], dtype=torch.get_default_dtype())
            if column.shape != (n_agents,):
                raise ValueError(
                    f"budgets[{name!r}] must have shape [n_agents] = [{n_agents}], got "
                    f"{list(column.shape)}."
                )
            columns.append(column)
        table = torch.stack(columns, -1)
    else:
        table = torch.as_tensor(budgets, dtype=torch.get_default_dtype())
        if list(table.shape) != shape:
            raise ValueError(
                f"budgets must have shape [n_agents, n_constraints] = {shape} (columns "
                f"{list(names)}), or be a mapping {{name: [n_agents]}}; got shape "
                f"{list(table.shape)}."
            )
    if not bool(torch.isfinite(table).all()):
        raise ValueError(f"budgets must be finite, got {table.tolist()}.")
    return table


def per_constraint(
    name: str, values: torch.Tensor, constraint_names: Sequence[str]
) -> dict[str, torch.Tensor]:
    """``{"budget": v[0], "budget_spacing": v[1]}`` from a ``[n_constraints]`` tensor.

    A 0-d ``values`` is the single-constraint case: ``{name: values}``.
    """
    if values.ndim == 0:
        return {name: values}
    return {constraint_key(name, c): values[k] for k, c in enumerate(constraint_names)}
