"""Objectives: reward/cost estimation, sequential HAPPO (+ per-agent Lagrangian), MACPO, MAPPO.

- :class:`RewardCostGAE`: reward and cost advantages / targets from ``V_R(s)``
  and ``V_C(s)``, each with its own value normaliser.
- :class:`HAPPOLoss`: one agent's factor-weighted clipped surrogate, with an
  optional per-agent Lagrange multiplier and budget.
- :class:`SequentialHAPPOUpdate`: one iteration of the paper's update (random
  agent order, correction factor, per-agent budgets, both critics).
- :class:`MACPOUpdate`: the same loop with a CPO trust-region step per agent.
- :class:`MAPPOUpdate`: TorchRL's ``MAPPOLoss`` behind the same call signature.

Several constraints (each with its own critic, budget and multiplier per agent):
``extra_cost_critics`` / ``extra_costs`` on the estimator, the loss and the
update; naming and budget tables in :mod:`torchrl_collab.objectives.constraints`.
"""

from torchrl_collab.objectives.constraints import PRIMARY_COST, budget_table, constraint_key
from torchrl_collab.objectives.critic import clipped_value_loss
from torchrl_collab.objectives.estimators import RewardCostGAE
from torchrl_collab.objectives.happo import HAPPOLoss
from torchrl_collab.objectives.lagrangian import (
    COST_SURROGATE_TYPES,
    LagrangeMultiplier,
    cost_surrogate,
    effective_horizon,
    episode_to_step_budget,
)
from torchrl_collab.objectives.macpo import MACPOUpdate, conjugate_gradient, cpo_direction
from torchrl_collab.objectives.mappo import MAPPOUpdate, make_mappo_modules
from torchrl_collab.objectives.sequential import BUDGET_HORIZONS, SequentialUpdate
from torchrl_collab.objectives.sequential_happo import SequentialHAPPOUpdate

__all__ = [
    "BUDGET_HORIZONS",
    "COST_SURROGATE_TYPES",
    "HAPPOLoss",
    "LagrangeMultiplier",
    "MACPOUpdate",
    "MAPPOUpdate",
    "PRIMARY_COST",
    "RewardCostGAE",
    "SequentialHAPPOUpdate",
    "SequentialUpdate",
    "budget_table",
    "clipped_value_loss",
    "conjugate_gradient",
    "constraint_key",
    "cost_surrogate",
    "cpo_direction",
    "effective_horizon",
    "episode_to_step_budget",
    "make_mappo_modules",
]
