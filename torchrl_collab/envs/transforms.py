"""The paper's reward and cost terms, a cost penalty and episode metrics, as TorchRL transforms.

Each term is a :class:`~torchrl.envs.transforms.Transform` that reads a few
documented keys, so it works on any env that provides them (not only
:class:`~torchrl_collab.envs.TransportEnv`). A term writes its value, shape
``[*B, 1]``, under its own key (``("reward_terms", name)`` or
``("cost_terms", name)``, for logging) and adds it to the team signal
broadcast to every agent: ``("agents", "reward")`` or ``("agents", "cost")``,
shape ``[*B, n_agents, 1]``. A term's key is in the env's reward spec, as the team
signals are: a per-step signal of the transition, found under ``"next"`` and not
carried into the next step's root by ``step_mdp`` (which carries every observation
entry, at a cost per entry on every step). Terms are additive, so their order does not matter;
:class:`CostPenalty` must come after the cost terms and :class:`EpisodeMetrics`
last.

Quantities at time ``t`` are read from the step's input tensordict, those at
``t + 1`` from its ``"next"`` tensordict, so a term such as ``r_f`` needs no
"previous position" entry.

Paper (Lei et al., "Dual-Quadruped Collaborative Transportation in Narrow
Environments via Safe Reinforcement Learning"), Section II-B, with
``I(.)`` the indicator:

- :class:`MoveForwardReward`: ``r_f = w_f I(|p_t - p_d| < |p_{t-1} - p_d|)``
- :class:`DestinationReward`: ``r_d = w_d I(|p_t - p_d| < b)``
- :class:`OpposingCommandCost`: ``c_m = w_m I(a_l^a a_l^b < 0)``
- :class:`CollisionCost`: ``c_c = w_c sum_i I(o_i > 0)``

Not in the paper: :class:`ClearanceCost`, ``c_k = w_k sum_j I(d_j < margin)``, a
training-time safety margin on each team part's clearance ``d_j``.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

TEAM_REWARD_KEY = ("agents", "reward")
TEAM_COST_KEY = ("agents", "cost")


def _check_weight(owner: str, name: str, value: float) -> float:
    value = float(value)
    if not value >= 0 or value == float("inf"):
        raise ValueError(f"{owner}: {name} must be a finite number >= 0, got {value}")
    return value


def _scalar(value: float | int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``value`` as a 0-dim CPU tensor: the constant operand of a transform's arithmetic.

    A Python number is wrapped into a new tensor at every op it enters, which is about half
    the cost of an op on the env's ``[B, 1]`` tensors; a 0-dim tensor is not wrapped, and it
    mixes with tensors on any device as a number would (a CPU scalar operand).

    Examples:
        >>> mask = torch.tensor([[True], [False]])
        >>> (mask * _scalar(5.0)).squeeze(-1).tolist()  # bool * float32 -> float32
        [5.0, 0.0]
    """
    return torch.tensor(value, dtype=dtype)


def _distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``|a - b|`` over the last dimension, ``[*B, 1]`` (``Tensor.norm``'s value, without its
    Python dispatch)."""
    return torch.linalg.vector_norm(a - b, dim=-1, keepdim=True)


def _batch_shape(next_tensordict: TensorDictBase, team_key: NestedKey) -> torch.Size:
    # the team signal is [*B, n_agents, 1]
    return next_tensordict.get(team_key).shape[:-2]


def _set_spec(spec: Composite, key: NestedKey, leaf) -> None:
    """Set ``spec[key] = leaf``, creating nested composites with the parent's shape."""
    key = (key,) if isinstance(key, str) else tuple(key)
    node = spec
    for part in key[:-1]:
        if part not in node.keys():
            node[part] = Composite(shape=spec.shape, device=spec.device)
        node = node[part]
    node[key[-1]] = leaf


