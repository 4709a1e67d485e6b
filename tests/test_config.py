"""TrainConfig: every flag acts; the defaults build what the recipes built before."""

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_collab.envs import TEAMS, OpposingCommandCost, make_env
from torchrl_collab.modules import make_agent_actors
from torchrl_collab.objectives import make_mappo_modules
from torchrl_collab.training import TrainConfig, build_policy_and_update, parse_config


@pytest.fixture(scope="module")
def gate_env():
    return make_env("gate", num_envs=2, seed=0, num_threads=1)


def _state(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


@pytest.mark.parametrize("method", ["safe_happo", "mappo"])
def test_default_init_log_std_reproduces_the_previous_initialisation(gate_env, method):
    # before --init-log-std acted, the builders called these with their default std 0.5
    torch.manual_seed(3)
    if method == "mappo":
        before, _ = make_mappo_modules(gate_env, num_cells=(16,))
    else:
        before = make_agent_actors(gate_env, num_cells=(16,))
    after, _ = build_policy_and_update(TrainConfig(method=method, hidden=(16,), seed=3), gate_env)
    expected, got = _state(before), _state(after)
    assert expected.keys() == got.keys()
    for key in expected:
        assert torch.equal(expected[key], got[key]), key
    assert TrainConfig().init_log_std == math.log(0.5)


@pytest.mark.parametrize("method", ["safe_happo", "mappo"])
def test_seed_sets_the_initial_networks(gate_env, method):
    def build(seed):
        torch.rand(7)  # whatever ran before must not matter
        policy, update = build_policy_and_update(
            TrainConfig(method=method, hidden=(16,), seed=seed), gate_env
        )
        return _state(update)

    first, again, other = build(5), build(5), build(6)
    assert first.keys() == again.keys() == other.keys()
    for key in first:
        assert torch.equal(first[key], again[key]), key
    weights = [k for k in first if k.endswith("weight")]
    assert weights and not all(torch.equal(first[k], other[k]) for k in weights)


@pytest.mark.parametrize("method", ["safe_happo", "mappo"])
def test_init_log_std_sets_the_actors_initial_std(gate_env, method):
    policy, _ = build_policy_and_update(
        TrainConfig(method=method, hidden=(16,), init_log_std=-1.0), gate_env
    )
    scales = [p for name, p in policy.named_parameters() if "state_independent_scale" in name]
    assert len(scales) == (1 if method == "mappo" else 2)
    for scale in scales:  # the parameter is the log-std (scale_mapping="exp")
        torch.testing.assert_close(scale, torch.full_like(scale, -1.0))
    td = gate_env.reset()
    actor = policy if method == "mappo" else policy.actors[0]
    data = td if method == "mappo" else policy.views[0].select(td, *actor.in_keys)
    std = actor.get_dist(data).base_dist.scale
    torch.testing.assert_close(std, torch.full_like(std, math.exp(-1.0)))


def test_a_device_that_does_not_exist_is_a_clear_error(capsys):
    with pytest.raises(ValueError, match="--device must be 'cpu', 'cuda' or 'cuda:N', got 'tpu'"):
        TrainConfig(device="tpu")
    with pytest.raises(SystemExit):
        parse_config(["--device", "cuda:99"], description="", defaults=TrainConfig())
    assert "--device 'cuda:99'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--init-log-std must be a finite number"):
        TrainConfig(init_log_std=float("nan"))


# -- every TrainConfig field reaches the object it configures ----------------------------

#: A valid value other than the default for every field (method, run_dir, resume and device
#: are checked on their own below).
NON_DEFAULT = dict(
    scene="corridor",
    total_frames=12,
    num_envs=3,
    rollout_steps=2,
    seed=7,
    num_threads=1,
    logger="none",
    eval_trials=3,
    eval_seed=123,
    progress=False,
    cost_limit=2.5,
    allocator_window=4,
    allocation_period=3,
    allocator_lag=7.5,
    allocator_detrend=True,
    acquisition="ei",
    min_share=0.2,
    reward_weight=0.7,
    cost_weight=1.3,
    lagrangian_lr=0.4,
    lagrangian_init=0.3,
    lagrangian_max=7.0,
    lagrangian_max_step=0.02,
    budget_horizon="discounted",
    cost_penalty=2.0,
    clearance_margin=0.08,
    clearance_weight=2.0,
    hard_start_fraction=0.4,
    hard_start_clearance=0.2,
    hard_start_capacity=64,
    hard_start_timeouts=True,
    opposing_weight=0.0,
    opposing_tolerance=0.05,
    actor_lr=1e-3,
    critic_lr=2e-3,
    epochs=2,
    minibatches=1,
    clip_epsilon=0.3,
    entropy_coeff=0.02,
    gamma=0.95,
    gae_lambda=0.9,
    max_grad_norm=5.0,
    hidden=(16, 8),
    init_log_std=-1.0,
    target_kl=0.02,
    tracking="legged",
    team="hetero",
    range_rays=4,
    range_frame="world",
    randomise_scene=True,
    layout_ramp_frames=30,
    corridor_width_range=(1.2, 1.4),
    corner_deg_range=(100.0, 130.0),
    collector_backend="process",  # recorded, not started
    num_collectors=3,
)


