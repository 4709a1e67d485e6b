"""Train the proposed method and the four baselines on the same seeds; write Table II and Fig. 2.

Every method runs through the same Trainer, env, evaluation and budget of frames
(any training flag below applies to all of them). Finished runs are reused and
interrupted ones resumed, so the comparison can be stopped and started again.

    python recipes/compare.py                               # 5 methods, seed 0, defaults
    python recipes/compare.py --seeds 0 1 2 --total-frames 3000000 --out-dir runs/compare

Writes, in ``--out-dir``: ``table2.md`` and ``table2.json`` (means over seeds,
beside the paper's numbers) and ``fig2_training_curves.png`` (mean episode
reward and cost during training, one curve per method).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

from torchrl_collab.training import CHECKPOINT, METHODS, TrainConfig, parse_config, train_method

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
METRICS = ("collision_rate", "arrival_rate", "straightness", "time_s")


def run_one(config: TrainConfig) -> dict:
    """Train (or reuse / resume) one run; return its summary."""
    run_dir = Path(config.run_dir)
    summary = run_dir / "summary.json"
    if summary.is_file():
        return json.loads(summary.read_text())
    if (run_dir / CHECKPOINT).is_file():
        config = dataclasses.replace(config, resume=str(run_dir))
    train_method(config)
    return json.loads(summary.read_text())


def _mean(values):
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return sum(values) / len(values) if values else None


def _fmt(value, digits=1):
    return "-" if value is None else f"{value:.{digits}f}"


def table(results: dict[str, list[dict]]) -> tuple[str, dict]:
    lines = [
        "| Method | Collision % | Arrival % | Straightness | Time s | paper: coll. / arr. / "
        "straight. / time |",
        "|---|---|---|---|---|---|",
    ]
    rows = {}
    for method, runs in results.items():
        row = {k: _mean([r.get(k) for r in runs]) for k in METRICS}
        row.update(
            seeds=len(runs),
            trials=runs[0]["trials"],
            train_time_s=_mean([r.get("train_time_s") for r in runs]),
            frames=runs[0].get("frames"),
        )
        rows[method] = row
        paper = " / ".join(_fmt(v, 2 if i == 2 else 1) for i, v in enumerate(PAPER[method]))
        lines.append(
            f"| {LABELS[method]} | {_fmt(row['collision_rate'])} | "
            f"{_fmt(row['arrival_rate'])} | {_fmt(row['straightness'], 2)} | "
            f"{_fmt(row['time_s'])} | {paper} |"
        )
    return "\n".join(lines) + "\n", rows


def curves(out_dir: Path, results: dict[str, list[dict]]) -> dict:
    """Mean training curves over seeds, from each run's checkpoint history."""
    import torch

    out = {}
    for method, runs in results.items():
        per_seed = []
        for run in runs:
            saved = torch.load(Path(run["run_dir"]) / CHECKPOINT, weights_only=False)
            per_seed.append([r for r in saved["history"] if "episode/reward" in r])
        length = min(len(h) for h in per_seed)
        if not length:
            continue
        out[LABELS[method]] = {
            key: [sum(h[i][src] for h in per_seed) / len(per_seed) for i in range(length)]
            for key, src in (
                ("frames", "frames"),
                ("reward", "episode/reward"),
                ("cost", "episode/cost"),
            )
        }
    return out


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], add_help=False)
    parser.add_argument("--methods", nargs="+", default=list(LABELS), choices=METHODS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--out-dir", default="runs/compare")
    ours, rest = parser.parse_known_args(argv)
    if "-h" in rest or "--help" in rest:
        parser.print_help()
        print("\nTraining flags shared by every method:")
    base = parse_config(rest, description=__doc__, defaults=TrainConfig())
    out_dir = Path(ours.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    results: dict[str, list[dict]] = {}
    for method in ours.methods:
        for seed in ours.seeds:
            run_dir = out_dir / f"{method}_s{seed}"
            config = dataclasses.replace(
                base, method=method, seed=seed, run_dir=str(run_dir), resume=""
            )
            summary = run_one(config)
            summary["run_dir"] = str(run_dir)
            results.setdefault(method, []).append(summary)
            print(f"{LABELS[method]} seed {seed}: {json.dumps(summary)}", flush=True)

    markdown, rows = table(results)
    (out_dir / "table2.md").write_text(markdown)
    (out_dir / "table2.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(markdown)
    mean_curves = curves(out_dir, results)
    if mean_curves:
        from torchrl_collab.plotting import plot_training_curves

        plot_training_curves(
            mean_curves,
            out_dir / "fig2_training_curves.png",
            title=f"{base.scene}: mean over seeds {ours.seeds}",
        )
    return rows


if __name__ == "__main__":
    main()
