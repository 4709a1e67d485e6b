"""Seconds per collection iteration of the Trainer's collector backends, side by side.

Builds the Trainer's own collectors (``Trainer.make_collector``) for direct, process and ray
with 1 and 2 workers, all alive at once, and times their iterations interleaved (round r of
every backend, then round r + 1), so that all see the same load of a shared host. An
iteration is what ``Trainer.train`` does around the update: the weight sync
(``collector.update_policy_weights_``) and the next ``[num_envs, rollout_steps]`` batch.
One MuJoCo thread per env batch and one torch thread per process (and a direct collector
with two MuJoCo threads, the same cores as two workers); the policy is the proposed method's
(two actors, [128, 128]), sampling.

    python benchmarks/collector_backends.py                    # 300 envs x 100 steps, 5 rounds
    python benchmarks/collector_backends.py --envs 60 --steps 50 --rounds 3

Reported per backend: the start (construction and the first batch, not counted in the
rounds), the median seconds per iteration and of its weight sync, env-steps/s, and the
overhead per iteration over direct (the difference of the medians). Ray is started here
with 4 logical CPUs so that the 1- and 2-worker Ray collectors fit side by side.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import torch

from torchrl_collab.training import TrainConfig, Trainer, build_env, build_policy_and_update

#: name -> (backend, workers, MuJoCo threads per env batch)
BACKENDS = {
    "direct": ("direct", 1, 1),
    "direct-2threads": ("direct", 1, 2),
    "process1": ("process", 1, 1),
    "process2": ("process", 2, 1),
    "ray1": ("ray", 1, 1),
    "ray2": ("ray", 2, 1),
}


def make(backend: str, workers: int, threads: int, args, total_frames: int):
    config = TrainConfig(
        num_envs=args.envs,
        rollout_steps=args.steps,
        num_threads=threads,
        collector_backend=backend,
        num_collectors=workers,
        logger="none",
        progress=False,
        run_dir=tempfile.mkdtemp(prefix=f"bench_{backend}{workers}x{threads}_"),
    )
    env = build_env(config)
    policy, update = build_policy_and_update(config, env)
    trainer = Trainer(config, env, policy, update)
    start = time.perf_counter()
    trainer.collector = trainer.make_collector(total_frames)
    batches = iter(trainer.collector)
    trainer.sync_weights()
    batch = trainer.next_batch(batches)
    assert batch.batch_size == torch.Size([args.envs, args.steps]), batch.batch_size
    return trainer, batches, time.perf_counter() - start


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=300)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument(
        "--backends", nargs="+", default=list(BACKENDS), help=f"some of {list(BACKENDS)}"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "disable")
    chosen = {name: BACKENDS[name] for name in args.backends}
    if any(backend == "ray" for backend, _, _ in chosen.values()):
        import ray

        ray.init(num_cpus=4, include_dashboard=False, log_to_driver=False)
    total = args.envs * args.steps * (args.rounds + 1)
    runs = {}
    for name, (backend, workers, threads) in chosen.items():
        runs[name] = make(backend, workers, threads, args, total)
        print(f"{name:16s}: started in {runs[name][2]:.1f} s", flush=True)
    times = {name: [] for name in runs}
    syncs = {name: [] for name in runs}
    for r in range(args.rounds):
        for name, (trainer, batches, _) in runs.items():
            start = time.perf_counter()
            syncs[name].append(trainer.sync_weights())
            trainer.next_batch(batches)
            times[name].append(time.perf_counter() - start)
        print(f"round {r + 1}/{args.rounds} done", flush=True)
    frames = args.envs * args.steps
    base = statistics.median(times["direct"]) if "direct" in times else None
    print(
        f"\n{args.envs} envs x {args.steps} steps = {frames} frames per iteration, "
        f"{args.rounds} rounds\n"
    )
    print(
        "| backend | workers | MuJoCo threads each | start s | s / iteration (min-max) | "
        "weight sync s | env-steps/s | overhead vs direct s / iteration |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, values in times.items():
        backend, workers, threads = chosen[name]
        med = statistics.median(values)
        over = "-" if base is None or name == "direct" else f"{med - base:+.3f}"
        print(
            f"| {backend} | {workers} | {threads} | {runs[name][2]:.1f} | {med:.3f} "
            f"({min(values):.3f}-{max(values):.3f}) | {statistics.median(syncs[name]):.4f} | "
            f"{frames / med:,.0f} | {over} |"
        )
    for trainer, _, _ in runs.values():
        trainer.collector.shutdown()
    if any(backend == "ray" for backend, _, _ in chosen.values()):
        ray.shutdown()


if __name__ == "__main__":
    main()
