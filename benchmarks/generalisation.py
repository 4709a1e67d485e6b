"""The generalisation table: a policy evaluated on held-out variants of its scene family.

Each row of ``torchrl_collab.generalisation.HELD_OUT[family]`` is evaluated with
``--trials`` unseen trials (each trial of a family row its own draw of the dimensions),
and marked *inside* or *outside* the ranges the checkpoint was trained on. The same
table for a policy trained on one fixed scene shows what sensing and randomisation buy.

Usage::

    python benchmarks/generalisation.py --checkpoint runs/gate_family_rays24_s0/checkpoint.pt \\
        --json docs/results/generalisation/gate_family_rays24_s0.json

Writes the rows (the Table II figures of each variant, its coverage, the evaluation seed ``eval_seed``)
as JSON and prints them as a markdown table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from torchrl_collab.envs import make_team
from torchrl_collab.evaluation import evaluate
from torchrl_collab.generalisation import HELD_OUT, training_coverage
from torchrl_collab.training import load_checkpoint_policy, sensing_kwargs


def family_of(scene: str) -> str:
    """The :data:`HELD_OUT` family a training scene belongs to (``gate_narrow``: ``gate``).

    Examples:
        >>> family_of("gate_narrow"), family_of("corridor")
        ('gate', 'corridor')
        >>> family_of("forest")
        Traceback (most recent call last):
        ...
        ValueError: no held-out variants for scene 'forest': one of ['corridor', 'gate']
    """
    family = "gate" if scene.startswith("gate") else scene
    if family not in HELD_OUT:
        raise ValueError(f"no held-out variants for scene {scene!r}: one of {sorted(HELD_OUT)}")
    return family


def markdown(rows: list[dict]) -> str:
    """The rows as a markdown table."""
    lines = [
        "| variant | vs training ranges | collision % | arrival % | straightness | time s |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        straight = row["straightness"]
        shown = "-" if straight is None else f"{straight:.2f}"  # None: no trial arrived
        lines.append(
            f"| {row['variant']} | {row['coverage']} | {row['collision_rate']:.0f} | "
            f"{row['arrival_rate']:.0f} | {shown} | {row['time_s']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a recipe's checkpoint.pt")
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--seed", type=int, default=None, help="default: the config's (unseen)")
    parser.add_argument("--num-threads", type=int, default=1, help="MuJoCo threads")
    parser.add_argument("--json", default=None, help="write the rows here")
    args = parser.parse_args(argv)
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    if args.num_threads < 1:
        parser.error(f"--num-threads must be >= 1, got {args.num_threads}")
    if not Path(args.checkpoint).is_file():
        parser.error(f"--checkpoint: no such file {args.checkpoint!r}")
    if args.json and not Path(args.json).parent.is_dir():
        parser.error(f"--json: no directory {str(Path(args.json).parent)!r}")
    policy, config = load_checkpoint_policy(args.checkpoint)
    try:
        family = family_of(config.scene)
    except ValueError as err:
        parser.error(f"--checkpoint: {err}")
    seed = config.evaluation_seed if args.seed is None else args.seed
    rows = []
    for variant in HELD_OUT[family]:
        start = time.perf_counter()
        result = evaluate(
            policy,
            scene=variant.build(),
            trials=args.trials,
            seed=seed,
            env_kwargs={
                "num_threads": args.num_threads,
                "team": make_team(config.team),
                **sensing_kwargs(config),
            },
        )
        rows.append(
            {
                "variant": variant.name,
                "coverage": training_coverage(variant, config),
                "dims": {k: list(v) for k, v in variant.ranges().items()},
                "family": variant.family,
                **result.row(),
                "eval_s": round(time.perf_counter() - start, 1),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    print(markdown(rows))
    if args.json:
        Path(args.json).write_text(
            json.dumps({"checkpoint": args.checkpoint, "rows": rows}, indent=1)
        )
    return rows


if __name__ == "__main__":
    main()
