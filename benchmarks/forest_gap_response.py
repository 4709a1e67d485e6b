"""Does a forest policy steer for the gaps? The payload's lateral position at each tree column
against the centre of that column's middle gap, over unseen layouts.

Each forest column holds two trees, one in the lower and one in the upper half of the
strip (``torchrl_collab.envs.scenes.forest``), so the middle gap is centred at
``g = (y_lower + y_upper) / 2``. Where the payload crosses the column's x it is at some
``y``; over trials and columns the least-squares slope of ``y`` on ``g`` is 0 for a
team that ignores the trees (it drives down the centre line whatever the layout) and 1
for one that threads the middle gap through its centre. The script prints the
evaluation row, the slope and the correlation.

It also splits the contacts by column and by the free width of that column's middle gap
(between the two trees' surfaces): per bin, how many trials had that layout and in how
many of them the team touched one of that column's trees (``by_gap``). A policy that
only ever threads the middle gap collides where that gap is narrower than the team.
And it splits the collided trials by the rod's heading at the start (``by_start_heading``:
side by side, diagonal, in line), and the trials that ran out of time by the middle gap of
the column they stopped before (``stalls_by_gap``); and, for the columns whose middle
gap is under 0.6 m free, whether the team went through the middle, through a side gap
or stopped before them (``narrow_column_passes``), and the trials' outcomes by their
layout's narrowest middle gap (``outcomes_by_narrowest_gap``: where a layout needs a side
gap, as the team cannot thread one under about 0.4 m). ``opposing_by_outcome`` gives the
mean share of control steps in which the robots' commands opposed along the link (the
paper's ``c_m``) over the trials that arrived, collided and ran out of time: a team that
stalls in a tug of war along the rod shows it there.

Usage::

    python benchmarks/forest_gap_response.py --checkpoint runs/forest_s0/checkpoint.pt
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from torchrl_collab.envs import make_team
from torchrl_collab.envs.scenes import NARROW_GAP
from torchrl_collab.evaluation import EvaluationResult, evaluate
from torchrl_collab.training import load_checkpoint_policy, sensing_kwargs


def gap_response(result: EvaluationResult) -> dict:
    """Slope and correlation of the payload's y at each column on the middle gap's centre.

    Examples:
        >>> from types import SimpleNamespace
        >>> import torch
        >>> layout = torch.tensor([[[1.0, -0.5], [1.0, 0.9]]])  # one column, gap centre 0.2
        >>> paths = torch.tensor([[[0.0, 0.0], [2.0, 0.2]]])  # crosses x = 1 at y = 0.2
        >>> response = gap_response(SimpleNamespace(obstacle_layout=layout, payload_paths=paths))
        >>> response["pairs"], round(response["mean_abs_miss_m"], 3)
        (1, 0.0)
    """
    layout, paths = result.obstacle_layout, result.payload_paths  # [T, 2 C, 2], [T, S, 2]
    if layout is None or layout.shape[1] % 2:
        raise ValueError("gap_response needs a forest evaluation (trees in columns of two)")
    ys, centres = [], []
    for c in range(layout.shape[1] // 2):
        lower, upper = layout[:, 2 * c], layout[:, 2 * c + 1]
        past = paths[..., 0] >= lower[:, :1]  # [T, S]: the path has reached the column's x
        crossed = past.any(1)
        first = past.float().argmax(1)
        y = paths[torch.arange(len(paths)), first, 1]
        ys.append(y[crossed])
        centres.append(((lower[:, 1] + upper[:, 1]) / 2)[crossed])
    y, g = torch.cat(ys).double(), torch.cat(centres).double()
    out = {"pairs": len(y), "mean_abs_miss_m": (y - g).abs().mean().item()}
    if len(y) > 1 and g.var() > 0:
        cov = torch.cov(torch.stack([y, g]))
        out["slope"] = (cov[0, 1] / cov[1, 1]).item()
        out["correlation"] = (cov[0, 1] / (cov[0, 0] * cov[1, 1]).sqrt()).item()
    return out


#: Bin edges of a middle gap's free width, m (the team is 0.31 m wide when in line).
GAP_EDGES = (0.0, 0.6, 0.9, 1.2, math.inf)


def contacts_by_gap(result, edges: tuple[float, ...] = GAP_EDGES) -> list[dict]:
    """Per column and middle-gap width bin: ``trials`` with such a gap, and ``touched``,
    those in which a contact event was on one of that column's two trees.

    The free width of column ``c``'s middle gap is ``y_upper - y_lower - 2 r`` (``r``:
    the scene's ``tree_radius``); tree ``k`` of the layout stands in column ``k // 2``.

    Examples:
        >>> from types import SimpleNamespace
        >>> import torch
        >>> layout = torch.tensor([[[1.0, -0.3], [1.0, 0.3]], [[1.0, -0.9], [1.0, 0.9]]])
        >>> labels = ("wall", "tree0", "tree1")
        >>> atlas = SimpleNamespace(trial=torch.tensor([0, 1]), obstacle=torch.tensor([2, 0]),
        ...                         obstacle_labels=labels)
        >>> scene = SimpleNamespace(extras={"tree_radius": 0.2})
        >>> rows = contacts_by_gap(SimpleNamespace(obstacle_layout=layout, contacts=atlas,
        ...                                        scene_spec=scene))
        >>> [(r["gap_m"], r["trials"], r["touched"]) for r in rows if r["trials"]]
        [((0.0, 0.6), 1, 1), ((1.2, None), 1, 0)]
    """
    layout, atlas = result.obstacle_layout, result.contacts
    if layout is None or layout.shape[1] % 2 or atlas is None:
        raise ValueError("contacts_by_gap needs a forest evaluation with contacts=True")
    radius = result.scene_spec.extras["tree_radius"]
    trials, columns = layout.shape[0], layout.shape[1] // 2
    first_tree = list(atlas.obstacle_labels).index("tree0")
    on_tree = atlas.obstacle >= first_tree
    touched = torch.zeros(trials, columns, dtype=torch.bool)
    column = (atlas.obstacle[on_tree] - first_tree) // 2
    touched[atlas.trial[on_tree], column] = True
    gap = layout[:, 1::2, 1] - layout[:, 0::2, 1] - 2 * radius  # [T, C]
    rows = []
    for c in range(columns):
        for low, high in zip(edges[:-1], edges[1:], strict=True):
            inside = (gap[:, c] >= low) & (gap[:, c] < high)
            rows.append(
                {
                    "column": c,
                    "gap_m": (low, high if math.isfinite(high) else None),  # None: no bound
                    "trials": int(inside.sum()),
                    "touched": int((touched[:, c] & inside).sum()),
                }
            )
    return rows


def stalls_by_gap(result, edges: tuple[float, ...] = GAP_EDGES) -> list[dict]:
    """Where the trials that neither arrived nor collided (they ran out of time) stopped:
    per bin of the free width of the middle gap of the column ahead of them (the first
    column whose x their payload never reached), ``stalled`` trials and the mean
    ``distance_m`` from the payload's last position to that column's x.

    A trial that passed every column and still ran out of time is counted under
    ``gap_m = None``.

    Examples:
        >>> from types import SimpleNamespace
        >>> import torch
        >>> layout = torch.tensor([[[1.0, -0.3], [1.0, 0.3]], [[1.0, -0.9], [1.0, 0.9]]])
        >>> paths = torch.tensor([[[-1.0, 0.0], [-0.5, 0.0]], [[-1.0, 0.0], [2.0, 0.0]]])
        >>> result = SimpleNamespace(obstacle_layout=layout, payload_paths=paths,
        ...     scene_spec=SimpleNamespace(extras={"tree_radius": 0.2}),
        ...     outcomes=lambda: {"collided": [False, False], "arrived": [False, True]})
        >>> [(r["gap_m"], r["stalled"], r["distance_m"]) for r in stalls_by_gap(result)
        ...  if r["stalled"]]
        [((0.0, 0.6), 1, 1.5)]
    """
    layout, paths = result.obstacle_layout, result.payload_paths  # [T, 2 C, 2], [T, S, 2]
    if layout is None or layout.shape[1] % 2:
        raise ValueError("stalls_by_gap needs a forest evaluation (trees in columns of two)")
    outcome = result.outcomes()
    collided = torch.tensor(outcome["collided"], dtype=torch.bool)
    arrived = torch.tensor(outcome["arrived"], dtype=torch.bool)
    stalled = ~collided & ~arrived
    radius = result.scene_spec.extras["tree_radius"]
    column_x = layout[:, 0::2, 0]  # [T, C]
    gap = layout[:, 1::2, 1] - layout[:, 0::2, 1] - 2 * radius  # [T, C]
    reached = paths[..., 0].amax(1, keepdim=True) >= column_x  # [T, C]
    ahead = (~reached).float().argmax(1)  # the first column not reached
    passed_all = reached.all(1)
    ids = torch.arange(len(layout))
    gap_ahead, x_ahead = gap[ids, ahead], column_x[ids, ahead]
    distance = x_ahead - paths[:, -1, 0]
    rows = []
    for low, high in zip(edges[:-1], edges[1:], strict=True):
        inside = stalled & ~passed_all & (gap_ahead >= low) & (gap_ahead < high)
        rows.append(
            {
                "gap_m": (low, high if math.isfinite(high) else None),
                "stalled": int(inside.sum()),
                "distance_m": round(distance[inside].mean().item(), 3) if inside.any() else None,
            }
        )
    rows.append({"gap_m": None, "stalled": int((stalled & passed_all).sum()), "distance_m": None})
    return rows


def narrow_column_passes(result, narrow: float = NARROW_GAP) -> dict[str, int]:
    """How the team met each column whose middle gap is under ``narrow`` m free (a side
    gap is then over 1 m wide): ``middle`` (its payload crossed the column's x between
    the two trees), ``side`` (beside one of them) or ``stopped`` (never reached the
    column's x); ``*_collided`` counts those of each kind whose trial collided.

    Examples:
        >>> from types import SimpleNamespace
        >>> import torch
        >>> layout = torch.tensor([[[1.0, -0.3], [1.0, 0.3]]] * 3)  # a 0.2 m middle gap
        >>> paths = torch.tensor([[[0.0, 0.0], [2.0, 0.0]], [[0.0, 0.0], [2.0, 1.0]],
        ...                       [[0.0, 0.0], [0.5, 0.0]]])
        >>> result = SimpleNamespace(obstacle_layout=layout, payload_paths=paths,
        ...     scene_spec=SimpleNamespace(extras={"tree_radius": 0.2}),
        ...     outcomes=lambda: {"collided": [True, False, False]})
        >>> narrow_column_passes(result)
        {'middle': 1, 'side': 1, 'stopped': 1, 'middle_collided': 1, 'side_collided': 0, 'stopped_collided': 0}
    """
    layout, paths = result.obstacle_layout, result.payload_paths  # [T, 2 C, 2], [T, S, 2]
    if layout is None or layout.shape[1] % 2:
        raise ValueError("narrow_column_passes needs a forest evaluation (trees in columns of two)")
    collided = torch.tensor(result.outcomes()["collided"], dtype=torch.bool)
    radius = result.scene_spec.extras["tree_radius"]
    lower, upper = layout[:, 0::2], layout[:, 1::2]  # [T, C, 2]
    is_narrow = upper[..., 1] - lower[..., 1] - 2 * radius < narrow  # [T, C]
    past = paths[:, None, :, 0] >= lower[..., :1]  # [T, C, S]: reached the column's x
    reached = past.any(-1)
    first = past.float().argmax(-1)  # [T, C]
    y = paths[..., 1].gather(1, first)  # [T, C]: the payload's y where it reached it
    between = (lower[..., 1] < y) & (y < upper[..., 1])
    kinds = {"middle": reached & between, "side": reached & ~between, "stopped": ~reached}
    counts = {k: int((is_narrow & m).sum()) for k, m in kinds.items()}
    hit = is_narrow & collided[:, None]
    counts.update({f"{k}_collided": int((hit & m).sum()) for k, m in kinds.items()})
    return counts


#: Bins of a trial's narrowest middle gap (m free): the team (0.31 m wide) cannot thread one
#: under about 0.4 m, so those layouts need a side gap.
NARROWEST_EDGES = (0.0, 0.3, 0.4, 0.5, 0.6, 0.9, math.inf)


def outcomes_by_narrowest_gap(result, edges: tuple[float, ...] = NARROWEST_EDGES) -> list[dict]:
    """The trials' outcomes by the free width of their layout's narrowest middle gap
    (``min`` over the columns of ``y_upper - y_lower - 2 r``): per bin, ``trials``,
    ``arrived``, ``collided`` and ``stalled`` (neither: they ran out of time).

    Examples:
        >>> from types import SimpleNamespace
        >>> import torch
        >>> narrow = [[1.0, -0.3], [1.0, 0.3], [3.0, -0.9], [3.0, 0.9]]  # 0.2 and 1.4 m free
        >>> wide = [[1.0, -0.9], [1.0, 0.9], [3.0, -0.9], [3.0, 0.9]]
        >>> result = SimpleNamespace(obstacle_layout=torch.tensor([narrow, wide, wide]),
        ...     scene_spec=SimpleNamespace(extras={"tree_radius": 0.2}),
        ...     outcomes=lambda: {"collided": [True, False, False], "arrived": [False, True, False]})
        >>> [(r["gap_m"], r["trials"], r["arrived"], r["collided"], r["stalled"])
        ...  for r in outcomes_by_narrowest_gap(result) if r["trials"]]
        [((0.0, 0.3), 1, 0, 1, 0), ((0.9, None), 2, 1, 0, 1)]
    """
    layout = result.obstacle_layout  # [T, 2 C, 2]
    if layout is None or layout.shape[1] % 2:
        raise ValueError(
            "outcomes_by_narrowest_gap needs a forest evaluation (trees in columns of two)"
        )
    outcome = result.outcomes()
    collided = torch.tensor(outcome["collided"], dtype=torch.bool)
    arrived = torch.tensor(outcome["arrived"], dtype=torch.bool)
    radius = result.scene_spec.extras["tree_radius"]
    narrowest = (layout[:, 1::2, 1] - layout[:, 0::2, 1] - 2 * radius).amin(1)  # [T]
    rows = []
    for low, high in zip(edges[:-1], edges[1:], strict=True):
        inside = (narrowest >= low) & (narrowest < high)
        rows.append(
            {
                "gap_m": (low, high if math.isfinite(high) else None),
                "trials": int(inside.sum()),
                "arrived": int((inside & arrived).sum()),
                "collided": int((inside & collided).sum()),
                "stalled": int((inside & ~arrived & ~collided).sum()),
            }
        )
    return rows


def opposing_by_outcome(result) -> dict[str, float | None]:
    """Mean ``opposing_share`` (steps with ``c_m``'s indicator up, per trial) over the trials
    that ``arrived``, ``collided`` and ``stalled`` (neither: they ran out of time); ``None``
    for an outcome no trial had.

    Examples:
        >>> from types import SimpleNamespace
        >>> result = SimpleNamespace(outcomes=lambda: {"collided": [False, True, False],
        ...     "arrived": [True, False, False], "opposing_share": [0.1, 0.2, 0.8]})
        >>> opposing_by_outcome(result)
        {'arrived': 0.1, 'collided': 0.2, 'stalled': 0.8}
    """
    outcome = result.outcomes()
    share = torch.tensor(outcome["opposing_share"], dtype=torch.float64)
    collided = torch.tensor(outcome["collided"], dtype=torch.bool)
    arrived = torch.tensor(outcome["arrived"], dtype=torch.bool)
    groups = {"arrived": arrived, "collided": collided, "stalled": ~arrived & ~collided}
    return {
        name: round(share[mask].mean().item(), 4) if mask.any() else None
        for name, mask in groups.items()
    }


def collisions_by_start_heading(result, edges: tuple[float, ...] = (0.0, 0.33, 0.66, 1.0)):
    """Trials and collided trials per bin of ``|cos|`` of the rod's start heading (robot 0
    to robot 1): near 0 the team starts side by side, near 1 in line along the strip.

    Examples:
        >>> from types import SimpleNamespace
        >>> import torch
        >>> robots = torch.tensor([[[[0.0, 0.0], [0.0, 1.2]]], [[[0.0, 0.0], [1.2, 0.0]]]])
        >>> result = SimpleNamespace(robot_paths=robots,
        ...                          outcomes=lambda: {"collided": [True, False]})
        >>> [(r["trials"], r["collided"]) for r in collisions_by_start_heading(result)]
        [(1, 1), (0, 0), (1, 0)]
    """
    start = result.robot_paths[:, 0]  # [T, n, 2]
    rod = start[:, 1] - start[:, 0]
    along = (rod[:, 0] / rod.norm(dim=-1)).abs()
    collided = torch.tensor(result.outcomes()["collided"], dtype=torch.bool)
    rows = []
    for k, (low, high) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
        last = k == len(edges) - 2  # the last bin holds its upper edge (|cos| = 1)
        inside = (along >= low) & ((along <= high) if last else (along < high))
        rows.append(
            {
                "abs_cos_heading": (low, high),
                "trials": int(inside.sum()),
                "collided": int((collided & inside).sum()),
            }
        )
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--seed", type=int, default=None, help="default: the config's")
    parser.add_argument("--num-threads", type=int, default=1)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if args.trials < 2:
        parser.error(f"--trials must be >= 2, got {args.trials}")
    if not Path(args.checkpoint).is_file():
        parser.error(f"--checkpoint: no such file {args.checkpoint!r}")
    policy, config = load_checkpoint_policy(args.checkpoint)
    if config.scene != "forest":
        parser.error(f"--checkpoint: trained on {config.scene!r}, not the forest")
    result = evaluate(
        policy,
        scene="forest",
        trials=args.trials,
        seed=config.evaluation_seed if args.seed is None else args.seed,
        env_kwargs={
            "num_threads": args.num_threads,
            "team": make_team(config.team),
            **sensing_kwargs(config),
        },
        contacts=True,
    )
    by_gap = contacts_by_gap(result)
    by_heading = collisions_by_start_heading(result)
    stalls = stalls_by_gap(result)
    opposing = opposing_by_outcome(result)
    narrow = narrow_column_passes(result)
    by_narrowest = outcomes_by_narrowest_gap(result)
    row = {
        **result.row(),
        **gap_response(result),
        "by_gap": by_gap,
        "by_start_heading": by_heading,
        "stalls_by_gap": stalls,
        "opposing_by_outcome": opposing,
        "narrow_column_passes": narrow,
        "outcomes_by_narrowest_gap": by_narrowest,
        "checkpoint": args.checkpoint,
    }
    print(result.markdown(config.method))
    print("| column | middle gap m | trials | touched that column |\n|---|---|---|---|")
    for r in by_gap:
        low, high = r["gap_m"]
        shown = f"{low:g}-{high:g}" if high is not None else f">= {low:g}"
        print(f"| {r['column']} | {shown} | {r['trials']} | {r['touched']} |")
    print("| abs cos of the start heading | trials | collided |\n|---|---|---|")
    for r in by_heading:
        low, high = r["abs_cos_heading"]
        print(f"| {low:g}-{high:g} | {r['trials']} | {r['collided']} |")
    print("| middle gap ahead m | stalled (ran out of time) | mean distance to it m |")
    print("|---|---|---|")
    for r in stalls:
        if r["gap_m"] is None:
            shown = "past every column"
        else:
            low, high = r["gap_m"]
            shown = f"{low:g}-{high:g}" if high is not None else f">= {low:g}"
        print(f"| {shown} | {r['stalled']} | {r['distance_m']} |")
    print("share of steps with opposed commands (c_m), by outcome:", opposing)
    print("columns with a middle gap under 0.6 m, how the team met them:", narrow)
    print("| narrowest middle gap m | trials | arrived | collided | ran out of time |")
    print("|---|---|---|---|---|")
    for r in by_narrowest:
        low, high = r["gap_m"]
        shown = f"{low:g}-{high:g}" if high is not None else f">= {low:g}"
        print(f"| {shown} | {r['trials']} | {r['arrived']} | {r['collided']} | {r['stalled']} |")
    print(json.dumps(row))
    if args.json:
        Path(args.json).write_text(json.dumps(row, indent=1))
    return row


if __name__ == "__main__":
    main()
