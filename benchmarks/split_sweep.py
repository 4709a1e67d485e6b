"""Split sweep: fixed budget splits against EI and UCA, over seeds (how much the split matters).

Trains sequential HAPPO with per-agent Lagrangian budgets (the proposed method's update)
under a ``FixedAllocator`` at each share of ``--shares`` (agent 0 gets ``s`` of the team
budget ``d = u - J_C``, agent 1 gets ``1 - s``), under the EI allocator (the proposed
method), and under UCA, on every seed of ``--seeds``; any training flag after the sweep's
own applies to every run (``--team hetero``, ``--total-frames``, ...):

    python benchmarks/split_sweep.py --team hetero --seeds 0 1 2 --num-threads 1
    python benchmarks/split_sweep.py --shares 0.2 0.5 0.8 --seeds 0 --total-frames 1500000
    python benchmarks/split_sweep.py --table-only --out-dir runs/split_sweep
    python benchmarks/split_sweep.py --table-only --out-dir runs/split_sweep --export DIR

Arms and their run directories (``OUT/<arm>_s<seed>``, resumable as in
``recipes/compare.py``: a done run is reused, a killed one resumes, ``--table-only``
trains nothing and builds the table from the directories found; ``--export DIR`` copies
each run's record, JSON only, and the table into ``DIR``, as ``recipes/compare.py`` does):

- ``fixed<s>`` (``fixed0.10`` ...): ``safe_happo`` with ``--fixed-shares s 1-s``;
- ``uca``: the uniform split, which is the share 0.5 (a share of 0.5 in ``--shares`` is
  this run, not trained twice);
- ``ei``: ``safe_happo`` as it is, EI allocation (``--no-ei`` leaves it out);
- ``ei_w<w2>`` (``--ei-cost-weights 10`` gives ``ei_w10``): EI whose objective weighs the
  cost by ``w2`` instead (``--cost-weight``), the other arms as they are; ``ei_k<K>``: EI
  holding each proposal for ``K`` iterations (``--allocation-period``); both, ``ei_w10_k10``
  (``--ei-variants w10_k10 k5``: any such arms by their suffix).

For two-robot teams. Per arm it reports ``F = w1 J_R - w2 J_C`` (the allocator's
objective, recomputed from each iteration's logged ``J_R`` and ``J_C`` so that every arm
is scored with the same weights: one column per cost weight in the sweep; its mean over
the last ``--f-last`` training iterations of each seed) and
the Table II figures of the final evaluation, each with a 95 % stratified-bootstrap
interval over seeds (and iterations or trials within each seed: rliable, as
``torchrl_collab.comparison``); for EI its share of agent 0 over training and at the end
(the mean over the same last iterations); the *oracle*, the fixed split of the highest
arrival % (ties: fewer collisions, then higher F), with its paired difference to UCA
and to EI on the same evaluation seeds. Writes ``split_sweep.json``, ``split_sweep.md``
and ``split_sweep.png`` (F and the safety figures against the share, the EI shares
over training on top) in ``--out-dir``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import typing
from pathlib import Path

import numpy as np

from torchrl_collab.comparison import (
    METRICS,
    RunMismatch,
    RunNotReady,
    collect_runs,
    export_runs,
    find_runs,
    format_interval,
    interval_estimates,
    load_history,
    load_run_config,
    outcome_matrix,
    paired_difference,
    parse_script_args,
    run_dir_name,
    select_runs,
)
from torchrl_collab.training import TrainConfig, parse_config

DEFAULT_SHARES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
PER_RUN_FLAGS = {
    "--seed": "--seeds",
    "--run-dir": "--out-dir",
    "--resume": "--out-dir",
    "--fixed-shares": "--shares",
}
DIGITS = {"F": 1, "collision_rate": 1, "arrival_rate": 1, "straightness": 2, "time_s": 1}


def arm_name(share: float) -> str:
    """The arm of a fixed split: ``fixed0.30``; the share 0.5 is UCA.

    Examples:
        >>> arm_name(0.3), arm_name(0.5)
        ('fixed0.30', 'uca')
    """
    return "uca" if abs(share - 0.5) < 1e-9 else f"fixed{share:.2f}"


#: The cost weight ``w2`` of TrainConfig's objective: its EI arm is ``ei``.
DEFAULT_COST_WEIGHT = TrainConfig().cost_weight


_EI_ARM = re.compile(
    r"ei(?:_w(?P<w>[0-9]*\.?[0-9]+(?:e[+-]?[0-9]+)?))?(?:_k(?P<k>[0-9]+))?"
    r"(?:_lag(?P<lag>[0-9]*\.?[0-9]+))?(?P<drift>_dt|_ta)?"
)


class EIArm(typing.NamedTuple):
    """What an EI arm's name says: the objective's cost weight, the hold, the lag the
    allocator is told (``--allocator-lag``) and its model of F's drift."""

    cost_weight: float = DEFAULT_COST_WEIGHT
    period: int = 1
    detrend: bool = False
    time_aware: bool = False
    lag: float = 1.0


