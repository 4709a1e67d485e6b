"""Reward and cost advantages from two centralised critics, in one call."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.modules.value_norm import ValueNorm
from torchrl.objectives.value import GAE

from torchrl_collab.objectives._utils import check_unit_interval
from torchrl_collab.objectives.constraints import (
    PRIMARY_COST,
    check_extra_cost_names,
    constraint_key,
)

__all__ = ["RewardCostGAE"]


class RewardCostGAE(TensorDictModuleBase):
    """GAE for the reward and the cost of a cooperative team, from ``V_R(s)`` and ``V_C(s)``.

    Composes TorchRL's :class:`~torchrl.objectives.value.GAE` (its vectorised
    recursion, done / terminated semantics and key handling) twice: once on
    the reward with ``V_R`` and once on the cost with ``V_C``. Each critic has
    its **own** :class:`~torchrl.modules.ValueNorm` (SafePO shares one
    normaliser between reward and cost critics, mixing two scales): a critic
    predicts normalised values, and they are denormalised before the
    recursion (HARL: ``A = returns - denormalised value``).

    Episode ends: a step with ``("next", "terminated")`` stops the recursion
    and does not bootstrap; a step that is done but not terminated (the time
    limit) bootstraps from ``V(("next", state))``, the state before the reset.
    Each critic runs once over the batch: ``V(("next", s))[t]`` reuses
    ``V(s)[t + 1]`` wherever the inputs are equal (checked, as in a rollout),
    so only episode ends and the last step are evaluated again.

    The team reward and cost are read per agent (``[*B, T, n_agents, 1]``,
    the team signal broadcast to each agent; their agent-mean is the team
    signal) or at team level (``[*B, T, 1]``). The advantages and value
    targets are team quantities; with an agent dimension in the reward they
    are written broadcast to every agent (views, no copies), so agent ``i``
    reads ``("agents", "advantage")[..., i, :]``.

    Several constraints: ``extra_cost_critics={"spacing": V_spacing}`` adds
    one constraint per entry beside the paper's cost, each with its own
    critic, normaliser, advantage and value target, under the paper's cost
    keys suffixed with ``"_<name>"`` (:mod:`torchrl_collab.objectives.constraints`).

    Reference: Schulman et al., *High-Dimensional Continuous Control Using
    Generalized Advantage Estimation*, ICLR 2016; Kuba et al., *Trust Region
    Policy Optimisation in Multi-Agent Reinforcement Learning*, ICLR 2022.

    Args:
        reward_critic (TensorDictModule): ``V_R``, writing one ``[*B, 1]`` entry.
        cost_critic (TensorDictModule, optional): ``V_C``; ``None`` computes
            the reward entries only (penalty baselines).

    Keyword Args:
        gamma (float): discount, in ``[0, 1)``. Defaults to ``0.99``.
        lmbda (float): GAE lambda, in ``[0, 1]``. Defaults to ``0.95``.
        reward_value_norm (ValueNorm, optional): ``V_R``'s normaliser.
        cost_value_norm (ValueNorm, optional): ``V_C``'s normaliser; must not
            be the same object as ``reward_value_norm``.
        time_dim (int, optional): the time dimension of the batch. Defaults
            to the last batch dimension.
        extra_cost_critics (Mapping[str, TensorDictModule], optional): one
            more constraint per entry, ``{name: V_{C_name}}`` (needs
            ``cost_critic``). Constraint ``name`` reads ``("next", cost +
            "_<name>")`` and writes ``cost_advantage + "_<name>"`` and
            ``cost_value_target + "_<name>"`` (e.g. ``("agents",
            "cost_spacing")`` -> ``("agents", "cost_advantage_spacing")``),
            with the same GAE; see :mod:`torchrl_collab.objectives.constraints`.
            Each critic needs its own value key.
        extra_cost_value_norms (Mapping[str, ValueNorm], optional): the extra
            critics' normalisers, by name (a name left out: no normaliser);
            each a different object.

    Reads ``critic.in_keys`` at the root and under ``"next"``; ``("next",
    reward)``, ``("next", cost)``, ``("next", done)``, ``("next",
    terminated)``. Writes each critic's output at its own out key (the
    critic's raw, possibly normalised, prediction; reused by the critic
    update for value clipping) and ``advantage``, ``value_target``,
    ``cost_advantage``, ``cost_value_target`` (raw units). All keys are
    settable with :meth:`set_keys`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import PopArtValueNorm
        >>> from torchrl_collab.modules import make_critic
        >>> B, T, n = 4, 6, 2
        >>> gae = RewardCostGAE(
        ...     make_critic(state_dim=5), make_critic(state_dim=5, value_key="cost_value"),
        ...     reward_value_norm=PopArtValueNorm(shape=1),
        ...     cost_value_norm=PopArtValueNorm(shape=1),
        ... )
        >>> batch = TensorDict({
        ...     "state": torch.randn(B, T, 5),
        ...     ("next", "state"): torch.randn(B, T, 5),
        ...     ("next", "agents", "reward"): torch.randn(B, T, 1, 1).expand(B, T, n, 1),
        ...     ("next", "agents", "cost"): torch.rand(B, T, 1, 1).expand(B, T, n, 1),
        ...     ("next", "done"): torch.zeros(B, T, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(B, T, 1, dtype=torch.bool),
        ... }, [B, T])
        >>> batch = gae(batch)
        >>> batch["agents", "advantage"].shape, batch["agents", "cost_value_target"].shape
        (torch.Size([4, 6, 2, 1]), torch.Size([4, 6, 2, 1]))
    """

    # Why not a subclass of TorchRL's ValueEstimatorBase, for its set_keys / tensor_keys:
    # that base is one estimator over one value_network, and its constructor brings
    # options (shifted, differentiable, skip_existing, value chunking, vmap) and a
    # forward(params=, target_params=) contract that this two-critic estimator does not
    # honour, so a loss or a user would take it for something it is not; its set_keys also
    # refuses None (ours restores the default). The GAE recursion itself is TorchRL's
    # (self._gae); these few lines only name the keys.
    @dataclass
    class _AcceptedKeys:
        """Keys read and written; change them with :meth:`RewardCostGAE.set_keys`.

        Attributes:
            reward: under ``"next"``. Defaults to ``("agents", "reward")``.
            cost: under ``"next"``. Defaults to ``("agents", "cost")``.
            done: under ``"next"``. Defaults to ``"done"``.
            terminated: under ``"next"``. Defaults to ``"terminated"``.
            advantage: written. Defaults to ``("agents", "advantage")``.
            value_target: written. Defaults to ``("agents", "value_target")``.
            cost_advantage: written. Defaults to ``("agents", "cost_advantage")``.
            cost_value_target: written. Defaults to ``("agents", "cost_value_target")``.
        """

        reward: NestedKey = ("agents", "reward")
        cost: NestedKey = ("agents", "cost")
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        advantage: NestedKey = ("agents", "advantage")
        value_target: NestedKey = ("agents", "value_target")
        cost_advantage: NestedKey = ("agents", "cost_advantage")
        cost_value_target: NestedKey = ("agents", "cost_value_target")

    default_keys = _AcceptedKeys

    def __init__(
        self,
        reward_critic: TensorDictModule,
        cost_critic: TensorDictModule | None = None,
        *,
        gamma: float = 0.99,
        lmbda: float = 0.95,
        reward_value_norm: ValueNorm | None = None,
        cost_value_norm: ValueNorm | None = None,
        time_dim: int | None = None,
        extra_cost_critics: Mapping[str, TensorDictModule] | None = None,
        extra_cost_value_norms: Mapping[str, ValueNorm] | None = None,
    ):
        super().__init__()
        check_unit_interval("gamma", gamma, closed_right=False)
        check_unit_interval("lmbda", lmbda, closed_right=True)
        if reward_value_norm is not None and reward_value_norm is cost_value_norm:
            raise ValueError(
                "reward_value_norm and cost_value_norm must be two different ValueNorm objects: "
                "reward and cost returns have different scales."
            )
        self.reward_critic = reward_critic
        self.cost_critic = cost_critic
        self.reward_value_norm = reward_value_norm
        self.cost_value_norm = cost_value_norm
        self.reward_value_key = self._value_key(reward_critic, "reward_critic")
        self.cost_value_key = (
            None if cost_critic is None else self._value_key(cost_critic, "cost_critic")
        )
        if self.cost_value_key is not None and self.cost_value_key == self.reward_value_key:
            raise ValueError(
                f"reward_critic and cost_critic both write {self.reward_value_key!r}; give the "
                "cost "
                "critic its own value key, e.g. make_critic(env, value_key='cost_value')."
            )
        self._set_extra_costs(extra_cost_critics or {}, extra_cost_value_norms or {})
        self.gamma = float(gamma)
        self.lmbda = float(lmbda)
        # One TorchRL GAE on generic keys, fed the reward then the cost.
        self.time_dim = time_dim
        self._gae = GAE(gamma=gamma, lmbda=lmbda, value_network=None, time_dim=time_dim)
        self._tensor_keys = self._AcceptedKeys()

    def _set_extra_costs(self, critics: Mapping, value_norms: Mapping) -> None:
        names = check_extra_cost_names(list(critics), argument="extra_cost_critics")
        if names and self.cost_critic is None:
            raise ValueError(
                "extra_cost_critics are constraints beside the paper's cost: give the cost_critic "
                "(V_C) too."
            )
        unknown = set(value_norms) - set(names)
        if unknown:
            raise ValueError(
                f"extra_cost_value_norms has no critic for {sorted(unknown)}; critics: "
                f"{list(names)}."
            )
        norms = [self.reward_value_norm, self.cost_value_norm, *value_norms.values()]
        norms = [n for n in norms if n is not None]
        if len({id(n) for n in norms}) != len(norms):
            raise ValueError(
                "every critic needs its own ValueNorm object: reward and cost returns (and the "
                "returns of different costs) have different scales."
            )
        self.extra_cost_critics = nn.ModuleDict(dict(critics))
        self.extra_cost_value_norms = nn.ModuleDict(dict(value_norms))
        self.extra_cost_value_keys = {
            name: self._value_key(critic, f"extra_cost_critics[{name!r}]")
            for name, critic in critics.items()
        }
        keys = [self.reward_value_key, self.cost_value_key, *self.extra_cost_value_keys.values()]
        keys = [k for k in keys if k is not None]
        if len(set(keys)) != len(keys):
            raise ValueError(
                f"every critic must write its own value key, got {keys}; e.g. "
                "make_critic(env, value_key='cost_value_spacing')."
            )

    @property
    def cost_names(self) -> tuple[str, ...]:
        """The constraints estimated: ``("cost", *extra_cost_critics)``, or ``()`` without a
        cost critic."""
        if self.cost_critic is None:
            return ()
        return (PRIMARY_COST, *self.extra_cost_critics.keys())

    def _cost_parts(self):
        """``(name, critic, value norm, value key)`` of every constraint, the paper's first."""
        if self.cost_critic is None:
            return []
        parts = [(PRIMARY_COST, self.cost_critic, self.cost_value_norm, self.cost_value_key)]
        for name, critic in self.extra_cost_critics.items():
            norm = (
                self.extra_cost_value_norms[name] if name in self.extra_cost_value_norms else None
            )
            parts.append((name, critic, norm, self.extra_cost_value_keys[name]))
        return parts

    @staticmethod
    def _value_key(critic, name):
        out_keys = getattr(critic, "out_keys", None)
        if not out_keys:
            raise TypeError(
                f"{name} must be a TensorDictModule with out_keys, got {type(critic).__name__}."
            )
        return unravel_key(out_keys[-1])

    @property
    def tensor_keys(self) -> _AcceptedKeys:
        return self._tensor_keys

    def set_keys(self, **kwargs) -> None:
        """Set key names (see ``_AcceptedKeys``); ``None`` restores a default."""
        for key, value in kwargs.items():
            if key not in self._AcceptedKeys.__dataclass_fields__:
                raise ValueError(
                    f"{key!r} is not an accepted key; accepted: "
                    f"{list(self._AcceptedKeys.__dataclass_fields__)}."
                )
            setattr(
                self._tensor_keys,
                key,
                getattr(self.default_keys(), key) if value is None else unravel_key(value),
            )

    @property
    def in_keys(self):
        keys = self.tensor_keys
        critics = [self.reward_critic] + [part[1] for part in self._cost_parts()]
        in_keys = [k for c in critics for k in c.in_keys]
        in_keys += [unravel_key(("next", k)) for k in in_keys]
        signals = [keys.reward, keys.done, keys.terminated]
        signals += [constraint_key(keys.cost, name) for name in self.cost_names]
        in_keys += [unravel_key(("next", k)) for k in signals]
        return list(dict.fromkeys(in_keys))

    @property
    def out_keys(self):
        keys = self.tensor_keys
        out = [self.reward_value_key, keys.advantage, keys.value_target]
        for name, _, _, value_key in self._cost_parts():
            out += [
                value_key,
                constraint_key(keys.cost_advantage, name),
                constraint_key(keys.cost_value_target, name),
            ]
        return out

    @staticmethod
    def _team(
        tensor: torch.Tensor, name: str, key, batch_dims: int, *, reduce: str
    ) -> tuple[torch.Tensor, int | None]:
        """Team signal ``[*B, T, 1]`` and the agent count if ``tensor`` has an agent dimension."""
        extra = tensor.ndim - batch_dims
        if extra == 0:
            return tensor.unsqueeze(-1), None
        if extra == 1 and tensor.shape[-1] == 1:
            return tensor, None
        if extra == 2 and tensor.shape[-1] == 1:
            n = tensor.shape[-2]
            return (tensor.mean(-2) if reduce == "mean" else tensor.any(-2)), n
        raise ValueError(
            f"('next', {key!r}) must be [*batch, 1] (team) or [*batch, n_agents, 1] (per agent) "
            f"with batch dims {batch_dims}; got {name} of shape {list(tensor.shape)}."
        )

    def _next_values(self, tensordict, critic, key, value):
        """``V(("next", s))``, reusing ``V(s[t + 1])`` wherever the next inputs equal them.

        In a collector batch ``("next", s)[t]`` is ``s[t + 1]`` except where an
        episode ended (the pre-reset final state) and at the last step. The
        equality is checked, not assumed, and the critic is evaluated only on
        the remaining rows: one critic pass over the batch instead of two.
        """
        next_inputs = tensordict.get("next").select(*critic.in_keys)
        time_dim = tensordict.batch_dims - 1
        if self.time_dim not in (None, -1, time_dim) or tensordict.batch_size[time_dim] < 2:
            return critic(next_inputs).get(key)
        inputs = tensordict.select(*critic.in_keys)
        bd = tensordict.batch_dims
        reusable = None
        for k in critic.in_keys:
            cur = inputs.get(k)
            nxt = next_inputs.get(k).narrow(time_dim, 0, cur.shape[time_dim] - 1)
            cur = cur.narrow(time_dim, 1, cur.shape[time_dim] - 1)
            eq = (nxt == cur).reshape(*nxt.shape[:bd], -1).all(-1)
            reusable = eq if reusable is None else reusable & eq
        last = torch.zeros_like(reusable.narrow(time_dim, 0, 1))
        reusable = torch.cat([reusable, last], time_dim)
        shifted = torch.cat(
            [
                value.narrow(time_dim, 1, value.shape[time_dim] - 1),
                torch.zeros_like(value.narrow(time_dim, 0, 1)),
            ],
            time_dim,
        )
        fresh = ~reusable
        next_value = shifted
        if fresh.any():
            next_value[fresh] = critic(next_inputs[fresh]).get(key)
        return next_value

    def _values(self, tensordict, critic, value_norm, key):
        value = critic(tensordict.select(*critic.in_keys)).get(key)
        expected = (*tensordict.batch_size, 1)
        if tuple(value.shape) != expected:
            raise ValueError(
                f"RewardCostGAE needs a centralised team critic writing {key!r} of shape "
                f"[*batch, 1] = {list(expected)}, got {list(value.shape)}."
            )
        next_value = self._next_values(tensordict, critic, key, value)
        tensordict.set(key, value)
        if value_norm is not None:
            value, next_value = value_norm.denormalize(value), value_norm.denormalize(next_value)
        return value, next_value

    def _gae_call(self, value, next_value, signal, done, terminated, batch_size):
        data = TensorDict(
            {
                "state_value": value,
                "reward": signal,
                "next": {
                    "state_value": next_value,
                    "reward": signal,
                    "done": done,
                    "terminated": terminated,
                },
            },
            batch_size,
        )
        self._gae(data)
        return data.get("advantage"), data.get("value_target")

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims < 1 or tensordict.batch_size.numel() == 0:
            raise ValueError(
                "RewardCostGAE needs a non-empty [*B, T] batch, got batch_size "
                f"{list(tensordict.batch_size)}."
            )
        keys = self.tensor_keys
        bd = tensordict.batch_dims
        next_td = tensordict.get("next")
        reward, n_agents = self._team(
            next_td.get(keys.reward), "reward", keys.reward, bd, reduce="mean"
        )
        done, _ = self._team(next_td.get(keys.done), "done", keys.done, bd, reduce="any")
        terminated = next_td.get(keys.terminated, None)
        terminated = (
            done
            if terminated is None
            else self._team(terminated, "terminated", keys.terminated, bd, reduce="any")[0]
        )

        def write(key, tensor):
            if n_agents is not None:
                tensor = tensor.unsqueeze(-2).expand(*tensor.shape[:-1], n_agents, tensor.shape[-1])
            tensordict.set(key, tensor)

        value, next_value = self._values(
            tensordict, self.reward_critic, self.reward_value_norm, self.reward_value_key
        )
        adv, target = self._gae_call(
            value, next_value, reward, done, terminated, tensordict.batch_size
        )
        write(keys.advantage, adv)
        write(keys.value_target, target)
        for name, critic, value_norm, value_key in self._cost_parts():
            cost_key = constraint_key(keys.cost, name)
            cost, n_cost = self._team(next_td.get(cost_key), name, cost_key, bd, reduce="mean")
            if n_cost != n_agents:
                raise ValueError(
                    f"('next', {keys.reward!r}) and ('next', {cost_key!r}) disagree on the agent "
                    f"dimension: {n_agents} vs {n_cost}."
                )
            value, next_value = self._values(tensordict, critic, value_norm, value_key)
            adv, target = self._gae_call(
                value, next_value, cost, done, terminated, tensordict.batch_size
            )
            write(constraint_key(keys.cost_advantage, name), adv)
            write(constraint_key(keys.cost_value_target, name), target)
        return tensordict
