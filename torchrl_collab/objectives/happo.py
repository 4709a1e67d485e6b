"""HAPPO's per-agent clipped surrogate, with an optional per-agent Lagrangian term."""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, dispatch
from torch import nn
from torchrl.objectives import AUTO_LOSS_MASK_KEYS, ClipPPOLoss

from torchrl_collab.objectives._utils import (
    check_positive,
    check_unit_interval,
    expand_mask,
    masked_mean,
    masked_minmax,
    masked_standardize,
)
from torchrl_collab.objectives.constraints import (
    PRIMARY_COST,
    check_extra_cost_names,
    constraint_key,
)
from torchrl_collab.objectives.lagrangian import (
    COST_SURROGATE_TYPES,
    LagrangeMultiplier,
    cost_surrogate,
    episode_to_step_budget,
)

__all__ = ["HAPPOLoss"]


class HAPPOLoss(ClipPPOLoss):
    r"""The HAPPO surrogate of one agent, optionally with a per-agent Lagrange multiplier.

    In a sequential HAPPO iteration the agents are updated one after the
    other in a random order; the agent updated ``k``-th maximises

    .. math::

        \mathbb{E}\big[M \min(r A,\ \mathrm{clip}(r, 1-\epsilon, 1+\epsilon) A)\big]
        + c_H\, \mathcal{H}[\pi],

    where ``r`` is its ratio to its policy before its own update and ``M`` the
    *correction factor*, the product over the agents updated before it of
    their new-to-old ratios (detached, never clipped; ``M = 1`` for the
    first). As ``M > 0``, this is :class:`~torchrl.objectives.ClipPPOLoss` run
    on the advantage ``M * A``, which is how it is computed: everything else
    (ratio, clipping, entropy, masks, reductions, diagnostics) is TorchRL's,
    through its public surface only: the advantage is standardised and
    factor-weighted here and handed to ``ClipPPOLoss.forward`` with TorchRL's
    own standardisation off, and the per-sample ratio the cost surrogate needs
    is recomputed from the actor's log-probabilities (``get_dist``), not read
    from TorchRL's internals.
    The loss reads one agent's entries: see
    :class:`~torchrl_collab.modules.AgentView` and
    :class:`~torchrl_collab.objectives.SequentialHAPPOUpdate`, which builds
    them and the factor.

    With ``lagrangian=True`` (the paper's method) the advantage is the hybrid

    .. math::

        A = \frac{\hat A_R - \lambda_i \hat A_C}{1 + \lambda_i}

    (``hat``: standardised) with ``lambda_i >= 0`` the agent's own multiplier,
    updated after the agent's epochs by :meth:`update_multiplier` with the
    agent's cost surrogate ``L_C^i`` against its per-step budget ``c_i / H``
    (residual ``L_C^i - c_i / H``; see :mod:`torchrl_collab.objectives.lagrangian`
    for the units). The
    ``1 / (1 + lambda)`` rescaling (``rescale_advantage``) is a positive
    factor, so it leaves the maximiser of the Lagrangian for a given lambda
    unchanged; it keeps the advantage scale, hence the step size and the
    weight of the entropy bonus relative to the surrogate, bounded as lambda
    grows, and makes a large lambda a near-pure cost minimisation instead of a
    step that blows up. With ``lagrangian=False`` it is plain HAPPO (the
    penalty baseline, where the env folds the cost into the reward).

    Several constraints (``extra_costs=("spacing",)``, needs ``lagrangian``):
    each extra constraint ``k`` has its own multiplier ``lambda_{i,k}`` and
    budget ``c_{i,k}``, and reads its own raw cost advantage at
    ``cost_advantage + "_<name>"``; the hybrid advantage becomes
    ``(A_R - sum_k lambda_k A_k) / (1 + sum_k lambda_k)`` (standardised
    advantages), :meth:`set_budget` takes one budget per constraint and
    :meth:`update_multipliers` moves every multiplier with its own residual.
    See :mod:`torchrl_collab.objectives.constraints`.

    Reference: Kuba et al., *Trust Region Policy Optimisation in Multi-Agent
    Reinforcement Learning*, ICLR 2022; Lei et al., *Dual-Quadruped
    Collaborative Transportation in Narrow Environments via Safe
    Reinforcement Learning* (cost-advantage decomposition, per-agent
    budgets).

    Args:
        actor_network (ProbabilisticTensorDictSequential): the agent's actor.

    Keyword Args:
        clip_epsilon (float): PPO clip. Defaults to ``0.2``.
        entropy_coeff (float): entropy bonus weight. Defaults to ``0.01``.
        normalize_advantage (bool): standardise the reward (and cost)
            advantage over the valid entries of each call, before the factor
            weighting (HARL standardises over the whole batch: the same with
            one minibatch). Defaults to ``True``. Kept as
            :attr:`standardize_advantage`; ClipPPOLoss's own
            ``normalize_advantage`` stays ``False``, so the factor-weighted
            advantage is not standardised a second time.
        lagrangian (bool): add the per-agent Lagrangian term. Defaults to ``False``.
        gamma (float): discount, used to convert the budget to per-step
            units. Defaults to ``0.99``.
        multiplier_init (float): initial ``lambda_i``. Defaults to ``0.0``.
        multiplier_lr (float): dual step ``alpha``. Defaults to ``1.0``.
        multiplier_max (float, optional): cap on ``lambda_i``. Defaults to ``None``.
        multiplier_max_step (float, optional): bound on each multiplier step, see
            :class:`LagrangeMultiplier`. Defaults to ``None``.
        rescale_advantage (bool): divide the hybrid advantage by
            ``1 + lambda_i``. Defaults to ``True``.
        cost_surrogate_type (str): ``"marginal"`` (default) or ``"weighted"``,
            see :func:`~torchrl_collab.objectives.cost_surrogate`.
        extra_costs (sequence of str): names of constraints beside the
            paper's cost, each with its own multiplier (same ``multiplier_*``
            options) and budget. Defaults to ``()``.
        report_cost_surrogate (bool): with ``lagrangian``, return this call's
            ``cost_surrogate`` (it costs one more actor pass, without gradient, to
            recompute the ratio). Defaults to ``True``;
            :class:`~torchrl_collab.objectives.SequentialHAPPOUpdate` turns it
            off, as it measures ``L_C`` on the whole batch after the agent's steps.
        functional (bool): as in ClipPPOLoss. Defaults to ``True``.
        reduction (str): as in ClipPPOLoss. Defaults to ``"mean"``.

    Reads ``actor_network.in_keys``, ``action``, ``sample_log_prob`` (the
    log-prob before this agent's update), ``advantage``, ``factor`` (optional,
    ``[*B, 1]``), ``cost_advantage`` (raw, when ``lagrangian``) and the
    validity masks of :attr:`loss_mask_key`. Returns ``loss_objective``,
    ``loss_entropy`` and detached diagnostics: ``clip_fraction``,
    ``kl_approx``, ``entropy``, ``ESS``, ``max_ratio``, ``mean_ratio``,
    ``factor_mean`` / ``factor_min`` / ``factor_max`` and, when
    ``lagrangian``, ``lagrange_multiplier``, ``budget`` (episode units),
    ``budget_per_step`` and ``cost_surrogate`` (this call's ``L_C``; not with
    ``report_cost_surrogate=False``), and the same suffixed ``"_<name>"`` for
    each of ``extra_costs``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_collab.modules import make_actor
        >>> actor = make_actor(4, 2)
        >>> loss = HAPPOLoss(actor, lagrangian=True, gamma=0.99)
        >>> loss.set_budget(5.0)
        >>> with torch.no_grad():
        ...     data = actor(TensorDict({"observation": torch.randn(16, 4)}, [16]))
        >>> data["advantage"] = torch.randn(16, 1)
        >>> data["cost_advantage"] = torch.randn(16, 1)
        >>> data["factor"] = torch.ones(16, 1)
        >>> out = loss(data)
        >>> (out["loss_objective"] + out["loss_entropy"]).backward()
        >>> loss.budget_per_step  # c_i / H; no episode length given: H = 1 / (1 - gamma) = 100
        tensor(0.0500)
        >>> lam = loss.update_multiplier(torch.tensor(0.3))  # 0 + 1.0 * (0.3 - 0.05)
        >>> round(lam.item(), 4)
        0.25

        A second constraint, with its own budget and multiplier:

        >>> loss = HAPPOLoss(actor, lagrangian=True, gamma=0.99, extra_costs=["spacing"])
        >>> loss.set_budget({"cost": 5.0, "spacing": 1.0})
        >>> data["cost_advantage_spacing"] = torch.randn(16, 1)
        >>> out = loss(data)
        >>> out["lagrange_multiplier_spacing"].item(), out["budget_spacing"].item()
        (0.0, 1.0)
        >>> loss.update_multipliers(torch.tensor([0.0, 0.3]))  # only "spacing" is over budget
        tensor([0.0000, 0.2900])
    """

    # Extending the parent's _AcceptedKeys is TorchRL's documented way to add keys to
    # set_keys() / tensor_keys (see LossModule's docstring).
    @dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """ClipPPOLoss's keys plus the cost advantage and the correction factor.

        Attributes:
            cost_advantage (NestedKey): the raw cost advantage. Defaults to ``"cost_advantage"``.
            factor (NestedKey): the HAPPO correction factor ``M``. Defaults to ``"factor"``.
        """

        cost_advantage: NestedKey = "cost_advantage"
        factor: NestedKey = "factor"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        *,
        clip_epsilon: float = 0.2,
        entropy_coeff: float = 0.01,
        normalize_advantage: bool = True,
        lagrangian: bool = False,
        gamma: float = 0.99,
        multiplier_init: float = 0.0,
        multiplier_lr: float = 1.0,
        multiplier_max: float | None = None,
        multiplier_max_step: float | None = None,
        rescale_advantage: bool = True,
        cost_surrogate_type: Literal["marginal", "weighted"] = "marginal",
        extra_costs: Sequence[str] = (),
        report_cost_surrogate: bool = True,
        functional: bool = True,
        reduction: str | None = None,
        samples_mc_entropy: int = 1,
    ):
        check_positive("clip_epsilon", clip_epsilon)
        check_positive("entropy_coeff", entropy_coeff, allow_zero=True)
        check_unit_interval("gamma", gamma, closed_right=False)
        if cost_surrogate_type not in COST_SURROGATE_TYPES:
            raise ValueError(
                f"cost_surrogate_type must be one of {COST_SURROGATE_TYPES}, "
                f"got {cost_surrogate_type!r}."
            )
        super().__init__(
            actor_network,
            None,
            clip_epsilon=clip_epsilon,
            entropy_coeff=entropy_coeff,
            critic_coeff=None,
            # forward() standardises before the factor weighting; ClipPPOLoss must not
            # standardise M * A again
            normalize_advantage=False,
            functional=functional,
            reduction=reduction,
            samples_mc_entropy=samples_mc_entropy,
        )
        self.standardize_advantage = bool(normalize_advantage)
        self.lagrangian = lagrangian
        self.gamma = float(gamma)
        self.episode_length: float | None = None  # set with each budget
        self.rescale_advantage = rescale_advantage
        self.cost_surrogate_type = cost_surrogate_type
        self.report_cost_surrogate = bool(report_cost_surrogate)
        self.multiplier = LagrangeMultiplier(
            init=multiplier_init,
            lr=multiplier_lr,
            max_value=multiplier_max,
            max_step=multiplier_max_step,
        )
        self.register_buffer("budget", torch.zeros(()))
        self.extra_costs = check_extra_cost_names(extra_costs, argument="extra_costs")
        if self.extra_costs and not lagrangian:
            raise ValueError("extra_costs are Lagrangian constraints: they need lagrangian=True.")
        self.extra_multipliers = nn.ModuleDict(
            {
                name: LagrangeMultiplier(
                    init=multiplier_init,
                    lr=multiplier_lr,
                    max_value=multiplier_max,
                    max_step=multiplier_max_step,
                )
                for name in self.extra_costs
            }
        )
        if self.extra_costs:  # only then: single-constraint state dicts keep their keys
            self.register_buffer("extra_budgets", torch.zeros(len(self.extra_costs)))
        self._custom_out_keys: list | None = None

    # -- keys -----------------------------------------------------------------

    @property
    def in_keys(self):
        """ClipPPOLoss's in_keys plus the advantage, the factor and each cost advantage.

        Computed from :attr:`tensor_keys` on every access, so :meth:`set_keys` is reflected.
        """
        keys = [self.tensor_keys.advantage, self.tensor_keys.factor]
        keys += [self._cost_advantage_key(name) for name in self.constraint_names]
        return list(dict.fromkeys([*super().in_keys, *keys]))

    @in_keys.setter
    def in_keys(self, values):
        ClipPPOLoss.in_keys.fset(self, values)

    @property
    def out_keys(self):
        if self._custom_out_keys is None:
            keys = [
                "loss_objective",
                "clip_fraction",
                "kl_approx",
                "ESS",
                "max_ratio",
                "mean_ratio",
                "factor_mean",
                "factor_min",
                "factor_max",
            ]
            if self.entropy_bonus:
                keys += ["entropy", "loss_entropy"]
            per_constraint = ["lagrange_multiplier", "budget", "budget_per_step"]
            if self.report_cost_surrogate:
                per_constraint.append("cost_surrogate")
            for name in self.constraint_names:
                keys += [constraint_key(k, name) for k in per_constraint]
            return keys
        return self._custom_out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._custom_out_keys = values

    # -- Lagrangian -----------------------------------------------------------

    @property
    def constraint_names(self) -> tuple[str, ...]:
        """``("cost", *extra_costs)`` with ``lagrangian``, else ``()``."""
        return (PRIMARY_COST, *self.extra_costs) if self.lagrangian else ()

    def _cost_advantage_key(self, name: str) -> NestedKey:
        return constraint_key(self.tensor_keys.cost_advantage, name)

    @property
    def lagrange_multiplier(self) -> torch.Tensor:
        """The current ``lambda_i`` of the paper's constraint (a 0-d buffer)."""
        return self.multiplier.value

    @property
    def lagrange_multipliers(self) -> torch.Tensor:
        """Every constraint's ``lambda_{i,k}``, ``[n_constraints]`` (order of constraint_names)."""
        extra = [m.value for m in self.extra_multipliers.values()]
        return torch.stack([self.multiplier.value, *extra])

    @property
    def budgets(self) -> torch.Tensor:
        """Every constraint's ``c_{i,k}``, ``[n_constraints]`` (order of constraint_names)."""
        if not self.extra_costs:
            return self.budget.reshape(1)
        return torch.cat([self.budget.reshape(1), self.extra_budgets])

    def _per_constraint(self, values, what: str) -> torch.Tensor:
        """``values`` (a ``[n_constraints]`` sequence or ``{name: value}``) as a tensor."""
        names = (PRIMARY_COST, *self.extra_costs)
        if isinstance(values, Mapping):
            if set(values) != set(names):
                raise ValueError(
                    f"{what} must have one entry per constraint {list(names)}, got "
                    f"{sorted(values)}."
                )
            values = torch.stack([torch.as_tensor(values[n]).reshape(()) for n in names])
        values = torch.as_tensor(values, dtype=self.budget.dtype)
        if values.numel() != len(names):
            expected = (
                "one finite number"
                if len(names) == 1
                else f"{len(names)} finite numbers, one per constraint {list(names)}"
            )
            raise ValueError(f"{what} must be {expected}, got {values}.")
        return values.reshape(-1)

    def set_budget(self, budget, *, episode_length: float | None = None) -> None:
        """Set ``c_i``, in episode-cost units (a share of ``d = u - J_C``).

        With ``extra_costs``: one budget per constraint, a ``[n_constraints]``
        tensor (order of :attr:`constraint_names`) or ``{name: budget}``.
        ``episode_length`` ``L`` (mean steps per episode, ``None``: endless) sets
        the horizon ``H`` of the per-step bound ``c_i / H``:
        ``H = (1 - gamma^L) / (1 - gamma)``, or ``1 / (1 - gamma)`` for ``None``
        (:func:`~torchrl_collab.objectives.effective_horizon`).
        """
        self.episode_length = episode_length
        budget = self._per_constraint(budget, "budget")
        if not bool(torch.isfinite(budget).all()):
            raise ValueError(f"budget must be finite, got {budget.tolist()}.")
        self.budget.copy_(budget[0])
        if self.extra_costs:
            self.extra_budgets.copy_(budget[1:])

    @property
    def budget_per_step(self) -> torch.Tensor:
        """``c_i / H``, the bound on the per-step cost surrogate, with ``H`` the horizon of
        :meth:`set_budget` (``(1 - gamma^L) / (1 - gamma)``; ``1 / (1 - gamma)`` for endless
        episodes)."""
        return episode_to_step_budget(self.budget, self.gamma, self.episode_length)

    def update_multiplier(self, cost_surrogate_value: torch.Tensor) -> torch.Tensor:
        """Move ``lambda_i`` with the residual ``L_C^i - c_i / H``; returns the new value.

        ``lambda_i <- clamp(lambda_i + clamp(alpha (L_C^i - c_i / H), -s, s), 0, lambda_max)``
        with ``alpha = multiplier_lr``, ``s = multiplier_max_step`` (no bound if
        ``None``), ``lambda_max = multiplier_max`` (no cap if ``None``) and ``c_i / H``
        :attr:`budget_per_step`. A non-finite ``L_C^i`` leaves ``lambda_i`` unchanged.

        Example:
            >>> from torchrl_collab.modules import make_actor
            >>> loss = HAPPOLoss(make_actor(4, 2), lagrangian=True, gamma=0.99,
            ...                  multiplier_lr=3.0, multiplier_max_step=0.05)
            >>> loss.set_budget(5.0, episode_length=30)  # H = (1 - 0.99^30) / 0.01 = 26.03
            >>> round(loss.budget_per_step.item(), 4)
            0.1921
            >>> round(loss.update_multiplier(torch.tensor(0.2)).item(), 4)  # 3 * (0.2 - 0.1921)
            0.0237
            >>> round(loss.update_multiplier(torch.tensor(0.5)).item(), 4)  # 0.92, bounded: + 0.05
            0.0737
            >>> round(loss.update_multiplier(torch.tensor(0.0)).item(), 4)  # -0.58, bounded: - 0.05
            0.0237
            >>> loss.update_multiplier(torch.tensor(-1.0)).item()  # - 0.05, projected onto >= 0
            0.0
        """
        return self.multiplier.update(cost_surrogate_value - self.budget_per_step)

    def update_multipliers(self, cost_surrogates) -> torch.Tensor:
        """Move every constraint's multiplier with its own residual; returns them all.

        ``lambda_{i,k} <- clamp(lambda_{i,k} + clamp(alpha (L_{C_k}^i - c_{i,k} / H), -s, s),
        0, lambda_max)`` (the rule of :meth:`update_multiplier`, one horizon ``H`` for
        every constraint), with ``cost_surrogates`` the per-step ``L_{C_k}^i``, a
        ``[n_constraints]`` tensor (order of :attr:`constraint_names`) or
        ``{name: L}``. Returns ``[n_constraints]``.
        """
        if not self.lagrangian:
            raise RuntimeError("update_multipliers needs HAPPOLoss(lagrangian=True).")
        surrogates = self._per_constraint(cost_surrogates, "cost_surrogates")
        residuals = surrogates - episode_to_step_budget(
            self.budgets, self.gamma, self.episode_length
        )
        multipliers = [self.multiplier, *self.extra_multipliers.values()]
        return torch.stack([m.update(r) for m, r in zip(multipliers, residuals, strict=True)])

    def cost_surrogate(self, ratio, factor, cost_advantage, mask=None) -> torch.Tensor:
        """This agent's ``L_C`` (per-step units) in the configured ``cost_surrogate_type``."""
        return cost_surrogate(
            ratio, factor, cost_advantage, mask=mask, surrogate_type=self.cost_surrogate_type
        )

    # -- forward --------------------------------------------------------------

    def _mask_keys(self) -> tuple[NestedKey, ...]:
        """The entries :attr:`loss_mask_key` names: ``"auto"`` is TorchRL's ``AUTO_LOSS_MASK_KEYS``.

        The same rule ``ClipPPOLoss`` applies to its reductions, read from the
        public ``loss_mask_key`` and ``AUTO_LOSS_MASK_KEYS``.
        """
        key = self.loss_mask_key
        if key is None:
            return ()
        if isinstance(key, str) and key == "auto":
            return tuple(AUTO_LOSS_MASK_KEYS)
        return (key,)

    def _valid_mask(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        mask = None
        for key in self._mask_keys():
            m = tensordict.get(key, None)
            if m is not None:
                m = (
                    m.reshape(*tensordict.batch_size, -1).all(-1)
                    if m.ndim > tensordict.batch_dims
                    else m
                )
                mask = m if mask is None else mask & m
        return mask

    @torch.no_grad()
    def ratio(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``pi_theta(a | o) / pi_old(a | o)`` per sample, ``[*B, 1]``, without gradient.

        ``pi_old`` is the log-probability at ``tensor_keys.sample_log_prob``; ``pi_theta``
        the actor's (its parameters as the loss holds them) at ``tensor_keys.action``:
        the ratio ClipPPOLoss clips, recomputed through the actor's public ``get_dist``.
        """
        params = (
            self.actor_network_params.to_module(self.actor_network)
            if self.functional
            else contextlib.nullcontext()
        )
        with params:
            dist = self.actor_network.get_dist(tensordict)
        log_prob = dist.log_prob(tensordict.get(self.tensor_keys.action))
        old_log_prob = tensordict.get(self.tensor_keys.sample_log_prob)
        return (log_prob - old_log_prob).unsqueeze(-1).exp()

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = tensordict.clone(False)
        keys = self.tensor_keys
        advantage = tensordict.get(keys.advantage, None)
        if advantage is None:
            raise KeyError(
                f"HAPPOLoss needs the advantage at {keys.advantage!r}; compute it first "
                "(e.g. RewardCostGAE) and select this agent's entries."
            )
        mask = self._valid_mask(tensordict)
        if self.standardize_advantage:
            advantage = masked_standardize(advantage, mask)
        raw_cost_advs = []
        if self.lagrangian:
            lambdas = self.lagrange_multipliers
            for name, lam in zip(self.constraint_names, lambdas, strict=True):
                key = self._cost_advantage_key(name)
                raw_cost_adv = tensordict.get(key, None)
                if raw_cost_adv is None:
                    raise KeyError(
                        f"HAPPOLoss(lagrangian=True) needs the cost advantage at {key!r}."
                    )
                raw_cost_advs.append(raw_cost_adv)
                cost_adv = (
                    masked_standardize(raw_cost_adv, mask)
                    if self.standardize_advantage
                    else raw_cost_adv
                )
                advantage = advantage - lam * cost_adv
            if self.rescale_advantage:
                advantage = advantage / (1.0 + lambdas.sum())
        factor = tensordict.get(keys.factor, None)
        if factor is not None:
            if factor.shape != advantage.shape:
                raise ValueError(
                    f"factor at {keys.factor!r} must have the advantage's shape "
                    f"{list(advantage.shape)}, "
                    f"got {list(factor.shape)}."
                )
            factor = factor.detach()
            advantage = factor * advantage
        tensordict.set(keys.advantage, advantage)
        td_out = super().forward(tensordict)

        with torch.no_grad():
            f = factor if factor is not None else torch.ones_like(advantage)
            fmin, fmax = masked_minmax(f, mask)
            td_out.set("factor_mean", masked_mean(f, mask))
            td_out.set("factor_min", fmin)
            td_out.set("factor_max", fmax)
            if self.lagrangian:
                ratio = self.ratio(tensordict) if self.report_cost_surrogate else None
                budgets = self.budgets
                per_step = episode_to_step_budget(budgets, self.gamma, self.episode_length)
                for k, name in enumerate(self.constraint_names):
                    td_out.set(constraint_key("lagrange_multiplier", name), lambdas[k].clone())
                    td_out.set(constraint_key("budget", name), budgets[k].clone())
                    td_out.set(constraint_key("budget_per_step", name), per_step[k].clone())
                    if ratio is not None:
                        td_out.set(
                            constraint_key("cost_surrogate", name),
                            self.cost_surrogate(
                                ratio, factor, raw_cost_advs[k], expand_mask(mask, ratio)
                            ),
                        )
        return td_out