def ei_arm_name(
    cost_weight: float,
    period: int = 1,
    detrend: bool = False,
    time_aware: bool = False,
    lag: float = 1.0,
) -> str:
    """The EI arm whose objective weighs the cost by ``cost_weight``, that holds each
    proposal for ``period`` iterations (suffix ``_k``), is told the shares filtered by a
    lag of ``lag`` iterations (suffix ``_lag``, ``--allocator-lag``) and models F's drift
    over training: net of a line (``detrend``, suffix ``_dt``, ``--allocator-detrend``) or
    with time as a GP input (``time_aware``, suffix ``_ta``, ``--allocator-time-aware``);
    the defaults leave their part of the name out.

    Examples:
        >>> ei_arm_name(1.0), ei_arm_name(10.0), ei_arm_name(2.5, 10), ei_arm_name(1.0, 5)
        ('ei', 'ei_w10', 'ei_w2.5_k10', 'ei_k5')
        >>> ei_arm_name(10.0, 10, detrend=True), ei_arm_name(100.0, 10, time_aware=True)
        ('ei_w10_k10_dt', 'ei_w100_k10_ta')
        >>> ei_arm_name(100.0, 10, time_aware=True, lag=45.0)
        'ei_w100_k10_lag45_ta'
    """
    name = "ei" if cost_weight == DEFAULT_COST_WEIGHT else f"ei_w{cost_weight:g}"
    name = name if period == 1 else f"{name}_k{period}"
    name = name if lag == 1.0 else f"{name}_lag{lag:g}"
    return f"{name}_dt" if detrend else f"{name}_ta" if time_aware else name


def parse_ei_arm(arm: str) -> EIArm | None:
    """The :class:`EIArm` of an EI arm's name, ``None`` for any other name.

    Examples:
        >>> tuple(parse_ei_arm("ei_w10_k10")), parse_ei_arm("uca")
        ((10.0, 10, False, False, 1.0), None)
        >>> parse_ei_arm("ei_w100_k10_lag45_ta")
        EIArm(cost_weight=100.0, period=10, detrend=False, time_aware=True, lag=45.0)
    """
    match = _EI_ARM.fullmatch(arm)
    if match is None:
        return None
    w, k, lag = match["w"], match["k"], match["lag"]
    return EIArm(
        cost_weight=DEFAULT_COST_WEIGHT if w is None else float(w),
        period=1 if k is None else int(k),
        detrend=match["drift"] == "_dt",
        time_aware=match["drift"] == "_ta",
        lag=1.0 if lag is None else float(lag),
    )


def is_ei_arm(arm: str) -> bool:
    return parse_ei_arm(arm) is not None


