"""Builders that turn a :class:`TrainConfig` into the library objects a recipe composes.

One function per object (env, policy + update, allocator, the collector workers'
envs), so the five recipes and ``evaluate.py`` build the same objects the same
way, and a checkpoint can be turned back into a policy from its saved config alone.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torchrl.envs import TransformedEnv

from torchrl_collab.allocation import (
    BudgetAllocator,
    EIAllocator,
    FixedAllocator,
    HeldAllocator,
    UniformAllocator,
)
from torchrl_collab.envs import make_env
from torchrl_collab.envs.controllers import LEGGED_TRACKING, PlanarVelocityController
from torchrl_collab.envs.curriculum import LayoutRamp
from torchrl_collab.envs.scenes import SCENE_FAMILIES, TransportScene, forest, make_scene
from torchrl_collab.envs.starts import HardStartReplay, PathStarts
from torchrl_collab.envs.team import make_team
from torchrl_collab.envs.transport import ROBOT_FEATURES
from torchrl_collab.modules import make_agent_actors, make_critic
from torchrl_collab.objectives import (
    MACPOUpdate,
    MAPPOUpdate,
    SequentialHAPPOUpdate,
    make_mappo_modules,
)
from torchrl_collab.training.config import TrainConfig

#: Methods whose reward carries the cost as a penalty (the paper's reward-only baselines).
PENALTY_METHODS = ("happo", "mappo")
#: Methods that take per-agent budgets, and the allocator each uses.
ALLOCATORS = {"safe_happo": "ei", "uca": "uniform", "macpo": "ei"}


def build_scene(config: TrainConfig) -> TransportScene:
    """``config.scene``, or with ``randomise_scene`` its family (:data:`SCENE_FAMILIES`)
    drawing the config's ranges; the forest with ``forest_narrow_fraction`` of its
    columns drawn with a narrow middle gap, its destinations spread by
    ``forest_goal_spread`` and its starts by ``forest_start_spread`` and
    ``forest_side_starts``.

    Examples:
        >>> build_scene(TrainConfig(scene="gate", randomise_scene=True)).name
        'gate_family'
        >>> build_scene(TrainConfig(scene="forest", forest_narrow_fraction=0.5)).extras["narrow_fraction"]
        0.5
    """
    if config.scene == "forest":  # its own family: it redraws its trees in any case
        return forest(
            narrow_fraction=config.forest_narrow_fraction,
            goal_spread=config.forest_goal_spread,
            start_spread=config.forest_start_spread,
            side_start_fraction=config.forest_side_starts,
        )
    if config.randomise_scene:
        return SCENE_FAMILIES[config.scene](**config.scene_family_kwargs())
    return make_scene(config.scene)


def sensing_kwargs(config: TrainConfig) -> dict:
    """What the robots of ``config`` sense, as env keyword arguments: ``range_rays``
    resolved against the training scene, so an evaluation on another scene observes the
    same features, the rays' ``range_frame`` when the robots have rays, and
    ``waypoints`` when they observe the planner's.

    Examples:
        >>> sensing_kwargs(TrainConfig(scene="forest")), sensing_kwargs(TrainConfig())
        ({'range_rays': 24, 'range_frame': 'body'}, {'range_rays': 0})
        >>> sensing_kwargs(TrainConfig(scene="forest", range_frame="world"))["range_frame"]
        'world'
        >>> sensing_kwargs(TrainConfig(scene="forest", waypoints=True))["waypoints"]
        'gaps'
    """
    rays = config.range_rays if config.range_rays >= 0 else make_scene(config.scene).range_rays
    sensed = {"range_rays": rays, "range_frame": config.range_frame} if rays else {"range_rays": 0}
    return {**sensed, "waypoints": config.waypoint_planner} if config.waypoints else sensed


def build_env(
    config: TrainConfig,
    *,
    num_envs: int | None = None,
    seed: int | None = None,
    steps_taken: int = 0,
) -> TransformedEnv:
    """The training env: :func:`make_env` on :func:`build_scene` (the scene or its family),
    with the config's team (:data:`~torchrl_collab.envs.TEAMS`) and the robots'
    :func:`sensing_kwargs`, with the cost penalty if the method is reward-only and the
    clearance cost if ``clearance_margin`` is set and the hard-start replay if
    ``hard_start_fraction`` is (training only: the evaluation builds its own env, without
    them), and the layout ramp if ``layout_ramp_frames`` is, its clock at ``steps_taken``
    control steps of each env (a collector worker's at the iteration it starts at)."""
    penalty = config.cost_penalty if config.method in PENALTY_METHODS else None
    extra = {}
    if config.tracking == "legged":  # planar bases that follow commands as the Go2 does
        extra["controller"] = PlanarVelocityController(lag=LEGGED_TRACKING)
    if config.hard_start_fraction:
        extra["hard_starts"] = HardStartReplay(
            config.hard_start_fraction,
            capacity=config.hard_start_capacity,
            clearance=config.hard_start_clearance,
            timeouts=config.hard_start_timeouts,
        )
    if config.forest_path_starts:
        extra["path_starts"] = PathStarts(config.forest_path_starts)
    if config.layout_ramp_frames:
        # each env takes total_frames / num_envs steps, whatever share of them a worker holds
        steps = max(1, config.layout_ramp_frames // config.num_envs)
        extra.update(layout_ramp=LayoutRamp(steps), steps_taken=steps_taken)
    return make_env(
        build_scene(config),
        team=make_team(config.team),
        num_envs=num_envs or config.num_envs,
        seed=config.seed if seed is None else seed,
        cost_penalty=penalty,
        weights={"opposing_command": config.opposing_weight},
        opposing_tolerance=config.opposing_tolerance,
        clearance_margin=config.clearance_margin or None,
        clearance_weight=config.clearance_weight,
        num_threads=config.num_threads or None,
        robot=config.robot,
        **sensing_kwargs(config),
        **extra,
    )


def worker_seed(seed: int, worker: int, start_iteration: int = 0) -> int:
    """The seed of collector worker ``worker`` in a run of seed ``seed`` whose workers start
    at iteration ``start_iteration`` (0 for a new run, the checkpoint's iteration on resume).

    ``numpy.random.SeedSequence([seed, worker, start_iteration])``: statistically independent
    streams for different workers and restarts, the same for the same triple.

    Examples:
        >>> worker_seed(0, 0) == worker_seed(0, 0) != worker_seed(0, 1)
        True
        >>> worker_seed(0, 1, start_iteration=5) != worker_seed(0, 1)
        True
    """
    entropy = [int(seed), int(worker), int(start_iteration)]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0] & 0x7FFF_FFFF)