class _TeamTerm(Transform):
    """One term of the team reward or cost: written under ``term_key`` and added to ``team_key``."""

    team_key: NestedKey

    def __init__(self, *, in_keys: Sequence[NestedKey], term_key: NestedKey, team_key: NestedKey):
        super().__init__(in_keys=list(in_keys), out_keys=[term_key])
        self.term_key = term_key
        self.team_key = team_key

    def term(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> torch.Tensor:
        """The term's value, ``[*B, 1]``, for the step ``tensordict -> next_tensordict``."""
        raise NotImplementedError

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        value = self.term(tensordict, next_tensordict)
        next_tensordict.set(self.term_key, value)
        team = next_tensordict.get(self.team_key)
        # [*B, 1] -> [*B, 1, 1]: the same team value for every agent. Out of place: the
        # team tensor may be shared with the input (e.g. an env that returns a constant).
        next_tensordict.set(self.team_key, team + value.unsqueeze(-2))
        return next_tensordict

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        # a signal of the step, as the team reward and cost are: nothing to write at reset
        _set_spec(
            reward_spec,
            self.term_key,
            Unbounded((*reward_spec.shape, 1), device=reward_spec.device),
        )
        return reward_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            f"{type(self).__name__} needs a step (t -> t+1): use it inside a TransformedEnv."
        )


class MoveForwardReward(_TeamTerm):
    """``r_f = weight * I(|p_{t+1} - p_d| < |p_t - p_d|)``: the payload got closer.

    Keyword Args:
        weight: ``w_f`` (1 in the paper).
        position_key: the payload centre, ``[*B, 2]``.
        destination_key: the destination, ``[*B, 2]``.
        term_key: where the term is written.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_collab.envs import TransportEnv
        >>> from torchrl_collab.envs.transforms import MoveForwardReward
        >>> env = TransformedEnv(TransportEnv(num_envs=2, seed=0), MoveForwardReward())
        >>> td = env.rollout(2)
        >>> td["next", "reward_terms", "move_forward"].shape
        torch.Size([2, 2, 1])
    """

    def __init__(
        self,
        weight: float = 1.0,
        *,
        position_key: NestedKey = ("payload", "position"),
        destination_key: NestedKey = "destination",
        term_key: NestedKey = ("reward_terms", "move_forward"),
    ):
        super().__init__(
            in_keys=[position_key, destination_key], term_key=term_key, team_key=TEAM_REWARD_KEY
        )
        self.weight = _check_weight("MoveForwardReward", "weight", weight)
        self._weight = _scalar(self.weight)
        self.position_key, self.destination_key = position_key, destination_key

    def term(self, tensordict, next_tensordict):
        destination = next_tensordict.get(self.destination_key)
        before = _distance(tensordict.get(self.position_key), destination)
        after = _distance(next_tensordict.get(self.position_key), destination)
        return (after < before) * self._weight  # bool * float32 -> float32