def arm_config(base: TrainConfig, arm: str, share: float | None) -> TrainConfig:
    """The config of an arm: ``uca``, an EI arm (safe_happo) or a fixed split of ``share``."""
    if arm == "uca":
        return dataclasses.replace(base, method="uca", fixed_shares=())
    if is_ei_arm(arm):
        ei = parse_ei_arm(arm)
        return dataclasses.replace(
            base,
            method="safe_happo",
            fixed_shares=(),
            cost_weight=ei.cost_weight,
            allocation_period=ei.period,
            allocator_detrend=ei.detrend,
            allocator_time_aware=ei.time_aware,
            allocator_lag=ei.lag,
        )
    return dataclasses.replace(
        base, method="safe_happo", fixed_shares=(share, round(1.0 - share, 12))
    )


def arm_share(config: TrainConfig) -> float | None:
    """The fixed share of agent 0 of an arm's config (0.5 for UCA, ``None`` for EI)."""
    if config.method == "uca":
        return 0.5
    return float(config.fixed_shares[0]) if config.fixed_shares else None


def arm_of(config: TrainConfig) -> str:
    """The arm a run's config trains (the inverse of :func:`arm_config`); another method's
    name for a run that is no arm of the sweep.

    Examples:
        >>> arm_of(TrainConfig(fixed_shares=(0.3, 0.7))), arm_of(TrainConfig(method="uca"))
        ('fixed0.30', 'uca')
        >>> arm_of(TrainConfig()), arm_of(TrainConfig(cost_weight=10.0, allocation_period=5))
        ('ei', 'ei_w10_k5')
        >>> arm_of(TrainConfig(method="mappo"))
        'mappo'
    """
    if config.method not in ("safe_happo", "uca"):
        return config.method
    share = arm_share(config)
    if share is None:
        return ei_arm_name(
            config.cost_weight,
            config.allocation_period,
            config.allocator_detrend,
            config.allocator_time_aware,
            config.allocator_lag,
        )
    return arm_name(share)


def is_sweep_arm(arm: str) -> bool:
    return arm == "uca" or arm.startswith("fixed") or is_ei_arm(arm)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], add_help=False, allow_abbrev=False
    )
    parser.add_argument(
        "--shares",
        nargs="+",
        type=float,
        default=None,
        help=f"shares of agent 0, in (0, 1), distinct (default: {list(DEFAULT_SHARES)}; "
        "0.5 is UCA)",
    )
    parser.add_argument(
        "--seeds", nargs="+", type=int, default=None, help="training seeds (default: 0)"
    )
    parser.add_argument(
        "--ei", action=argparse.BooleanOptionalAction, default=True, help="train the EI arm"
    )
    parser.add_argument(
        "--ei-cost-weights",
        nargs="+",
        type=float,
        default=(),
        metavar="W2",
        help="also train EI with these cost weights w2 of its objective (arms ei_w<W2>)",
    )
    parser.add_argument(
        "--ei-variants",
        nargs="+",
        default=(),
        metavar="SUFFIX",
        help="also train these EI arms, named by suffix: w<W2> (cost weight), k<K> (each "
        "proposal held for K iterations), or both, e.g. w10_k10 (arm ei_w10_k10); a final _dt "
        "(or dt alone) detrends F (--allocator-detrend), e.g. w10_k10_dt; a final _ta (or ta) "
        "gives the GP time as an input (--allocator-time-aware), e.g. w100_k10_ta",
    )
    parser.add_argument("--out-dir", default="runs/split_sweep")
    parser.add_argument(
        "--table-only", action="store_true", help="train nothing: tabulate the runs in --out-dir"
    )
    parser.add_argument(
        "--f-last", type=int, default=10, help="training iterations F and EI's share are read over"
    )
    parser.add_argument(
        "--export",
        default=None,
        metavar="DIR",
        help="also copy each run's record (its JSON files, no checkpoint) and the table into DIR, "
        "where --table-only --out-dir DIR builds the same table",
    )
    parser.add_argument("--bootstrap-reps", type=int, default=2000)
    parser.add_argument("--confidence", type=float, default=0.95)
    parser.add_argument("--bootstrap-seed", type=int, default=0)
    return parser


