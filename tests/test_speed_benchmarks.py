"""benchmarks/time_to_solve.py: what it times and what it records, on a stand-in recipe."""

import json
from pathlib import Path

STAND_IN = """
import argparse, json, pathlib, time
parser = argparse.ArgumentParser()
parser.add_argument("--seed", type=int)
parser.add_argument("--run-dir")
parser.add_argument("--no-progress", action="store_true")
parser.add_argument("--total-frames", type=int)
args = parser.parse_args()
time.sleep(0.2)
run = pathlib.Path(args.run_dir)
run.mkdir(parents=True)
row = {"collision_rate": 0.0, "arrival_rate": 96.0 + args.seed, "straightness": 0.95,
       "time_s": 4.5, "frames": args.total_frames}
(run / "summary.json").write_text(json.dumps(row))
print("| method | collision % |", flush=True)
time.sleep(2.0)  # after the row: not counted
"""


def test_time_to_solve_times_the_printed_row_and_records_the_command(tmp_path, load_benchmark):
    tts = load_benchmark("time_to_solve")
    recipe = tmp_path / "recipe.py"
    recipe.write_text(STAND_IN)
    row = tts.time_one(3, ["--total-frames", "7"], tmp_path / "runs", recipe=recipe)
    assert 0.2 <= row["wall_clock_s"] < 2.0  # to the row, not to the process's exit
    assert row["command"].startswith("python recipes/gate_safe_happo.py --seed 3 --run-dir ")
    assert row["command"].endswith("--no-progress --total-frames 7")
    assert row["frames"] == 7 and row["arrival_rate"] == 99.0 and row["solved"]
    assert not tts.solved({**row, "collision_rate": 1.0})
    assert not tts.solved({**row, "straightness": 0.85})
    assert json.loads(json.dumps(row)) == row  # a JSON row


def test_env_throughput_replay_runs_the_env_rounds_physics_again():
    """The legged baseline replays the trot's recorded targets: the same trajectory exactly."""
    import importlib.util

    import mujoco.batch
    import numpy as np
    import torch

    from torchrl_collab.envs import make_env

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "env_throughput.py"
    spec = importlib.util.spec_from_file_location("env_throughput", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    env = make_env("gate", num_envs=3, seed=0, num_threads=1, robot="go2")
    base, ticks = env.base_env, []
    td = env.reset()
    trot = base.controller.joint_targets

    def recording():
        targets = trot()
        ticks.append(targets.reshape(3, -1).numpy().copy())
        return targets

    base.controller.joint_targets = recording
    state = base.batch.state.copy()
    for _ in range(2):
        td.set(("agents", "action"), torch.full((3, 2, 3), 0.3))
        td = env.step(td)["next"]
    replay = mujoco.batch.Batch(base.mj_model, 3, nthread=1)
    bench.replay_ticks(replay, state, ticks, base.controller.decimation, 2 * base.frame_skip)
    decimation = base.controller.decimation
    assert len(ticks) == -(-70 // decimation)  # 70 substeps, a tick at every decimation-th
    assert np.array_equal(replay.bind("qpos"), base.batch.bind("qpos"))


def test_env_throughput_pairs_each_env_round_with_the_raw_round_before_it(load_benchmark):
    bench = load_benchmark("env_throughput")
    row = bench.measure(2, 1, 3, 2, "gate")
    raw, env = row["raw_rates"], row["env_rates"]
    assert len(raw) == len(env) == 3 and all(r > 0 for r in raw + env)
    paired = sorted(e / r for e, r in zip(env, raw, strict=True))
    assert row["paired_ratio"] == paired[1]  # the median of the three back-to-back ratios
    assert row["ratio"] == sorted(env)[1] / sorted(raw)[1]
    assert len(row["paired_ratio_quartiles"]) == 3 and row["paired_ratio_to_replay"] is None


def test_update_throughput_pairs_the_two_runs_of_each_repeat(tmp_path, monkeypatch, load_benchmark):
    import json
    import statistics
    import sys

    bench = load_benchmark("update_throughput")
    out = tmp_path / "update.json"
    argv = ["update_throughput.py", "--envs", "4", "--steps", "8", "--repeats", "3"]
    monkeypatch.setattr(sys, "argv", [*argv, "--json", str(out)])
    bench.main()
    row = json.loads(out.read_text())
    happo, mappo = row["happo_rates"], row["mappo_rates"]
    assert len(happo) == len(mappo) == 3 and row["samples"] == 32
    ratios = [h / m for h, m in zip(happo, mappo, strict=True)]
    assert row["paired_ratio"] == statistics.median(ratios)
    assert row["ratio"] == statistics.median(happo) / statistics.median(mappo)


def test_env_overhead_layers_wrap_what_they_name_and_time_the_physics_apart(load_benchmark):
    import time

    from torchrl.envs import TransformedEnv

    from torchrl_collab.envs import TransportEnv
    from torchrl_collab.envs.transforms import EpisodeMetrics, _TeamTerm

    bench = load_benchmark("env_overhead")
    layers = bench.build_layers("gate", num_envs=2, threads=1)
    assert tuple(layers) == bench.LAYERS
    assert type(layers["base"]) is TransportEnv
    kinds = {
        name: [type(t) for t in env.transform]
        for name, env in layers.items()
        if isinstance(env, TransformedEnv)
    }
    assert kinds["wrapper"] == []
    assert len(kinds["terms"]) == 4 and all(issubclass(k, _TeamTerm) for k in kinds["terms"])
    assert kinds["metrics"] == [EpisodeMetrics]
    assert kinds["full"] == kinds["terms"] + kinds["metrics"]
    # every layer steps its own simulations
    bases = {id(getattr(env, "base_env", env)) for env in layers.values()}
    assert len(bases) == len(layers)

    class Sleeper:
        def advance(self, seconds):
            time.sleep(seconds)

    sleeper = Sleeper()
    clock = bench.PhysicsClock(sleeper)
    start = time.perf_counter()
    sleeper.advance(0.05)
    time.sleep(0.05)  # outside the physics: not counted
    assert 0.05 <= clock.seconds < time.perf_counter() - start - 0.04

    result = bench.measure("gate", num_envs=2, threads=1, rounds=2, steps=2)
    for row in result["layers"].values():
        assert row["python_ms"] > 0 and row["physics_ms"] > 0 and row["implied_ratio"] > 0
    full, wrapper = result["layers"]["full"], result["layers"]["wrapper"]
    assert result["cost_ms"]["four_terms"] == (
        result["layers"]["terms"]["python_ms"] - wrapper["python_ms"]
    )
    assert full["implied_ratio"] == result["raw_ms"] / (full["physics_ms"] + full["python_ms"])
