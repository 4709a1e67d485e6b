"""Which forest layouts can the team pass at all? And which of those do the policies fail?

Draws the layouts of an evaluation (``--trials`` and ``--seed`` as in
``recipes/evaluate.py``: the same ``make_env`` seed gives the same trees) and asks of each
whether the team in line, a 1.9 m x 0.33 m rectangle (two 0.70 m robots and their 1.2 m
rod), can get through without coming within ``--margin`` of a tree or a wall
(``torchrl_collab.envs.passability.strip_passable``: a search over the team's poses
``(x, y, heading)``). It prints the share of passable layouts by the layout's narrowest
middle gap, and, given evaluation rows of policies on the same trials (``--rows``, the
JSON that ``recipes/evaluate.py --trials N --seed S --json`` writes, with its per-trial
``outcomes``), how each policy did on the passable and on the blocked layouts. With
``--expert`` it also evaluates ``torchrl_collab.experts.ForestPathExpert`` (the search's
motion through each layout, tracked by a feedback law) on the same trials: the row of a team
that knows the way.

Usage::

    python benchmarks/forest_passability.py --trials 500 --seed 60000 \
        --rows docs/results/forest/*_eval500_s60000.json
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from torchrl_collab.envs import make_env
from torchrl_collab.envs.passability import strip_passable

#: Bin edges of a layout's narrowest middle gap (free width, m), as in forest_gap_response.py.
NARROWEST_EDGES = (0.0, 0.3, 0.4, 0.5, 0.6, 0.9, math.inf)


def narrowest_middle_gap(trees: torch.Tensor, tree_radius: float = 0.2) -> torch.Tensor:
    """``[B]``: the smallest free width between a column's two trees, over the columns.

    Examples:
        >>> narrowest_middle_gap(torch.tensor([[[1.0, -0.5], [1.0, 0.5], [3.0, -1.0], [3.0, 0.2]]]))
        tensor([0.6000])
    """
    y = trees[..., 1].reshape(trees.shape[0], -1, 2)
    return ((y[..., 1] - y[..., 0]).abs() - 2 * tree_radius).min(-1).values


def by_narrowest(passable: torch.Tensor, narrowest: torch.Tensor, edges=NARROWEST_EDGES) -> list:
    """Per bin of the narrowest middle gap: trials and passable layouts.

    Examples:
        >>> by_narrowest(torch.tensor([True, False, True]), torch.tensor([0.2, 0.25, 1.0]),
        ...              edges=(0.0, 0.3, math.inf))
        [{'gap_m': [0.0, 0.3], 'trials': 2, 'passable': 1}, {'gap_m': [0.3, None], 'trials': 1, 'passable': 1}]
    """
    rows = []
    for low, high in zip(edges[:-1], edges[1:], strict=True):
        inside = (narrowest >= low) & (narrowest < high)
        rows.append(
            {
                "gap_m": [low, high if math.isfinite(high) else None],
                "trials": int(inside.sum()),
                "passable": int((inside & passable).sum()),
            }
        )
    return rows


def policy_on_passable(passable: torch.Tensor, outcomes: dict) -> dict:
    """A policy's arrivals and collisions on the passable and on the blocked layouts
    (``outcomes``: an evaluation row's per-trial ``arrived`` and ``collided``).

    Examples:
        >>> policy_on_passable(torch.tensor([True, True, False]),
        ...                    {"arrived": [True, False, False], "collided": [False, True, True]})
        {'passable': {'trials': 2, 'arrived': 1, 'collided': 1}, 'blocked': {'trials': 1, 'arrived': 0, 'collided': 1}}
    """
    arrived = torch.tensor(outcomes["arrived"], dtype=torch.bool)
    collided = torch.tensor(outcomes["collided"], dtype=torch.bool)
    if len(arrived) != len(passable):
        raise ValueError(
            f"an evaluation row of {len(arrived)} trials against {len(passable)} layouts"
        )
    success = arrived & ~collided
    out = {}
    for name, mask in (("passable", passable), ("blocked", ~passable)):
        out[name] = {
            "trials": int(mask.sum()),
            "arrived": int((mask & success).sum()),
            "collided": int((mask & collided).sum()),
        }
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=500)
    parser.add_argument("--seed", type=int, default=60000)
    parser.add_argument(
        "--margin",
        type=float,
        nargs="+",
        default=[0.025],
        help="clearance (m) the team keeps from trees and walls; one search per margin",
    )
    parser.add_argument("--rows", nargs="*", default=[], help="evaluation rows on these trials")
    parser.add_argument("--expert", action="store_true", help="also evaluate ForestPathExpert")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    if any(not m > 0 for m in args.margin):
        parser.error(f"--margin must be > 0, got {args.margin}")
    env = make_env("forest", num_envs=args.trials, seed=args.seed, range_rays=0, num_threads=1)
    env.reset()
    trees = env.base_env.obstacle_layout
    narrowest = narrowest_middle_gap(trees)
    out = {"trials": args.trials, "seed": args.seed, "margins": {}}
    for margin in args.margin:
        start = time.perf_counter()
        passable = strip_passable(trees, margin=margin)
        seconds = time.perf_counter() - start
        entry = {
            "passable": int(passable.sum()),
            "seconds": round(seconds, 1),
            "by_narrowest_gap": by_narrowest(passable, narrowest),
            "per_trial": passable.tolist(),
            "policies": {},
        }
        print(
            f"margin {margin:g} m: {entry['passable']} of {args.trials} layouts passable "
            f"({seconds:.0f} s)"
        )
        print("| narrowest middle gap m | trials | passable |\n|---|---|---|")
        for r in entry["by_narrowest_gap"]:
            low, high = r["gap_m"]
            shown = f"{low:g}-{high:g}" if high is not None else f">= {low:g}"
            print(f"| {shown} | {r['trials']} | {r['passable']} |")
        if args.rows:
            print(
                "| policy row | arrived / passable | collided on passable | "
                "arrived / blocked | collided on blocked |\n|---|---|---|---|---|"
            )
        for path in args.rows:
            row = json.loads(Path(path).read_text())
            split = policy_on_passable(passable, row["outcomes"])
            entry["policies"][Path(path).name] = split
            p, b = split["passable"], split["blocked"]
            print(
                f"| {Path(path).name} | {p['arrived']} / {p['trials']} | {p['collided']} | "
                f"{b['arrived']} / {b['trials']} | {b['collided']} |"
            )
        out["margins"][str(margin)] = entry
    if args.expert:
        from torchrl_collab.evaluation import evaluate
        from torchrl_collab.experts import ForestPathExpert

        start = time.perf_counter()
        result = evaluate(
            None,
            scene="forest",
            trials=args.trials,
            seed=args.seed,
            make_policy=ForestPathExpert,
            env_kwargs={"range_rays": 0, "num_threads": 1},
        )
        out["expert"] = {**result.row(), "seconds": round(time.perf_counter() - start, 1)}
        out["expert_outcomes"] = result.outcomes()
        print(result.markdown("ForestPathExpert (planner and tracker)"))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
