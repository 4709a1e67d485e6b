"""Train the proposed method and the four baselines on several seeds; write Table II and Fig. 2.

Every method runs through the same Trainer, env, evaluation and budget of frames
(any training flag below applies to all of them), one run directory per method and
training seed:

    python recipes/compare.py                               # 5 methods, seed 0, defaults
    python recipes/compare.py --seeds 0 1 2 3 4 --out-dir runs/compare
    python recipes/compare.py --methods safe_happo uca --seeds 0 1 --num-threads 1
    python recipes/compare.py --table-only --out-dir runs/compare   # train nothing
    python recipes/compare.py --table-only --out-dir runs/compare --export docs/results/compare

Run directories: ``OUT/<method>_s<seed>/`` (``config.json``, ``checkpoint.pt``, and
``summary.json`` with the per-trial outcomes once the run is done; see
``torchrl_collab.comparison``). A done run is never trained again and a killed one
resumes from its checkpoint, so the comparison can be stopped and started again, and
split over invocations and machines: train some methods or seeds in each (``--methods``,
``--seeds``), copy the run directories into one ``OUT``, and build the table there with
``--table-only``, which trains nothing and takes every ``<method>_s<seed>`` directory it
finds (or those of ``--methods`` / ``--seeds``; a requested run that is missing or not
done is an error, never left out). A run whose config differs from the others (or from
the flags given) is refused, naming the fields. A done run's *record* (``config.json``,
``summary.json``, ``history.json``, ``eval.json``: tens of kB, no checkpoint) is enough
for the table and the curves: ``--export DIR`` copies the records and the table to
``DIR``, e.g. to keep them under version control and add seeds to them later.

Writes, in ``--out-dir``:

- ``table2.md`` and ``table2.json``: per method, collision %, arrival %, straightness
  and time s over all seeds x trials with a 95 % stratified-bootstrap interval (rliable:
  seeds and, within each, trials resampled), beside the paper's numbers; one row per
  seed; the probability that ours (``safe_happo``) beats UCA on arrival and on
  collisions (rliable's probability of improvement) and the paired difference on the
  same evaluation seeds (TorchRL's ``paired_comparison``); the training time in all;
- ``fig2_training_curves.png``: mean episode reward and cost during training over the
  seeds, one curve per method, shaded: a 95 % bootstrap interval of the mean over seeds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from torchrl_collab.comparison import (
    METRICS,
    RunMismatch,
    RunNotReady,
    collect_runs,
    curve_band,
    export_runs,
    find_runs,
    format_interval,
    interval_estimates,
    load_history,
    load_run_config,
    outcome_matrix,
    paired_difference,
    parse_script_args,
    probability_of_improvement,
    run_dir_name,
    select_runs,
)
from torchrl_collab.training import METHODS, TrainConfig, parse_config

LABELS = {
    "mappo": "MAPPO",
    "happo": "HAPPO",
    "uca": "UCA",
    "macpo": "MACPO",
    "safe_happo": "Ours (safe HAPPO + EI allocation)",
}
#: The paper's Table II (gate, 30 trials): collision %, arrival %, straightness, time s.
PAPER = {
    "mappo": (90.0, 10.0, None, None),
    "happo": (83.3, 16.7, None, None),
    "uca": (6.7, 53.3, 0.68, 26.8),
    "macpo": (0.0, 6.7, 0.74, 32.0),
    "safe_happo": (0.0, 100.0, 0.95, 18.3),
}
#: Flags compare.py sets for every run itself.
PER_RUN_FLAGS = {"--seed": "--seeds", "--run-dir": "--out-dir", "--resume": "--out-dir"}
DIGITS = {"collision_rate": 1, "arrival_rate": 1, "straightness": 2, "time_s": 1}


def _fmt(value, digits=1):
    return "-" if value is None else f"{value:.{digits}f}"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], add_help=False, allow_abbrev=False
    )
    parser.add_argument(
        "--methods",
        nargs="+",
        default=None,
        choices=METHODS,
        help="methods to train / tabulate (default: all five; with --table-only, all found)",
    )
    parser.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        default=None,
        help="training seeds, distinct and >= 0 (default: 0; with --table-only, all found)",
    )
    parser.add_argument("--out-dir", default="runs/compare")
    parser.add_argument(
        "--table-only",
        action="store_true",
        help="train nothing: build the table from the run directories in --out-dir",
    )
    parser.add_argument(
        "--bootstrap-reps", type=int, default=2000, help="bootstrap resamples of each interval"
    )
    parser.add_argument("--confidence", type=float, default=0.95, help="coverage of the intervals")
    parser.add_argument("--bootstrap-seed", type=int, default=0, help="seed of the resampling")
    parser.add_argument(
        "--export",
        default=None,
        metavar="DIR",
        help="also copy each run's record (its JSON files, no checkpoint) and the table into DIR, "
        "where --table-only --out-dir DIR builds the same table",
    )
    return parser


def check_args(parser: argparse.ArgumentParser, ours, rest: list[str]) -> None:
    """Bad input exits with a message naming the flag."""
    if ours.seeds is not None:
        negative = [s for s in ours.seeds if s < 0]
        if negative:
            parser.error(f"--seeds must be >= 0, got {negative}")
        duplicates = sorted({s for s in ours.seeds if ours.seeds.count(s) > 1})
        if duplicates:
            parser.error(f"--seeds has duplicates: {duplicates}")
    if ours.methods is not None and len(set(ours.methods)) != len(ours.methods):
        parser.error(f"--methods has duplicates: {ours.methods}")
    if ours.bootstrap_reps < 1:
        parser.error(f"--bootstrap-reps must be >= 1, got {ours.bootstrap_reps}")
    if not 0 < ours.confidence < 1:
        parser.error(f"--confidence must be in (0, 1), got {ours.confidence}")
    for token in rest:
        flag = token.split("=", 1)[0]
        if flag in PER_RUN_FLAGS:
            parser.error(f"{flag} is set per run by compare.py: use {PER_RUN_FLAGS[flag]} instead")


def collect(ours, rest: list[str], out_dir: Path) -> dict[str, dict[int, dict]]:
    """``{method: {seed: summary}}``: trained, resumed or reused (``--table-only``: found)."""
    requested = None
    if rest or not ours.table_only:
        requested = parse_config(rest, description=__doc__, defaults=TrainConfig())
    if ours.table_only:
        found = find_runs(out_dir)
        unknown = sorted({arm for arm, _ in found} - set(METHODS))
        if unknown:
            raise RunMismatch(
                f"{out_dir} holds runs of unknown methods {unknown}; methods: {list(METHODS)}"
            )
        order = {m: i for i, m in enumerate(LABELS)}
        found = dict(sorted(found.items(), key=lambda item: (order[item[0][0]], item[0][1])))
        planned = select_runs(found, ours.methods, ours.seeds)
    else:
        methods, seeds = ours.methods or list(LABELS), ours.seeds or [0]
        planned = {(m, s): out_dir / run_dir_name(m, s) for m in methods for s in seeds}
    configs = {}
    for (method, seed), run_dir in planned.items():
        if requested is None:  # the run's own config, wherever it was trained
            configs[(method, seed)] = load_run_config(run_dir)
        else:
            configs[(method, seed)] = dataclasses.replace(
                requested, method=method, seed=seed, run_dir=str(run_dir), resume=""
            )
    return collect_runs(configs, train=not ours.table_only)


def table(
    results: dict[str, dict[int, dict]], *, reps: int, confidence: float, seed: int
) -> tuple[str, dict]:
    """Table II over seeds x trials (markdown and JSON), the per-seed rows, ours vs UCA."""
    level = f"{100 * confidence:g} %"
    methods = [m for m in LABELS if m in results]
    data = {"methods": {}, "per_seed": {}, "ours_vs_uca": None}
    estimates = {}
    for metric in METRICS:
        matrices = {
            m: outcome_matrix([results[m][s] for s in sorted(results[m])], metric) for m in methods
        }
        estimates[metric] = interval_estimates(
            matrices, metric, reps=reps, confidence=confidence, seed=seed
        )
    seeds_used = sorted({s for m in methods for s in results[m]})
    lines = [
        f"Point estimate over all training seeds x evaluation trials [{level} "
        "stratified-bootstrap interval: seeds, and trials within each seed, resampled]. "
        "Straightness is over the arrived trials; a bound is ? where some resamples have "
        "no arrival.",
        "",
        "| Method | seeds x trials | Collision % | Arrival % | Straightness | Time s | paper: "
        "coll. / arr. / straight. / time |",
        "|---|---|---|---|---|---|---|",
    ]
    total_time = 0.0
    for m in methods:
        runs = [results[m][s] for s in sorted(results[m])]
        train_times = [r.get("train_time_s") or 0.0 for r in runs]
        total_time += sum(train_times)
        row = {metric: estimates[metric][m] for metric in METRICS}
        row.update(
            label=LABELS[m],
            seeds=sorted(results[m]),
            trials=runs[0]["trials"],
            frames=runs[0].get("frames"),
            train_time_s=sum(train_times) / len(train_times),
            train_time_s_total=sum(train_times),
        )
        data["methods"][m] = row
        paper = " / ".join(_fmt(v, 2 if i == 2 else 1) for i, v in enumerate(PAPER[m]))
        cells = " | ".join(format_interval(row[k], DIGITS[k]) for k in METRICS)
        lines.append(f"| {LABELS[m]} | {len(runs)} x {row['trials']} | {cells} | {paper} |")
        data["per_seed"][m] = [
            {
                "seed": s,
                **{k: results[m][s].get(k) for k in METRICS},
                "eval_seed": results[m][s].get("eval_seed"),
                "frames": results[m][s].get("frames"),
                "train_time_s": results[m][s].get("train_time_s"),
                "run_dir": results[m][s].get("run_dir"),
            }
            for s in sorted(results[m])
        ]
    lines += [
        "",
        "Per training seed (each over its own evaluation trials):",
        "",
        "| Method | seed | Collision % | Arrival % | Straightness | Time s | frames | train s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m in methods:
        for r in data["per_seed"][m]:
            cells = " | ".join(_fmt(r[k], DIGITS[k]) for k in METRICS)
            lines.append(
                f"| {LABELS[m]} | {r['seed']} | {cells} | {r['frames']} | "
                f"{_fmt(r['train_time_s'], 0)} |"
            )
    versus = ours_vs_uca(results, reps=reps, confidence=confidence, seed=seed)
    if versus is not None:
        data["ours_vs_uca"] = versus
        paired = "paired on the same evaluation seeds" if versus["paired"] else "not paired"
        lines += [
            "",
            f"Ours against UCA on training seeds {versus['seeds']} ({level} intervals; the "
            f"difference {paired}):",
            "",
            "| | P(ours > UCA) | ours - UCA, % points |",
            "|---|---|---|",
        ]
        for key, name in (("arrival", "arrival"), ("no_collision", "no collision")):
            entry = versus[key]
            difference = entry["paired_difference"]
            lines.append(
                f"| {name} | {format_interval(entry['probability_of_improvement'], 2)} | "
                f"{format_interval(difference, 1) if difference else '-'} |"
            )
    lines += ["", f"Training time of these runs in all: {total_time:.0f} s."]
    data["seeds"] = seeds_used
    data["compute"] = {"train_time_s_total": total_time}
    data["bootstrap"] = {
        "reps": reps,
        "confidence": confidence,
        "seed": seed,
        "interval": "rliable get_interval_estimates, task_bootstrap=True, runs = trials, "
        "tasks = training seeds; percentile",
    }
    return "\n".join(lines) + "\n", data


def ours_vs_uca(results, *, reps: int, confidence: float, seed: int) -> dict | None:
    """P(ours > UCA) and the paired difference on arrival and on no-collision (``None``
    unless both were trained on some common seed)."""
    if "safe_happo" not in results or "uca" not in results:
        return None
    seeds = sorted(set(results["safe_happo"]) & set(results["uca"]))
    if not seeds:
        return None
    ours = [results["safe_happo"][s] for s in seeds]
    uca = [results["uca"][s] for s in seeds]
    # trial t of seed k starts from the same state for both when the evaluation seeds agree
    paired = all(
        a.get("eval_seed") is not None and a.get("eval_seed") == b.get("eval_seed")
        for a, b in zip(ours, uca, strict=True)
    )
    out = {"seeds": seeds, "paired": paired}
    for key, metric in (("arrival", "arrival_rate"), ("no_collision", "collision_rate")):
        x, y = outcome_matrix(ours, metric), outcome_matrix(uca, metric)
        if metric == "collision_rate":  # higher is better: the collision-free trials
            x, y = 100.0 - x, 100.0 - y
        options = dict(reps=reps, confidence=confidence, seed=seed)
        out[key] = {
            "probability_of_improvement": probability_of_improvement(x, y, **options),
            "paired_difference": paired_difference(x, y, **options) if paired else None,
        }
    return out


def curves(results: dict[str, dict[int, dict]], *, reps: int, confidence: float, seed: int):
    """Training curves per method: the mean over seeds and its bootstrap band."""
    out = {}
    for method in [m for m in LABELS if m in results]:
        histories = []
        for s in sorted(results[method]):
            histories.append(load_history(results[method][s]["run_dir"]))
        options = dict(reps=reps, confidence=confidence, seed=seed)
        reward = curve_band(histories, "episode/reward", **options)
        cost = curve_band(histories, "episode/cost", **options)
        if not reward["frames"] or cost["frames"] != reward["frames"]:
            continue
        out[LABELS[method]] = {
            "frames": reward["frames"],
            "reward": reward["mean"],
            "reward_low": reward["low"],
            "reward_high": reward["high"],
            "cost": cost["mean"],
            "cost_low": cost["low"],
            "cost_high": cost["high"],
        }
    return out


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    ours, rest, out_dir = parse_script_args(
        parser, argv, description=__doc__, check_args=check_args
    )
    try:
        results = collect(ours, rest, out_dir)
    except (RunMismatch, RunNotReady, FileNotFoundError) as err:
        parser.error(str(err))
    options = dict(reps=ours.bootstrap_reps, confidence=ours.confidence, seed=ours.bootstrap_seed)
    markdown, data = table(results, **options)
    (out_dir / "table2.md").write_text(markdown)
    (out_dir / "table2.json").write_text(json.dumps(data, indent=2) + "\n")
    print(markdown)
    mean_curves = curves(results, **options)
    if mean_curves:
        from torchrl_collab.plotting import plot_training_curves

        scene = next(iter(next(iter(results.values())).values())).get("scene", "")
        plot_training_curves(
            mean_curves,
            out_dir / "fig2_training_curves.png",
            title=f"{scene}: mean over seeds {data['seeds']} "
            f"({100 * ours.confidence:g} % interval shaded)",
        )
    if ours.export:
        count = export_runs(
            results,
            ours.export,
            table_dir=out_dir,
            table_files=("table2.md", "table2.json", "fig2_training_curves.png"),
        )
        print(f"records of {count} runs exported to {ours.export}")
    return data["methods"]


if __name__ == "__main__":
    main()
