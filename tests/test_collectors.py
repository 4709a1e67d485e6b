"""The Trainer's collector backends (direct, process, ray), their bad input and faults, devices.

The process and Ray tests start real workers (TorchRL's MultiSyncCollector and RayCollector, a
local Ray instance of two CPUs started here): 2 workers x 2 envs x 5 steps per iteration. Most
of their time is the workers' start (each imports torch, TorchRL and MuJoCo), so each test
starts its workers once and does all its checks on that run.
"""

import os
import signal
import socket
import time

import pytest
import torch

from torchrl_collab.training import (
    CHECKPOINT,
    CollectorFailed,
    TrainConfig,
    Trainer,
    build_allocator,
    build_env,
    build_policy_and_update,
    build_worker_envs,
    check_ray_address,
    parse_config,
    worker_seed,
)

TINY = dict(
    num_envs=4,
    rollout_steps=5,
    eval_trials=1,
    hidden=(16,),
    epochs=1,
    minibatches=1,
    logger="none",
    progress=False,
    num_threads=1,
)


def _trainer(run_dir, **overrides):
    config = TrainConfig(**{**TINY, "run_dir": str(run_dir), **overrides})
    env = build_env(config)
    policy, update = build_policy_and_update(config, env)
    allocator = build_allocator(config, env.base_env.n_agents)
    return Trainer(config, env, policy, update, allocator=allocator)


def _layout(batch):
    """What the update sees of a batch: its size, dim names, and each entry's shape and dtype."""
    entries = {k: (v.shape, v.dtype) for k, v in batch.items(True, True)}
    return batch.batch_size, tuple(batch.names), entries


class Watch:
    """Wraps an update: records the layout of each batch; on call ``kill_at`` (after the
    update), kills collector worker 1 the way a crash would."""

    def __init__(self, trainer, *, kill_at=None):
        self.trainer, self.update, self.kill_at = trainer, trainer.update, kill_at
        self.layouts, self.batches = [], []

    def __call__(self, batch, budgets):
        self.layouts.append(_layout(batch))
        self.batches.append(batch.clone())
        out = self.update(batch, budgets)
        if len(self.layouts) == self.kill_at:
            collector = self.trainer.collector
            if self.trainer.config.collector_backend == "process":
                os.kill(collector.procs[1].pid, signal.SIGKILL)
                collector.procs[1].join()
            else:
                import ray

                ray.kill(collector.remote_collectors[1])
        return out

    def __getattr__(self, name):
        return getattr(self.update, name)


@pytest.fixture(scope="module")
def direct(tmp_path_factory):
    """One iteration on the direct backend: the reference layout, history row and checkpoint."""
    trainer = _trainer(tmp_path_factory.mktemp("direct") / "run", total_frames=20)
    watch = trainer.update = Watch(trainer)
    trainer.train()
    saved = torch.load(trainer.run_dir / CHECKPOINT, weights_only=False)
    return {
        "layout": watch.layouts[0],
        "row": set(trainer.history[0]),
        "state": set(saved["state"]),
        "env": trainer.env,
    }


def _check_like_direct(trainer, watch, direct, iterations):
    assert [r["iteration"] for r in trainer.history] == list(range(1, iterations + 1))
    size, names, entries = direct["layout"]
    assert size == torch.Size([4, 5]) and names == (None, "time")
    for layout in watch.layouts:
        assert layout == direct["layout"]
    for row in trainer.history:
        assert set(row) == direct["row"]
    saved = torch.load(trainer.run_dir / CHECKPOINT, weights_only=False)
    assert set(saved["state"]) == direct["state"]


def _check_within_specs(env, batches):
    """Every step of every batch is within the direct env's observation and done specs (the
    actions are the policy's unclipped samples, which the env clips)."""
    specs = [env.full_observation_spec, env.full_done_spec]
    for batch in batches:
        for t in range(batch.shape[1]):
            for spec in specs:
                assert spec.is_in(batch[:, t].select(*spec.keys(True, True)))
                assert spec.is_in(batch[:, t]["next"].select(*spec.keys(True, True)))