def check_args(parser: argparse.ArgumentParser, ours, rest: list[str]) -> None:
    if ours.shares is not None:
        bad = [s for s in ours.shares if not 0 < s < 1]
        if bad:
            parser.error(f"--shares must lie in (0, 1), got {bad}")
        if len({round(s, 9) for s in ours.shares}) != len(ours.shares):
            parser.error(f"--shares has duplicates: {ours.shares}")
    if ours.seeds is not None:
        if any(s < 0 for s in ours.seeds):
            parser.error(f"--seeds must be >= 0, got {[s for s in ours.seeds if s < 0]}")
        if len(set(ours.seeds)) != len(ours.seeds):
            parser.error(f"--seeds has duplicates: {ours.seeds}")
    weights = list(ours.ei_cost_weights)
    if any(not (w >= 0 and np.isfinite(w)) for w in weights) or len(set(weights)) < len(weights):
        parser.error(f"--ei-cost-weights must be distinct finite numbers >= 0, got {weights}")
    for suffix in ours.ei_variants:
        parsed = parse_ei_arm(f"ei_{suffix}")
        if parsed is None or parsed[1] < 1 or not np.isfinite(parsed[0]):
            parser.error(
                f"--ei-variants: {suffix!r} is not w<W2>, k<K>, w<W2>_k<K>, each optionally "
                "followed by _dt or _ta, or dt or ta (e.g. w10_k10, w10_k10_dt, w100_k10_ta)"
            )
    for name in ("f_last", "bootstrap_reps"):
        if getattr(ours, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(ours, name)}")
    if not 0 < ours.confidence < 1:
        parser.error(f"--confidence must be in (0, 1), got {ours.confidence}")
    for token in rest:
        flag = token.split("=", 1)[0]
        if flag in PER_RUN_FLAGS:
            parser.error(f"{flag} is set per run by split_sweep.py: use {PER_RUN_FLAGS[flag]}")


def collect(ours, rest: list[str], out_dir: Path) -> tuple[dict, dict, dict]:
    """``({arm: {seed: summary}}, {arm: share}, {arm: config of its first seed})``: trained,
    resumed, reused or found."""
    requested = None
    if rest or not ours.table_only:
        requested = parse_config(rest, description=__doc__, defaults=TrainConfig())
    shares = list(ours.shares or DEFAULT_SHARES)
    arms = {arm_name(s): s for s in sorted(shares)}
    arms.setdefault("uca", 0.5)
    main = requested if requested is not None else TrainConfig()
    drift = (main.allocator_detrend, main.allocator_time_aware, main.allocator_lag)
    if ours.ei:
        arms[ei_arm_name(main.cost_weight, main.allocation_period, *drift)] = None
    for weight in ours.ei_cost_weights:
        arms[ei_arm_name(weight, main.allocation_period, *drift)] = None
    for suffix in ours.ei_variants:
        arms[ei_arm_name(*parse_ei_arm(f"ei_{suffix}"))] = None
    if ours.table_only:
        found = {k: v for k, v in find_runs(out_dir).items() if is_sweep_arm(k[0])}
        if not found:
            raise FileNotFoundError(f"no split-sweep runs found in {str(out_dir)!r}")
        names = list(arms) if ours.shares is not None else None
        planned = select_runs(found, names, ours.seeds)
        if ours.shares is None and not ours.ei:
            planned = {k: v for k, v in planned.items() if not is_ei_arm(k[0])}
    else:
        seeds = ours.seeds or [0]
        planned = {(a, s): out_dir / run_dir_name(a, s) for a in arms for s in seeds}
    configs = {}
    for (arm, seed), run_dir in planned.items():
        if requested is None:
            configs[(arm, seed)] = load_run_config(run_dir)
        else:
            config = arm_config(requested, arm, arms.get(arm, _share_of_name(arm)))
            configs[(arm, seed)] = dataclasses.replace(
                config, seed=seed, run_dir=str(run_dir), resume=""
            )
    for (arm, _), config in configs.items():
        if arm_of(config) != arm:
            raise RunMismatch(
                f"{config.run_dir}: its config (method {config.method!r}, fixed_shares "
                f"{list(config.fixed_shares)}) trains the arm {arm_of(config)!r}, not {arm!r}"
            )
    results = collect_runs(
        configs,
        train=not ours.table_only,
        arm_fields=(
            "method",
            "fixed_shares",
            "cost_weight",
            "allocation_period",
            "allocator_detrend",
            "allocator_time_aware",
            "allocator_lag",
        ),
    )
    first = {arm: configs[(arm, s)] for arm, s in reversed(list(configs))}
    return results, {arm: arm_share(c) for arm, c in first.items()}, first