class WorkerEnv:
    """The env constructor of one collector worker (picklable: it travels to the worker).

    Called in the worker, it builds :func:`build_env` with ``num_envs / num_collectors`` envs
    (its own ``mujoco.batch``, ``config.num_threads`` MuJoCo threads) and the worker's seed
    :func:`worker_seed` ``(config.seed, worker, start_iteration)`` for the envs' reset sampler,
    and seeds the torch RNG of the process it runs in with the same seed: the policy's action
    noise in that worker.

    Args:
        config: the run's :class:`TrainConfig`.
        worker: the worker's index, ``0 <= worker < config.num_collectors``; its envs are
            rows ``worker * m`` to ``(worker + 1) * m - 1`` of the collected batch
            (``m = num_envs / num_collectors``).

    Keyword Args:
        start_iteration: the iteration the workers start at (see :func:`worker_seed`).

    Examples:
        >>> cfg = TrainConfig(num_envs=4, num_collectors=2, collector_backend="process",
        ...                   num_threads=1)
        >>> make = WorkerEnv(cfg, 1)  # in the worker: env = make()
        >>> make.num_envs, make.seed == worker_seed(0, 1)
        (2, True)
    """

    def __init__(self, config: TrainConfig, worker: int, *, start_iteration: int = 0):
        if not 0 <= worker < config.num_collectors:
            raise ValueError(
                f"worker must be in [0, {config.num_collectors}) (--num-collectors), got {worker}"
            )
        self.config, self.worker, self.start_iteration = config, worker, start_iteration

    @property
    def seed(self) -> int:
        return worker_seed(self.config.seed, self.worker, self.start_iteration)

    @property
    def num_envs(self) -> int:
        return self.config.num_envs // self.config.num_collectors

    def __call__(self) -> TransformedEnv:
        torch.manual_seed(self.seed)
        steps_taken = self.start_iteration * self.config.rollout_steps
        return build_env(
            self.config, num_envs=self.num_envs, seed=self.seed, steps_taken=steps_taken
        )

    def __repr__(self) -> str:
        return (
            f"WorkerEnv(worker={self.worker}, num_envs={self.num_envs}, seed={self.seed}, "
            f"start_iteration={self.start_iteration})"
        )


