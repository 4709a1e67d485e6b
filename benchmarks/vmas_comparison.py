"""Env-steps/s of VMAS ``joint_passage`` beside ``make_env("gate")``, side by side in one run.

Both are TorchRL envs stepped the same way (``step_and_maybe_reset`` with random actions
from the action spec, so both pay TorchRL's plumbing), with the same number of parallel
envs and of threads, each used the env's own way: torch intra-op threads for VMAS (a
torch-vectorised simulator), MuJoCo batch threads for ours (with one torch thread, as in
``benchmarks/env_throughput.py``). Rounds of the two loops are interleaved and the
medians compared, so the ratio holds on a shared, noisy machine.

On a machine shared with another busy process, VMAS's many small multi-threaded torch
ops can stall on OpenMP barriers whenever a core is taken (rounds 20x slower than
usual); ``--threads 1`` shows the speed without that effect.
``make_env("gate")`` includes the paper's reward/cost terms and episode metrics;
VMAS's joint_passage computes its own rewards.

Usage::

    pip install vmas
    python benchmarks/vmas_comparison.py                     # 300 envs, 2 threads
    python benchmarks/vmas_comparison.py --num-envs 3000 --rounds 3
"""

from __future__ import annotations

import argparse
import statistics
import time


def stepper(env, steps: int, torch_threads: int):
    """A function that runs ``steps`` random steps of ``env`` and returns env-steps/s."""
    import torch

    state = {"td": env.reset()}
    keys = list(env.full_action_spec.keys(True, True))

    def run() -> float:
        torch.set_num_threads(torch_threads)
        td = state["td"]
        start = time.perf_counter()
        for _ in range(steps):
            td.update(env.full_action_spec.rand().select(*keys))
            _, td = env.step_and_maybe_reset(td)
        state["td"] = td
        return steps * env.batch_size.numel() / (time.perf_counter() - start)

    return run


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--num-envs", type=int, default=300)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--vmas-steps", type=int, default=10, help="steps per VMAS round")
    parser.add_argument("--gate-steps", type=int, default=100, help="steps per gate round")
    args = parser.parse_args(argv)

    from torchrl.envs.libs.vmas import VmasEnv

    from torchrl_collab.envs import make_env

    vmas = VmasEnv("joint_passage", num_envs=args.num_envs, continuous_actions=True, seed=0)
    gate = make_env("gate", num_envs=args.num_envs, seed=0, num_threads=args.threads)
    loops = {
        "vmas joint_passage": stepper(vmas, args.vmas_steps, torch_threads=args.threads),
        "make_env('gate')": stepper(gate, args.gate_steps, torch_threads=1),
    }
    for run in loops.values():
        run()  # warm up
    rates = {name: [] for name in loops}
    for _ in range(args.rounds):
        for name, run in loops.items():
            rates[name].append(run())
    medians = {name: statistics.median(r) for name, r in rates.items()}
    vmas_rate, gate_rate = medians.values()

    print(
        f"num_envs={args.num_envs} threads={args.threads} rounds={args.rounds} "
        f"(median env-steps/s, random actions)"
    )
    for name, rate in medians.items():
        spread = f"{min(rates[name]):.0f}-{max(rates[name]):.0f}"
        print(f"  {name:<20} {rate:>9.0f} env-steps/s   (rounds {spread})")
    print(f"  ratio gate / vmas    {gate_rate / vmas_rate:>9.1f}x")
    return {
        "num_envs": args.num_envs,
        "threads": args.threads,
        "vmas_steps_per_s": vmas_rate,
        "gate_steps_per_s": gate_rate,
        "ratio": gate_rate / vmas_rate,
    }


if __name__ == "__main__":
    main()