def _share_of_name(arm: str) -> float | None:
    if arm.startswith("fixed"):
        return float(arm.removeprefix("fixed"))
    return 0.5 if arm == "uca" else None  # EI arms: no fixed share


def histories(runs: dict[int, dict]) -> dict[int, list[dict]]:
    """Each seed's training history (:func:`~torchrl_collab.comparison.load_history`)."""
    return {seed: load_history(summary["run_dir"]) for seed, summary in sorted(runs.items())}


def last_values(history: list[dict], key: str, last: int) -> list[float]:
    """The logged ``key`` of the last ``last`` iterations that logged it.

    Examples:
        >>> last_values([{"F": 1.0}, {}, {"F": 2.0}, {"F": 3.0}], "F", 2)
        [2.0, 3.0]
    """
    return [row[key] for row in history if key in row][-last:]


def objective_values(
    history: list[dict], reward_weight: float, cost_weight: float, last: int
) -> list[float]:
    """``F = w1 J_R - w2 J_C`` of the last ``last`` iterations that fed the allocator (those
    that logged ``allocator/objective``), from their logged ``J_R`` and ``J_C``.

    Examples:
        >>> rows = [{"J_R": 10.0, "J_C": 1.0}, {"J_R": 10.0, "J_C": 2.0, "allocator/objective": 8.0}]
        >>> objective_values(rows, 1.0, 1.0, 5), objective_values(rows, 1.0, 10.0, 5)
        ([8.0], [-10.0])
    """
    rows = [r for r in history if "allocator/objective" in r and "J_R" in r and "J_C" in r]
    return [reward_weight * r["J_R"] - cost_weight * r["J_C"] for r in rows][-last:]


def weight_label(cost_weight: float) -> str:
    return f"{cost_weight:g}"


def _ei_summary(histories: dict[int, list[dict]], f_last: int, options: dict) -> dict:
    finals = [last_values(h, "share/0", f_last) for h in histories.values()]
    length = min((len(v) for v in finals), default=0)
    final = {"estimate": None, "ci_low": None, "ci_high": None}
    if length:
        matrix = np.array([v[-length:] for v in finals], dtype=float).T
        final = interval_estimates({"ei": matrix}, "share", **options)["ei"]
    return {
        "final_share": final,
        "share_history": [
            {
                "seed": s,
                "frames": [r["frames"] for r in h if "share/0" in r],
                "share": [r["share/0"] for r in h if "share/0" in r],
            }
            for s, h in histories.items()
        ],
    }


