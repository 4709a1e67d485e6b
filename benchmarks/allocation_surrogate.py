"""Budget allocators on a surrogate of the cart team, calibrated on its split sweep: seconds, not hours.

A split sweep trains a team for every arm and seed (the cart sweep took 9 558 s of
training for 32 runs). This benchmark replays what those runs measured, so that an
allocator can be tried on the same problem in a minute. Calibrated from the run records
of ``benchmarks/split_sweep.py --team cart`` (``--sweep``, default
``docs/results/split_sweep/cart``):

- **the split's effect**: ``J_C(s)`` and ``J_R(s)``, the mean of each fixed-share arm's
  last 50 iterations over its seeds, linear between the shares swept (beyond the lowest
  one, the slope of the first two continued), and each arm's per-iteration standard
  deviation about its own seed's mean (the noise);
- **the drift**: the mean over the fixed arms of ``J_C`` and ``J_R`` at iteration ``t``
  less the arm's final level, so the surrogate learns as the teams did;
- **the lag**: a share acts through the Lagrange multipliers, which integrate the
  budget's violation, so the cost follows the *filtered* share
  ``s_bar_t = s_bar_{t-1} + (s_t - s_bar_{t-1}) / tau``. ``tau`` is the time constant
  whose ``s_bar`` best explains the EI runs' ``J_C`` after iteration 60 (the R^2 of
  ``J_C_t ~ J_C(s_bar_t)`` with a free offset per run, over a grid of ``tau``; the
  table of R^2 against ``tau`` is printed and saved).

At iteration ``t`` under the allocator's shares ``s_t``::

    J_C_t = J_C(s_bar_t) + drift_C(t) + sigma_C(s_bar_t) * e,   e ~ N(0, 1)
    J_R_t = J_R(s_bar_t) + drift_R(t) + sigma_R(s_bar_t) * e'

and the allocator observes ``F = J_R - w2 J_C`` (``--cost-weight``, 100 as in the
sweep's EI arms). Scored by the cost the split leads to, ``J_C(s_bar)`` averaged over the
last 50 iterations (against the best fixed split's and the uniform split's), and by
the final ``s_bar``.

Usage::

    python benchmarks/allocation_surrogate.py                       # every arm, 8 seeds
    python benchmarks/allocation_surrogate.py --arms uca ei_w100_k10 --seeds 4 --json out.json
    python benchmarks/allocation_surrogate.py --horizon 2 --seeds 8 --first-seed 8   # 400 iterations, seeds 8-15
"""

from __future__ import annotations

import argparse
import glob
import json
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from torchrl_collab.allocation import (
    BudgetAllocator,
    EIAllocator,
    FixedAllocator,
    HeldAllocator,
    UniformAllocator,
)

TAUS = (1, 3, 5, 10, 15, 20, 30, 45, 60, 90)
LAST = 50


def _history(run_dir: str) -> dict:
    return json.loads((Path(run_dir) / "history.json").read_text())


def calibrate(sweep: str, *, settle: int = 60) -> dict:
    """The surrogate's parameters from a split sweep's run records (see the module doc)."""
    shares, cost, reward, cost_sd, reward_sd, drift_c, drift_r = [], [], [], [], [], [], []
    for arm_dir in sorted({d.rsplit("_s", 1)[0] for d in glob.glob(f"{sweep}/*_s*")}):
        arm = Path(arm_dir).name
        share = 0.5 if arm == "uca" else float(arm[5:]) if arm.startswith("fixed") else None
        if share is None:
            continue
        runs = [_history(d) for d in sorted(glob.glob(f"{arm_dir}_s*"))]
        jc = np.array([r["J_C"] for r in runs], float)
        jr = np.array([r["J_R"] for r in runs], float)
        shares.append(share)
        cost.append(jc[:, -LAST:].mean())
        reward.append(jr[:, -LAST:].mean())
        cost_sd.append((jc[:, -LAST:] - jc[:, -LAST:].mean(1, keepdims=True)).std())
        reward_sd.append((jr[:, -LAST:] - jr[:, -LAST:].mean(1, keepdims=True)).std())
        with warnings.catch_warnings():  # iteration 0 logs no J_C yet: an all-NaN column
            warnings.simplefilter("ignore", RuntimeWarning)
            drift_c.append(np.nanmean(jc - jc[:, -LAST:].mean(1, keepdims=True), 0))
            drift_r.append(np.nanmean(jr - jr[:, -LAST:].mean(1, keepdims=True), 0))
    if len(shares) < 2:
        raise ValueError(f"--sweep: {sweep} holds fewer than two fixed-share arms (uca, fixed<s>)")
    order = np.argsort(shares)
    table = {
        k: np.asarray(v)[order].tolist()
        for k, v in dict(
            shares=shares, cost=cost, reward=reward, cost_sd=cost_sd, reward_sd=reward_sd
        ).items()
    }
    calib = {
        **table,
        "drift_cost": np.nan_to_num(np.mean(drift_c, 0)).tolist(),
        "drift_reward": np.nan_to_num(np.mean(drift_r, 0)).tolist(),
    }
    r2 = {tau: _lag_fit(sweep, calib, tau, settle) for tau in TAUS}
    calib["lag_r2"] = r2
    calib["tau"] = max(r2, key=r2.get)
    return calib