class DestinationReward(_TeamTerm):
    """``r_d = weight * I(|p_{t+1} - p_d| < radius)``: the payload is at its destination.

    When arrival ends the episode (as in :class:`~torchrl_collab.envs.TransportEnv`),
    the per-step indicator pays once, and a team that earns ``r_f`` for every step
    of progress then earns more by approaching ever more slowly than by arriving:
    every step it delays pays ``w_f``. ``hold_steps`` removes that incentive: set to
    the env's step limit, the arrival step pays ``weight * (hold_steps - t)`` (with
    ``t`` the steps elapsed before it), which is what the indicator would have paid
    had the team held the destination until truncation. Arriving one step earlier
    is then worth ``w_d - w_f`` more.

    Keyword Args:
        weight: ``w_d`` (10 in the paper).
        radius: the arrival radius ``b``, in m.
        hold_steps: see above; ``None`` pays the plain indicator.
        position_key, destination_key: as in :class:`MoveForwardReward`.
        step_count_key: steps elapsed, ``[*B, 1]`` (read with ``hold_steps``).
        term_key: where the term is written.
    """

    def __init__(
        self,
        weight: float = 10.0,
        radius: float = 0.5,
        *,
        hold_steps: int | None = None,
        position_key: NestedKey = ("payload", "position"),
        destination_key: NestedKey = "destination",
        step_count_key: NestedKey = "step_count",
        term_key: NestedKey = ("reward_terms", "destination"),
    ):
        in_keys = [position_key, destination_key] + ([step_count_key] if hold_steps else [])
        super().__init__(in_keys=in_keys, term_key=term_key, team_key=TEAM_REWARD_KEY)
        self.weight = _check_weight("DestinationReward", "weight", weight)
        if not float(radius) > 0:
            raise ValueError(f"DestinationReward: radius must be > 0, got {radius}")
        if hold_steps is not None and (int(hold_steps) != hold_steps or hold_steps < 1):
            raise ValueError(
                f"DestinationReward: hold_steps must be None or an integer >= 1, got {hold_steps}"
            )
        self.radius, self.hold_steps = float(radius), hold_steps
        self._weight, self._radius = _scalar(self.weight), _scalar(self.radius)
        # the steps left to hold after the arrival step, hold_steps - (step_count - 1)
        self._hold_after = _scalar(int(hold_steps or 0) + 1, torch.int64)
        self.position_key, self.destination_key = position_key, destination_key
        self.step_count_key = step_count_key

    def term(self, tensordict, next_tensordict):
        distance = _distance(
            next_tensordict.get(self.position_key), next_tensordict.get(self.destination_key)
        )
        inside = distance < self._radius
        if self.hold_steps is None:
            return inside * self._weight
        # t = step_count - 1 steps elapsed before this one: pays w_d (hold_steps - t), >= w_d
        remaining = (self._hold_after - next_tensordict.get(self.step_count_key)).clamp_min_(1)
        return (remaining * self._weight).mul_(inside)