def sweep(
    results,
    shares,
    *,
    f_last: int,
    reps: int,
    confidence: float,
    seed: int,
    reward_weight: float = 1.0,
    cost_weights: tuple[float, ...] = (DEFAULT_COST_WEIGHT,),
) -> dict:
    """The sweep's table: per arm F (at every cost weight of ``cost_weights``, the first
    being the sweep's own) and the Table II figures with intervals, EI's shares, the oracle."""
    options = dict(reps=reps, confidence=confidence, seed=seed)
    order = sorted(results, key=lambda a: (shares[a] is None, shares[a] or 0.0, a))
    out = {"arms": {}, "ei": None, "ei_arms": {}, "oracle": None}
    out["objective"] = {"reward_weight": reward_weight, "cost_weights": list(cost_weights)}
    logged = {arm: histories(results[arm]) for arm in order}
    for arm in order:
        runs = [results[arm][s] for s in sorted(results[arm])]
        entry = {"share": shares[arm], "seeds": sorted(results[arm]), "trials": runs[0]["trials"]}
        for metric in METRICS:
            matrix = outcome_matrix(runs, metric)
            entry[metric] = interval_estimates({arm: matrix}, metric, **options)[arm]
        entry["F_by_cost_weight"] = {}
        for weight in cost_weights:
            values = [
                objective_values(h, reward_weight, weight, f_last) for h in logged[arm].values()
            ]
            length = min((len(v) for v in values), default=0)
            estimate = {"estimate": None, "ci_low": None, "ci_high": None}
            if length:  # [last iterations, seeds]
                f_matrix = np.array([v[-length:] for v in values], dtype=float).T
                estimate = interval_estimates({arm: f_matrix}, "F", **options)[arm]
            entry["F_by_cost_weight"][weight_label(weight)] = estimate
            if weight == cost_weights[0]:
                entry["F"], main_values = estimate, values
        entry["per_seed"] = [
            {
                "seed": s,
                **{k: results[arm][s].get(k) for k in METRICS},
                "F": float(np.mean(v)) if v else None,
                "train_time_s": results[arm][s].get("train_time_s"),
            }
            for s, v in zip(sorted(results[arm]), main_values, strict=True)
        ]
        entry["train_time_s_total"] = sum(r.get("train_time_s") or 0.0 for r in runs)
        out["arms"][arm] = entry
        if is_ei_arm(arm):
            out["ei_arms"][arm] = _ei_summary(logged[arm], f_last, options)
    out["ei"] = out["ei_arms"].get("ei")
    out["oracle"] = oracle(results, out["arms"], **options)
    out["compute"] = {
        "train_time_s_total": sum(a["train_time_s_total"] for a in out["arms"].values())
    }
    out["bootstrap"] = {"reps": reps, "confidence": confidence, "seed": seed, "f_last": f_last}
    return out


def oracle(results, arms: dict, **options) -> dict | None:
    """The best fixed split (highest arrival %, then fewest collisions, then highest F) and
    its paired differences to UCA and to EI (``other - oracle`` is what the other loses)."""
    fixed = [a for a, e in arms.items() if e["share"] is not None]
    if not fixed:
        return None

    def rank(arm):
        e = arms[arm]
        f = e["F"]["estimate"]
        return (
            e["arrival_rate"]["estimate"] or 0.0,
            -(e["collision_rate"]["estimate"] or 0.0),
            f if f is not None else -np.inf,
        )

    best = max(fixed, key=rank)
    out = {"arm": best, "share": arms[best]["share"], "by": "arrival %, collisions, F"}
    spread = [arms[a]["arrival_rate"]["estimate"] or 0.0 for a in fixed]
    out["arrival_spread"] = max(spread) - min(spread)
    for other in ("uca", *sorted(a for a in results if is_ei_arm(a))):
        if other not in results or other == best:
            continue
        seeds = sorted(set(results[best]) & set(results[other]))
        if not seeds:
            continue
        pairs = {}
        for key, metric in (("arrival", "arrival_rate"), ("no_collision", "collision_rate")):
            x = outcome_matrix([results[other][s] for s in seeds], metric)
            y = outcome_matrix([results[best][s] for s in seeds], metric)
            if metric == "collision_rate":
                x, y = 100.0 - x, 100.0 - y
            pairs[key] = paired_difference(x, y, **options)
        out[f"{other}_minus_oracle"] = {"seeds": seeds, **pairs}
    return out