def _curve(calib: dict, key: str, share: float) -> float:
    """``calib[key]`` at ``share``: linear between the swept shares, the first slope below."""
    s, v = calib["shares"], calib[key]
    if share < s[0]:
        return v[0] + (v[0] - v[1]) / (s[1] - s[0]) * (s[0] - share)
    return float(np.interp(share, s, v))


def _filtered(shares: np.ndarray, tau: float, start: float = 0.5) -> np.ndarray:
    out, level = np.empty_like(shares), start
    for i, s in enumerate(shares):
        level += (s - level) / tau
        out[i] = level
    return out


def _lag_fit(sweep: str, calib: dict, tau: float, settle: int) -> float:
    """R^2 of the EI runs' ``J_C`` after ``settle`` iterations on ``J_C(s_bar)`` (lag ``tau``),
    with a free offset per run."""
    sse = sst = 0.0
    for run_dir in sorted(glob.glob(f"{sweep}/ei*_s*")):
        h = _history(run_dir)
        s, jc = np.array(h["share/0"], float), np.array(h["J_C"], float)
        ok = np.isfinite(s) & np.isfinite(jc)
        s, jc = s[ok], jc[ok]
        level = _filtered(s, tau)[settle:]
        y = jc[settle:]
        residual = y - np.array([_curve(calib, "cost", x) for x in level])
        sse += float(((residual - residual.mean()) ** 2).sum())
        sst += float(((y - y.mean()) ** 2).sum())
    return 1.0 - sse / sst if sst > 0 else float("nan")


def simulate(
    allocator: BudgetAllocator, calib: dict, *, seed: int, cost_weight: float, tau: float
) -> dict:
    """One surrogate run of ``len(calib["drift_cost"])`` iterations under ``allocator``."""
    rng = np.random.default_rng(seed)
    level, trace = 0.5, []
    for t, (drift_c, drift_r) in enumerate(
        zip(calib["drift_cost"], calib["drift_reward"], strict=True)
    ):
        share = float(allocator.propose()[0])
        level += (share - level) / tau
        cost = _curve(calib, "cost", level)
        J_C = cost + drift_c + _curve(calib, "cost_sd", level) * rng.standard_normal()
        J_R = (
            _curve(calib, "reward", level)
            + drift_r
            + _curve(calib, "reward_sd", level) * rng.standard_normal()
        )
        allocator.observe(torch.tensor([share, 1.0 - share]), J_R - cost_weight * J_C)
        trace.append((t, share, level, cost))
    trace = np.array(trace)
    return {
        "final_cost": float(trace[-LAST:, 3].mean()),
        "final_filtered_share": float(trace[-1, 2]),
        "shares": trace[:, 1].round(4).tolist(),
    }


