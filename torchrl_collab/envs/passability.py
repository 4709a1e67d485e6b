"""Can the team pass a forest layout at all? A search over the team's poses.

A forest layout is a strip between two walls with round trees in it. The team in line
(two robots aligned with their rod) covers a rectangle: half-length
``link / 2 + robot_length / 2`` along its heading, half-width ``robot_width / 2``.
:func:`strip_passable` asks whether that rectangle can slide and turn from one end of
the strip to the other without coming within ``margin`` of a tree or a wall: a
breadth-first search on a grid of poses ``(x, y, heading)``, batched over layouts in
torch. A pose is free when

``dist(rectangle(x, y, theta), tree_k) >= r + margin`` for every tree, and
``|y| + a |sin theta| + b |cos theta| <= half_width - margin``,

with ``a``, ``b`` the rectangle's half extents. The heading lives on ``[0, pi)`` (the team
is symmetric end to end), the grid moves one step in one coordinate at a time, and the
steps are small enough (``dx``, ``dy`` and ``hypot(a, b) dtheta`` at most ``2 margin``) that the poses
between two free neighbours keep clear of the obstacles too: a free path on the grid is a
collision-free motion. The converse does not hold exactly (a motion may need poses between
the grid's), so the search can call a layout blocked that a finer grid would pass.
"""

from __future__ import annotations

import math

import torch


def free_poses(
    trees: torch.Tensor,
    tree_radius: float,
    half_width: float,
    xs: torch.Tensor,
    ys: torch.Tensor,
    headings: torch.Tensor,
    half_extent: tuple[float, float],
    margin: float,
) -> torch.Tensor:
    """``[B, X, Y, H]`` bool: where the rectangle of ``half_extent`` (along, across its
    heading) keeps ``margin`` from every tree (``trees`` ``[B, K, 2]``) and both walls.

    Examples:
        >>> xs, ys, th = torch.tensor([0.0, 1.0]), torch.tensor([0.0]), torch.tensor([0.0, math.pi / 2])
        >>> free = free_poses(torch.tensor([[[1.0, 0.5]]]), 0.2, 1.0, xs, ys, th, (0.5, 0.1), 0.05)
        >>> free[0, :, 0].tolist()  # at x = 1 turned across, the rectangle reaches the tree
        [[True, True], [True, False]]
    """
    a, b = half_extent
    cos, sin = headings.cos(), headings.sin()  # [H]
    dx = trees[:, :, 0, None] - xs  # [B, K, X]
    dy = trees[:, :, 1, None] - ys  # [B, K, Y]
    free = torch.empty(trees.shape[0], len(xs), len(ys), len(headings), dtype=torch.bool)
    reach = (tree_radius + margin) ** 2
    for h in range(len(headings)):  # one heading at a time keeps the [B, K, X, Y] tensors small
        c, s = cos[h], sin[h]
        u = (c * dx[..., None] + s * dy[:, :, None, :]).abs_().sub_(a).clamp_(min=0.0)
        v = (c * dy[:, :, None, :] - s * dx[..., None]).abs_().sub_(b).clamp_(min=0.0)
        clear = (u.square_() + v.square_() >= reach).all(1)  # [B, X, Y]
        walls = ys.abs() + a * s.abs() + b * c.abs() <= half_width - margin  # [Y]
        free[..., h] = clear & walls
    return free


def reachable_end(free: torch.Tensor, max_sweeps: int | None = None) -> torch.Tensor:
    """``[B]`` bool: whether a path of free poses, one grid step at a time (the heading
    wrapping round), joins the first x-slice of ``free`` ``[B, X, Y, H]`` to its last.

    Examples:
        >>> free = torch.ones(2, 4, 3, 2, dtype=torch.bool)
        >>> free[1, 2, :, :] = False  # a wall across the strip at the third x
        >>> reachable_end(free).tolist()
        [True, False]
    """
    reach = torch.zeros_like(free)
    reach[:, 0] = free[:, 0]
    limit = max_sweeps or 4 * sum(free.shape[1:])
    for sweep in range(limit):
        grown = reach.clone()
        grown[:, 1:] |= reach[:, :-1]
        grown[:, :-1] |= reach[:, 1:]
        grown[:, :, 1:] |= reach[:, :, :-1]
        grown[:, :, :-1] |= reach[:, :, 1:]
        grown |= reach.roll(1, 3) | reach.roll(-1, 3)
        grown &= free
        if sweep % 8 == 7 and (torch.equal(grown, reach) or bool(grown[:, -1].any((1, 2)).all())):
            reach = grown
            break
        reach = grown
    return reach[:, -1].any((1, 2))


def strip_passable(
    trees: torch.Tensor,
    *,
    tree_radius: float = 0.2,
    half_width: float = 1.65,
    x_range: tuple[float, float] = (-1.2, 8.0),
    half_extent: tuple[float, float] = (0.95, 0.165),
    margin: float = 0.025,
    chunk: int = 25,
) -> torch.Tensor:
    """``[B]`` bool: whether the team's rectangle can get from ``x_range[0]`` to
    ``x_range[1]`` through each layout of ``trees`` ``[B, K, 2]`` (see the module).

    The grid's steps follow from ``margin``: ``dx = dy = 2 margin`` and
    ``dtheta <= 2 margin / hypot(a, b)`` (a corner's radius), so every move of one step
    sweeps the rectangle's outline by at most ``2 margin``: each pose between two free
    neighbours is within ``margin`` of one of them, so it stays clear.
    The defaults are the forest's strip and trees and the default team in line (two
    0.70 m x 0.31 m robots and their 1.2 m rod, with the collision points' 0.01 m).

    Examples:
        >>> open_strip = torch.tensor([[[4.0, 1.4], [4.0, -1.4]]])  # 2.4 m between the trees
        >>> narrow = torch.tensor([[[4.0, 0.3], [4.0, -0.3]]])  # a 0.2 m middle, sides of 1.15 m
        >>> strip_passable(torch.cat([open_strip, narrow]), margin=0.05).tolist()
        [True, True]
        >>> wall = torch.tensor([[[4.0, y] for y in (-1.2, -0.6, 0.0, 0.6, 1.2)]])
        >>> strip_passable(wall, margin=0.05).tolist()  # five trees 0.2 m apart block it
        [False]
    """
    if not margin > 0:
        raise ValueError(f"strip_passable: margin must be > 0, got {margin}")
    step = 2 * margin
    x0, x1 = x_range
    xs = torch.arange(x0, x1 + 1e-9, step)
    ys = torch.arange(-half_width, half_width + 1e-9, step)
    n_headings = math.ceil(math.pi / (step / math.hypot(*half_extent)))
    headings = torch.arange(n_headings) * (math.pi / n_headings)
    out = []
    for part in trees.to(torch.float32).split(chunk):
        free = free_poses(part, tree_radius, half_width, xs, ys, headings, half_extent, margin)
        out.append(reachable_end(free))
    return torch.cat(out)
