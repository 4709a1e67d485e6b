"""Time to solve: wall-clock of ``recipes/gate_safe_happo.py`` from start to its printed row.

For each seed, runs the recipe as a user would (a fresh process, its defaults plus any
extra flags after ``--``), times it from launch to the moment it prints its Table II
row, and keeps that row (``summary.json``: collision %, arrival %, straightness, time,
frames, training seconds). Runs one seed after the other, so each has the machine to
itself (as far as the machine is ours).

    python benchmarks/time_to_solve.py --seeds 1 2
    python benchmarks/time_to_solve.py --seeds 1 --out docs/results/speed/time_to_solve.json \
        -- --total-frames 3000000

A seed counts as solved with 0 % collisions, >= 95 % arrival and straightness >= 0.9 on
its 100 unseen trials (the issue's bar).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "gate_safe_happo.py"


def solved(row: dict) -> bool:
    """The bar: 0 % collisions, >= 95 % arrival, straightness >= 0.9.

    >>> solved({"collision_rate": 0.0, "arrival_rate": 96.0, "straightness": 0.95})
    True
    >>> solved({"collision_rate": 1.0, "arrival_rate": 99.0, "straightness": 0.95})
    False
    """
    return (
        row["collision_rate"] == 0.0
        and row["arrival_rate"] >= 95.0
        and (row.get("straightness") or 0.0) >= 0.9
    )


def time_one(seed: int, extra: list[str], run_root: Path, recipe: Path = RECIPE) -> dict:
    """Run the recipe for ``seed``; the wall-clock to its printed row, and the row."""
    run_dir = run_root / f"seed{seed}"
    cmd = [sys.executable, str(recipe), "--seed", str(seed), "--run-dir", str(run_dir)]
    cmd += ["--no-progress", *extra]
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    printed_at, lines = None, []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("| ") and printed_at is None:
            printed_at = time.perf_counter()
    if proc.wait() != 0 or printed_at is None:
        raise RuntimeError(f"seed {seed}: {' '.join(cmd)} failed:\n{''.join(lines[-20:])}")
    summary = json.loads((run_dir / "summary.json").read_text())
    return {
        "seed": seed,
        "wall_clock_s": round(printed_at - start, 1),
        "solved": solved(summary),
        "command": " ".join(["python", "recipes/gate_safe_happo.py", *cmd[2:]]),
        **summary,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", default="", help="JSON file for the rows (default: print)")
    parser.add_argument("--run-root", default="", help="where the runs go (default: a temp dir)")
    argv = sys.argv[1:] if argv is None else argv
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = parser.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    root = Path(own.run_root or tempfile.mkdtemp(prefix="time_to_solve_"))
    rows = []
    for seed in own.seeds:
        row = time_one(seed, extra, root)
        rows.append(row)
        print(
            f"seed {seed}: {row['wall_clock_s']:.0f} s to the printed row; "
            f"coll {row['collision_rate']:.1f} % arr {row['arrival_rate']:.1f} % "
            f"straight {row.get('straightness')} time {row['time_s']:.1f} s "
            f"({'solved' if row['solved'] else 'NOT solved'})",
            flush=True,
        )
        if own.out:
            Path(own.out).parent.mkdir(parents=True, exist_ok=True)
            Path(own.out).write_text(json.dumps(rows, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    main()
