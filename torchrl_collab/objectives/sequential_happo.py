"""Sequential HAPPO: the per-agent PPO step of the sequential loop, with per-agent budgets."""

from __future__ import annotations

from typing import Literal

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_collab.modules import MultiAgentPolicy
from torchrl_collab.objectives._optim import adam, guarded_step, mean_diagnostics
from torchrl_collab.objectives._utils import check_int, check_positive
from torchrl_collab.objectives.constraints import per_constraint
from torchrl_collab.objectives.happo import HAPPOLoss
from torchrl_collab.objectives.sequential import (
    ADVANTAGE,
    COST_ADVANTAGE,
    FACTOR,
    SequentialUpdate,
)

__all__ = ["SequentialHAPPOUpdate"]


class SequentialHAPPOUpdate(SequentialUpdate):
    """One iteration of sequential HAPPO, optionally with per-agent Lagrangian budgets (the paper).

    Each agent, in a fresh seeded random order, runs ``num_epochs`` x
    ``num_minibatches`` steps of its own :class:`HAPPOLoss` with its own Adam
    (``eps=1e-5``) and gradient-norm clip; then (``lagrangian=True``) its
    multiplier moves with its whole-batch cost surrogate against its budget
    ``c_i``. A step whose loss or gradient norm is non-finite is skipped and
    counted (``"skipped_steps"``), as is a minibatch with no valid sample
    (``"empty_steps"``); parameters never receive NaN. Defaults are HARL's.

    Args:
        policy (MultiAgentPolicy): the per-agent actors.
        reward_critic (TensorDictModule): ``V_R(s)``.
        cost_critic (TensorDictModule, optional): ``V_C(s)``; required with
            ``lagrangian=True``.

    Keyword Args:
        lagrangian (bool): per-agent Lagrangian term; ``False`` is plain HAPPO
            (the penalty baseline, cost folded into the reward by the env).
            Defaults to ``True``.
        lr (float): actors' Adam learning rate. Defaults to ``5e-4``.
        num_epochs (int): defaults to ``5``.
        num_minibatches (int): defaults to ``1``.
        clip_epsilon (float): defaults to ``0.2``.
        entropy_coeff (float): defaults to ``0.01``.
        multiplier_init, multiplier_lr, multiplier_max, multiplier_max_step, rescale_advantage,
        normalize_advantage: see :class:`HAPPOLoss`.
        critic_lr, critic_epochs (default ``num_epochs``), critic_minibatches
        (default ``num_minibatches``), and the rest: see
        :class:`SequentialUpdate`.

    ``update(batch, budgets)`` reads the keys of :class:`RewardCostGAE`
    (``("next", "agents", "reward" | "cost")``, ``("next", "done" |
    "terminated")``, the critics' ``"state"``), and per agent its view's
    ``"observation"`` and ``"action"``. It writes the estimator's entries into
    ``batch`` and returns the diagnostics: ``"order"``; ``"agents"``
    ``[n_agents]`` with ``loss_objective``, ``loss_entropy``, ``entropy``,
    ``clip_fraction``, ``kl_approx``, ``ESS``, ``factor_mean/min/max``,
    ``grad_norm``, ``skipped_steps``, ``empty_steps`` (means over the
    agent's steps), ``kl`` (after its update), ``cost_surrogate``,
    ``lagrange_multiplier`` (after its update), ``budget``,
    ``budget_per_step``; ``"critic"`` with ``loss_reward_critic``,
    ``loss_cost_critic``, ``explained_variance_reward`` / ``_cost``,
    ``skipped_steps``; ``"skipped_steps"``.

    With ``extra_cost_critics={"spacing": V_spacing}`` (see
    :class:`SequentialUpdate`), ``budgets`` is a ``[n_agents, n_constraints]``
    table or ``{"cost": [n_agents], "spacing": [n_agents]}``; every agent's
    :class:`HAPPOLoss` gets one multiplier per constraint, and the
    diagnostics add ``cost_surrogate_spacing``, ``lagrange_multiplier_spacing``,
    ``budget_spacing``, ``budget_per_step_spacing`` per agent and
    ``loss_cost_spacing_critic``, ``explained_variance_cost_spacing``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_collab.modules import AgentView, MultiAgentPolicy, make_actor, make_critic
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <...>
        >>> B, T, n, obs, state = 4, 8, 2, 5, 6
        >>> policy = MultiAgentPolicy([make_actor(obs, 3, num_cells=[16]) for _ in range(n)],
        ...                           [AgentView("agents", i) for i in range(n)])
        >>> update = SequentialHAPPOUpdate(
        ...     policy, make_critic(state_dim=state, num_cells=[16]),
        ...     make_critic(state_dim=state, value_key="cost_value", num_cells=[16]), seed=0,
        ... )
        >>> batch = TensorDict({
        ...     ("agents", "observation"): torch.randn(B, T, n, obs),
        ...     "state": torch.randn(B, T, state),
        ...     ("next", "state"): torch.randn(B, T, state),
        ...     ("next", "agents", "reward"): torch.randn(B, T, 1, 1).expand(B, T, n, 1),
        ...     ("next", "agents", "cost"): torch.rand(B, T, 1, 1).expand(B, T, n, 1),
        ...     ("next", "done"): torch.zeros(B, T, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(B, T, 1, dtype=torch.bool),
        ... }, [B, T])
        >>> with torch.no_grad():
        ...     batch = policy(batch)
        >>> d = 2.0  # u - J_C, from the team's recent episodes
        >>> diag = update(batch, budgets=torch.tensor([0.7, 0.3]) * d)
        >>> diag["order"].shape, diag["agents", "lagrange_multiplier"].shape
        (torch.Size([2]), torch.Size([2]))
    """

    def __init__(
        self,
        policy: MultiAgentPolicy,
        reward_critic: TensorDictModule,
        cost_critic: TensorDictModule | None = None,
        *,
        lagrangian: bool = True,
        lr: float = 5e-4,
        num_epochs: int = 5,
        num_minibatches: int = 1,
        clip_epsilon: float = 0.2,
        entropy_coeff: float = 0.01,
        normalize_advantage: bool = True,
        multiplier_init: float = 0.0,
        multiplier_lr: float = 1.0,
        multiplier_max: float | None = None,
        multiplier_max_step: float | None = None,
        rescale_advantage: bool = True,
        critic_epochs: int | None = None,
        critic_minibatches: int | None = None,
        cost_surrogate_type: Literal["marginal", "weighted"] = "marginal",
        **kwargs,
    ):
        check_positive("lr", lr)
        check_int("num_epochs", num_epochs)
        check_int("num_minibatches", num_minibatches)
        if lagrangian and cost_critic is None:
            raise ValueError(
                "lagrangian=True needs a cost_critic (V_C) to estimate the cost advantage."
            )
        if kwargs.get("extra_cost_critics") and not lagrangian:
            raise ValueError(
                "extra_cost_critics are Lagrangian constraints: they need lagrangian=True."
            )
        super().__init__(
            policy,
            reward_critic,
            cost_critic,
            critic_epochs=num_epochs if critic_epochs is None else critic_epochs,
            critic_minibatches=num_minibatches
            if critic_minibatches is None
            else critic_minibatches,
            cost_surrogate_type=cost_surrogate_type,
            **kwargs,
        )
        self.lagrangian = lagrangian
        self.requires_budgets = lagrangian
        self.num_epochs = num_epochs
        self.num_minibatches = num_minibatches
        losses = []
        for actor in policy.actors:
            loss = HAPPOLoss(
                actor,
                clip_epsilon=clip_epsilon,
                entropy_coeff=entropy_coeff,
                normalize_advantage=normalize_advantage,
                lagrangian=lagrangian,
                gamma=self.gamma,
                multiplier_init=multiplier_init,
                multiplier_lr=multiplier_lr,
                multiplier_max=multiplier_max,
                multiplier_max_step=multiplier_max_step,
                rescale_advantage=rescale_advantage,
                cost_surrogate_type=cost_surrogate_type,
                extra_costs=tuple(self.extra_cost_critics) if lagrangian else (),
                # L_C is measured on the whole batch after the agent's steps (forward)
                report_cost_surrogate=False,
                # the loss uses the actor's own parameters: one optimiser per agent
                functional=False,
            )
            loss.set_keys(advantage=ADVANTAGE, cost_advantage=COST_ADVANTAGE, factor=FACTOR)
            if self.mask_key is not None:
                loss.loss_mask_key = self.mask_key
            losses.append(loss)
        self.losses = nn.ModuleList(losses)
        # One Adam per agent: Adam moves a parameter whose gradient is a zero
        # tensor (momentum), so a shared optimiser would move the agents that
        # are not being updated unless every gradient were reset to None.
        self.actor_optimizers = [adam(a.parameters(), lr=lr) for a in policy.actors]

    def _minibatch_counts(self):
        return {**super()._minibatch_counts(), "num_minibatches": self.num_minibatches}

    def _update_agent(self, agent, data, budget):
        loss_module = self.losses[agent]
        optimizer = self.actor_optimizers[agent]
        params = [p for p in self.policy.actors[agent].parameters() if p.requires_grad]
        if self.lagrangian:
            loss_module.set_budget(budget, episode_length=self.episode_length)
        mask = data.get(self.mask_key, None) if self.mask_key is not None else None
        stats, last, skipped, empty = [], None, 0, 0
        for _ in range(self.num_epochs):
            for idx in self._minibatches(data.batch_size.numel(), self.num_minibatches):
                mb = data if idx is None else data[idx]
                if mask is not None and not bool((mask if idx is None else mask[idx]).any()):
                    empty += 1
                    continue
                out = loss_module(mb)
                last = out
                total = out["loss_objective"] + out.get("loss_entropy", 0.0)
                grad_norm = guarded_step(optimizer, params, total, self.max_grad_norm)
                if grad_norm is None:
                    skipped += 1
                    continue
                out = out.detach()
                out.set("grad_norm", grad_norm)
                stats.append(out)
        row = {}
        if stats:
            row = mean_diagnostics(stats)
        elif last is not None:
            row = {k: v.detach() for k, v in last.items()}
        row["skipped_steps"] = torch.tensor(float(skipped))
        row["empty_steps"] = torch.tensor(float(empty))
        return row

    def _after_agent(self, agent, cost_surrogate, budget):
        if not self.lagrangian:
            return {}
        loss = self.losses[agent]
        if len(self.cost_names) == 1:
            return {"lagrange_multiplier": loss.update_multiplier(cost_surrogate)}
        lambdas = loss.update_multipliers(cost_surrogate)
        return per_constraint("lagrange_multiplier", lambdas, self.cost_names)