def markdown(data: dict) -> str:
    weights = [weight_label(w) for w in data["objective"]["cost_weights"]]
    w1 = data["objective"]["reward_weight"]
    f_heads = " | ".join(f"F, w2 = {w}" for w in weights)
    lines = [
        f"F = w1 J_R - w2 J_C with w1 = {w1:g}, over the last iterations of each seed.",
        "",
        f"| arm | share of agent 0 | seeds | {f_heads} | Collision % | Arrival % | "
        "Straightness | Time s |",
        "|---|---|---|" + "---|" * len(weights) + "---|---|---|---|",
    ]
    for arm, e in data["arms"].items():
        share = "EI" if e["share"] is None else f"{e['share']:.2f}"
        ei = data["ei_arms"].get(arm)
        if ei and ei["final_share"]["estimate"] is not None:
            share = f"EI, final {format_interval(ei['final_share'], 2)}"
        f_cells = " | ".join(
            format_interval(e["F_by_cost_weight"][w], DIGITS["F"]) for w in weights
        )
        cells = " | ".join(format_interval(e[k], DIGITS[k]) for k in METRICS)
        lines.append(f"| {arm} | {share} | {len(e['seeds'])} | {f_cells} | {cells} |")
    best = data["oracle"]
    if best:
        lines += [
            "",
            f"Oracle (best fixed split by {best['by']}): {best['arm']}, "
            f"arrival spread over the fixed splits {best['arrival_spread']:.1f} % points.",
        ]
        for other in ("uca", *data["ei_arms"]):
            entry = best.get(f"{other}_minus_oracle")
            if entry:
                lines.append(
                    f"{other} - oracle on seeds {entry['seeds']} (paired, % points): arrival "
                    f"{format_interval(entry['arrival'])}, no collision "
                    f"{format_interval(entry['no_collision'])}."
                )
    lines += ["", f"Training time in all: {data['compute']['train_time_s_total']:.0f} s."]
    return "\n".join(lines) + "\n"


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    ours, rest, out_dir = parse_script_args(
        parser, argv, description=__doc__, check_args=check_args
    )
    try:
        results, shares, configs = collect(ours, rest, out_dir)
    except (RunMismatch, RunNotReady, FileNotFoundError, ValueError) as err:
        parser.error(str(err))
    # F of every arm at the sweep's own weights (its fixed arms'), then at each EI arm's
    fixed = [c for a, c in configs.items() if not is_ei_arm(a)] or list(configs.values())
    weights = [fixed[0].cost_weight]
    weights += sorted({c.cost_weight for c in configs.values()} - set(weights))
    data = sweep(
        results,
        shares,
        reward_weight=fixed[0].reward_weight,
        cost_weights=tuple(weights),
        f_last=ours.f_last,
        reps=ours.bootstrap_reps,
        confidence=ours.confidence,
        seed=ours.bootstrap_seed,
    )
    text = markdown(data)
    (out_dir / "split_sweep.json").write_text(json.dumps(data, indent=2) + "\n")
    (out_dir / "split_sweep.md").write_text(text)
    print(text)
    from torchrl_collab.plotting import plot_split_sweep

    any_run = next(iter(next(iter(results.values())).values()))
    plot_split_sweep(
        data, out_dir / "split_sweep.png", title=f"{any_run.get('scene', '')} split sweep"
    )
    if ours.export:
        count = export_runs(
            results,
            ours.export,
            table_dir=out_dir,
            table_files=("split_sweep.md", "split_sweep.json", "split_sweep.png"),
        )
        print(f"records of {count} runs exported to {ours.export}")
    return data


if __name__ == "__main__":
    main()