def build_worker_envs(config: TrainConfig, *, start_iteration: int = 0) -> list[WorkerEnv]:
    """One :class:`WorkerEnv` per collector worker (``config.num_collectors`` of them)."""
    return [
        WorkerEnv(config, k, start_iteration=start_iteration) for k in range(config.num_collectors)
    ]


def build_policy_and_update(config: TrainConfig, env):
    """The method's policy (what acts in the env) and its update (what trains it), on
    ``config.device`` (the update holds the policy, the critics and their optimisers).

    Seeds torch's global generator with ``config.seed`` first: the networks' initial
    weights and the actions the policy samples during collection (it draws from that
    generator) then follow ``--seed``, so two runs of a recipe with the same seed start
    from the same networks. A resumed run restores the generator from its checkpoint.
    """
    torch.manual_seed(config.seed)
    policy, update = _build_policy_and_update(config, env)
    if torch.device(config.device) != torch.device("cpu"):
        update.to(config.device)  # the policy, critics, normalisers and multipliers with it
    return policy, update


def _build_policy_and_update(config: TrainConfig, env):
    common = dict(
        num_epochs=config.epochs,
        num_minibatches=config.minibatches,
        clip_epsilon=config.clip_epsilon,
        entropy_coeff=config.entropy_coeff,
        gamma=config.gamma,
        lmbda=config.gae_lambda,
        max_grad_norm=config.max_grad_norm,
        seed=config.seed,
    )
    init_scale = math.exp(config.init_log_std)  # the actors' initial std
    if config.method == "mappo":
        actor, critic = make_mappo_modules(env, num_cells=config.hidden, init_scale=init_scale)
        return actor, MAPPOUpdate(actor, critic, lr=config.actor_lr, **common)
    policy = make_agent_actors(env, num_cells=config.hidden, init_scale=init_scale)
    reward_critic = make_critic(env, num_cells=config.hidden)
    constrained = config.method in ALLOCATORS
    cost_critic = (
        make_critic(env, value_key="cost_value", num_cells=config.hidden) if constrained else None
    )
    if config.method == "macpo":
        update = MACPOUpdate(
            policy,
            reward_critic,
            cost_critic,
            target_kl=config.target_kl,
            gamma=config.gamma,
            lmbda=config.gae_lambda,
            critic_lr=config.critic_lr,
            critic_epochs=config.epochs,
            critic_minibatches=config.minibatches,
            max_grad_norm=config.max_grad_norm,
            budget_horizon=config.budget_horizon,
            seed=config.seed,
        )
        return policy, update
    update = SequentialHAPPOUpdate(
        policy,
        reward_critic,
        cost_critic,
        lagrangian=constrained,
        lr=config.actor_lr,
        critic_lr=config.critic_lr,
        multiplier_init=config.lagrangian_init,
        multiplier_lr=config.lagrangian_lr,
        multiplier_max=config.lagrangian_max,
        multiplier_max_step=config.lagrangian_max_step or None,
        budget_horizon=config.budget_horizon,
        **common,
    )
    return policy, update