class OpposingCommandCost(_TeamTerm):
    """``c_m = weight * I(a_l^a * a_l^b < 0)``: the robots push the payload apart or together.

    ``a_l^i`` is robot ``i``'s commanded linear velocity projected on the link
    between the two robots (the line through their centres at the time of the
    command). With more than two robots the cost sums over every pair.

    With ``tolerance = tau > 0`` a command within ``tau`` (m/s) of zero along the link
    has no direction: ``c_m = weight * I(a_l^a * a_l^b < 0, |a_l^a| > tau, |a_l^b| > tau)``,
    ``a_l^i`` then the projection on the *unit* link. A deviation from the paper (whose
    ``tau`` is 0): when the team moves across its link, both projections are about 0 and
    the paper's sign test fires on the exploration noise about every other step, so it
    prices sideways motion; the dead band keeps pricing robots that drive against each
    other (README, *Beyond the gate*).

    Keyword Args:
        weight: ``w_m`` (1 in the paper).
        tolerance: ``tau``, m/s (0, the paper's: any opposed signs count).
        command_key: the world-frame commanded linear velocities, ``[*B, n, 2]``
            (read from ``"next"``: the command applied during the step).
        position_key: the robots' centres, ``[*B, n, 2]``, read at the step's start.
        term_key: where the term is written.

    Examples:
        >>> from tensordict import TensorDict
        >>> position = torch.tensor([[[0.0, 0.0], [1.2, 0.0]]])  # a link along x
        >>> command = torch.tensor([[[0.05, 0.5], [-0.05, 0.5]]])  # sideways, 0.05 m/s apart
        >>> td = TensorDict({("agents", "position"): position}, [1])
        >>> nxt = TensorDict({("agents", "linear_command"): command}, [1])
        >>> OpposingCommandCost().term(td, nxt).item(), OpposingCommandCost(tolerance=0.1).term(td, nxt).item()
        (1.0, 0.0)
        >>> nxt["agents", "linear_command"] = torch.tensor([[[-0.3, 0.0], [0.3, 0.0]]])  # a tug
        >>> OpposingCommandCost(tolerance=0.1).term(td, nxt).item()
        1.0
    """

    def __init__(
        self,
        weight: float = 1.0,
        *,
        tolerance: float = 0.0,
        command_key: NestedKey = ("agents", "linear_command"),
        position_key: NestedKey = ("agents", "position"),
        term_key: NestedKey = ("cost_terms", "opposing_command"),
    ):
        super().__init__(
            in_keys=[command_key, position_key], term_key=term_key, team_key=TEAM_COST_KEY
        )
        self.weight = _check_weight("OpposingCommandCost", "weight", weight)
        self.tolerance = _check_weight("OpposingCommandCost", "tolerance", tolerance)
        self._weight, self._zero = _scalar(self.weight), _scalar(0.0)
        self._tolerance = _scalar(self.tolerance)
        self.command_key, self.position_key = command_key, position_key
        self._pairs: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def _pair_index(self, n: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        """The first and the second robot of every pair, ``[P]`` each (cached per ``n``)."""
        key = (n, device)
        if key not in self._pairs:
            pairs = torch.tensor(list(itertools.combinations(range(n), 2)), dtype=torch.long)
            pairs = pairs.reshape(-1, 2).to(device)
            self._pairs[key] = (pairs[:, 0].contiguous(), pairs[:, 1].contiguous())
        return self._pairs[key]

    def _opposed(self, along_first, along_second, link) -> torch.Tensor:
        """``[*B, P]`` bools: the pairs' projections (on the unscaled ``link``, ``[*B, P,
        2]``) have opposite signs, each beyond the dead band (``tolerance * |link|``)."""
        opposed = along_first * along_second < self._zero
        if self.tolerance:
            band = link.norm(dim=-1).mul_(self._tolerance)
            opposed &= torch.minimum(along_first.abs(), along_second.abs()) > band
        return opposed

    def term(self, tensordict, next_tensordict):
        command = next_tensordict.get(self.command_key)
        position = tensordict.get(self.position_key)
        if position.shape[-2] == 2:  # the paper's team, one pair: a third of the ops below
            link = position.diff(dim=-2)  # [*B, 1, 2]
            along = (command * link).sum(-1)  # [*B, 2]: a_i . (p_2 - p_1)
            if not self.tolerance:  # the paper's sign test, in the fewest ops
                return (along.prod(-1, keepdim=True) < self._zero) * self._weight
            return self._opposed(along[..., :1], along[..., 1:], link) * self._weight
        first, second = self._pair_index(position.shape[-2], position.device)
        # [*B, P, 2]; index_select(-2, i) is position[..., i, :], at less cost (all pairs by
        # broadcasting, [*B, n, n, 2], costs twice as much at n = 2)
        link = position.index_select(-2, second) - position.index_select(-2, first)
        along_first = (command.index_select(-2, first) * link).sum(-1)
        along_second = (command.index_select(-2, second) * link).sum(-1)
        # the link's length scales both projections alike: the sign is what counts
        opposing = self._opposed(along_first, along_second, link).sum(-1, keepdim=True)
        return opposing * self._weight


class CollisionCost(_TeamTerm):
    """``c_c = weight * sum_i I(o_i > 0)`` over all collision points.

    By default the points are the robots' four quadrant points each and the
    payload's point(s), so ``h = 4 n + 1`` for a rod.

    Keyword Args:
        weight: ``w_c`` (5 in the paper).
        collision_keys: entries whose every element is a collision point
            reading (``> 0``: in contact), each ``[*B, ...]``.
        term_key: where the term is written.
    """

    def __init__(
        self,
        weight: float = 5.0,
        *,
        collision_keys: Sequence[NestedKey] = (("agents", "collision"), ("payload", "collision")),
        term_key: NestedKey = ("cost_terms", "collision"),
    ):
        if not collision_keys:
            raise ValueError("CollisionCost: collision_keys must name at least one entry")
        super().__init__(in_keys=list(collision_keys), term_key=term_key, team_key=TEAM_COST_KEY)
        self.weight = _check_weight("CollisionCost", "weight", weight)
        self._weight, self._zero = _scalar(self.weight), _scalar(0.0)
        self.collision_keys = list(collision_keys)

    def term(self, tensordict, next_tensordict):
        batch_dims = len(_batch_shape(next_tensordict, self.team_key))
        count = None
        for key in self.collision_keys:
            points = next_tensordict.get(key) > self._zero
            points = points.flatten(batch_dims).sum(-1, keepdim=True)
            count = points if count is None else count + points
        return count * self._weight


class ClearanceCost(_TeamTerm):
    """``c_k = weight * sum_j I(d_j < margin)``: team parts within ``margin`` of an obstacle.

    Not one of the paper's terms: a training-time safety margin. ``d_j`` is the
    clearance of team part ``j`` (each robot and the payload,
    :class:`~torchrl_collab.envs.clearance.TeamClearance`, at the end of the step). The
    contact cost ``c_c`` cannot tell a path that passes an obstacle by 1 cm from one
    that passes by 30 cm, and a policy that learns the first touches in a few trials in a
    hundred; pricing the margin makes the learnt paths keep it. The evaluation counts
    contacts only (:class:`EpisodeMetrics`' ``collided``), so the margin is not in its figures.

    Keyword Args:
        margin: clearance below which a part costs, in m (``> 0``).
        weight: ``w_k``, per part and step (1 by default: a fifth of one contact point's
            ``w_c``, since a near miss is not a collision).
        clearance_keys: entries of clearances in m, each ``[*B, ...]``
            (:class:`~torchrl_collab.envs.TransportEnv` with ``clearance=True``).
        term_key: where the term is written.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_collab.envs import TransportEnv
        >>> env = TransformedEnv(
        ...     TransportEnv("gate", num_envs=2, seed=0, clearance=True), ClearanceCost(0.05))
        >>> td = env.rollout(2)
        >>> td["next", "cost_terms", "clearance"].shape
        torch.Size([2, 2, 1])
        >>> ClearanceCost(0.0)
        Traceback (most recent call last):
        ...
        ValueError: ClearanceCost: margin must be a finite number > 0, got 0.0
    """

    def __init__(
        self,
        margin: float,
        weight: float = 1.0,
        *,
        clearance_keys: Sequence[NestedKey] = (("agents", "clearance"), ("payload", "clearance")),
        term_key: NestedKey = ("cost_terms", "clearance"),
    ):
        margin = float(margin)
        if not 0 < margin < float("inf"):
            raise ValueError(f"ClearanceCost: margin must be a finite number > 0, got {margin}")
        if not clearance_keys:
            raise ValueError("ClearanceCost: clearance_keys must name at least one entry")
        super().__init__(in_keys=list(clearance_keys), term_key=term_key, team_key=TEAM_COST_KEY)
        self.margin = margin
        self.weight = _check_weight("ClearanceCost", "weight", weight)
        self._margin, self._weight = _scalar(margin), _scalar(self.weight)
        self.clearance_keys = list(clearance_keys)

    def term(self, tensordict, next_tensordict):
        batch_dims = len(_batch_shape(next_tensordict, self.team_key))
        count = None
        for key in self.clearance_keys:
            near = next_tensordict.get(key) < self._margin
            near = near.flatten(batch_dims).sum(-1, keepdim=True)
            count = near if count is None else count + near
        return count * self._weight


class CostPenalty(Transform):
    """Folds the cost into the reward, ``r <- r - coeff * c``, for the reward-only baselines.

    Place it after the cost terms. The cost entry itself is left as it is, so the
    same metrics can be logged for every method.

    Args:
        coeff: the penalty weight (>= 0).

    Examples:
        >>> CostPenalty(-1.0)
        Traceback (most recent call last):
        ...
        ValueError: CostPenalty: coeff must be a finite number >= 0, got -1.0
    """

    def __init__(
        self,
        coeff: float = 1.0,
        *,
        reward_key: NestedKey = TEAM_REWARD_KEY,
        cost_key: NestedKey = TEAM_COST_KEY,
    ):
        super().__init__(in_keys=[cost_key], out_keys=[reward_key])
        self.coeff = _check_weight("CostPenalty", "coeff", coeff)
        self._coeff = _scalar(self.coeff)
        self.reward_key, self.cost_key = reward_key, cost_key

    def _step(self, tensordict, next_tensordict):
        reward = next_tensordict.get(self.reward_key)
        cost = next_tensordict.get(self.cost_key)
        return next_tensordict.set(self.reward_key, reward - self._coeff * cost.to(reward.dtype))

    def forward(self, tensordict):
        raise RuntimeError("CostPenalty works inside a TransformedEnv.")


class EpisodeMetrics(Transform):
    """Running episode metrics under ``"episode"``; at a ``done`` step they are the episode's.

    Entries (``[*B, 1]``): ``reward`` and ``cost`` (sums of the team signals),
    ``collided`` (any collision point in contact, robots' or payload's),
    ``arrived`` (the episode terminated and no robot fell), ``fell`` (a robot
    fell: the env's ``("agents", "fell")``, if it has one), ``straightness`` (payload displacement
    along the start-to-destination direction / payload path length; 0 before
    the payload moves), ``duration_s`` (seconds elapsed; at the end of an
    episode that did not arrive, the full horizon ``max_steps * control_dt``, as
    in the paper's Table II), ``length`` (steps) and ``physics_failure``.
    ``start_position`` and ``path_length`` are carried to compute straightness.

    Like :class:`~torchrl.envs.transforms.RewardSum`, the values travel in the
    tensordict from step to step, so nothing is kept in the transform.

    Keyword Args:
        control_dt: seconds per step.
        max_steps: the step limit.
        position_key, destination_key, collision_keys: the payload centre, the
            destination and the collision-point entries.

    Examples:
        >>> from torchrl_collab.envs import make_env
        >>> env = make_env("gate", num_envs=2, seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "episode", "duration_s"][:, -1].squeeze(-1).tolist()
        [0.5249999761581421, 0.5249999761581421]
    """

    FLOAT_KEYS = ("reward", "cost", "straightness", "duration_s", "path_length")
    BOOL_KEYS = ("collided", "arrived", "fell", "physics_failure")

    def __init__(
        self,
        *,
        control_dt: float,
        max_steps: int,
        position_key: NestedKey = ("payload", "position"),
        destination_key: NestedKey = "destination",
        collision_keys: Sequence[NestedKey] = (("agents", "collision"), ("payload", "collision")),
        reward_key: NestedKey = TEAM_REWARD_KEY,
        cost_key: NestedKey = TEAM_COST_KEY,
        fell_key: NestedKey = ("agents", "fell"),
    ):
        if not control_dt > 0:
            raise ValueError(f"EpisodeMetrics: control_dt must be > 0, got {control_dt}")
        if int(max_steps) != max_steps or max_steps < 1:
            raise ValueError(f"EpisodeMetrics: max_steps must be an integer >= 1, got {max_steps}")
        super().__init__(
            in_keys=[position_key, destination_key, reward_key, cost_key, *collision_keys]
        )
        self.control_dt, self.max_steps = float(control_dt), int(max_steps)
        self._control_dt = _scalar(self.control_dt)  # int64 length * float32 -> float32
        self._horizon_s = self.max_steps * self.control_dt
        self._zero, self._one = _scalar(0.0), _scalar(1, torch.int64)
        self.position_key, self.destination_key = position_key, destination_key
        self.collision_keys = list(collision_keys)
        self.reward_key, self.cost_key = reward_key, cost_key
        self.fell_key = fell_key

    def _fresh(self, position: torch.Tensor) -> dict:
        shape = position.shape[:-1]
        zeros = torch.zeros(*shape, 1, device=position.device)
        out = {k: zeros.clone() for k in self.FLOAT_KEYS}
        out.update(
            {
                k: torch.zeros(*shape, 1, dtype=torch.bool, device=position.device)
                for k in self.BOOL_KEYS
            }
        )
        out["length"] = torch.zeros(*shape, 1, dtype=torch.int64, device=position.device)
        out["start_position"] = position.clone()
        return out

    def _reset(self, tensordict, tensordict_reset):
        # Written for every env; for a partial reset, TorchRL keeps the running
        # values of the envs that are not reset.
        for key, value in self._fresh(tensordict_reset.get(self.position_key)).items():
            tensordict_reset.set(("episode", key), value)
        return tensordict_reset

    def _step(self, tensordict, next_tensordict):
        position = next_tensordict.get(self.position_key)
        before = tensordict.get("episode", None)
        if before is None:  # a step from a tensordict that did not come from reset()
            before = self._fresh(tensordict.get(self.position_key))
        before = dict(before.items())  # one pass over the running values, not a get per entry
        batch_dims = position.ndim - 1
        touched = before["collided"]
        for key in self.collision_keys:
            hit = (next_tensordict.get(key) > self._zero).flatten(batch_dims)
            touched = touched | hit.any(-1, keepdim=True)
        path_length = before["path_length"] + _distance(position, tensordict.get(self.position_key))
        start = before["start_position"]
        goal = next_tensordict.get(self.destination_key) - start
        along = ((position - start) * goal).sum(-1, keepdim=True)
        along = along / torch.linalg.vector_norm(goal, dim=-1, keepdim=True).clamp_min(1e-9)
        # before the payload moves, along = path_length = 0: 0 / 1e-9 = 0 (and while it has
        # moved under 1e-9 m, |along| <= path_length keeps the ratio in [-1, 1])
        straightness = along / path_length.clamp_min(1e-9)
        length = before["length"] + self._one
        fell_now = next_tensordict.get(self.fell_key, None)
        fell_now = (
            torch.zeros_like(before["fell"])
            if fell_now is None
            else fell_now.flatten(batch_dims).any(-1, keepdim=True)
        )
        # a fall also terminates the episode, as a failure
        arrived = next_tensordict.get("terminated") & ~fell_now
        # the paper counts a trial that does not arrive as the full horizon
        cut_short = next_tensordict.get("done") & ~arrived
        # masked_fill takes a number: where() with a CPU 0-dim tensor need not mix devices
        duration = (length * self._control_dt).masked_fill_(cut_short, self._horizon_s)
        failure = next_tensordict.get("physics_failure", None)
        values = {
            "reward": before["reward"] + next_tensordict.get(self.reward_key).mean(-2),
            "cost": before["cost"] + next_tensordict.get(self.cost_key).mean(-2),
            "collided": touched,
            "arrived": arrived,  # a new tensor already
            "fell": before["fell"] | fell_now,
            "straightness": straightness,
            "duration_s": duration,
            "path_length": path_length,
            "length": length,
            "physics_failure": before["physics_failure"]
            if failure is None
            else before["physics_failure"] | failure,
            "start_position": start.clone(),
        }
        # on the step's device: a device-less tensordict would be moved there leaf by leaf
        episode = TensorDict(
            values, batch_size=next_tensordict.batch_size, device=next_tensordict.device
        )
        next_tensordict.set("episode", episode)
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape, device = observation_spec.shape, observation_spec.device
        leaves = {k: Unbounded((*shape, 1), device=device) for k in self.FLOAT_KEYS}
        leaves.update(
            {
                k: Categorical(2, (*shape, 1), dtype=torch.bool, device=device)
                for k in self.BOOL_KEYS
            }
        )
        leaves["length"] = Unbounded((*shape, 1), dtype=torch.int64, device=device)
        leaves["start_position"] = Unbounded((*shape, 2), device=device)
        observation_spec["episode"] = Composite(leaves, shape=shape, device=device)
        return observation_spec

    def forward(self, tensordict):
        raise RuntimeError("EpisodeMetrics works inside a TransformedEnv.")