class Built:
    """The objects a recipe builds from one config, and what its run handed on."""

    def __init__(self, method, run_dir):
        from torchrl_collab.training import Trainer, build_allocator, build_env

        self.config = TrainConfig(method=method, run_dir=str(run_dir), **NON_DEFAULT)
        self.env = build_env(self.config)
        self.policy, self.update = build_policy_and_update(self.config, self.env)
        self.allocator = build_allocator(self.config, self.env.base_env.n_agents)
        self.trainer = Trainer(
            self.config, self.env, self.policy, self.update, allocator=self.allocator
        )

    def run(self):
        """train() with the collector and the evaluation recorded instead of run."""
        from torchrl_collab import evaluation
        from torchrl_collab.training import trainer as trainer_module

        recorded = {}

        class RecordingCollector:
            def __init__(self, env, policy, **kwargs):
                recorded["collector"] = kwargs
                recorded["collector_envs"] = env

            def __iter__(self):
                return iter(())

            def update_policy_weights_(self, policy):
                recorded["weights_sent"] = policy

            def shutdown(self):
                pass

        def recording_evaluate(policy, **kwargs):
            recorded["evaluate"] = kwargs

        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(trainer_module, "Collector", RecordingCollector)
            mp.setattr(evaluation, "evaluate", recording_evaluate)
            self.trainer.train()
        self.recorded = recorded
        return self

    def budgets_of_one_iteration(self):
        """The budgets and logged row of one Trainer.iteration, the update only recorded."""
        seen = {}
        update = self.trainer.update

        class RecordingUpdate:
            def __call__(self, batch, budgets):
                seen["budgets"] = budgets
                return TensorDict({}, [])

            def __getattr__(self, name):
                return getattr(update, name)

        batch = self.env.rollout(2, self.policy, break_when_any_done=False)
        self.trainer.update = RecordingUpdate()
        try:
            row = self.trainer.iteration(batch)
        finally:
            self.trainer.update = update
        return row, seen["budgets"]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    cache = {}

    def get(method):
        if method not in cache:
            cache[method] = Built(method, tmp_path_factory.mktemp(method)).run()
        return cache[method]

    return get


def _lr(optimizer):
    return optimizer.param_groups[0]["lr"]


def _sizes(module):
    return [m.out_features for m in module.modules() if isinstance(m, torch.nn.Linear)]


def _check_resume(b, _):
    from torchrl_collab.training import Trainer

    trainer = b.trainer
    trainer.frames = 42
    trainer._last_good = trainer._state()
    trainer.save_checkpoint()
    config = parse_config(
        ["--resume", str(trainer.run_dir)], description="", defaults=TrainConfig()
    )
    resumed = Trainer(config, b.env, b.policy, b.update, allocator=b.allocator)
    assert config.resume == str(trainer.run_dir) and resumed.frames == 42


def _check_device(b, _):  # the default, cpu, reaches the update; a missing device is refused
    # (tests/test_collectors.py: "cuda" reaches the update and the direct collector)
    assert TrainConfig().device == "cpu"
    built = b("safe_happo")
    assert all(p.device.type == "cpu" for p in built.update.parameters())
    assert built.recorded["collector"]["policy_device"] == "cpu"  # the workers' CPU policy
    with pytest.raises(ValueError, match="--device"):
        TrainConfig(device="cuda:99")


def _check_collector_backend(b, v):
    recorded = b("safe_happo").recorded
    assert recorded["collector"]["backend"] == v and recorded["collector"]["sync"] is True
    assert recorded["weights_sent"] is b("safe_happo").policy  # through TorchRL's weight sync