def build_allocator(config: TrainConfig, n_agents: int) -> BudgetAllocator | None:
    """The budget allocator of the method (``None`` for the reward-only baselines).

    The one place an allocator is built from a config: an :class:`EIAllocator`
    (``allocator_window``, ``min_share``, ``acquisition``, ``reward_weight``,
    ``cost_weight``, ``seed``, ``allocator_detrend``, ``allocator_time_aware``; held for
    ``allocation_period`` iterations and told the shares filtered by ``allocator_lag``
    by a :class:`HeldAllocator` when either is above 1) for ``safe_happo`` and ``macpo``, a
    :class:`UniformAllocator` for ``uca``; with ``fixed_shares`` a
    :class:`FixedAllocator` of those shares instead of the EI allocator (``min_share``
    bounds EI's search, not a fixed split).

    Examples:
        >>> build_allocator(TrainConfig(fixed_shares=(0.3, 0.7)), 2).propose()
        tensor([0.3000, 0.7000])
        >>> build_allocator(TrainConfig(allocation_period=5), 2)
        HeldAllocator(EIAllocator(n_agents=2, window=10, min_share=0.1, acquisition='log_ei'), period=5)
        >>> build_allocator(TrainConfig(allocation_period=10, allocator_lag=45), 2).lag
        45.0
        >>> build_allocator(TrainConfig(fixed_shares=(0.3, 0.7)), 3)
        Traceback (most recent call last):
        ...
        ValueError: --fixed-shares: the team has 3 agents, got 2 shares (0.3, 0.7)
    """
    kind = ALLOCATORS.get(config.method)
    if kind is None:
        return None
    if config.fixed_shares:
        shares = config.fixed_shares
        if len(shares) != n_agents:
            raise ValueError(
                f"--fixed-shares: the team has {n_agents} agents, got {len(shares)} shares {shares}"
            )
        return FixedAllocator(
            shares, reward_weight=config.reward_weight, cost_weight=config.cost_weight
        )
    if kind == "uniform":
        return UniformAllocator(
            n_agents, reward_weight=config.reward_weight, cost_weight=config.cost_weight
        )
    allocator = EIAllocator(
        n_agents,
        window=config.allocator_window,
        min_share=config.min_share,
        acquisition=config.acquisition,
        reward_weight=config.reward_weight,
        cost_weight=config.cost_weight,
        seed=config.seed,
        detrend=config.allocator_detrend,
        time_aware=config.allocator_time_aware,
    )
    if config.allocation_period > 1 or config.allocator_lag > 1:
        allocator = HeldAllocator(allocator, config.allocation_period, lag=config.allocator_lag)
    return allocator


def saved_range_rays(update_state: dict, config: TrainConfig) -> int:
    """The range finders per robot that saved actors were built for: a robot's actor
    reads ``n`` observation blocks of ``len(ROBOT_FEATURES) + R`` features, so
    ``R = in_features / n - len(ROBOT_FEATURES)`` (``in_features`` of the first actor's
    first weight matrix).

    Examples:
        >>> import torch
        >>> state = {"policy.actors.0.net.0.weight": torch.zeros(128, 2 * (15 + 8))}
        >>> saved_range_rays(state, TrainConfig(scene="forest"))
        8
    """
    actor = ("policy.actors.0.", "loss.actor_network_params.")  # per-agent actors; MAPPO's
    weights = [v for k, v in update_state.items() if k.startswith(actor) and v.dim() == 2]
    if not weights:
        raise ValueError("saved_range_rays: no actor weights in the saved update state")
    n = make_team(config.team).n_robots
    width, features = weights[0].shape[1], len(ROBOT_FEATURES)
    if width % n or width // n < features:
        raise ValueError(
            f"saved_range_rays: an actor input of {width} is not {n} blocks of "
            f"{features} + R features"
        )
    return width // n - features


def load_checkpoint_policy(checkpoint: str | Path):
    """The policy of a recipe's ``checkpoint.pt`` and the :class:`TrainConfig` it was trained
    with (the saved config's fields that this version knows; the run's paths cleared)."""
    saved = torch.load(checkpoint, weights_only=False, map_location="cpu")
    known = {f for f in TrainConfig.__dataclass_fields__}
    values = {k: v for k, v in saved["config"].items() if k in known}
    config = TrainConfig(**{**values, "resume": "", "run_dir": "", "init_from": ""})
    if config.range_rays < 0:  # "the scene's default" of its day: read it off the actors
        config.range_rays = saved_range_rays(saved["state"]["update"], config)
    env = build_env(config, num_envs=1)
    policy, update = build_policy_and_update(config, env)
    update.load_state_dict(saved["state"]["update"])
    return policy, config
