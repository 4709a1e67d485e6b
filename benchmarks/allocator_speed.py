"""Seconds per propose + observe round of the budget allocators, window full.

Each configuration first fills the observation window (untimed), then times
``--rounds`` rounds on a noisy synthetic objective and prints mean and max per round.
Goal: below 0.5 s a round, so allocation is negligible next to a training iteration.
"fallbacks" counts timed rounds that did not use the GP; "warnings caught" counts the
numerical warnings of gpytorch / botorch the allocator caught (and did not print).

    python benchmarks/allocator_speed.py --rounds 20 --window 10
"""

from __future__ import annotations

import argparse
import time

import torch

from torchrl_collab.allocation import ACQUISITIONS, EIAllocator, UniformAllocator


def synthetic_objective(shares: torch.Tensor, generator: torch.Generator) -> float:
    """Smooth bowl with its optimum off-centre, plus observation noise."""
    n = shares.numel()
    target = torch.linspace(2.0, 1.0, n, dtype=torch.float64)
    target = target / target.sum()
    noise = 0.05 * float(torch.randn(1, generator=generator))
    return 1.0 - 5.0 * float(((shares.double() - target) ** 2).sum()) + noise


def time_rounds(alloc, *, warmup: int, rounds: int, seed: int = 0) -> tuple[list[float], int, dict]:
    """Per-round seconds, number of timed rounds that fell back, final diagnostics."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(warmup):
        shares = alloc.propose()
        alloc.observe(shares, synthetic_objective(shares, g))
    seconds, fallbacks = [], 0
    for _ in range(rounds):
        start = time.perf_counter()
        shares = alloc.propose()
        alloc.observe(shares, synthetic_objective(shares, g))
        seconds.append(time.perf_counter() - start)
        fallbacks += int(alloc.diagnostics().get("last_was_fallback", 0.0))
    return seconds, fallbacks, alloc.diagnostics()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=20, help="timed rounds per configuration")
    parser.add_argument("--window", type=int, default=10, help="GP observation window W")
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 3], help="team sizes")
    parser.add_argument(
        "--acquisitions", nargs="+", default=list(ACQUISITIONS), choices=ACQUISITIONS
    )
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    print(f"rounds={args.rounds} window={args.window} threads={torch.get_num_threads()}")
    header = (
        f"{'agents':>6} {'allocator':>10} {'mean s':>8} {'max s':>8} "
        f"{'fallbacks':>9} {'warnings caught':>15}"
    )
    print(header)
    print("-" * len(header))
    for n_agents in args.agents:
        configs = [("uniform", UniformAllocator(n_agents))]
        configs += [
            (acq, EIAllocator(n_agents, window=args.window, acquisition=acq, seed=0))
            for acq in args.acquisitions
        ]
        for name, alloc in configs:
            seconds, fallbacks, diag = time_rounds(alloc, warmup=args.window, rounds=args.rounds)
            mean = sum(seconds) / len(seconds)
            print(
                f"{n_agents:>6} {name:>10} {mean:>8.4f} {max(seconds):>8.4f} "
                f"{fallbacks:>9d} {int(diag.get('warnings_suppressed', 0)):>15d}"
            )


if __name__ == "__main__":
    main()
