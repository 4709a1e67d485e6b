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
    for sweep in range(max_sweeps or 4 * sum(free.shape[1:])):
        grown = _grow(reach, free)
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
    xs, ys, headings = (g.float() for g in _pose_grid(half_width, x_range, half_extent, margin))
    out = []
    for part in trees.to(torch.float32).split(chunk):
        free = free_poses(part, tree_radius, half_width, xs, ys, headings, half_extent, margin)
        out.append(reachable_end(free))
    return torch.cat(out)


def _pose_grid(half_width, x_range, half_extent, margin) -> tuple[torch.Tensor, ...]:
    """The search's grid, float64: ``x`` and ``y`` every ``2 margin`` m, headings on
    ``[0, pi)`` at most ``2 margin / hypot(a, b)`` rad apart."""
    step = 2 * margin
    xs = torch.arange(x_range[0], x_range[1] + 1e-9, step, dtype=torch.float64)
    ys = torch.arange(-half_width, half_width + 1e-9, step, dtype=torch.float64)
    n_headings = math.ceil(math.pi / (step / math.hypot(*half_extent)))
    return xs, ys, torch.arange(n_headings, dtype=torch.float64) * (math.pi / n_headings)


def _grow(reach: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """``reach`` and its free neighbours one grid step away (the heading wrapping round)."""
    grown = reach.clone()
    grown[:, 1:] |= reach[:, :-1]
    grown[:, :-1] |= reach[:, 1:]
    grown[:, :, 1:] |= reach[:, :, :-1]
    grown[:, :, :-1] |= reach[:, :, 1:]
    grown |= reach.roll(1, 3) | reach.roll(-1, 3)
    return grown & free


def search_distances(free: torch.Tensor, max_sweeps: int | None = None) -> torch.Tensor:
    """``[B, X, Y, H]`` int32: the number of grid steps from the first x-slice of ``free``
    to each free pose (-1 where none reaches), by the sweeps of :func:`reachable_end`, which
    stop once every layout reaches its last x-slice (or nothing grows).

    Examples:
        >>> free = torch.ones(1, 3, 2, 1, dtype=torch.bool)
        >>> free[0, 1, 0] = False  # a tree at the middle x, bottom row
        >>> search_distances(free)[0, :, :, 0].tolist()  # stops once the last x is reached
        [[0, 0], [-1, 1], [-1, 2]]
    """
    reach = torch.zeros_like(free)
    reach[:, 0] = free[:, 0]
    dist = torch.full(free.shape, -1, dtype=torch.int32)
    dist[:, 0][free[:, 0]] = 0
    for sweep in range(max_sweeps or 4 * sum(free.shape[1:])):
        grown = _grow(reach, free)
        new = grown & ~reach
        if not bool(new.any()):
            break
        dist[new] = sweep + 1
        reach = grown
        if bool(reach[:, -1].any((1, 2)).all()):
            break
    return dist


def backtrack(dist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The shortest grid path of each layout, from the first x-slice to the nearest pose of
    the last: ``cells`` ``[B, L, 3]`` (x, y, heading indices, start first, padded with the
    end) and ``length`` ``[B]`` (0 where the end is not reached), from ``dist``
    (:func:`search_distances`). Each step goes to a neighbour one step nearer the start.

    Examples:
        >>> free = torch.ones(1, 3, 2, 1, dtype=torch.bool)
        >>> free[0, 1, 0] = False
        >>> cells, length = backtrack(search_distances(free))
        >>> length.tolist(), cells[0, :, :2].tolist()
        ([3], [[0, 1], [1, 1], [2, 1]])
    """
    B, X, Y, H = dist.shape
    end = dist[:, -1].reshape(B, -1)
    masked = torch.where(end >= 0, end, torch.iinfo(torch.int32).max)
    best = masked.argmin(-1)
    reached = end.gather(1, best[:, None]).squeeze(1) >= 0
    i = torch.full((B,), X - 1)
    j, h = best // H, best % H
    d = torch.where(reached, dist[torch.arange(B), i, j, h], 0)
    steps = int(d.max()) if B else 0
    cells = torch.empty(B, steps + 1, 3, dtype=torch.long)
    rows = torch.arange(B)
    moves = torch.tensor([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]])
    for t in range(steps, -1, -1):  # walk back from the end; shorter paths wait at the start
        cells[:, t] = torch.stack([i, j, h], -1)
        if t == 0:
            break
        ni = (i[:, None] + moves[:, 0]).clamp(0, X - 1)
        nj = (j[:, None] + moves[:, 1]).clamp(0, Y - 1)
        nh = (h[:, None] + moves[:, 2]) % H
        nd = dist[rows[:, None], ni, nj, nh]  # [B, 6]
        step = (nd == (d - 1)[:, None]) & (d > 0)[:, None]
        k = step.to(torch.int8).argmax(-1)
        move = step.any(-1)
        i = torch.where(move, ni[rows, k], i)
        j = torch.where(move, nj[rows, k], j)
        h = torch.where(move, nh[rows, k], h)
        d = torch.where(move, d - 1, d)
    # a path of d steps sits at the end of the [steps + 1] rows: shift it to the front
    length = torch.where(
        reached, dist[rows, cells[:, -1, 0], cells[:, -1, 1], cells[:, -1, 2]] + 1, 0
    )
    offset = (steps + 1 - length).clamp(max=steps)
    index = (torch.arange(steps + 1)[None] + offset[:, None]).clamp(max=steps)
    return cells.gather(1, index[..., None].expand(-1, -1, 3)), length


def strip_paths(
    trees: torch.Tensor,
    *,
    tree_radius: float = 0.2,
    half_width: float = 1.65,
    x_range: tuple[float, float] = (-1.2, 8.0),
    half_extent: tuple[float, float] = (0.95, 0.165),
    margin: float = 0.05,
    chunk: int = 25,
) -> list[torch.Tensor]:
    """For each layout of ``trees`` ``[B, K, 2]``, a collision-free motion of the team's
    rectangle through the strip as poses ``[L, 3]`` (x, y, heading in ``[0, pi)``; m, rad),
    one grid step apart and each keeping ``margin`` (see :func:`strip_passable`), from
    ``x_range[0]`` to ``x_range[1]``; an empty ``[0, 3]`` tensor where there is none.

    Examples:
        >>> trees = torch.tensor([[[4.0, 0.3], [4.0, -0.3]]])  # the middle shut: a side way
        >>> path = strip_paths(trees, margin=0.05)[0]
        >>> bool(path[0, 0] < 0 and path[-1, 0] > 7.9), bool(path[:, 1].abs().max() > 0.6)
        (True, True)
    """
    if not margin > 0:
        raise ValueError(f"strip_paths: margin must be > 0, got {margin}")
    xs, ys, headings = _pose_grid(half_width, x_range, half_extent, margin)
    out = []
    for part in trees.to(torch.float32).split(chunk):
        free = free_poses(
            part,
            tree_radius,
            half_width,
            xs.float(),
            ys.float(),
            headings.float(),
            half_extent,
            margin,
        )
        cells, length = backtrack(search_distances(free))
        for c, n in zip(cells, length.tolist(), strict=True):
            c = c[:n]
            out.append(torch.stack([xs[c[:, 0]], ys[c[:, 1]], headings[c[:, 2]]], -1))
    return out