@pytest.mark.slow
def test_process_backend_batch_matches_direct_a_dead_worker_stops_and_resume_goes_on(
    tmp_path, direct
):
    run = tmp_path / "run"
    trainer = _trainer(run, total_frames=80, collector_backend="process", num_collectors=2)
    watch = trainer.update = Watch(trainer, kill_at=3)
    with pytest.raises(CollectorFailed) as failure:
        trainer.train()
    message = str(failure.value)
    assert "worker 1 (killed by signal 9)" in message
    assert f"--resume {run}" in message and "holds iteration 3" in message
    _check_like_direct(trainer, watch, direct, iterations=3)
    _check_within_specs(direct["env"], watch.batches)
    resumed = _trainer(
        run, total_frames=80, collector_backend="process", num_collectors=2, resume=str(run)
    )
    assert resumed.iteration_count == 3
    result = resumed.train()
    assert [r["iteration"] for r in resumed.history] == [1, 2, 3, 4] and result.trials == 1
    assert resumed.history[-1]["time_weight_sync_s"] > 0


@pytest.fixture
def local_ray():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.mark.slow
def test_ray_backend_batch_matches_direct_and_a_dead_actor_is_named(tmp_path, direct, local_ray):
    trainer = _trainer(tmp_path / "run", total_frames=60, collector_backend="ray", num_collectors=2)
    watch = trainer.update = Watch(trainer, kill_at=2)
    with pytest.raises(CollectorFailed, match=r"collector worker 1 \(\w+\) died"):
        trainer.train()
    _check_like_direct(trainer, watch, direct, iterations=2)
    _check_within_specs(direct["env"], watch.batches)
    assert local_ray.is_initialized()  # the test's Ray instance is left to the test


# -- bad input, fast: no worker starts ----------------------------------------------------


def test_collector_flags_are_checked_at_construction(capsys):
    with pytest.raises(ValueError, match=r"--num-collectors must divide --num-envs \(10\)"):
        TrainConfig(num_envs=10, num_collectors=3, collector_backend="process")
    with pytest.raises(ValueError, match="--num-collectors must be 1"):
        TrainConfig(num_envs=4, num_collectors=2)  # the direct backend
    with pytest.raises(ValueError, match=r"--collector-backend must be one of \['direct', 'proc"):
        TrainConfig(collector_backend="threads")
    with pytest.raises(ValueError, match="--ray-address is only read by --collector-backend ray"):
        TrainConfig(ray_address="127.0.0.1:6379")
    with pytest.raises(ValueError, match="--num-collectors must be >= 1"):
        TrainConfig(num_collectors=0)
    with pytest.raises(SystemExit):
        parse_config(
            ["--collector-backend", "process", "--num-envs", "6", "--num-collectors", "4"],
            description="",
            defaults=TrainConfig(),
        )
    assert "--num-collectors must divide --num-envs (6)" in capsys.readouterr().err


def test_an_unreachable_ray_address_fails_within_seconds(tmp_path):
    with socket.socket() as s:  # a port on this machine where nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    trainer = _trainer(tmp_path / "run", collector_backend="ray", ray_address=f"127.0.0.1:{port}")
    start = time.perf_counter()
    with pytest.raises(ConnectionError, match=f"--ray-address '127.0.0.1:{port}': nothing answers"):
        trainer.train()
    assert time.perf_counter() - start < 10
    with pytest.raises(ValueError, match="--ray-address must be host:port"):
        check_ray_address("head-node")


def test_a_resumed_run_may_name_a_new_ray_address(tmp_path):
    trainer = _trainer(tmp_path / "run", collector_backend="ray", num_collectors=2)
    trainer.save_checkpoint()
    resumed = parse_config(
        ["--resume", str(trainer.run_dir), "--ray-address", "10.1.2.3:6379"],
        description="",
        defaults=TrainConfig(),
    )
    assert resumed.ray_address == "10.1.2.3:6379" and resumed.num_collectors == 2