def _check_num_collectors(b, v):
    recorded = b("safe_happo").recorded
    assert recorded["collector"]["num_collectors"] == v
    envs = recorded["collector_envs"]
    assert [e.worker for e in envs] == list(range(v))
    assert all(e.num_envs == NON_DEFAULT["num_envs"] // v for e in envs)


def _check_ray_address(b, _):  # needs the ray backend: on its own
    import socket
    import tempfile

    from torchrl_collab.training import Trainer, build_env
    from torchrl_collab.training import trainer as trainer_module

    recorded = {}

    class RecordingCollector:
        def __init__(self, env, policy, **kwargs):
            recorded.update(kwargs)

    with socket.socket() as server:  # something that answers at the address
        server.bind(("127.0.0.1", 0))
        server.listen()
        host, port = server.getsockname()
        address = f"{host}:{port}"
        config = TrainConfig(
            num_envs=2,
            collector_backend="ray",
            ray_address=address,
            logger="none",
            run_dir=tempfile.mkdtemp(),
        )
        env = build_env(config)
        policy, update = build_policy_and_update(config, env)
        trainer = Trainer(config, env, policy, update, allocator=None)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(trainer_module, "Collector", RecordingCollector)
            trainer.make_collector(config.frames_per_batch)
    assert recorded["backend"] == "ray"
    assert recorded["backend_options"]["ray_init_config"]["address"] == address


def _check_robot(b, _):  # legs cannot combine with the lagged planar bases: on its own
    from torchrl_collab.envs import Go2GaitController
    from torchrl_collab.training import build_env

    env = build_env(TrainConfig(robot="go2", num_envs=2, num_threads=1))
    assert env.base_env.robot == "go2" and isinstance(env.base_env.controller, Go2GaitController)
    assert b("safe_happo").recorded["evaluate"]["robot"] == "planar"


def _check_init_from(b, _):
    from torchrl_collab.training import Trainer

    source = b("safe_happo")
    source.trainer._last_good = source.trainer._state()
    path = source.trainer.save_checkpoint()
    fresh = Built.__new__(Built)
    config = TrainConfig(
        method="safe_happo", run_dir=str(path.parent / "tuned"), init_from=str(path), **NON_DEFAULT
    )
    from torchrl_collab.training import build_env

    env = build_env(config)
    fresh.policy, fresh.update = build_policy_and_update(config, env)
    with torch.no_grad():
        for p in fresh.update.parameters():
            p.add_(1.0)  # differ from the source before the load
    Trainer(config, env, fresh.policy, fresh.update)
    saved = source.update.state_dict()
    assert all(torch.equal(v, saved[k]) for k, v in fresh.update.state_dict().items())


def _check_method(b, _):
    from torchrl_collab.allocation import EIAllocator, UniformAllocator
    from torchrl_collab.objectives import MACPOUpdate, MAPPOUpdate, SequentialHAPPOUpdate

    def allocator_kind(allocator):  # the EI allocator inside allocation_period's wrapper
        return type(getattr(allocator, "inner", allocator))

    kinds = {
        m: (type(b(m).update), allocator_kind(b(m).allocator))
        for m in ("safe_happo", "uca", "happo", "mappo", "macpo")
    }
    assert kinds == {
        "safe_happo": (SequentialHAPPOUpdate, EIAllocator),
        "uca": (SequentialHAPPOUpdate, UniformAllocator),
        "happo": (SequentialHAPPOUpdate, type(None)),
        "mappo": (MAPPOUpdate, type(None)),
        "macpo": (MACPOUpdate, EIAllocator),
    }
    assert b("safe_happo").update.lagrangian and not b("happo").update.lagrangian


def _penalty(env):
    from torchrl_collab.envs import CostPenalty

    return [t.coeff for t in env.transform if isinstance(t, CostPenalty)]


def _opposing(env):
    return [t.weight for t in env.transform if isinstance(t, OpposingCommandCost)]


def _clearance(env):
    from torchrl_collab.envs import ClearanceCost

    return [(t.margin, t.weight) for t in env.transform if isinstance(t, ClearanceCost)]


#: field -> check(get, value): ``get(method)`` is the Built of that method.
CHECKS = {
    "method": _check_method,
    "scene": lambda b, v: (
        b("safe_happo").env.base_env.scene.extras["family_of"] == v  # randomise_scene is on
        and b("safe_happo").recorded["evaluate"]["scene"] == v  # the fixed scene
    ),
    "total_frames": lambda b, v: b("safe_happo").recorded["collector"]["total_frames"] == v,
    "num_envs": lambda b, v: b("safe_happo").env.batch_size == (v,),
    "rollout_steps": lambda b, v: (
        b("safe_happo").recorded["collector"]["frames_per_batch"] == NON_DEFAULT["num_envs"] * v
    ),
    "seed": lambda b, v: (
        b("safe_happo").env.base_env._generator.initial_seed() == v
        and b("safe_happo").update.generator.initial_seed() == v
        and b("mappo").update.generator.initial_seed() == v
        and b("safe_happo").allocator.inner._generator.initial_seed() == v
    ),
    "run_dir": lambda b, v: (
        str(b("safe_happo").trainer.run_dir) == b("safe_happo").config.run_dir
        and (b("safe_happo").trainer.run_dir / "summary.json").is_file()
    ),
    "resume": lambda b, v: _check_resume(b("safe_happo"), v),
    "device": lambda b, v: _check_device(b, v),
    "collector_backend": _check_collector_backend,
    "num_collectors": _check_num_collectors,
    "ray_address": _check_ray_address,
    "num_threads": lambda b, v: b("safe_happo").env.base_env.batch.nthread == v,
    "logger": lambda b, v: b("safe_happo").trainer.logger is None,
    "eval_trials": lambda b, v: b("safe_happo").recorded["evaluate"]["trials"] == v,
    "eval_seed": lambda b, v: b("safe_happo").recorded["evaluate"]["seed"] == v,
    "progress": lambda b, v: (
        __import__("torchrl_collab.training.trainer", fromlist=["_"])._progress(
            b("safe_happo").config, 0
        )
        is None
    ),
    "cost_limit": lambda b, v: (
        lambda row, budgets: row["d"] == v and float(budgets.sum()) == pytest.approx(v)
    )(*b("uca").budgets_of_one_iteration()),
    # the EI allocator, inside the HeldAllocator that allocation_period=3 wraps it in
    "allocator_window": lambda b, v: b("safe_happo").allocator.inner.window == v,
    "allocator_detrend": lambda b, v: (
        b("safe_happo").allocator.inner.detrend == v and b("macpo").allocator.inner.detrend == v
    ),
    "allocation_period": lambda b, v: (
        b("safe_happo").allocator.period == v and b("macpo").allocator.period == v
    ),
    "allocator_lag": lambda b, v: (
        b("safe_happo").allocator.lag == v and b("macpo").allocator.lag == v
    ),
    "acquisition": lambda b, v: b("macpo").allocator.inner.acquisition == v,
    "min_share": lambda b, v: b("safe_happo").allocator.min_share == v,
    "reward_weight": lambda b, v: (
        b("safe_happo").allocator.reward_weight == v and b("uca").allocator.reward_weight == v
    ),
    "cost_weight": lambda b, v: (
        b("safe_happo").allocator.cost_weight == v and b("uca").allocator.cost_weight == v
    ),
    "lagrangian_lr": lambda b, v: all(
        loss.multiplier.lr == v for loss in b("safe_happo").update.losses
    ),
    "lagrangian_init": lambda b, v: all(
        loss.multiplier.value.item() == pytest.approx(v) for loss in b("uca").update.losses
    ),
    "lagrangian_max": lambda b, v: all(
        loss.multiplier.max_value == v for loss in b("safe_happo").update.losses
    ),
    "lagrangian_max_step": lambda b, v: all(
        loss.multiplier.max_step == v for loss in b("safe_happo").update.losses
    ),
    "budget_horizon": lambda b, v: (
        b("safe_happo").update.budget_horizon == v and b("macpo").update.budget_horizon == v
    ),
    "cost_penalty": lambda b, v: (
        _penalty(b("happo").env) == [v]
        and _penalty(b("mappo").env) == [v]
        and _penalty(b("safe_happo").env) == []
    ),
    "clearance_margin": lambda b, v: (
        _clearance(b("safe_happo").env) == [(v, NON_DEFAULT["clearance_weight"])]
        and b("safe_happo").env.base_env.report_clearance
        and "clearance" not in str(b("safe_happo").recorded["evaluate"]["env_kwargs"])
    ),
    "clearance_weight": lambda b, v: _clearance(b("mappo").env)[0][1] == v,
    "hard_start_fraction": lambda b, v: (
        b("safe_happo").env.base_env.hard_starts.settings.fraction == v
        and b("mappo").env.base_env.hard_starts.settings.fraction == v
        and "hard_starts" not in str(b("safe_happo").recorded["evaluate"]["env_kwargs"])
    ),
    "hard_start_clearance": lambda b, v: (
        b("safe_happo").env.base_env.hard_starts.settings.clearance == v
    ),
    "hard_start_timeouts": lambda b, v: (
        b("safe_happo").env.base_env.hard_starts.settings.timeouts == v
    ),
    "hard_start_capacity": lambda b, v: (
        b("safe_happo").env.base_env.hard_starts.settings.capacity == v
    ),
    "opposing_weight": lambda b, v: (
        _opposing(b("safe_happo").env) == _opposing(b("happo").env) == [v]
    ),
    "opposing_tolerance": lambda b, v: (
        [t.tolerance for t in b("safe_happo").env.transform if isinstance(t, OpposingCommandCost)]
        == [v]
    ),
    "actor_lr": lambda b, v: (
        all(_lr(o) == v for o in b("safe_happo").update.actor_optimizers)
        and _lr(b("mappo").update.optimizer) == v
    ),
    "critic_lr": lambda b, v: all(
        _lr(o) == v for m in ("safe_happo", "macpo") for o in b(m).update.critic_optimizers
    ),
    "epochs": lambda b, v: (
        b("safe_happo").update.num_epochs == v
        and b("safe_happo").update.critic_epochs == v
        and b("mappo").update.num_epochs == v
        and b("macpo").update.critic_epochs == v
    ),
    "minibatches": lambda b, v: (
        b("safe_happo").update.num_minibatches == v
        and b("mappo").update.num_minibatches == v
        and b("macpo").update.critic_minibatches == v
    ),
    "clip_epsilon": lambda b, v: (
        b("safe_happo").update.losses[0].clip_epsilon.item() == pytest.approx(v)
        and b("mappo").update.loss.clip_epsilon.item() == pytest.approx(v)
    ),
    "entropy_coeff": lambda b, v: (
        b("safe_happo").update.losses[0].entropy_coeff.item() == pytest.approx(v)
        and b("mappo").update.loss.entropy_coeff.item() == pytest.approx(v)
    ),
    "gamma": lambda b, v: (
        b("safe_happo").update.estimator.gamma == v
        and b("macpo").update.gamma == v
        and b("mappo").update.loss.value_estimator.gamma.item() == pytest.approx(v)
    ),
    "gae_lambda": lambda b, v: (
        b("safe_happo").update.estimator.lmbda == v
        and b("macpo").update.estimator.lmbda == v
        and b("mappo").update.loss.value_estimator.lmbda.item() == pytest.approx(v)
    ),
    "max_grad_norm": lambda b, v: all(
        b(m).update.max_grad_norm == v for m in ("safe_happo", "mappo", "macpo")
    ),
    "hidden": lambda b, v: (
        _sizes(b("safe_happo").policy.actors[0])[:-1] == list(v)
        and _sizes(b("safe_happo").update.reward_critic)[:-1] == list(v)
        and _sizes(b("mappo").policy)[:-1] == list(v)
    ),
    "init_log_std": lambda b, v: all(
        torch.equal(p, torch.full_like(p, v))
        for m in ("safe_happo", "mappo")
        for name, p in b(m).policy.named_parameters()
        if "state_independent_scale" in name
    ),
    "target_kl": lambda b, v: b("macpo").update.target_kl == v,
    "tracking": lambda b, v: b("safe_happo").env.base_env.controller.lag is not None,
    "robot": lambda b, v: _check_robot(b, v),
    "fixed_shares": lambda b, v: _check_fixed_shares(),
    "team": lambda b, v: (
        b("safe_happo").env.base_env.team == TEAMS[v]
        and b("safe_happo").recorded["evaluate"]["env_kwargs"]["team"] == TEAMS[v]
    ),
    "init_from": lambda b, v: _check_init_from(b, v),
    "range_rays": lambda b, v: (
        b("safe_happo").env.base_env.range_rays == v
        and b("safe_happo").recorded["evaluate"]["env_kwargs"]["range_rays"] == v
    ),
    "range_frame": lambda b, v: (
        b("safe_happo").env.base_env.range_frame == v
        and b("safe_happo").recorded["evaluate"]["env_kwargs"]["range_frame"] == v
    ),
    "randomise_scene": lambda b, v: b("safe_happo").env.base_env.scene.name == "corridor_family",
    "layout_ramp_frames": lambda b, v: (  # in control steps of each env; training only
        b("safe_happo").env.base_env.layout_ramp.steps == v // NON_DEFAULT["num_envs"]
        and "layout_ramp" not in str(b("safe_happo").recorded["evaluate"]["env_kwargs"])
    ),
    "corridor_width_range": lambda b, v: (
        b("safe_happo").env.base_env.scene.extras["corridor_width_range"] == v
    ),
    "corner_deg_range": lambda b, v: (
        b("safe_happo").env.base_env.scene.extras["corridor_corner_deg_range"] == v
    ),
    "gate_width_range": lambda b, v: _check_gate_range("width", (1.3, 1.4)),
    "gate_depth_range": lambda b, v: _check_gate_range("depth", (0.6, 0.7)),
    "gate_offset_range": lambda b, v: _check_gate_range("offset", (0.1, 0.2)),
    "scene_defaults": lambda b, v: _check_scene_defaults(),
    "forest_narrow_fraction": lambda b, v: _check_forest_narrow_fraction(),
    "forest_goal_spread": lambda b, v: _check_forest_goal_spread(),
    "forest_start_spread": lambda b, v: _check_forest_start_spread(),
    "forest_side_starts": lambda b, v: _check_forest_side_starts(),
    "waypoints": lambda b, v: _check_waypoints(),
    "waypoint_planner": lambda b, v: _check_waypoints(),  # with --waypoints: test_waypoints.py
    "forest_path_starts": lambda b, v: _check_forest_path_starts(),
    "imitation_iterations": lambda b, v: _check_imitation_iterations(),
    "allocator_time_aware": lambda b, v: _check_allocator_time_aware(),
}


@pytest.mark.parametrize("lag", [0.5, float("nan"), float("inf")])
def test_allocator_lag_rejects_what_is_no_lag(lag):
    with pytest.raises(ValueError, match=r"--allocator-lag must be a finite number >= 1"):
        TrainConfig(allocator_lag=lag)


def _check_allocator_time_aware():  # excludes allocator_detrend, which NON_DEFAULT sets
    import dataclasses

    from torchrl_collab.training import build_allocator

    config = TrainConfig(allocator_time_aware=True, allocation_period=3)
    with pytest.raises(ValueError, match="choose one"):
        TrainConfig(allocator_time_aware=True, allocator_detrend=True)
    return all(
        build_allocator(dataclasses.replace(config, method=m), 2).inner.time_aware
        for m in ("safe_happo", "macpo")
    )


def _check_imitation_iterations():  # the forest only; the Trainer's stage: test_imitation.py
    with pytest.raises(ValueError, match="--imitation-iterations learns from the forest"):
        TrainConfig(scene="gate", imitation_iterations=1)
    with pytest.raises(ValueError, match="--imitation-iterations must be >= 0"):
        TrainConfig(scene="forest", imitation_iterations=-1)
    return TrainConfig(scene="forest", imitation_iterations=3).imitation_iterations == 3


def _check_forest_path_starts():  # the forest only, training only
    from torchrl_collab.training import build_env

    config = TrainConfig(scene="forest", forest_path_starts=0.4, num_envs=2, num_threads=1)
    pool = build_env(config).base_env.path_starts
    return pool is not None and pool.settings.fraction == 0.4


def _check_waypoints():  # the forest only; the evaluation observes them too
    from torchrl_collab.training import build_env

    config = TrainConfig(scene="forest", waypoints=True, num_envs=2, num_threads=1)
    env = build_env(config)
    with pytest.raises(ValueError, match="--waypoints reads the forest's gap planner"):
        TrainConfig(scene="gate", waypoints=True)
    trained = env.base_env.observation_spec["agents", "observation"].shape[-1]
    plain = build_env(TrainConfig(scene="forest", num_envs=2, num_threads=1)).base_env
    return (
        env.base_env.waypoints
        and trained == plain.observation_spec["agents", "observation"].shape[-1] + 2 * 4
    )


def _check_forest_side_starts():  # the forest only, training only
    from torchrl_collab.training import build_env

    config = TrainConfig(scene="forest", forest_side_starts=0.5, num_envs=256, num_threads=1)
    env = build_env(config).base_env
    start_y = env.reset()["payload", "position"][:, 1].abs()
    with pytest.raises(ValueError, match="--forest-side-starts draws the forest"):
        TrainConfig(scene="gate", forest_side_starts=0.5)
    with pytest.raises(ValueError, match=r"--forest-side-starts must be in \[0, 1\]"):
        TrainConfig(scene="forest", forest_side_starts=1.5)
    lanes = float(((start_y >= 0.7 - 1e-3) & (start_y <= 1.0 + 1e-3)).double().mean())
    return env.scene.extras["side_start_fraction"] == 0.5 and 0.4 < lanes < 0.6


def _check_forest_start_spread():  # the forest only, training only
    from torchrl_collab.training import build_env

    config = TrainConfig(scene="forest", forest_start_spread=0.8, num_envs=256, num_threads=1)
    env = build_env(config).base_env
    start_y = env.reset()["payload", "position"][:, 1]
    with pytest.raises(ValueError, match="--forest-start-spread draws the forest"):
        TrainConfig(scene="gate", forest_start_spread=0.7)
    with pytest.raises(ValueError, match=r"--forest-start-spread must be in \[0, 0.8\] m"):
        TrainConfig(scene="forest", forest_start_spread=0.9)
    plain = build_env(TrainConfig(scene="forest", num_envs=256, num_threads=1)).base_env
    plain_y = plain.reset()["payload", "position"][:, 1]
    return (
        env.scene.extras["start_spread"] == 0.8
        and bool(0.6 < start_y.abs().max() <= 0.8 + 1e-3)
        and bool(plain_y.abs().max() <= 0.5 + 1e-3)
    )


def _check_forest_goal_spread():  # the forest only, training only
    from torchrl_collab.training import build_env

    config = TrainConfig(scene="forest", forest_goal_spread=0.6, num_envs=64, num_threads=1)
    env = build_env(config).base_env
    goal_y = env.reset()["destination"][:, 1]
    with pytest.raises(ValueError, match="--forest-goal-spread draws the forest"):
        TrainConfig(scene="gate", forest_goal_spread=0.5)
    with pytest.raises(ValueError, match=r"--forest-goal-spread must be in \[0, 0.8\] m"):
        TrainConfig(scene="forest", forest_goal_spread=0.9)
    return env.scene.extras["goal_spread"] == 0.6 and bool(0.3 < goal_y.abs().max() <= 0.6)


def _check_forest_narrow_fraction():  # the Built runs use the corridor: build a forest run's env
    from torchrl_collab.training import build_env

    config = TrainConfig(scene="forest", forest_narrow_fraction=0.4, num_envs=2, num_threads=1)
    scene = build_env(config).base_env.scene
    return scene.name == "forest" and scene.extras["narrow_fraction"] == 0.4


def _check_gate_range(name, value):  # the Built runs use the corridor: build a gate run's env
    from torchrl_collab.training import build_env

    config = TrainConfig(
        scene="gate",
        randomise_scene=True,
        num_envs=2,
        num_threads=1,
        **{f"gate_{name}_range": value},
    )
    assert build_env(config).base_env.scene.extras[f"gate_{name}_range"] == value


def _check_scene_defaults():
    from torchrl_collab.training import config as config_module

    table = {"forest": {"total_frames": 1234, "entropy_coeff": 0.03}}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(config_module, "SCENE_DEFAULTS", table)
        applied = parse_config(
            ["--scene", "forest", "--entropy-coeff", "0.05"], description="", defaults=TrainConfig()
        )
        other = parse_config(["--scene", "gate"], description="", defaults=TrainConfig())
    assert applied.total_frames == 1234 and applied.entropy_coeff == 0.05  # the flag wins
    assert applied.scene_defaults == {"total_frames": 1234}
    assert other.scene_defaults == {} and other.total_frames == TrainConfig().total_frames


def _check_fixed_shares():
    from torchrl_collab.allocation import FixedAllocator
    from torchrl_collab.training import build_allocator

    for method in ("safe_happo", "macpo"):
        allocator = build_allocator(TrainConfig(method=method, fixed_shares=(0.2, 0.8)), 2)
        assert isinstance(allocator, FixedAllocator)
        assert allocator.propose().tolist() == pytest.approx([0.2, 0.8])
    for method, match in (("uca", "uniform split"), ("happo", "no budgets")):
        with pytest.raises(ValueError, match=match):
            TrainConfig(method=method, fixed_shares=(0.2, 0.8))
    with pytest.raises(ValueError, match="summing to 1"):
        TrainConfig(fixed_shares=(0.2, 0.7))
    return True


def _check_checkpoint_every_s(b, _):  # when checkpoints are written: tests/test_trainer.py
    config = parse_config(["--checkpoint-every-s", "5"], description="", defaults=TrainConfig())
    assert config.checkpoint_every_s == 5.0
    with pytest.raises(ValueError, match="--checkpoint-every-s must be >= 0"):
        TrainConfig(checkpoint_every_s=-1.0)
    resumed = parse_config(
        ["--resume", b("safe_happo").config.run_dir, "--checkpoint-every-s", "0"],
        description="",
        defaults=TrainConfig(),
    )
    return resumed.checkpoint_every_s == 0.0  # how a run executes: --resume may change it


CHECKS["checkpoint_every_s"] = _check_checkpoint_every_s


def test_every_field_has_a_check():
    import dataclasses

    assert set(CHECKS) == {f.name for f in dataclasses.fields(TrainConfig)}
    assert set(NON_DEFAULT) == set(CHECKS) - {
        "method",
        "run_dir",
        "resume",
        "device",
        "robot",
        "init_from",
        "gate_width_range",
        "gate_depth_range",
        "gate_offset_range",
        "scene_defaults",
        "forest_narrow_fraction",  # the forest only: checked on its own config
        "forest_goal_spread",  # the forest only: checked on its own config
        "forest_start_spread",  # the forest only: checked on its own config
        "forest_side_starts",  # the forest only: checked on its own config
        "waypoints",  # the forest only: checked on its own config
        "waypoint_planner",  # with --waypoints only: tests/test_waypoints.py
        "forest_path_starts",  # the forest only: checked on its own config
        "imitation_iterations",  # the forest only: tests/test_imitation.py runs it
        "ray_address",
        "fixed_shares",  # only for safe_happo and macpo: checked on its own config
        "allocator_time_aware",  # excludes allocator_detrend: checked on its own config
        "checkpoint_every_s",  # when the checkpoints are written: tests/test_trainer.py
    }


@pytest.mark.parametrize("name", sorted(CHECKS))
def test_field_reaches_what_it_configures(built, name):
    value = NON_DEFAULT.get(name)
    if name in NON_DEFAULT:
        assert value != getattr(TrainConfig(), name), "the check must use a non-default value"
    result = CHECKS[name](built, value)
    assert result is None or result is True, f"{name}={value!r} did not reach its object"


# -- per-scene defaults -------------------------------------------------------------------


def test_scene_defaults_are_what_the_saved_config_shows(tmp_path, monkeypatch):
    import json

    from torchrl_collab.training import Trainer, build_env
    from torchrl_collab.training import config as config_module

    monkeypatch.setitem(config_module.SCENE_DEFAULTS, "corridor", {"rollout_steps": 3, "seed": 9})
    config = parse_config(
        [
            "--scene",
            "corridor",
            "--seed",
            "2",
            "--num-envs",
            "2",
            "--run-dir",
            str(tmp_path),
            "--logger",
            "none",
            "--num-threads",
            "1",
            "--no-progress",
        ],
        description="",
        defaults=TrainConfig(),
    )
    assert config.rollout_steps == 3 and config.seed == 2  # --seed was given: it wins
    env = build_env(config)
    policy, update = build_policy_and_update(config, env)
    Trainer(config, env, policy, update)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["rollout_steps"] == 3 and saved["seed"] == 2
    assert saved["scene_defaults"] == {"rollout_steps": 3}
    assert TrainConfig.load(tmp_path / "config.json") == config


def test_scene_defaults_table_holds_valid_fields_for_every_scene():
    from torchrl_collab.training.config import SCENE_DEFAULTS, SCENE_NAMES, scene_defaults

    assert set(SCENE_DEFAULTS) == set(SCENE_NAMES)
    for scene, entries in SCENE_DEFAULTS.items():
        TrainConfig(scene=scene, **entries)  # every entry is a valid value of its field
    with pytest.raises(ValueError, match="unknown fields \\['frames'\\]"):
        scene_defaults("gate", set(), {"gate": {"frames": 1}})


def test_the_forest_trains_with_its_rays_and_without_the_entropy_bonus():
    from torchrl_collab.training.config import LONG_TRAINING

    forest = parse_config(["--scene", "forest"], description="", defaults=TrainConfig())
    assert forest.range_rays == 24 and forest.entropy_coeff == 0.0
    assert forest.scene_defaults == {**LONG_TRAINING, "range_rays": 24, "entropy_coeff": 0.0}
    bonus = ["--scene", "forest", "--entropy-coeff", "0.01"]
    explicit = parse_config(bonus, description="", defaults=TrainConfig())
    assert explicit.entropy_coeff == 0.01
    assert explicit.scene_defaults == {**LONG_TRAINING, "range_rays": 24}
    gate = parse_config(["--scene", "gate"], description="", defaults=TrainConfig())
    assert gate.entropy_coeff == TrainConfig().entropy_coeff == 0.01


def test_the_gate_trains_short_and_a_scene_default_gives_way_to_a_flag():
    gate = parse_config([], description="", defaults=TrainConfig())
    assert (gate.rollout_steps, gate.total_frames, gate.clearance_margin) == (25, 2_400_000, 0.1)
    assert gate.hard_start_fraction == 0.25
    assert gate.clearance_weight == 5.0 and gate.scene_defaults == {}
    frames = parse_config(
        ["--scene", "gate_narrow", "--total-frames", "50"], description="", defaults=TrainConfig()
    )
    assert frames.total_frames == 50 and "total_frames" not in frames.scene_defaults


@pytest.mark.parametrize("scene", ["gate_narrow", "corridor", "forest"])
def test_the_other_scenes_train_long_with_the_gates_margin_and_hard_starts(scene):
    config = parse_config(["--scene", scene], description="", defaults=TrainConfig())
    assert (config.rollout_steps, config.total_frames) == (100, 8_100_000)
    assert (config.clearance_margin, config.clearance_weight) == (0.1, 5.0)
    assert config.hard_start_fraction == 0.25
    assert config.layout_ramp_frames == 0  # the fixed scene: nothing to widen


def test_the_corridor_family_widens_its_ranges_by_default():
    family = ["--scene", "corridor", "--randomise-scene"]
    config = parse_config(family, description="", defaults=TrainConfig())
    assert config.layout_ramp_frames == 4_000_000
    assert config.scene_defaults == {
        "rollout_steps": 100,
        "total_frames": 8_100_000,
        "range_rays": 24,
        "layout_ramp_frames": 4_000_000,
    }
    off = parse_config(
        family + ["--layout-ramp-frames", "0"], description="", defaults=TrainConfig()
    )
    assert off.layout_ramp_frames == 0 and "layout_ramp_frames" not in off.scene_defaults
    gates = parse_config(["--randomise-scene"], description="", defaults=TrainConfig())
    assert gates.layout_ramp_frames == 0  # the gate family trains on its full ranges
    with pytest.raises(SystemExit):  # the error names the flag (argparse prints it)
        parse_config(["--layout-ramp-frames", "10"], description="", defaults=TrainConfig())


def test_the_gate_family_trains_long_and_both_families_sense_their_obstacles():
    gates = parse_config(["--randomise-scene"], description="", defaults=TrainConfig())
    assert gates.scene_defaults == {
        "rollout_steps": 100,
        "total_frames": 8_100_000,
        "range_rays": 24,
    }
    assert (gates.clearance_margin, gates.hard_start_fraction) == (0.1, 0.25)  # the gate's own
    fixed = parse_config([], description="", defaults=TrainConfig())
    assert fixed.scene_defaults == {} and fixed.range_rays == -1  # the gate: blind, 2.4M frames
    assert fixed.total_frames == 2_400_000
    blind = ["--randomise-scene", "--range-rays", "0", "--total-frames", "600000"]
    config = parse_config(blind, description="", defaults=TrainConfig())
    assert (config.range_rays, config.total_frames) == (0, 600_000)  # explicit flags win
    assert config.scene_defaults == {"rollout_steps": 100}


def test_the_corridor_trains_long_with_the_gates_margin_and_hard_starts():
    corridor = parse_config(["--scene", "corridor"], description="", defaults=TrainConfig())
    assert corridor.scene_defaults == {"rollout_steps": 100, "total_frames": 8_100_000}
    uniform = ["--scene", "corridor", "--hard-start-fraction", "0"]
    assert parse_config(uniform, description="", defaults=TrainConfig()).hard_start_fraction == 0


def test_a_config_saved_before_a_field_existed_loads_as_it_ran(tmp_path):
    import json

    from torchrl_collab.training.config import ADDED_LATER

    path = tmp_path / "config.json"
    TrainConfig(num_envs=8, hard_start_fraction=0.3).save(path)
    assert TrainConfig.load(path).hard_start_fraction == 0.3  # saved: kept
    old = {k: v for k, v in json.loads(path.read_text()).items() if k not in ADDED_LATER}
    path.write_text(json.dumps(old))
    loaded = TrainConfig.load(path)
    # a run from before the margin and the replay resumes without them, not with today's
    assert (loaded.clearance_margin, loaded.hard_start_fraction) == (0.0, 0.0)
    assert TrainConfig().hard_start_fraction > 0 and TrainConfig().clearance_margin > 0
    assert loaded.num_envs == 8


def test_resume_takes_only_execution_settings_from_the_command_line(tmp_path):
    TrainConfig(num_threads=1, total_frames=600, seed=3).save(tmp_path / "config.json")
    resumed = parse_config(
        ["--resume", str(tmp_path), "--num-threads", "2", "--total-frames", "9", "--seed", "5"],
        description="",
        defaults=TrainConfig(),
    )
    # threads may change (the same states either way); what the run computes may not
    assert resumed.num_threads == 2
    assert (resumed.total_frames, resumed.seed) == (600, 3)
    kept = parse_config(["--resume", str(tmp_path)], description="", defaults=TrainConfig())
    assert kept.num_threads == 1  # not the command line's default (0)
    with pytest.raises(SystemExit):
        parse_config(
            ["--resume", str(tmp_path), "--num-threads", "-2"],
            description="",
            defaults=TrainConfig(),
        )


def test_a_checkpoint_of_the_scene_default_rays_of_its_day_is_read_off_its_actors(tmp_path):
    from torchrl_collab.training import Trainer, load_checkpoint_policy
    from torchrl_collab.training.builders import build_env, saved_range_rays

    for method, rays in (("safe_happo", 3), ("mappo", 5)):
        config = TrainConfig(
            method=method,
            scene="forest",
            range_rays=rays,
            num_envs=2,
            num_threads=1,
            run_dir=str(tmp_path / method),
        )
        env = build_env(config)
        policy, update = build_policy_and_update(config, env)
        assert saved_range_rays(update.state_dict(), config) == rays
        trainer = Trainer(config, env, policy, update)
        trainer.save_checkpoint()
        # as an old run saved it: "-1, the scene's default", which has changed since
        saved = torch.load(trainer.run_dir / "checkpoint.pt", weights_only=False)
        saved["config"]["range_rays"] = -1
        torch.save(saved, trainer.run_dir / "checkpoint.pt")
        _, loaded = load_checkpoint_policy(trainer.run_dir / "checkpoint.pt")
        assert loaded.range_rays == rays
    with pytest.raises(ValueError, match="no actor weights"):
        saved_range_rays({}, TrainConfig())
    with pytest.raises(ValueError, match="blocks of"):
        saved_range_rays({"policy.actors.0.w": torch.zeros(4, 7)}, TrainConfig())
