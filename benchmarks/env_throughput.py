"""Env-steps/s of ``make_env("gate")`` beside raw ``mujoco.batch.Batch`` on the same model.

``--robot go2`` measures the legged team the same way: the env runs the trot controller (one
torch evaluation of every leg at every inner tick, 15 ms at the trot's 67 Hz, in chunks of
``mujoco.batch`` steps), the raw loop steps the same model and substeps in one call per env
step with the joint targets held (robots standing). Standing is cheaper physics than walking
(steady contacts), so a second baseline *replays* each env round's physics: a raw batch
starts from the state that round started from and is given, every inner tick, the joint
targets the trot wrote then (recorded during the round), stepping ``decimation`` substeps
per tick with no controller or env Python; ``make_env / replay`` is what the controller's
and the env's Python (and recording every substep's sensors) cost on top of the same walking
physics. Envs that the round reset are not reset in the replay.

Both loops step the very same compiled model (``env.mj_model``) with the same
``frame_skip``, number of simulations and threads, with random actions; the
env loop also runs TorchRL's plumbing, the paper's four terms and the episode
metrics, and resets finished envs (``step_and_maybe_reset``). Rounds of the two
loops are interleaved and the medians compared, so that the ratio holds on a
shared, noisy machine. The host's speed also drifts within a run (by a factor of two
between sittings, and by a third between rounds seconds apart), so the script also
reports the *paired* ratio, the median over rounds of ``env_i / raw_i`` for the two
rounds run back to back: with short rounds (``--steps 20 --rounds 60``) the host's drift
cancels within each pair. Each size runs in its own process, so the peak memory
(max RSS) printed for it is that size's own.

Usage::

    python benchmarks/env_throughput.py                 # 1, 30, 300, 3000 envs
    python benchmarks/env_throughput.py --sizes 300 --rounds 10 --threads 2
    python benchmarks/env_throughput.py --robot go2 --sizes 300 --rounds 5
    python benchmarks/env_throughput.py --sizes 300 --steps 20 --rounds 60   # paired, short

VMAS ``joint_passage`` reference (measured on this project's 2-core machine
with 2 threads): about 2.5k env-steps/s at 300 envs and 7.0k at 3000.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import subprocess
import sys
import time

VMAS_REFERENCE = {300: 2500.0, 3000: 7000.0}


def replay_ticks(batch, state, ticks, decimation: int, substeps: int) -> None:
    """Step ``batch`` from ``state`` through ``substeps`` physics steps, writing the joint
    targets ``ticks[i]`` (``[num_envs, nu]``) before each inner tick of ``decimation``
    substeps: the physics an env round ran, without its controller or env Python."""
    batch.state[:] = state
    batch.forward()
    ctrl, left = batch.bind("ctrl"), substeps
    for targets in ticks:
        ctrl[:] = targets
        k = min(decimation, left)
        batch.step(nstep=k)
        left -= k


def measure(
    num_envs: int,
    threads: int,
    rounds: int,
    steps: int,
    scene: str,
    robot: str = "planar",
    clearance_margin: float | None = None,
) -> dict:
    import numpy as np
    import torch

    from torchrl_collab.envs import make_env

    torch.set_num_threads(1)
    env = make_env(
        scene,
        num_envs=num_envs,
        seed=0,
        num_threads=threads,
        robot=robot,
        clearance_margin=clearance_margin,
    )
    base = env.base_env
    import mujoco.batch

    raw = mujoco.batch.Batch(base.mj_model, num_envs, nthread=threads)
    ctrl = raw.bind("ctrl")
    td = env.reset()
    raw.state[:] = base.batch.state  # the same valid initial states (not qpos0)
    raw.forward()
    rng = np.random.default_rng(0)
    low, high = -base.team.robot.command_bounds, base.team.robot.command_bounds
    low, high = np.tile(low, base.n_agents), np.tile(high, base.n_agents)
    spec = env.full_action_spec["agents", "action"]
    # Both loops draw their random commands the same way, one uniform draw over the bounds
    # per step (spec.rand() would add TorchRL's spec machinery, which no policy runs, to
    # the env's side only).
    action_low, action_high = spec.space.low, spec.space.high

    legged = robot != "planar"
    if legged:
        ctrl[:] = base.batch.bind("ctrl")  # the stance targets, held
        # the replay baseline: the joint targets the trot wrote at each tick of the last env
        # round, and the state that round started from
        controller, ticks = base.controller, []
        trot = controller.joint_targets

        def recording_joint_targets():
            targets = trot()
            ticks.append(targets.reshape(num_envs, -1).numpy().copy())
            return targets

        controller.joint_targets = recording_joint_targets  # an instance attribute: this run only
        # every round a whole number of inner ticks, so that each starts at a tick
        per = controller.decimation // math.gcd(controller.decimation, base.frame_skip)
        steps = -(-steps // per) * per
        replay = mujoco.batch.Batch(base.mj_model, num_envs, nthread=threads)
        last_round: dict = {}

    def raw_round() -> float:
        start = time.perf_counter()
        for _ in range(steps):
            if not legged:
                ctrl[:] = rng.uniform(low, high, size=ctrl.shape)
            raw.step(nstep=base.frame_skip)
        return steps * num_envs / (time.perf_counter() - start)

    def replay_round() -> float:
        start = time.perf_counter()
        replay_ticks(
            replay,
            last_round["state"],
            last_round["ticks"],
            controller.decimation,
            steps * base.frame_skip,
        )
        return steps * num_envs / (time.perf_counter() - start)

    def env_round() -> float:
        nonlocal td
        if legged:
            ticks.clear()
            state = base.batch.state.copy()
        start = time.perf_counter()
        for _ in range(steps):
            action = torch.rand(action_low.shape).mul_(action_high - action_low).add_(action_low)
            td.set(("agents", "action"), action)
            _, td = env.step_and_maybe_reset(td)
        rate = steps * num_envs / (time.perf_counter() - start)
        if legged:
            last_round.update(state=state, ticks=list(ticks))
        return rate

    raw_round(), env_round()  # warm up
    raw_rates, env_rates, replay_rates = [], [], []
    for _ in range(rounds):
        raw_rates.append(raw_round())
        env_rates.append(env_round())
        if legged:
            replay_rates.append(replay_round())
    raw_rate, env_rate = statistics.median(raw_rates), statistics.median(env_rates)
    paired = [e / r for e, r in zip(env_rates, raw_rates, strict=True)]
    paired_replay = [e / r for e, r in zip(env_rates, replay_rates, strict=False)]
    return {
        "num_envs": num_envs,
        "threads": threads,
        "frame_skip": base.frame_skip,
        "robot": robot,
        "clearance_margin": clearance_margin,
        "raw_steps_per_s": raw_rate,
        "env_steps_per_s": env_rate,
        "ratio": env_rate / raw_rate,
        # the median of env_i / raw_i over rounds run back to back: the host's drift cancels
        "raw_rates": raw_rates,
        "env_rates": env_rates,
        "paired_ratio": statistics.median(paired),
        "paired_ratio_quartiles": statistics.quantiles(paired, n=4) if len(paired) > 1 else None,
        # legged: the same walking physics without the controller's and the env's Python
        "replay_steps_per_s": statistics.median(replay_rates) if replay_rates else None,
        "ratio_to_replay": env_rate / statistics.median(replay_rates) if replay_rates else None,
        "paired_ratio_to_replay": statistics.median(paired_replay) if paired_replay else None,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 30, 300, 3000])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="steps per round (default: about 60k env-steps per round)",
    )
    parser.add_argument("--scene", default="gate")
    parser.add_argument("--robot", default="planar", choices=["planar", "go2"])
    parser.add_argument(
        "--clearance-margin",
        type=float,
        default=None,
        help="the env also computes the team's clearance and ClearanceCost (a training option)",
    )
    parser.add_argument("--json", default=None, help="also write the results to this file")
    parser.add_argument("--single", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.single:  # child process: one size, result as JSON on stdout
        steps = args.steps or max(20, min(400, 60_000 // args.sizes[0]))
        steps = steps if args.robot == "planar" or args.steps else max(5, steps // 10)
        print(
            json.dumps(
                measure(
                    args.sizes[0],
                    args.threads,
                    args.rounds,
                    steps,
                    args.scene,
                    args.robot,
                    args.clearance_margin,
                )
            )
        )
        return

    results = []
    for size in args.sizes:
        cmd = [
            sys.executable,
            __file__,
            "--single",
            "--sizes",
            str(size),
            "--threads",
            str(args.threads),
            "--rounds",
            str(args.rounds),
            "--scene",
            args.scene,
            "--robot",
            args.robot,
        ]
        if args.steps:
            cmd += ["--steps", str(args.steps)]
        if args.clearance_margin is not None:
            cmd += ["--clearance-margin", str(args.clearance_margin)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        results.append(json.loads(out.strip().splitlines()[-1]))

    print(
        f"robot={args.robot} scene={args.scene} threads={args.threads} frame_skip={results[0]['frame_skip']} "
        f"rounds={args.rounds} (medians; paired: the median of env/raw over back-to-back rounds)"
    )
    print(
        f"{'envs':>6} {'raw MuJoCo/s':>13} {'make_env/s':>11} {'ratio':>6} {'paired':>7} "
        f"{'x VMAS':>7} {'peak RSS MiB':>13}"
    )
    for r in results:
        vmas = VMAS_REFERENCE.get(r["num_envs"])
        vs = f"{r['env_steps_per_s'] / vmas:6.1f}x" if vmas else "      -"
        print(
            f"{r['num_envs']:>6} {r['raw_steps_per_s']:>13.0f} {r['env_steps_per_s']:>11.0f} "
            f"{r['ratio']:>6.2f} {r['paired_ratio']:>7.2f} {vs:>7} {r['peak_rss_mib']:>13.0f}"
        )
        if r["replay_steps_per_s"]:
            print(
                f"{'':>6} replayed walking physics {r['replay_steps_per_s']:.0f}/s, "
                f"make_env / replay {r['ratio_to_replay']:.2f} "
                f"(paired {r['paired_ratio_to_replay']:.2f})"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