def test_worker_envs_have_their_own_share_and_seed_stream():
    config = TrainConfig(num_envs=6, num_collectors=3, collector_backend="process", seed=4)
    fns = build_worker_envs(config)
    assert [f.num_envs for f in fns] == [2, 2, 2]
    assert len({f.seed for f in fns}) == 3 and fns[1].seed == worker_seed(4, 1)
    # a resume restarts the workers on streams of their own, the same for the same iteration
    later = build_worker_envs(config, start_iteration=7)
    assert {f.seed for f in later}.isdisjoint(f.seed for f in fns)
    assert [f.seed for f in later] == [f.seed for f in build_worker_envs(config, start_iteration=7)]
    with torch.random.fork_rng():
        env = fns[1]()
        assert torch.initial_seed() == fns[1].seed  # the worker's policy noise
    assert env.batch_size == torch.Size([2])
    assert env.base_env._generator.initial_seed() == fns[1].seed


def test_another_env_on_a_worker_backend_needs_worker_envs(tmp_path):
    from torchrl_collab.training import EnvAdapter

    class Counting(EnvAdapter):
        def episode_statistics(self, batch):
            return {"episodes": 0.0}

    trainer = _trainer(tmp_path / "run")
    config = TrainConfig(**{**TINY, "collector_backend": "process", "num_collectors": 2})
    with pytest.raises(TypeError, match="pass worker_envs"):
        Trainer(config, trainer.env, trainer.policy, trainer.update, env_adapter=Counting())
    Trainer(  # accepted with its own worker envs
        config,
        trainer.env,
        trainer.policy,
        trainer.update,
        env_adapter=Counting(),
        worker_envs=lambda start: build_worker_envs(config, start_iteration=start),
    )


# -- devices --------------------------------------------------------------------------------


def test_an_unknown_or_absent_device_is_a_clear_error(capsys):
    for device in ("tpu", "cpu:1", "gpu"):
        with pytest.raises(ValueError, match="--device must be 'cpu', 'cuda' or 'cuda:N'"):
            TrainConfig(device=device)
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA device"):
            TrainConfig(device=f"cuda:{torch.cuda.device_count()}")
    else:
        with pytest.raises(ValueError, match="no CUDA device on this machine"):
            TrainConfig(device="cuda")
        with pytest.raises(SystemExit):
            parse_config(["--device", "cuda:0"], description="", defaults=TrainConfig())
        assert "--device 'cuda:0': no CUDA device" in capsys.readouterr().err


def test_the_device_reaches_the_modules_and_the_collector(tmp_path, monkeypatch):
    """Without a GPU: ``--device cuda`` (the check of its existence passed) moves the update,
    with the policy and the critics in it, and the direct collector puts the policy there."""
    import torchrl_collab.training.config as config_module
    import torchrl_collab.training.trainer as trainer_module

    monkeypatch.setattr(config_module, "check_device", lambda device: None)
    moved = []
    original_to = torch.nn.Module.to

    def recording_to(module, *args, **kwargs):
        moved.append((type(module).__name__, args[0] if args else kwargs.get("device")))
        return module  # stays on the CPU: no GPU here

    monkeypatch.setattr(torch.nn.Module, "to", recording_to)
    trainer = _trainer(tmp_path / "run", device="cuda", total_frames=20)
    assert ("SequentialHAPPOUpdate", "cuda") in moved
    update = trainer.update
    assert update.policy is trainer.policy  # so the policy moves with the update
    monkeypatch.setattr(torch.nn.Module, "to", original_to)

    recorded = {}

    class RecordingCollector:
        def __init__(self, env, policy, **kwargs):
            recorded.update(kwargs, policy=policy)

    monkeypatch.setattr(trainer_module, "Collector", RecordingCollector)
    trainer.make_collector(20)
    assert recorded["policy"] is trainer.policy
    assert recorded["policy_device"] == torch.device("cuda")
    assert recorded["storing_device"] == torch.device("cuda")
    assert recorded["env_device"] == "cpu"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_short_training_on_the_gpu_keeps_the_update_there(tmp_path):
    trainer = _trainer(tmp_path / "run", device="cuda", total_frames=40)
    trainer.train()
    parameters = list(trainer.update.parameters())
    assert all(p.device.type == "cuda" for p in parameters)
    assert all(torch.isfinite(p).all() for p in parameters)
    assert trainer.frames >= 40
