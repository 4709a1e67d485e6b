"""``make_env``: the paper's configuration of a transport env in one call."""

from __future__ import annotations

from torchrl.envs import Compose, TransformedEnv

from torchrl_collab.envs.scenes import TransportScene
from torchrl_collab.envs.transforms import (
    ClearanceCost,
    CollisionCost,
    CostPenalty,
    DestinationReward,
    EpisodeMetrics,
    MoveForwardReward,
    OpposingCommandCost,
)
from torchrl_collab.envs.transport import TransportEnv

#: The paper's weights (Section V-B): w_f, w_d, w_m, w_c.
PAPER_WEIGHTS = {
    "move_forward": 1.0,
    "destination": 10.0,
    "opposing_command": 1.0,
    "collision": 5.0,
}


def make_env(
    scene: str | TransportScene = "gate",
    *,
    num_envs: int,
    seed: int | None = None,
    weights: dict[str, float] | None = None,
    cost_penalty: float | None = None,
    hold_destination: bool = True,
    clearance_margin: float | None = None,
    clearance_weight: float = 1.0,
    opposing_tolerance: float = 0.0,
    **env_kwargs,
) -> TransformedEnv:
    """A :class:`TransportEnv` with the paper's reward and cost terms and the episode metrics.

    Args:
        scene: scene name or :class:`~torchrl_collab.envs.scenes.TransportScene`.

    Keyword Args:
        num_envs: number of simulations.
        seed: the env's seed.
        weights: overrides of :data:`PAPER_WEIGHTS` (keys ``move_forward``,
            ``destination``, ``opposing_command``, ``collision``).
        cost_penalty: if set, the cost is also folded into the reward with this
            coefficient (:class:`CostPenalty`), for the reward-only baselines.
        hold_destination: pay the destination reward for the steps the team
            would have held the destination until truncation (see
            :class:`DestinationReward`); ``False`` pays the plain indicator.
        clearance_margin: if set (m), a team part within it of an obstacle at the end of
            a step costs ``clearance_weight`` (:class:`ClearanceCost`, a training-time
            safety margin; not one of the paper's terms), and the env reports the
            clearances (``clearance=True``).
        clearance_weight: ``w_k`` of that term, per part and step.
        opposing_tolerance: the dead band of ``c_m``, m/s (:class:`OpposingCommandCost`'s
            ``tolerance``; 0, the paper's: any opposed signs count).
        **env_kwargs: forwarded to :class:`TransportEnv`.

    Examples:
        >>> from torchrl_collab.envs import make_env
        >>> env = make_env("gate", num_envs=8, seed=0)
        >>> td = env.rollout(4)
        >>> sorted(td["next", "cost_terms"].keys())
        ['collision', 'opposing_command']
        >>> td["next", "agents", "cost"].shape
        torch.Size([8, 4, 2, 1])
    """
    unknown = set(weights or {}) - set(PAPER_WEIGHTS)
    if unknown:
        raise ValueError(
            f"weights: unknown terms {sorted(unknown)}; allowed: {sorted(PAPER_WEIGHTS)}"
        )
    w = {**PAPER_WEIGHTS, **(weights or {})}
    if clearance_margin is not None:
        env_kwargs = {**env_kwargs, "clearance": True}
    base = TransportEnv(scene, num_envs=num_envs, seed=seed, **env_kwargs)
    transforms = [
        MoveForwardReward(w["move_forward"]),
        DestinationReward(
            w["destination"],
            base.arrival_radius,
            hold_steps=base.max_steps if hold_destination else None,
        ),
        OpposingCommandCost(w["opposing_command"], tolerance=opposing_tolerance),
        CollisionCost(w["collision"]),
    ]
    if clearance_margin is not None:
        transforms.append(ClearanceCost(clearance_margin, clearance_weight))
    if cost_penalty is not None:
        transforms.append(CostPenalty(cost_penalty))
    transforms.append(EpisodeMetrics(control_dt=base.control_dt, max_steps=base.max_steps))
    return TransformedEnv(base, Compose(*transforms))