def arms(cost_weight: float) -> dict[str, Callable[[int], BudgetAllocator]]:
    """The allocators compared, by name, each built from its seed."""
    ei = dict(min_share=0.1, cost_weight=cost_weight, grid_size=201, fit_maxiter=30)
    return {
        "uca": lambda seed: UniformAllocator(2),
        "fixed0.8": lambda seed: FixedAllocator([0.8, 0.2]),
        "ei_w100": lambda seed: EIAllocator(2, window=10, seed=seed, **ei),
        "ei_w100_k10": lambda seed: HeldAllocator(EIAllocator(2, window=10, seed=seed, **ei), 10),
        "ei_w100_k45": lambda seed: HeldAllocator(EIAllocator(2, window=10, seed=seed, **ei), 45),
        "ei_w100_k10_dt": lambda seed: HeldAllocator(
            EIAllocator(2, window=10, seed=seed, detrend=True, **ei), 10
        ),
        "ei_w100_k10_ta": lambda seed: HeldAllocator(
            EIAllocator(2, window=20, seed=seed, time_aware=True, **ei), 10
        ),
        "ei_w100_k10_ta_w10": lambda seed: HeldAllocator(
            EIAllocator(2, window=10, seed=seed, time_aware=True, **ei), 10
        ),
        "ei_w100_k10_ta_w40": lambda seed: HeldAllocator(
            EIAllocator(2, window=40, seed=seed, time_aware=True, **ei), 10
        ),
        # told the shares filtered by the multipliers' lag (HeldAllocator(lag=tau)), not
        # the shares proposed
        "ei_w100_lag30": lambda seed: HeldAllocator(
            EIAllocator(2, window=40, seed=seed, **ei), 1, lag=30.0
        ),
        "ei_w100_k10_lag45": lambda seed: HeldAllocator(
            EIAllocator(2, window=10, seed=seed, **ei), 10, lag=45.0
        ),
        **{
            f"ei_w100_k10_lag{lag}_ta": (
                lambda seed, lag=lag: HeldAllocator(
                    EIAllocator(2, window=20, seed=seed, time_aware=True, **ei), 10, lag=lag
                )
            )
            for lag in (30, 45, 60, 90)
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sweep", default="docs/results/split_sweep/cart")
    parser.add_argument("--arms", nargs="+", default=None, help="default: every arm")
    parser.add_argument("--seeds", type=int, default=8, help="surrogate runs per arm")
    parser.add_argument(
        "--first-seed", type=int, default=0, help="seeds first-seed, first-seed + 1, ..."
    )
    parser.add_argument("--cost-weight", type=float, default=100.0)
    parser.add_argument("--tau", type=float, default=None, help="default: the calibrated lag")
    parser.add_argument(
        "--horizon",
        type=int,
        default=1,
        help="iterations as a multiple of the sweep's (the drift is over by its end)",
    )
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args()
    torch.set_num_threads(1)  # tiny GPs: more threads only spin

    calib = calibrate(args.sweep)
    tau = args.tau or calib["tau"]
    if args.horizon < 1:
        raise SystemExit(f"--horizon must be an integer >= 1, got {args.horizon}")
    extra = (args.horizon - 1) * len(calib["drift_cost"])
    calib["drift_cost"] = calib["drift_cost"] + [0.0] * extra
    calib["drift_reward"] = calib["drift_reward"] + [0.0] * extra
    print("lag fit, R^2 against tau:", {k: round(v, 3) for k, v in calib["lag_r2"].items()})
    print(
        f"calibrated: tau {calib['tau']} iterations; J_C by share "
        + ", ".join(
            f"{s:.2f}: {c:.2f}" for s, c in zip(calib["shares"], calib["cost"], strict=True)
        )
    )
    available = arms(args.cost_weight)
    unknown = sorted(set(args.arms or ()) - set(available))
    if unknown:
        raise SystemExit(f"--arms: unknown {unknown}; allowed: {sorted(available)}")
    rows = {}
    for name in args.arms or available:
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            runs = [
                simulate(
                    available[name](seed), calib, seed=seed, cost_weight=args.cost_weight, tau=tau
                )
                for seed in range(args.first_seed, args.first_seed + args.seeds)
            ]
        costs = [r["final_cost"] for r in runs]
        finals = [r["final_filtered_share"] for r in runs]
        rows[name] = {
            "final_cost_mean": float(np.mean(costs)),
            "final_cost_per_seed": costs,
            "final_filtered_share_mean": float(np.mean(finals)),
            "final_filtered_share_per_seed": finals,
            "seconds": time.perf_counter() - start,
            "runs": runs,
        }
        print(
            f"{name:16s} J_C(s_bar), last {LAST}: {np.mean(costs):.2f} "
            f"[{min(costs):.2f}, {max(costs):.2f}]  final s_bar {np.mean(finals):.2f} "
            f"(sd {np.std(finals):.2f})  {rows[name]['seconds']:.0f} s",
            flush=True,
        )
    if args.json:
        out = {
            "calibration": calib,
            "tau": tau,
            "horizon": args.horizon,
            "cost_weight": args.cost_weight,
            "arms": rows,
        }
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
