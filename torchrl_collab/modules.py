"""Actor and critic builders for cooperative multi-agent training.

Every agent owns an independent Gaussian actor (its own ``nn.Module`` and
parameter tensors, so each has its own optimiser and can be left bit-identical
while another agent is updated, as HAPPO's sequential scheme requires). An
actor is a plain single-agent TorchRL :class:`~torchrl.modules.ProbabilisticActor`
that reads ``"observation"`` and writes ``"action"`` / ``"action_log_prob"``;
an :class:`AgentView` says where, inside a multi-agent batch, that agent's
entries live:

- ``AgentView("agents", index=i)``: the homogeneous TorchRL layout, where the
  group ``"agents"`` stacks every agent along the dimension right after the
  batch dimensions (``("agents", "observation")`` is ``[*B, n_agents, obs]``);
- ``AgentView("robot_a")``: an agent-specific group, one agent per group, for
  heterogeneous teams whose observation or action sizes differ.

:class:`MultiAgentPolicy` runs every agent's actor on a batch (one call per
agent, never per env) and is the policy a collector uses.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from contextvars import ContextVar
from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor

__all__ = [
    "AgentView",
    "BoundedNormalScale",
    "ExpandAgents",
    "MultiAgentPolicy",
    "make_actor",
    "make_agent_actors",
    "make_critic",
    "make_mlp",
    "make_shared_actor",
    "row_chunks",
]

OBSERVATION_KEY = "observation"
ACTION_KEY = "action"
LOG_PROB_KEY = "action_log_prob"


@dataclass(frozen=True)
class AgentView:
    """Where one agent's entries live inside a multi-agent tensordict.

    Args:
        group (NestedKey): the sub-tensordict holding the agent's
            ``"observation"``, ``"action"`` and ``"action_log_prob"``.
            Defaults to ``"agents"``.
        index (int, optional): the agent's position along the stacked agent
            dimension of ``group`` (the dimension right after the batch
            dimensions). ``None`` means ``group`` holds this agent alone.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "observation"): torch.zeros(4, 2, 5)}, [4])
        >>> AgentView("agents", index=1).select(td, "observation")["observation"].shape
        torch.Size([4, 5])
    """

    group: NestedKey = "agents"
    index: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "group", unravel_key(self.group))
        if self.index is not None and (isinstance(self.index, bool) or self.index < 0):
            raise ValueError(f"AgentView index must be None or an int >= 0, got {self.index!r}.")

    def select(self, tensordict: TensorDictBase, *keys: NestedKey) -> TensorDictBase:
        """The agent's entries ``keys`` (all of the group if none), batch ``tensordict.batch_size``.

        With an ``index`` the entries are views (``Tensor.select`` on the agent
        dimension), never copies.
        """
        group_td = tensordict.get(self.group)
        if keys:
            group_td = group_td.select(*keys)
        if self.index is None:
            return group_td
        dim = tensordict.batch_dims

        def pick(tensor):
            if tensor.ndim <= dim or self.index >= tensor.shape[dim]:
                raise IndexError(
                    f"AgentView(group={self.group!r}, index={self.index}) needs entries of shape "
                    f"[*batch, n_agents > {self.index}, ...] with batch "
                    f"{list(tensordict.batch_size)}, "
                    f"got {list(tensor.shape)}."
                )
            return tensor.select(dim, self.index)

        return group_td.apply(pick, batch_size=tensordict.batch_size)


_ROW_CHUNK: ContextVar[int | None] = ContextVar("torchrl_collab_row_chunk", default=None)


@contextlib.contextmanager
def row_chunks(size: int | None) -> Iterator[None]:
    """Within the block, networks built by :func:`make_mlp` run CPU batches ``size`` rows at a time.

    The networks are row-wise (``LayerNorm`` over features, ``Linear``,
    element-wise activations), so the chunks' outputs, concatenated, are the
    rows of a single pass up to float rounding (a matrix product may be
    blocked differently for fewer rows); under autograd the backward
    accumulates the chunks' gradients. On a CPU, a few thousand rows at a time
    keep each hidden layer in the cache and in memory the allocator reuses,
    where one pass over tens of thousands of rows writes every hidden layer to
    fresh memory (page faults) and reads it back; the sequential updates run
    their passes this way (their ``chunk_size``). Within a chunk the activations
    run in place on the ``Linear`` outputs (bit for bit the same values and
    gradients). CUDA tensors run in one pass as usual, batches of at most
    ``size`` rows in one chunk pass; ``None`` turns chunking off.

    Example:
        >>> from tensordict import TensorDict
        >>> critic = make_critic(state_dim=5)
        >>> td = TensorDict({"state": torch.randn(10, 5)}, [10])
        >>> with torch.no_grad():
        ...     whole = critic(td.clone())["state_value"]
        ...     with row_chunks(3):  # 4 passes of at most 3 rows
        ...         chunked = critic(td.clone())["state_value"]
        >>> torch.allclose(whole, chunked, rtol=1e-5, atol=1e-6)
        True
    """
    if size is not None and (isinstance(size, bool) or not isinstance(size, int) or size < 1):
        raise ValueError(f"row_chunks size must be None or an int >= 1, got {size!r}.")
    token = _ROW_CHUNK.set(size)
    try:
        yield
    finally:
        _ROW_CHUNK.reset(token)


class _RowChunked:
    """Mixin for a row-wise network: under :func:`row_chunks`, run a CPU batch in chunks."""

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        size = _ROW_CHUNK.get()
        if size is None or len(inputs) != 1:
            return super().forward(*inputs)
        x = inputs[0]
        if x.ndim < 2 or x.device.type != "cpu":
            return super().forward(x)
        if x.shape[:-1].numel() <= size:
            return self._chunk_pass(x)
        rows = x.reshape(-1, x.shape[-1])
        out = torch.cat([self._chunk_pass(part) for part in rows.split(size)])
        return out.view(*x.shape[:-1], out.shape[-1])

    def _chunk_pass(self, x: torch.Tensor) -> torch.Tensor:
        """One pass over a chunk (at most the chunk size rows)."""
        return super().forward(x)


class _NormalizedMLP(_RowChunked, nn.Sequential):
    """``LayerNorm`` over the inputs, then the MLP: ``nn.Sequential(norm, mlp)``, same keys.

    The inner MLP sees chunks of at most the chunk size, so it runs each in one pass.
    """


#: activations that a chunk's pass applies in place on the output of the ``Linear`` before
#: them: that output is a fresh tensor no one else holds, and neither ``Linear``'s backward
#: (its input and weight) nor the activation's (its result) needs the value it overwrites
_IN_PLACE = {nn.ReLU: torch.relu_, nn.Tanh: torch.tanh_}


class _MLP(_RowChunked, MLP):
    """TorchRL's :class:`~torchrl.modules.MLP`, run in chunks under :func:`row_chunks`.

    Within a chunk the activations after each ``Linear`` run in place (the same values and
    gradients): the chunk's hidden layer is then written once and stays in the cache.
    """

    def _chunk_pass(self, x: torch.Tensor) -> torch.Tensor:
        after_linear = False
        for layer in self:
            in_place = _IN_PLACE.get(type(layer)) if after_linear else None
            x = in_place(x) if in_place is not None else layer(x)
            after_linear = type(layer) is nn.Linear
        if self._reshape_out:
            x = x.view(*x.shape[:-1], *self.out_features)
        return x


def _orthogonal_init(mlp: nn.Module, *, hidden_gain: float, output_gain: float) -> None:
    linears = [m for m in mlp.modules() if isinstance(m, nn.Linear)]
    for i, layer in enumerate(linears):
        nn.init.orthogonal_(
            layer.weight, gain=output_gain if i == len(linears) - 1 else hidden_gain
        )
        nn.init.zeros_(layer.bias)


def make_mlp(
    in_features: int,
    out_features: int,
    *,
    num_cells: Sequence[int] = (128, 128),
    activation_class: type[nn.Module] = nn.ReLU,
    input_norm: bool = True,
    output_gain: float = 0.01,
) -> nn.Module:
    """An orthogonally initialised TorchRL :class:`~torchrl.modules.MLP` (HARL's init).

    Hidden layers get the activation's recommended orthogonal gain, the output
    layer ``output_gain`` (0.01 for policy means, so the first policy is close
    to a zero-mean Gaussian), biases zero. ``input_norm`` prepends a
    ``LayerNorm`` over the inputs (HARL's ``use_feature_normalization``),
    which makes the same defaults work for observations of any scale.
    """
    if in_features < 1 or out_features < 1:
        raise ValueError(
            f"in_features and out_features must be >= 1, got {in_features}, {out_features}."
        )
    mlp = _MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(num_cells),
        activation_class=activation_class,
    )
    name = {nn.ReLU: "relu", nn.Tanh: "tanh", nn.LeakyReLU: "leaky_relu"}.get(
        activation_class, "linear"
    )
    _orthogonal_init(mlp, hidden_gain=nn.init.calculate_gain(name), output_gain=output_gain)
    if input_norm:
        return _NormalizedMLP(nn.LayerNorm(in_features), mlp)
    return mlp


class BoundedNormalScale(nn.Module):
    """``loc -> (loc, max_scale * sigmoid(p))``: a state-independent std bounded by ``max_scale``.

    HARL's Gaussian actors bound their standard deviation this way
    (``sigmoid(log_std / std_x_coef) * std_y_coef``, ``std_x_coef = 1``), so that
    an entropy bonus cannot grow it past ``max_scale``. ``p`` starts where the std is
    ``init_scale``: ``p = log(init_scale / (max_scale - init_scale))``. The parameter
    has the name TorchRL's :class:`~tensordict.nn.AddStateIndependentNormalScale`
    gives its own (``state_independent_scale``), which this replaces for a bounded std.

    Example:
        >>> head = BoundedNormalScale(2, max_scale=0.5, init_scale=0.25)
        >>> loc, scale = head(torch.zeros(3, 2))
        >>> scale
        tensor([[0.2500, 0.2500],
                [0.2500, 0.2500],
                [0.2500, 0.2500]], grad_fn=<ExpandBackward0>)
    """

    def __init__(self, action_dim: int, *, max_scale: float, init_scale: float):
        super().__init__()
        if not max_scale > 0 or not math.isfinite(max_scale):
            raise ValueError(f"max_scale must be a finite number > 0, got {max_scale!r}.")
        if not 0 < init_scale < max_scale:
            raise ValueError(f"init_scale must be in (0, max_scale={max_scale}), got {init_scale}.")
        self.max_scale = float(max_scale)
        logit = math.log(init_scale / (max_scale - init_scale))  # inverts the sigmoid
        self.state_independent_scale = nn.Parameter(torch.full((action_dim,), logit))

    def forward(self, loc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        scale = self.max_scale * torch.sigmoid(self.state_independent_scale)
        return loc, scale.expand_as(loc)


def make_actor(
    observation_dim: int,
    action_dim: int,
    *,
    num_cells: Sequence[int] = (128, 128),
    activation_class: type[nn.Module] = nn.ReLU,
    input_norm: bool = True,
    init_scale: float = 0.5,
    max_scale: float | None = None,
    observation_key: NestedKey = OBSERVATION_KEY,
    action_key: NestedKey = ACTION_KEY,
) -> ProbabilisticActor:
    """One agent's Gaussian actor with a state-independent standard deviation (HARL).

    Reads ``observation_key`` ``[*B, observation_dim]``, writes ``action_key``
    ``[*B, action_dim]`` and its log-probability ``"<action>_log_prob"``
    ``[*B]``. The distribution is an unsquashed
    :class:`~torchrl.modules.IndependentNormal` (the env clips actions, as in
    HARL), so log-probabilities and entropies are exact.

    The standard deviation starts at ``init_scale``: ``exp(p)`` of a free
    parameter ``p``, or with ``max_scale`` HARL's bounded
    ``max_scale * sigmoid(p)`` (:class:`BoundedNormalScale`; HARL's
    MaMuJoCo actors: ``max_scale = 0.5``, ``init_scale = 0.5 sigmoid(1) = 0.366``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_actor(5, 2)
        >>> td = actor(TensorDict({"observation": torch.randn(8, 5)}, [8]))
        >>> td["action"].shape, td["action_log_prob"].shape
        (torch.Size([8, 2]), torch.Size([8]))
    """
    if init_scale <= 0:
        raise ValueError(f"init_scale must be > 0, got {init_scale}.")
    if max_scale is None:
        scale_head = AddStateIndependentNormalScale(
            action_dim, scale_mapping="exp", init_value=math.log(init_scale)
        )
    else:
        scale_head = BoundedNormalScale(action_dim, max_scale=max_scale, init_scale=init_scale)
    net = nn.Sequential(
        make_mlp(
            observation_dim,
            action_dim,
            num_cells=num_cells,
            activation_class=activation_class,
            input_norm=input_norm,
        ),
        scale_head,
    )
    action_key = unravel_key(action_key)
    prefix = action_key[:-1] if isinstance(action_key, tuple) else ()
    loc_key, scale_key = (*prefix, "loc"), (*prefix, "scale")
    module = TensorDictModule(net, in_keys=[observation_key], out_keys=[loc_key, scale_key])
    return ProbabilisticActor(
        module,
        in_keys=[loc_key, scale_key],
        out_keys=[action_key],
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )


class MultiAgentPolicy(TensorDictModuleBase):
    """The joint policy of independent per-agent actors, for collection.

    Agent ``i``'s actor reads its entries through ``views[i]``. Agents viewed
    in the same stacked group have their actions and log-probabilities
    stacked back along the agent dimension, so the output follows the
    TorchRL multi-agent layout (``("agents", "action")``
    ``[*B, n_agents, action_dim]`` and ``("agents", "action_log_prob")``
    ``[*B, n_agents]``); agents in their own group write in place there. One
    actor call per agent: no Python loop over envs. Actions are sampled under
    ``set_exploration_type(ExplorationType.RANDOM)`` (what collectors set) and
    are the means otherwise (TorchRL's default, deterministic).

    Args:
        actors (sequence of ProbabilisticActor): one per agent, each reading
            ``"observation"`` and writing ``"action"`` and
            ``"action_log_prob"`` relative to its view.
        views (sequence of AgentView): where each agent's entries live.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = MultiAgentPolicy(
        ...     [make_actor(5, 3), make_actor(5, 3)],
        ...     [AgentView("agents", 0), AgentView("agents", 1)],
        ... )
        >>> td = policy(TensorDict({("agents", "observation"): torch.randn(4, 2, 5)}, [4]))
        >>> td["agents", "action"].shape, td["agents", "action_log_prob"].shape
        (torch.Size([4, 2, 3]), torch.Size([4, 2]))
    """

    def __init__(self, actors: Sequence[ProbabilisticActor], views: Sequence[AgentView]):
        super().__init__()
        if len(actors) == 0:
            raise ValueError("MultiAgentPolicy needs at least one actor.")
        if len(actors) != len(views):
            raise ValueError(
                f"actors and views must have the same length (one view per agent), "
                f"got {len(actors)} actors and {len(views)} views."
            )
        self.actors = nn.ModuleList(actors)
        self.views = tuple(views)
        seen: dict = {}
        for view in self.views:
            if view.index is not None:
                seen.setdefault(view.group, []).append(view.index)
        for group, indices in seen.items():
            if sorted(indices) != list(range(len(indices))):
                raise ValueError(
                    f"the stacked group {group!r} must be covered by indices 0..{len(indices) - 1} "
                    f"exactly once, got {indices}."
                )
        in_keys, out_keys = [], []
        for actor, view in zip(self.actors, self.views, strict=True):
            group = view.group if isinstance(view.group, tuple) else (view.group,)
            in_keys += [unravel_key((*group, k)) for k in actor.in_keys]
            out_keys += [
                unravel_key((*group, k)) for k in (*actor.dist_sample_keys, *actor.log_prob_keys)
            ]
        self.in_keys = list(dict.fromkeys(in_keys))
        self.out_keys = list(dict.fromkeys(out_keys))

    def __len__(self) -> int:
        return len(self.actors)

    @property
    def n_agents(self) -> int:
        return len(self.actors)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        stacked: dict = {}
        for actor, view in zip(self.actors, self.views, strict=True):
            if view.index is None:
                actor(tensordict.get(view.group))
                continue
            out = actor(view.select(tensordict, *actor.in_keys))
            entries = stacked.setdefault(view.group, {})
            for key in (*actor.dist_sample_keys, *actor.log_prob_keys):
                entries.setdefault(key, {})[view.index] = out.get(key)
        dim = tensordict.batch_dims
        for group, entries in stacked.items():
            for key, per_agent in entries.items():
                tensors = [per_agent[i] for i in range(len(per_agent))]
                if len({t.shape for t in tensors}) != 1:
                    raise ValueError(
                        f"agents stacked in group {group!r} produce {key!r} of different shapes "
                        f"{[list(t.shape) for t in tensors]}; give heterogeneous agents their own "
                        "groups (AgentView(group) with index=None)."
                    )
                group_key = group if isinstance(group, tuple) else (group,)
                tensordict.set(
                    (*group_key, *((key,) if isinstance(key, str) else key)),
                    torch.stack(tensors, dim),
                )
        return tensordict


def _unbatched(env, name: str):
    spec = getattr(env, f"{name}_unbatched", None)
    return spec if spec is not None else getattr(env, name)


def make_agent_actors(
    env=None,
    *,
    group: NestedKey | Sequence[NestedKey] = "agents",
    observation_spec=None,
    action_spec=None,
    num_cells: Sequence[int] = (128, 128),
    activation_class: type[nn.Module] = nn.ReLU,
    input_norm: bool = True,
    init_scale: float = 0.5,
    max_scale: float | None = None,
) -> MultiAgentPolicy:
    """Independent per-agent actors built from an env's (or given) specs.

    With ``group`` a single key, the group stacks ``n_agents`` agents
    (``observation`` ``[n_agents, obs_dim]``, ``action``
    ``[n_agents, action_dim]``): one actor per agent, viewed by index. With
    ``group`` a list of keys, each group is one agent (heterogeneous teams).

    Args:
        env (EnvBase, optional): the env whose unbatched full observation and
            action specs are read. Give ``observation_spec`` and
            ``action_spec`` (unbatched Composites) instead to build without
            an env.

    Keyword Args:
        group: the stacked group key, or one group key per agent.
        num_cells, activation_class, input_norm, init_scale, max_scale: see
            :func:`make_actor`.

    Returns:
        a :class:`MultiAgentPolicy`; ``.actors[i]`` is agent ``i``'s actor.

    Example:
        >>> from torchrl.data import Composite, Unbounded
        >>> obs = Composite(agents=Composite(observation=Unbounded((3, 30)), shape=(3,)))
        >>> act = Composite(agents=Composite(action=Unbounded((3, 3)), shape=(3,)))
        >>> policy = make_agent_actors(observation_spec=obs, action_spec=act)
        >>> len(policy), policy.views[2]
        (3, AgentView(group='agents', index=2))
    """
    if env is not None:
        observation_spec = _unbatched(env, "full_observation_spec")
        action_spec = _unbatched(env, "full_action_spec")
    if observation_spec is None or action_spec is None:
        raise ValueError(
            "make_agent_actors needs an env, or both observation_spec and action_spec."
        )
    kwargs = dict(
        num_cells=num_cells,
        activation_class=activation_class,
        input_norm=input_norm,
        init_scale=init_scale,
        max_scale=max_scale,
    )
    stacked = isinstance(group, (str, tuple))
    groups = [group] if stacked else list(group)
    actors, views = [], []
    for g in groups:
        g = unravel_key(g)
        gk = g if isinstance(g, tuple) else (g,)
        obs_shape = observation_spec[(*gk, OBSERVATION_KEY)].shape
        act_shape = action_spec[(*gk, ACTION_KEY)].shape
        if stacked:
            if len(obs_shape) != 2 or len(act_shape) != 2 or obs_shape[0] != act_shape[0]:
                raise ValueError(
                    f"a stacked group {g!r} needs observation [n_agents, obs_dim] and action "
                    f"[n_agents, action_dim] specs, got {list(obs_shape)} and {list(act_shape)}."
                )
            for i in range(obs_shape[0]):
                actors.append(make_actor(obs_shape[-1], act_shape[-1], **kwargs))
                views.append(AgentView(g, index=i))
        else:
            actors.append(make_actor(obs_shape[-1], act_shape[-1], **kwargs))
            views.append(AgentView(g))
    return MultiAgentPolicy(actors, views)


class ExpandAgents(nn.Module):
    """Broadcast a team value ``[*B, 1]`` to every agent, ``[*B, n_agents, 1]`` (a view)."""

    def __init__(self, n_agents: int):
        super().__init__()
        if n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents}.")
        self.n_agents = n_agents

    def forward(self, value: torch.Tensor) -> torch.Tensor:
        return value.unsqueeze(-2).expand(*value.shape[:-1], self.n_agents, value.shape[-1])


def make_critic(
    env=None,
    *,
    state_key: NestedKey = "state",
    value_key: NestedKey = "state_value",
    state_dim: int | None = None,
    num_cells: Sequence[int] = (128, 128),
    activation_class: type[nn.Module] = nn.ReLU,
    input_norm: bool = True,
    n_agents: int | None = None,
) -> TensorDictModule:
    """A centralised critic ``V(s)`` reading ``state_key`` and writing ``value_key`` ``[*B, 1]``.

    Build one per signal: ``make_critic(env)`` for ``V_R`` and
    ``make_critic(env, value_key="cost_value")`` for ``V_C``. With
    ``n_agents``, the team value is broadcast to ``[*B, n_agents, 1]`` (the
    layout TorchRL's ``MAPPOLoss`` expects).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_critic(state_dim=35, value_key="cost_value")
        >>> critic(TensorDict({"state": torch.randn(4, 35)}, [4]))["cost_value"].shape
        torch.Size([4, 1])
    """
    if env is not None:
        state_dim = _unbatched(env, "full_observation_spec")[state_key].shape[-1]
    if state_dim is None:
        raise ValueError("make_critic needs an env or state_dim.")
    net = make_mlp(
        state_dim,
        1,
        num_cells=num_cells,
        activation_class=activation_class,
        input_norm=input_norm,
        output_gain=1.0,
    )
    if n_agents is not None:
        net = nn.Sequential(net, ExpandAgents(n_agents))
    return TensorDictModule(net, in_keys=[state_key], out_keys=[value_key])


def make_shared_actor(
    env=None,
    *,
    group: NestedKey = "agents",
    observation_spec=None,
    action_spec=None,
    num_cells: Sequence[int] = (128, 128),
    activation_class: type[nn.Module] = nn.ReLU,
    input_norm: bool = True,
    init_scale: float = 0.5,
    max_scale: float | None = None,
) -> ProbabilisticActor:
    """One actor whose parameters every agent of a stacked group shares (MAPPO).

    The same network as :func:`make_actor`, applied to
    ``(group, "observation")`` ``[*B, n_agents, obs_dim]`` at once (a
    ``Linear`` broadcasts over the agent dimension), writing
    ``(group, "action")`` and ``(group, "action_log_prob")``.
    """
    if env is not None:
        observation_spec = _unbatched(env, "full_observation_spec")
        action_spec = _unbatched(env, "full_action_spec")
    if observation_spec is None or action_spec is None:
        raise ValueError(
            "make_shared_actor needs an env, or both observation_spec and action_spec."
        )
    g = unravel_key(group)
    gk = g if isinstance(g, tuple) else (g,)
    obs_dim = observation_spec[(*gk, OBSERVATION_KEY)].shape[-1]
    act_dim = action_spec[(*gk, ACTION_KEY)].shape[-1]
    return make_actor(
        obs_dim,
        act_dim,
        num_cells=num_cells,
        activation_class=activation_class,
        input_norm=input_norm,
        init_scale=init_scale,
        max_scale=max_scale,
        observation_key=(*gk, OBSERVATION_KEY),
        action_key=(*gk, ACTION_KEY),
    )
