"""One iteration of a sequential (HAPPO-family) update, with a pluggable per-agent step."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import PopArtValueNorm

from torchrl_collab.modules import MultiAgentPolicy, row_chunks
from torchrl_collab.objectives._optim import adam
from torchrl_collab.objectives._utils import (
    check_int,
    check_positive,
    check_unit_interval,
    masked_mean,
)
from torchrl_collab.objectives.constraints import (
    budget_table,
    constraint_key,
    per_constraint,
)
from torchrl_collab.objectives.critic import (
    CRITIC_LOSSES,
    CriticFit,
    fit_critics,
    minibatch_indices,
)
from torchrl_collab.objectives.estimators import RewardCostGAE
from torchrl_collab.objectives.lagrangian import (
    COST_SURROGATE_TYPES,
    cost_surrogate,
    effective_horizon,
    episode_to_step_budget,
)

__all__ = ["BUDGET_HORIZONS", "SequentialUpdate"]

#: Allowed values of ``budget_horizon``: how episode-unit budgets become per-step bounds.
BUDGET_HORIZONS = ("episode", "discounted")

# Entries of the per-agent tensordicts the loop hands to an agent step.
ADVANTAGE = "advantage"
COST_ADVANTAGE = "cost_advantage"
FACTOR = "factor"


class SequentialUpdate(nn.Module):
    """The sequential update loop of HAPPO-family methods; subclasses define the per-agent step.

    One call runs one iteration on a collected ``[*B, T]`` batch:

    1. reward and cost advantages from the centralised critics, once, before
       any actor moves (:class:`RewardCostGAE`);
    2. a seeded random permutation of the agents (returned as ``"order"``);
    3. for each agent in that order: its log-probabilities over the whole
       batch *before* its update (not the rollout ones), its step
       (:meth:`_update_agent`, e.g. PPO epochs or a trust-region step) with
       the correction factor ``M`` of the agents already updated, then its
       ratio, its cost surrogate ``L_C`` and :meth:`_after_agent` (e.g. the
       multiplier update), and ``M <- M * ratio``;
    4. both critics, on normalised targets (:func:`fit_critics`).

    Several constraints: ``extra_cost_critics={"spacing": V_spacing}`` adds
    constraints beside the paper's cost (see
    :mod:`torchrl_collab.objectives.constraints`). Each gets its own critic
    (own Adam, own value normaliser), advantage and cost surrogate; the
    budgets become a ``[n_agents, n_constraints]`` table (or
    ``{name: [n_agents]}``), and the hooks receive agent ``i``'s row:
    ``budget`` and ``cost_surrogate`` are then ``[n_constraints]`` tensors
    ordered as :attr:`cost_names` (0-d with one constraint, as before). The
    per-agent data holds each extra raw advantage at
    ``"cost_advantage_<name>"``.

    Only agent ``i``'s own optimiser / step touches agent ``i``; the others
    are left bit-identical.

    Args:
        policy (MultiAgentPolicy): the per-agent actors and their views.
        reward_critic (TensorDictModule): ``V_R(s)``.
        cost_critic (TensorDictModule, optional): ``V_C(s)``.

    Keyword Args:
        estimator (RewardCostGAE, optional): defaults to one over the given
            critics with ``gamma``, ``lmbda`` and, if ``value_norm``, one
            :class:`~torchrl.modules.PopArtValueNorm` per critic.
        gamma (float): discount. Defaults to ``0.99``.
        lmbda (float): GAE lambda. Defaults to ``0.95``.
        value_norm (bool): normalise each critic's targets. Defaults to ``True``.
        critic_lr (float): Adam learning rate of the critics. Defaults to ``5e-4``.
        critic_epochs (int): defaults to ``5``.
        critic_minibatches (int): defaults to ``1``.
        max_grad_norm (float, optional): gradient-norm clip. Defaults to ``10.0``.
        clip_value (float, optional): value-clip radius (normalised units).
            Defaults to ``0.2``.
        critic_loss (str): ``"huber"`` (HARL, delta ``huber_delta``) or ``"mse"``.
        huber_delta (float): defaults to ``10.0``.
        cost_surrogate_type (str): ``"marginal"`` or ``"weighted"``, see
            :func:`~torchrl_collab.objectives.cost_surrogate`.
        budget_horizon (str): how episode-unit budgets become per-step bounds
            (see :mod:`torchrl_collab.objectives.lagrangian`): ``"episode"``
            (default) divides by the expected discounted episode length, with
            the mean length estimated from the batch: the mean step count at the
            episode ends where the batch has one (TorchRL's ``StepCounter``),
            samples per episode end otherwise (``1 / (1 - gamma)`` when no
            episode ended); ``"discounted"`` always
            uses ``1 / (1 - gamma)`` (SafePO's conversion).
        mask_key (NestedKey, optional): boolean entry ``[*B, T]`` marking valid
            steps, if present in a batch. Defaults to ``("collector", "mask")``.
        seed (int, optional): seed of the agent order and minibatch shuffles.
            Defaults to a draw from torch's global generator.
        extra_cost_critics (Mapping[str, TensorDictModule], optional):
            ``{name: V_{C_name}(s)}``, one per extra constraint (needs
            ``cost_critic``); each writes its own value key, e.g.
            ``make_critic(env, value_key="cost_value_spacing")``. Defaults to
            the ``estimator``'s (none when the update builds the estimator).
        chunk_size (int, optional): rows per network pass during the
            iteration (:func:`~torchrl_collab.modules.row_chunks`, for networks
            built by :mod:`torchrl_collab.modules`): the same values and
            gradients as one pass, up to float rounding, and faster on a CPU
            for large minibatches (the hidden layers of a chunk stay in the
            cache). ``None``: each minibatch in one pass. Defaults to ``8192``.
    """

    requires_budgets: bool = False

    def __init__(
        self,
        policy: MultiAgentPolicy,
        reward_critic: TensorDictModule,
        cost_critic: TensorDictModule | None = None,
        *,
        estimator: RewardCostGAE | None = None,
        gamma: float = 0.99,
        lmbda: float = 0.95,
        value_norm: bool = True,
        critic_lr: float = 5e-4,
        critic_epochs: int = 5,
        critic_minibatches: int = 1,
        max_grad_norm: float | None = 10.0,
        clip_value: float | None = 0.2,
        critic_loss: Literal["huber", "mse"] = "huber",
        huber_delta: float = 10.0,
        cost_surrogate_type: Literal["marginal", "weighted"] = "marginal",
        budget_horizon: Literal["episode", "discounted"] = "episode",
        mask_key: NestedKey | None = ("collector", "mask"),
        seed: int | None = None,
        extra_cost_critics: Mapping[str, TensorDictModule] | None = None,
        chunk_size: int | None = 8192,
    ):
        super().__init__()
        if chunk_size is not None:
            check_int("chunk_size", chunk_size)
        self.chunk_size = chunk_size
        if budget_horizon not in BUDGET_HORIZONS:
            raise ValueError(
                f"budget_horizon must be one of {BUDGET_HORIZONS}, got {budget_horizon!r}."
            )
        self.budget_horizon = budget_horizon
        self.episode_length: float | None = None  # estimated from each batch
        if not isinstance(policy, MultiAgentPolicy):
            raise TypeError(
                "policy must be a MultiAgentPolicy (see make_agent_actors), got "
                f"{type(policy).__name__}."
            )
        check_unit_interval("gamma", gamma, closed_right=False)
        check_unit_interval("lmbda", lmbda, closed_right=True)
        check_positive("critic_lr", critic_lr)
        check_int("critic_epochs", critic_epochs)
        check_int("critic_minibatches", critic_minibatches)
        check_positive("max_grad_norm", max_grad_norm, allow_none=True)
        check_positive("clip_value", clip_value, allow_none=True)
        check_positive("huber_delta", huber_delta)
        if critic_loss not in CRITIC_LOSSES:
            raise ValueError(f"critic_loss must be one of {CRITIC_LOSSES}, got {critic_loss!r}.")
        if cost_surrogate_type not in COST_SURROGATE_TYPES:
            raise ValueError(
                f"cost_surrogate_type must be one of {COST_SURROGATE_TYPES}, "
                f"got {cost_surrogate_type!r}."
            )
        self.policy = policy
        self.reward_critic = reward_critic
        self.cost_critic = cost_critic
        if estimator is None:
            extra_cost_critics = dict(extra_cost_critics or {})
            extra_norms = {name: PopArtValueNorm(shape=1) for name in extra_cost_critics}
            estimator = RewardCostGAE(
                reward_critic,
                cost_critic,
                gamma=gamma,
                lmbda=lmbda,
                reward_value_norm=PopArtValueNorm(shape=1) if value_norm else None,
                cost_value_norm=PopArtValueNorm(shape=1)
                if value_norm and cost_critic is not None
                else None,
                extra_cost_critics=extra_cost_critics,
                extra_cost_value_norms=extra_norms if value_norm else None,
            )
        elif (
            estimator.reward_critic is not reward_critic or estimator.cost_critic is not cost_critic
        ):
            raise ValueError(
                "estimator must be built on the same reward_critic and cost_critic as the update."
            )
        elif extra_cost_critics is not None and dict(estimator.extra_cost_critics) != dict(
            extra_cost_critics
        ):
            raise ValueError(
                "estimator must be built on the same extra_cost_critics as the update, got "
                f"{list(estimator.extra_cost_critics)} and {list(extra_cost_critics)}."
            )
        self.estimator = estimator
        self.gamma = estimator.gamma
        self.critic_epochs = critic_epochs
        self.critic_minibatches = critic_minibatches
        self.max_grad_norm = max_grad_norm
        self.clip_value = clip_value
        self.critic_loss = critic_loss
        self.huber_delta = huber_delta
        self.cost_surrogate_type = cost_surrogate_type
        self.mask_key = None if mask_key is None else unravel_key(mask_key)
        self.extra_cost_critics = estimator.extra_cost_critics
        critics = [reward_critic] + ([cost_critic] if cost_critic is not None else [])
        critics += list(self.extra_cost_critics.values())
        self.critic_optimizers = [adam(c.parameters(), lr=critic_lr) for c in critics]
        self.generator = torch.Generator()
        self.generator.manual_seed(
            int(torch.randint(0, 2**62, ()).item()) if seed is None else int(seed)
        )

    # -- hooks for the per-agent step ------------------------------------------

    def _update_agent(self, agent: int, data: TensorDictBase, budget: torch.Tensor | None) -> dict:
        """Update agent ``agent`` on ``data`` ``[N]``; return its diagnostics (0-d tensors).

        ``data`` holds the actor's inputs, the action, the log-probability
        before this update (under the actor's log-prob key), ``"advantage"``
        and ``"cost_advantage"`` (raw team advantages, ``[N, 1]``),
        ``"factor"`` ``[N, 1]`` and the mask if any.
        """
        raise NotImplementedError

    def _after_agent(
        self, agent: int, cost_surrogate: torch.Tensor | None, budget: torch.Tensor | None
    ) -> dict:
        """Called after agent ``agent``'s update with its whole-batch ``L_C`` (per-step units)."""
        return {}

    # -- helpers ---------------------------------------------------------------

    @property
    def n_agents(self) -> int:
        return self.policy.n_agents

    @property
    def cost_names(self) -> tuple[str, ...]:
        """The constraints: ``("cost", *extra_cost_critics)``, ``()`` without a cost critic."""
        return self.estimator.cost_names

    def _actor_keys(self, agent: int):
        actor = self.policy.actors[agent]
        return actor.in_keys, actor.dist_sample_keys[0], actor.log_prob_keys[0]

    def log_prob(self, agent: int, data: TensorDictBase) -> torch.Tensor:
        """Agent ``agent``'s log-probability ``[N]`` of its actions in ``data``."""
        actor = self.policy.actors[agent]
        _, action_key, _ = self._actor_keys(agent)
        return actor.get_dist(data).log_prob(data.get(action_key))

    def _check_budgets(self, budgets):
        n = self.n_agents
        if budgets is not None and len(self.cost_names) > 1:
            return budget_table(budgets, n_agents=n, constraint_names=self.cost_names)
        if budgets is None:
            if self.requires_budgets:
                shape = f"[n_agents] = [{n}]"
                if len(self.cost_names) > 1:
                    shape = (
                        f"[n_agents, n_constraints] = [{n}, {len(self.cost_names)}] (columns "
                        f"{list(self.cost_names)})"
                    )
                raise ValueError(
                    f"{type(self).__name__} needs budgets: a tensor of shape {shape} "
                    "of per-agent "
                    "cost budgets c_i in discounted-episode-cost units, summing to d = u - J_C."
                )
            return None
        budgets = torch.as_tensor(budgets, dtype=torch.get_default_dtype())
        if budgets.shape != (n,):
            raise ValueError(
                f"budgets must have shape [n_agents] = [{n}] (one budget c_i per agent, summing to "
                f"d = u - J_C), got shape {list(budgets.shape)}."
            )
        if not bool(torch.isfinite(budgets).all()):
            raise ValueError(f"budgets must be finite, got {budgets.tolist()}.")
        return budgets

    def _per_agent(self, tensor: torch.Tensor, agent: int, batch_dims: int, key) -> torch.Tensor:
        if tensor.ndim == batch_dims + 2:
            if tensor.shape[batch_dims] != self.n_agents:
                raise ValueError(
                    f"the batch has {tensor.shape[batch_dims]} agents at {key!r} but the policy "
                    "has "
                    f"{self.n_agents} actors."
                )
            return tensor.select(batch_dims, agent)
        return tensor

    def _team(self, tensor: torch.Tensor, batch_dims: int) -> torch.Tensor:
        # Targets are team quantities broadcast per agent: their agent-mean.
        return tensor.mean(batch_dims) if tensor.ndim == batch_dims + 2 else tensor

    def _prepare(self, batch: TensorDictBase):
        """Per-agent flat data ``[N]`` (contiguous, built once) and the flat critic data."""
        keys = self.estimator.tensor_keys
        bd = batch.batch_dims
        n_samples = batch.batch_size.numel()
        mask = batch.get(self.mask_key, None) if self.mask_key is not None else None
        if mask is not None:
            if mask.dtype is not torch.bool:
                raise TypeError(f"the mask at {self.mask_key!r} must be boolean, got {mask.dtype}.")
            mask = mask.reshape(n_samples, -1).all(-1)
        agent_data = []
        for agent, view in enumerate(self.policy.views):
            in_keys, action_key, _ = self._actor_keys(agent)
            data = view.select(batch, *in_keys, action_key).reshape(n_samples).contiguous()
            data.set(
                ADVANTAGE,
                self._per_agent(batch.get(keys.advantage), agent, bd, keys.advantage).reshape(
                    n_samples, 1
                ),
            )
            for name in self.cost_names:
                key = constraint_key(keys.cost_advantage, name)
                data.set(
                    constraint_key(COST_ADVANTAGE, name),
                    self._per_agent(batch.get(key), agent, bd, key).reshape(n_samples, 1),
                )
            if mask is not None:
                data.set(self.mask_key, mask)
            agent_data.append(data)
        critic_keys = list(self.reward_critic.in_keys) + [self.estimator.reward_value_key]
        targets = [self._team(batch.get(keys.value_target), bd).reshape(n_samples, 1)]
        for name, critic, _, value_key in self.estimator._cost_parts():
            critic_keys += list(critic.in_keys) + [value_key]
            target = batch.get(constraint_key(keys.cost_value_target, name))
            targets.append(self._team(target, bd).reshape(n_samples, 1))
        critic_data = batch.select(*dict.fromkeys(critic_keys)).reshape(n_samples)
        return agent_data, critic_data, targets, mask

    # -- the iteration ---------------------------------------------------------

    def forward(
        self, batch: TensorDictBase, budgets: torch.Tensor | Sequence[float] | None = None
    ) -> TensorDict:
        """Run one iteration on ``batch`` ``[*B, T]``; ``budgets`` ``[n_agents]`` are the ``c_i``.

        Returns the diagnostics: ``"order"`` ``[n_agents]`` (agent indices in
        update order), ``"agents"`` (a ``[n_agents]`` tensordict indexed by
        agent, not by order), ``"critic"`` and ``"skipped_steps"``.
        """
        with row_chunks(self.chunk_size):
            return self._iterate(batch, budgets)

    def _iterate(self, batch: TensorDictBase, budgets) -> TensorDict:
        if not isinstance(batch, TensorDictBase):
            raise TypeError(f"batch must be a TensorDict [*B, T], got {type(batch).__name__}.")
        if batch.batch_dims < 1 or batch.batch_size.numel() == 0:
            raise ValueError(
                "batch must be a non-empty [*B, T] TensorDict, got batch_size "
                f"{list(batch.batch_size)}."
            )
        budgets = self._check_budgets(budgets)
        n_samples = batch.batch_size.numel()
        for name, count in self._minibatch_counts().items():
            if count > n_samples:
                raise ValueError(
                    f"{name} ({count}) must be <= the number of samples in the batch ({n_samples})."
                )
        self.estimator(batch)
        agent_data, critic_data, targets, mask = self._prepare(batch)
        self.episode_length = self._mean_episode_length(batch, mask)

        order = torch.randperm(self.n_agents, generator=self.generator)
        factor = torch.ones(n_samples, 1, device=targets[0].device)  # on the batch's device
        rows: list[dict] = [None] * self.n_agents
        for agent in order.tolist():
            data = agent_data[agent]
            _, _, log_prob_key = self._actor_keys(agent)
            with torch.no_grad():
                old_log_prob = self.log_prob(agent, data)
            data.set(log_prob_key, old_log_prob)
            data.set(FACTOR, factor)
            budget = None if budgets is None else budgets[agent]
            row = dict(self._update_agent(agent, data, budget))
            with torch.no_grad():
                log_ratio = (self.log_prob(agent, data) - old_log_prob).unsqueeze(-1)
                ratio = log_ratio.exp()
                finite = torch.isfinite(ratio)
                ratio = torch.where(finite, ratio, torch.ones_like(ratio))
                row["nonfinite_ratios"] = (~finite).sum()
                # k3 estimator of KL(old || new): non-negative, low variance.
                row["kl"] = masked_mean(torch.where(finite, ratio - 1 - log_ratio, 0.0), mask)
                l_c = None
                if self.cost_names:
                    l_c = torch.stack(
                        [
                            cost_surrogate(
                                ratio,
                                factor,
                                data.get(constraint_key(COST_ADVANTAGE, name)),
                                mask=mask,
                                surrogate_type=self.cost_surrogate_type,
                            )
                            for name in self.cost_names
                        ]
                    )
                    l_c = l_c[0] if len(self.cost_names) == 1 else l_c
                    row.update(per_constraint("cost_surrogate", l_c, self.cost_names))
                if budget is not None:
                    row.update(per_constraint("budget", budget.clone(), self.cost_names))
                    row.update(
                        per_constraint(
                            "budget_per_step",
                            episode_to_step_budget(budget, self.gamma, self.episode_length),
                            self.cost_names,
                        )
                    )
                row.update(self._after_agent(agent, l_c, budget))
                factor = factor * ratio
            rows[agent] = row

        critics = [
            (self.reward_critic, self.estimator.reward_value_norm, self.estimator.reward_value_key)
        ]
        critics += [part[1:] for part in self.estimator._cost_parts()]
        # diagnostics loss_reward_critic, loss_cost_critic, loss_cost_spacing_critic...
        fit_names = ["reward", *(constraint_key("cost", name) for name in self.cost_names)]
        fits = [
            CriticFit(name, critic, value_key, norm, optimizer, target, critic_data.get(value_key))
            for name, (critic, norm, value_key), optimizer, target in zip(
                fit_names, critics, self.critic_optimizers, targets, strict=True
            )
        ]
        critic_diag = fit_critics(
            fits,
            critic_data,
            mask=mask,
            num_epochs=self.critic_epochs,
            num_minibatches=self.critic_minibatches,
            generator=self.generator,
            max_grad_norm=self.max_grad_norm,
            clip_value=self.clip_value,
            loss_type=self.critic_loss,
            huber_delta=self.huber_delta,
        )
        agents = _stack_rows(rows)
        skipped = critic_diag["skipped_steps"] + agents.get("skipped_steps", torch.zeros(1)).sum()
        return TensorDict(
            {
                "order": order,
                "agents": agents,
                "critic": TensorDict(critic_diag, []),
                "skipped_steps": skipped,
                # H: budgets in episode units are divided by it (see the lagrangian module)
                "budget_horizon": torch.tensor(effective_horizon(self.gamma, self.episode_length)),
                "num_samples": torch.tensor(n_samples),
            },
            [],
        )

    #: Where a batch may hold each step's count since reset (TorchRL's ``StepCounter`` key).
    step_count_key: NestedKey = ("next", "step_count")

    def _mean_episode_length(self, batch: TensorDictBase, mask) -> float | None:
        """The mean length of the episodes that ended in ``batch``, in steps.

        With a step counter (:attr:`step_count_key`, e.g. TorchRL's ``StepCounter``)
        it is the mean count at the episode ends: exact even when the episodes are
        longer than the batch. Without one, samples per episode end, which is the
        mean length only when every env ends several episodes per batch: envs that
        reset together with episodes of 200 steps in batches of 100 would read 100
        (or nothing). ``None``: no episode ended, or ``budget_horizon="discounted"``.
        """
        if self.budget_horizon == "discounted":
            return None
        done = batch.get(("next", self.estimator.tensor_keys.done), None)
        if done is None:
            return None
        done = done.reshape(batch.batch_size.numel(), -1).any(-1)
        if mask is not None:
            done = done & mask
        ends = int(done.sum())
        if not ends:
            return None
        counts = batch.get(self.step_count_key, None)
        if counts is not None:
            counts = counts.reshape(batch.batch_size.numel(), -1)[:, 0]
            return max(1.0, counts[done].double().mean().item())
        samples = int(mask.sum()) if mask is not None else done.numel()
        return samples / ends

    def _minibatch_counts(self) -> dict[str, int]:
        return {"critic_minibatches": self.critic_minibatches}

    def _minibatches(self, n_samples: int, num_minibatches: int):
        return minibatch_indices(n_samples, num_minibatches, self.generator)


def _stack_rows(rows: list[Mapping]) -> TensorDict:
    names = list(dict.fromkeys(k for row in rows for k in row))
    stacked = {}
    for name in names:
        values = [
            torch.as_tensor(row.get(name, float("nan"))).detach().float().reshape(())
            for row in rows
        ]
        stacked[name] = torch.stack(values)
    return TensorDict(stacked, [len(rows)])
