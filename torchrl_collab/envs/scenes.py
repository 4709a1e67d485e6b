"""Scenes: the narrow places the team carries its payload through.

A scene is a :class:`TransportScene`: a list of static obstacles (boxes and
cylinders, in the horizontal plane), a start region for the payload centre, a
destination, and optionally obstacles that move from one episode to the next
(the forest's trees). The team always travels from its start region, before the
obstacle, to a destination behind it. Each builder is a function of the
scene's dimensions:

- :func:`gate`: a wall with a gate (the paper's simulation: 1.5 m wide, 0.8 m deep);
- :func:`gate_narrow`: the paper's real-world gate (1.2 m wide, 1.2 m deep);
- :func:`corridor`: two 2.7 m x 1.3 m corridors joined at a 117 degree corner;
- :func:`forest`: a 7.2 m x 3.3 m strip with sparse trees forming junctions,
  a new layout drawn at every reset of an env.

A scene *family* draws the dimensions of its scene anew for every env at every
reset, within ranges (:data:`SCENE_FAMILIES`, by the name of the scene they
vary; the forest is its own family):

- :func:`gate_family`: gate width, depth and lateral position (the two wall
  halves move and change size per env); by default width 1.2 - 2.0 m, depth
  0.4 - 1.4 m, offset -1.0 - 1.0 m, spanning the paper's gate and the narrow gate;
- :func:`corridor_family`: corridor width and corner angle (the corridors' walls
  and the destination move per env); by default width 1.1 - 1.6 m, corner
  90 - 150 degrees, around the paper's 1.3 m and 117 degrees.

In an env, such obstacles are MuJoCo geoms whose position, size and heading are
per-simulation model values (``mujoco.batch.Batch.expand``); see
:class:`SceneLayout`.

Examples:
    >>> from torchrl_collab.envs.scenes import make_scene
    >>> scene = make_scene("gate")
    >>> scene.name, scene.destination
    ('gate', (2.5, 0.0))
    >>> make_scene("maze")
    Traceback (most recent call last):
    ...
    ValueError: scene must be one of ['corridor', 'forest', 'gate', 'gate_narrow'] or a TransportScene, got 'maze'
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from torchrl_collab.envs.curriculum import spread_uniform
from torchrl_collab.envs.team import (
    OBSTACLE_BIT,
    OBSTACLE_HEIGHT,
    OBSTACLES_BODY,
    TEAM_BIT,
    RobotSpec,
)
from torchrl_collab.envs.waypoints import ForestGapPlanner

WALL_THICKNESS = 0.1
#: A gate must be wider than one robot (the default Go2-sized base: 0.31 m).
ROBOT_WIDTH = RobotSpec().width


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle: a ``"box"`` (``size`` = half extents x, y) or a
    ``"cylinder"`` (``size`` = (radius,)), centred at ``centre``, turned by ``yaw``;
    ``label`` names it in the contact atlas (``""``: ``obstacle<k>``)."""

    kind: str
    centre: tuple[float, float]
    size: tuple[float, ...]
    yaw: float = 0.0
    label: str = ""

    def __post_init__(self):
        if self.kind not in ("box", "cylinder"):
            raise ValueError(f"Obstacle.kind must be 'box' or 'cylinder', got {self.kind!r}")


@dataclass(frozen=True)
class Region:
    """An axis-aligned box of the plane: ``centre`` and ``half_extent``, in m."""

    centre: tuple[float, float]
    half_extent: tuple[float, float]

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` uniform points, shape ``[n, 2]`` (float64)."""
        u = torch.rand(n, 2, generator=generator, dtype=torch.float64)
        centre = torch.tensor(self.centre, dtype=torch.float64)
        half = torch.tensor(self.half_extent, dtype=torch.float64)
        return centre + (2 * u - 1) * half


@dataclass(frozen=True)
class SceneLayout:
    """Per-env geometry of a scene's movable obstacles, as ``sample_layout`` draws it.

    ``centre`` ``[n, k, 2]``; optionally ``half_size`` ``[n, k, 2]`` (boxes' half
    extents in their own frame; the height stays), ``yaw`` ``[n, k]`` (rad) and the
    envs' ``destination`` ``[n, 2]``. ``None`` keeps the compiled value.
    """

    centre: torch.Tensor
    half_size: torch.Tensor | None = None
    yaw: torch.Tensor | None = None
    destination: torch.Tensor | None = None


@dataclass(frozen=True)
class TransportScene:
    """Everything a :class:`~torchrl_collab.envs.TransportEnv` needs to know about a place.

    Args:
        name: the scene's name.
        obstacles: static obstacles.
        start: region of the payload centre's initial position.
        destination: the payload's destination, (x, y) in m.
        bounds: (x_min, x_max, y_min, y_max) of the drawing area, in m.
        movable: cylinders whose centres are redrawn at every reset by
            ``sample_layout`` (tree radius in ``size``; ``centre`` is the
            layout of the compiled model).
        sample_layout: ``(n, generator) -> [n, len(movable), 2]`` float64
            centres, or a :class:`SceneLayout` (centres, sizes, headings and the
            destination of each env); required when ``movable`` is not empty. A scene
            family's (``extras["family_of"]``) also takes ``spread`` in ``[0, 1]``: draw on
            the middle ``spread`` of each range (:class:`~torchrl_collab.envs.LayoutRamp`).
        range_rays: default number of range-finder rays per robot (0: none),
            for scenes whose obstacles the robots cannot know from their
            positions alone.
        heading_range: the payload's initial heading (the direction from the
            first robot to the second) is drawn uniformly in this interval,
            in rad (default: any heading, so the team often starts side by side).
        robot_yaw_range: each robot's initial heading is drawn uniformly in
            this interval, in rad.
        sample_start: ``(k, generator) -> (centre [k, 2], heading [k])`` float64, the
            payload's initial positions and headings, drawn instead of from ``start`` and
            ``heading_range`` (``None``: those; ``start`` still bounds a replayed hard
            start).
        waypoint_planner: what ``TransportEnv(waypoints=True)`` reads the next waypoints
            from, with ``plan(trees [k, M, 2], destination [k, 2])`` at each placement and
            ``waypoints(plan, payload_position [B, 2]) -> [B, 2, 2]`` at each step
            (:class:`~torchrl_collab.envs.waypoints.ForestGapPlanner`; ``None``: none).
    """

    name: str
    obstacles: tuple[Obstacle, ...]
    start: Region
    destination: tuple[float, float]
    bounds: tuple[float, float, float, float]
    movable: tuple[Obstacle, ...] = ()
    sample_layout: Callable[[int, torch.Generator], torch.Tensor | SceneLayout] | None = None
    range_rays: int = 0
    heading_range: tuple[float, float] = (-math.pi, math.pi)
    robot_yaw_range: tuple[float, float] = (-math.pi, math.pi)
    extras: dict = field(default_factory=dict)
    sample_start: Callable[[int, torch.Generator], tuple[torch.Tensor, torch.Tensor]] | None = None
    waypoint_planner: ForestGapPlanner | None = None

    def __post_init__(self):
        if self.movable and self.sample_layout is None:
            raise ValueError("TransportScene: movable obstacles need a sample_layout function")
        if self.range_rays < 0:
            raise ValueError(f"TransportScene.range_rays must be >= 0, got {self.range_rays}")

    def obstacle_labels(self) -> tuple[str, ...]:
        """Names of the obstacles, then of the movable ones, as the contact atlas writes them.

        Examples:
            >>> make_scene("gate").obstacle_labels()
            ('wall_bottom', 'wall_top', 'wall_left', 'wall_right', 'gate_lower', 'gate_upper')
        """
        static = [o.label or f"obstacle{k}" for k, o in enumerate(self.obstacles)]
        movable = [o.label or f"movable{k}" for k, o in enumerate(self.movable)]
        return tuple(static + movable)

    def add_to(self, root) -> list[str]:
        """Add the obstacles to a PyMJCF root; returns the movable geoms' names.

        Each obstacle is the one geom of its own static body, all of them under the body
        :data:`OBSTACLES_BODY` (at the origin, so a geom's ``pos`` is its world position and
        a drawn layout writes world positions). One body per obstacle lets MuJoCo's broad
        phase drop the obstacles far from a team body; in the world body all of them went
        on to the narrow phase whenever any was near (the room's walls are 6-9 m long).
        """
        parent = root.worldbody.add("body", name=OBSTACLES_BODY)
        for k, obstacle in enumerate(self.obstacles):
            _add_obstacle(parent, f"obstacle{k}", obstacle)
        names = []
        for k, obstacle in enumerate(self.movable):
            names.append(f"movable{k}")
            _add_obstacle(parent, names[-1], obstacle)
        return names


def _add_obstacle(parent, name: str, obstacle: Obstacle) -> None:
    half_height = OBSTACLE_HEIGHT / 2
    common = dict(
        name=name,
        pos=[*obstacle.centre, half_height],
        euler=[0, 0, obstacle.yaw],
        contype=OBSTACLE_BIT,
        conaffinity=TEAM_BIT,
        rgba=[0.55, 0.35, 0.25, 1],
    )
    body = parent.add("body", name=f"{name}_body")
    if obstacle.kind == "box":
        body.add("geom", type="box", size=[*obstacle.size, half_height], **common)
    else:
        body.add("geom", type="cylinder", size=[obstacle.size[0], half_height], **common)


def wall(
    a: tuple[float, float],
    b: tuple[float, float],
    thickness: float = WALL_THICKNESS,
    *,
    label: str = "",
) -> Obstacle:
    """A box wall whose centre line runs from ``a`` to ``b``."""
    (ax, ay), (bx, by) = a, b
    length = math.hypot(bx - ax, by - ay)
    return Obstacle(
        "box",
        ((ax + bx) / 2, (ay + by) / 2),
        (length / 2, thickness / 2),
        math.atan2(by - ay, bx - ax),
        label,
    )


def _room(
    x_min: float, x_max: float, y_min: float, y_max: float, open_sides: tuple[str, ...] = ()
) -> list[Obstacle]:
    """Walls just outside a rectangle; ``open_sides`` among 'left', 'right', 'bottom', 'top'."""
    t = WALL_THICKNESS / 2
    sides = {
        "bottom": wall((x_min - 2 * t, y_min - t), (x_max + 2 * t, y_min - t), label="wall_bottom"),
        "top": wall((x_min - 2 * t, y_max + t), (x_max + 2 * t, y_max + t), label="wall_top"),
        "left": wall((x_min - t, y_min), (x_min - t, y_max), label="wall_left"),
        "right": wall((x_max + t, y_min), (x_max + t, y_max), label="wall_right"),
    }
    return [w for side, w in sides.items() if side not in open_sides]


def _check_gate(owner: str, width, depth, offset, arena_length: float, arena_width: float):
    """Gate dimensions (numbers or (low, high) ranges) that can be built, or a ValueError."""
    w_lo, w_hi = _range(owner, "width", width)
    d_lo, d_hi = _range(owner, "depth", depth)
    o_lo, o_hi = _range(owner, "offset", offset)
    if not (ROBOT_WIDTH < w_lo and w_hi < arena_width):
        raise ValueError(
            f"{owner}: width must lie in ({ROBOT_WIDTH} (a robot's width), "
            f"arena_width={arena_width}), got {width}"
        )
    if not (0 < d_lo and d_hi < arena_length / 3):
        raise ValueError(f"{owner}: depth must lie in (0, {arena_length / 3:.2f}), got {depth}")
    reach = arena_width / 2 - w_hi / 2  # the gate's edges must stay inside the arena
    if not (-reach < o_lo and o_hi < reach):
        raise ValueError(
            f"{owner}: offset must lie in ({-reach:.2f}, {reach:.2f}) "
            f"(arena_width/2 - width/2), got {offset}"
        )


def _range(owner: str, name: str, value) -> tuple[float, float]:
    """``(low, high)`` of a number or a pair; a ValueError naming ``name`` otherwise."""
    if isinstance(value, (int, float)):
        return float(value), float(value)
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: {name} must be a (low, high) pair, got {value!r}") from None
    if not (math.isfinite(low) and math.isfinite(high) and low <= high):
        raise ValueError(
            f"{owner}: {name} must be a (low, high) pair with low <= high, got {value}"
        )
    return low, high


def gate_halves(
    width: torch.Tensor, depth: torch.Tensor, offset: torch.Tensor, arena_width: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres and half extents, ``[n, 2, 2]`` each, of the wall's two halves (lower, upper)
    around a gate of ``width`` x ``depth`` centred at ``y = offset`` (all ``[n]``, float64).

    Examples:
        >>> import torch
        >>> one = lambda v: torch.tensor([v], dtype=torch.float64)
        >>> centre, half = gate_halves(one(1.5), one(0.8), one(0.5), arena_width=6.0)
        >>> centre[0].tolist(), half[0].tolist()  # gap from y = -0.25 to y = 1.25
        ([[0.0, -1.625], [0.0, 2.125]], [[0.4, 1.375], [0.4, 0.875]])
    """
    hy = arena_width / 2
    lower_edge, upper_edge = offset - width / 2, offset + width / 2
    zero = torch.zeros_like(width)
    centre = torch.stack(
        [
            torch.stack([zero, (lower_edge - hy) / 2], -1),
            torch.stack([zero, (upper_edge + hy) / 2], -1),
        ],
        1,
    )
    half = torch.stack(
        [
            torch.stack([depth / 2, (lower_edge + hy) / 2], -1),
            torch.stack([depth / 2, (hy - upper_edge) / 2], -1),
        ],
        1,
    )
    return centre, half


GATE_LABELS = ("gate_lower", "gate_upper")


def gate(
    width: float = 1.5,
    depth: float = 0.8,
    *,
    offset: float = 0.0,
    arena_length: float = 9.0,
    arena_width: float = 6.0,
    name: str = "gate",
) -> TransportScene:
    """A wall across a closed arena with one gate of ``width`` x ``depth`` (m), its centre at
    ``y = offset`` (0: the arena's centre line).

    The payload starts in a 1.0 m x 2.0 m region centred 2.5 m before the wall's
    centre line, with any heading, and must reach (2.5, 0), 2.5 m behind it.

    Examples:
        >>> gate(width=0.2)
        Traceback (most recent call last):
        ...
        ValueError: gate: width must lie in (0.31 (a robot's width), arena_width=6.0), got 0.2
    """
    _check_gate("gate", width, depth, offset, arena_length, arena_width)
    hx, hy = arena_length / 2, arena_width / 2
    f64 = dict(dtype=torch.float64)
    centre, half = gate_halves(
        torch.tensor([width], **f64),
        torch.tensor([depth], **f64),
        torch.tensor([offset], **f64),
        arena_width,
    )
    halves = [
        Obstacle("box", tuple(c), tuple(h), label=label)
        for c, h, label in zip(centre[0].tolist(), half[0].tolist(), GATE_LABELS, strict=True)
    ]
    start_x = -depth / 2 - 2.1
    return TransportScene(
        name=name,
        obstacles=tuple(_room(-hx, hx, -hy, hy) + halves),
        start=Region((start_x, 0.0), (0.5, 1.0)),
        destination=(2.5, 0.0),
        bounds=(-hx, hx, -hy, hy),
        extras={"gate_width": width, "gate_depth": depth, "gate_offset": offset},
    )


def gate_family(
    width: tuple[float, float] = (1.2, 2.0),
    depth: tuple[float, float] = (0.4, 1.4),
    offset: tuple[float, float] = (-1.0, 1.0),
    *,
    arena_length: float = 9.0,
    arena_width: float = 6.0,
) -> TransportScene:
    """The gate with its ``width``, ``depth`` and lateral ``offset`` drawn uniformly in these
    ranges (m) for every env at every reset. ``sample_layout(n, generator, spread)`` draws
    them on the middle ``spread`` of each range (:mod:`~torchrl_collab.envs.curriculum`).

    The start region is the one of the deepest gate; the destination stays at
    (2.5, 0) wherever the gate is, so a policy that must find the gate needs to
    sense it (``range_rays``).

    Examples:
        >>> import torch
        >>> scene = gate_family(width=(1.2, 1.6))
        >>> layout = scene.sample_layout(1000, torch.Generator().manual_seed(0))
        >>> gap = layout.centre[:, 1, 1] - layout.half_size[:, 1, 1] - (
        ...     layout.centre[:, 0, 1] + layout.half_size[:, 0, 1])
        >>> 1.2 <= float(gap.min()) and float(gap.max()) <= 1.6
        True
        >>> gate_family(depth=(-0.1, 0.5))
        Traceback (most recent call last):
        ...
        ValueError: gate_family: depth must lie in (0, 3.00), got (-0.1, 0.5)
    """
    _check_gate("gate_family", width, depth, offset, arena_length, arena_width)
    ranges = {
        "width": _range("gate_family", "width", width),
        "depth": _range("gate_family", "depth", depth),
        "offset": _range("gate_family", "offset", offset),
    }
    deepest = gate(
        ranges["width"][0], ranges["depth"][1], arena_length=arena_length, arena_width=arena_width
    )
    room, halves = deepest.obstacles[:4], deepest.obstacles[4:]

    def sample_layout(n: int, generator: torch.Generator, spread: float = 1.0) -> SceneLayout:
        u = spread_uniform(n, 3, generator, spread)
        low = torch.tensor([r[0] for r in ranges.values()], dtype=torch.float64)
        high = torch.tensor([r[1] for r in ranges.values()], dtype=torch.float64)
        w, d, o = (low + u * (high - low)).unbind(-1)
        centre, half = gate_halves(w, d, o, arena_width)
        return SceneLayout(centre=centre, half_size=half)

    return TransportScene(
        name="gate_family",
        obstacles=room,
        start=deepest.start,
        destination=deepest.destination,
        bounds=deepest.bounds,
        movable=halves,
        sample_layout=sample_layout,
        extras={"family_of": "gate", **{f"gate_{k}_range": v for k, v in ranges.items()}},
    )


def gate_narrow(width: float = 1.2, depth: float = 1.2) -> TransportScene:
    """The paper's real-world gate: narrower (1.2 m) and deeper (1.2 m)."""
    return gate(width, depth, name="gate_narrow")


CORRIDOR_LABELS = (
    "inner_wall_1",
    "inner_wall_2",
    "outer_wall_1",
    "outer_wall_2",
    "front_wall_upper",
    "front_wall_lower",
)
CORRIDOR_ROOM = (4.0, 2.0)  # the start room's length and half width


def corridor_walls(length: float, width: torch.Tensor, corner_deg: torch.Tensor) -> dict:
    """The walls of two ``length`` x ``width`` corridors joined at ``corner_deg``, batched.

    ``width`` and ``corner_deg`` are ``[n]`` (float64). Returns ``centre`` ``[n, 6, 2]``,
    ``half_size`` ``[n, 6, 2]``, ``yaw`` ``[n, 6]`` of the walls named in
    :data:`CORRIDOR_LABELS` (the corridors' inner and outer walls, then the two
    walls that close the start room's front around the entry) and the
    ``destination`` ``[n, 2]``, 1.2 m beyond the second corridor's exit.

    Examples:
        >>> import torch
        >>> walls = corridor_walls(2.7, torch.tensor([1.3], dtype=torch.float64),
        ...                        torch.tensor([90.0], dtype=torch.float64))
        >>> [round(v, 6) for v in walls["destination"][0].tolist()]  # straight up after the corner
        [2.7, 3.9]
    """
    turn = math.pi - torch.deg2rad(corner_deg)  # heading change at the corner (left turn)
    cos, sin = turn.cos(), turn.sin()
    zero = torch.zeros_like(width)
    exit_ = torch.stack([length + length * cos, length * sin], -1)
    starts, ends = [], []
    for s in (1, -1):  # +1: left (inner) wall, -1: right (outer) wall
        off = s * width / 2
        # where this side's first-corridor line (y = off) meets its second-corridor line
        # (through the corner shifted by off along the left normal (-sin, cos), along (cos, sin))
        along = off * (1 - cos) / sin  # distance along the second corridor to y = off
        joint = torch.stack([length - off * sin + along * cos, off], -1)
        end = exit_ + off[:, None] * torch.stack([-sin, cos], -1)
        entry = torch.stack([zero, off], -1)
        starts += [entry, joint]
        ends += [joint, end]
    half_y = CORRIDOR_ROOM[1]
    starts += [torch.stack([zero, width / 2], -1), torch.stack([zero, -width / 2], -1)]
    ends += [torch.stack([zero, zero + half_y], -1), torch.stack([zero, zero - half_y], -1)]
    a, b = torch.stack(starts, 1), torch.stack(ends, 1)  # [n, 6, 2]
    delta = b - a
    half = torch.stack(
        [delta.norm(dim=-1) / 2, torch.full_like(delta[..., 0], WALL_THICKNESS / 2)], -1
    )
    return {
        "centre": (a + b) / 2,
        "half_size": half,
        "yaw": torch.atan2(delta[..., 1], delta[..., 0]),
        "destination": exit_ + 1.2 * torch.stack([cos, sin], -1),
    }


def _check_corridor(owner: str, length: float, width, corner_deg) -> None:
    c_lo, c_hi = _range(owner, "corner_deg", corner_deg)
    w_lo, w_hi = _range(owner, "width", width)
    if not (60.0 <= c_lo and c_hi < 180.0):
        raise ValueError(f"{owner}: corner_deg must lie in [60, 180), got {corner_deg}")
    if not (ROBOT_WIDTH < w_lo and w_hi < min(length, 2 * CORRIDOR_ROOM[1])):
        raise ValueError(
            f"{owner}: width must lie in ({ROBOT_WIDTH} (a robot's width), "
            f"{min(length, 2 * CORRIDOR_ROOM[1])}), got {width}"
        )


def _corridor_room() -> list[Obstacle]:
    room_x, room_half_y = CORRIDOR_ROOM
    return _room(-room_x, 0.0, -room_half_y, room_half_y, open_sides=("right",))


def _corridor_bounds(destinations: list[tuple[float, float]], exits) -> tuple:
    room_x, room_half_y = CORRIDOR_ROOM
    xs = [-room_x] + [g[0] + 1.0 for g in destinations] + [e[0] + 1.0 for e in exits]
    ys = [-room_half_y, room_half_y] + [g[1] + 1.0 for g in destinations]
    return (min(xs), max(xs), min(ys), max(ys))


def corridor(length: float = 2.7, width: float = 1.3, corner_deg: float = 117.0) -> TransportScene:
    """Two ``length`` x ``width`` corridors joined at a ``corner_deg`` corner.

    The team starts in a room before the first corridor (which runs along +x
    from x = 0), turns left into the second one, and must reach a point 1.2 m
    beyond its exit.

    Examples:
        >>> corridor(corner_deg=180)
        Traceback (most recent call last):
        ...
        ValueError: corridor: corner_deg must lie in [60, 180), got 180
    """
    _check_corridor("corridor", length, width, corner_deg)
    f64 = dict(dtype=torch.float64)
    walls = corridor_walls(length, torch.tensor([width], **f64), torch.tensor([corner_deg], **f64))
    boxes = [
        Obstacle("box", tuple(c), tuple(h), y, label)
        for c, h, y, label in zip(
            walls["centre"][0].tolist(),
            walls["half_size"][0].tolist(),
            walls["yaw"][0].tolist(),
            CORRIDOR_LABELS,
            strict=True,
        )
    ]
    unrounded = tuple(walls["destination"][0].tolist())
    goal = tuple(round(v, 6) for v in unrounded)
    turn = math.pi - math.radians(corner_deg)
    exit_ = (length + length * math.cos(turn), length * math.sin(turn))
    return TransportScene(
        name="corridor",
        obstacles=tuple(boxes[:4] + _corridor_room() + boxes[4:]),
        start=Region((-2.0, 0.0), (0.5, 0.5)),
        destination=goal,
        bounds=_corridor_bounds([unrounded], [exit_]),
        extras={"corridor_length": length, "corridor_width": width, "corner_deg": corner_deg},
    )


def corridor_family(
    width: tuple[float, float] = (1.1, 1.6),
    corner_deg: tuple[float, float] = (90.0, 150.0),
    *,
    length: float = 2.7,
) -> TransportScene:
    """The corridor with its ``width`` (m) and ``corner_deg`` drawn uniformly in these ranges
    for every env at every reset; the destination follows the second corridor.
    ``sample_layout(n, generator, spread)`` draws them on the middle ``spread`` of each
    range (:mod:`~torchrl_collab.envs.curriculum`): with 0, every env gets the middle
    corridor.

    Examples:
        >>> import torch
        >>> scene = corridor_family(corner_deg=(100.0, 120.0))
        >>> layout = scene.sample_layout(4, torch.Generator().manual_seed(0))
        >>> layout.centre.shape, layout.destination.shape
        (torch.Size([4, 6, 2]), torch.Size([4, 2]))
        >>> corridor_family(corner_deg=(90.0, 200.0))
        Traceback (most recent call last):
        ...
        ValueError: corridor_family: corner_deg must lie in [60, 180), got (90.0, 200.0)
    """
    _check_corridor("corridor_family", length, width, corner_deg)
    ranges = {
        "width": _range("corridor_family", "width", width),
        "corner_deg": _range("corridor_family", "corner_deg", corner_deg),
    }
    middle = corridor(length, sum(ranges["width"]) / 2, sum(ranges["corner_deg"]) / 2)
    walls = middle.obstacles[:4] + middle.obstacles[-2:]
    # the drawing area holds every corner of the range (the exit sweeps an arc)
    corners = torch.linspace(*ranges["corner_deg"], 13, dtype=torch.float64)
    sweep = corridor_walls(length, torch.full_like(corners, ranges["width"][1]), corners)
    turn = math.pi - torch.deg2rad(corners)
    exits = torch.stack([length + length * turn.cos(), length * turn.sin()], -1)
    bounds = _corridor_bounds(sweep["destination"].tolist(), exits.tolist())

    def sample_layout(n: int, generator: torch.Generator, spread: float = 1.0) -> SceneLayout:
        u = spread_uniform(n, 2, generator, spread)
        (w_lo, w_hi), (c_lo, c_hi) = ranges["width"], ranges["corner_deg"]
        drawn = corridor_walls(
            length, w_lo + u[:, 0] * (w_hi - w_lo), c_lo + u[:, 1] * (c_hi - c_lo)
        )
        return SceneLayout(
            centre=drawn["centre"],
            half_size=drawn["half_size"],
            yaw=drawn["yaw"],
            destination=drawn["destination"],
        )

    return TransportScene(
        name="corridor_family",
        obstacles=middle.obstacles[4:-2],
        start=middle.start,
        destination=middle.destination,
        bounds=bounds,
        movable=walls,
        sample_layout=sample_layout,
        extras={"family_of": "corridor", **{f"corridor_{k}_range": v for k, v in ranges.items()}},
    )


#: Free width (m) of a forest column's middle gap under which the team should take a side gap.
NARROW_GAP = 0.6

#: ``|y|`` range (m) of the payload's start in a forest side lane (``side_start_fraction``),
#: in line along the strip (heading within :data:`SIDE_LANE_TILT` rad of 0 or pi), at least
#: 0.25 m clear of the wall. Off the centre line towards a side gap, not yet in it: a narrow
#: middle column's trees stand at ``|y| <= 0.7`` (their edge at 0.9), so the 0.31 m team
#: clears such a tree from ``|y| > 1.06`` on, up to 0.35 m further out.
SIDE_LANE = (0.7, 1.0)
SIDE_LANE_TILT = 0.25


def forest(
    length: float = 7.2,
    width: float = 3.3,
    *,
    columns: int = 3,
    tree_radius: float = 0.2,
    range_rays: int = 24,
    narrow_fraction: float = 0.0,
    goal_spread: float = 0.0,
    start_spread: float = 0.5,
    side_start_fraction: float = 0.0,
) -> TransportScene:
    """A ``length`` x ``width`` strip with sparse trees, redrawn at every reset.

    Trees stand in ``columns`` columns of two, each column jittered along x and
    each tree along y (one in the lower, one in the upper part of the strip), so
    every column offers the team up to three gaps to choose from: a junction. The
    three gaps of a column add up to ``width - 4 * tree_radius``, so at least one
    is wider than a third of that (0.83 m with the defaults) and the strip is
    always passable. The robots see the trees through ``range_rays`` range
    finders each: 24 by default, 15 degrees apart, so that a tree (0.4 m across)
    within about 1.5 m meets a ray. With 8 (45 degrees apart) a tree 1 m away can
    fall between two rays, and the policies trained on them drove down the centre
    line whatever the layout (README, *Beyond the gate*).

    ``narrow_fraction`` (in [0, 1], for training) redraws that fraction of the
    columns with a *narrow middle gap*: the two trees' distances ``a`` and ``s - a``
    from the centre line (each at least ``y_lo = r + 0.1``) add up to
    ``s ~ U(2 y_lo, NARROW_GAP + 2 r)``, with ``a ~ U(y_lo, s - y_lo)`` (both within
    the trees' band), so the middle gap's free width ``s - 2 r`` is under
    ``NARROW_GAP`` (0.6 m, about twice the team's width) and a side gap is the way
    through. With 0 (the default, and
    every evaluation) about 1 column in 10 is drawn so, and the policies trained on
    that steered into the narrow middle gap (README, *Beyond the gate*). Under a
    :class:`~torchrl_collab.envs.LayoutRamp` the fraction grows with the ramp:
    ``sample_layout(n, generator, spread=s)`` redraws ``narrow_fraction * s`` of the
    columns (from the same random draws, so ``s = 1`` is the plain call), so that the
    team first learns to move through the plain forest and meets the extra junctions as
    it goes (drawn at 0.25 or 0.5 from the first step, training collapsed: the team
    learnt to stand; ramped in at 0.25 over 6M frames, it collapsed later).

    ``goal_spread`` (m, for training) draws each layout's destination at
    ``y ~ U(-goal_spread, goal_spread)`` beyond the trees instead of on the centre line,
    so that training does not hold the team to one path down the middle (the policies
    trained on a centred destination never took a side gap; with 0.8 m neither did seed
    0's, but it touched half as often: README, *Beyond the gate*); at most ``width / 2 - 0.85`` (0.8 m
    with the defaults: the team, 0.75 m from the payload's centre to its farthest part,
    then arrives clear of the strip's walls). The layout then carries the destination
    (a :class:`SceneLayout`); with 0 (the default, and every evaluation) it is the
    tree centres alone, drawn exactly as before.

    ``start_spread`` (m) is the half-width of the band of the payload's start across the
    strip, ``y ~ U(-start_spread, start_spread)`` (0.5, the default and every evaluation;
    for training up to ``width / 2 - 0.85``, 0.8 m, so that the team in any heading starts
    clear of the walls): wider, more of the training episodes meet a narrow column from
    off the centre line, nearer a side gap.

    ``side_start_fraction`` (in [0, 1], for training) starts that share of the episodes
    towards a side lane: the payload at ``|y| ~ U(SIDE_LANE)`` (0.7 to 1.0 m) on either
    side, in line along the strip (heading within 0.25 rad of 0 or pi), so the team meets
    the first column off the centre line, on the side of a side gap (see
    :data:`SIDE_LANE`); the rest start as usual.
    With 0 (the default, and every evaluation) the starts are drawn exactly as before.

    Examples:
        >>> layout = forest(narrow_fraction=1.0).sample_layout(500, torch.Generator().manual_seed(0))
        >>> middle_gap = layout[:, 1::2, 1] - layout[:, 0::2, 1] - 2 * 0.2  # [n, columns]
        >>> bool((middle_gap < NARROW_GAP).all()), bool((middle_gap >= 0.2).all())
        (True, True)
        >>> ramped = forest(narrow_fraction=1.0).sample_layout  # half of them at spread 0.5
        >>> half = ramped(2000, torch.Generator().manual_seed(0), spread=0.5)
        >>> gap = half[:, 1::2, 1] - half[:, 0::2, 1] - 2 * 0.2
        >>> 0.5 < float((gap < NARROW_GAP).double().mean()) < 0.6  # 0.5 + 0.5 * about 0.1
        True
        >>> forest(narrow_fraction=1.5)
        Traceback (most recent call last):
        ...
        ValueError: forest: narrow_fraction must be in [0, 1], got 1.5
        >>> goals = forest(goal_spread=0.8).sample_layout(500, torch.Generator().manual_seed(0))
        >>> bool(goals.destination[:, 1].abs().max() <= 0.8), goals.centre.shape
        (True, torch.Size([500, 6, 2]))
        >>> forest(goal_spread=1.0)
        Traceback (most recent call last):
        ...
        ValueError: forest: goal_spread must be in [0, 0.8] for a 3.3 m wide strip, got 1.0
        >>> forest(start_spread=0.8).start
        Region(centre=(-1.9, 0.0), half_extent=(0.3, 0.8))
        >>> centre, heading = forest(side_start_fraction=1.0).sample_start(
        ...     1000, torch.Generator().manual_seed(0))
        >>> bool(((centre[:, 1].abs() >= 0.7) & (centre[:, 1].abs() <= 1.0)).all())
        True
        >>> bool((torch.sin(heading).abs() <= math.sin(0.25) + 1e-9).all())
        True
    """
    if columns < 1:
        raise ValueError(f"forest: columns must be >= 1, got {columns}")
    if not 0 < tree_radius < width / 6:
        raise ValueError(f"forest: tree_radius must be in (0, width/6), got {tree_radius}")
    if not 0.0 <= narrow_fraction <= 1.0:
        raise ValueError(f"forest: narrow_fraction must be in [0, 1], got {narrow_fraction}")
    half_w = width / 2
    spread_max = round(half_w - 0.85, 6)
    if not 0.0 <= goal_spread <= spread_max:
        raise ValueError(
            f"forest: goal_spread must be in [0, {spread_max:g}] for a {width:g} m wide strip, "
            f"got {goal_spread}"
        )
    if not 0.0 <= side_start_fraction <= 1.0:
        raise ValueError(
            f"forest: side_start_fraction must be in [0, 1], got {side_start_fraction}"
        )
    if not 0.0 <= start_spread <= spread_max:
        raise ValueError(
            f"forest: start_spread must be in [0, {spread_max:g}] for a {width:g} m wide strip, "
            f"got {start_spread}"
        )
    goal_x = length + 1.2
    spacing = length / columns
    start_room, goal_room = 3.2, 2.5
    obstacles = _room(-start_room, length + goal_room, -half_w, half_w)
    column_x = torch.tensor([(c + 0.5) * spacing for c in range(columns)], dtype=torch.float64)
    y_lo, y_hi = 0.1 + tree_radius, half_w - 0.25 - tree_radius  # |y| range of a tree

    def sample_layout(
        n: int, generator: torch.Generator, spread: float = 1.0
    ) -> torch.Tensor | SceneLayout:
        if not 0.0 <= spread <= 1.0:
            raise ValueError(f"forest: spread must lie in [0, 1], got {spread}")
        u = torch.rand(n, columns, 3, generator=generator, dtype=torch.float64)
        x = column_x + (u[..., 0] - 0.5) * (spacing - 4 * tree_radius) * 0.5
        lower = -(y_lo + u[..., 1] * (y_hi - y_lo))
        upper = y_lo + u[..., 2] * (y_hi - y_lo)
        if narrow_fraction > 0:  # |lower| + |upper| = s: a middle gap under NARROW_GAP
            v = torch.rand(n, columns, 3, generator=generator, dtype=torch.float64)
            s_hi = min(NARROW_GAP + 2 * tree_radius, 2 * y_hi)
            s = 2 * y_lo + v[..., 1] * (s_hi - 2 * y_lo)
            a_lo, a_hi = (s - y_hi).clamp(min=y_lo), (s - y_lo).clamp(max=y_hi)  # both in band
            a = a_lo + v[..., 2] * (a_hi - a_lo)
            junction = v[..., 0] < narrow_fraction * spread  # the same draws at any spread
            lower = torch.where(junction, -a, lower)
            upper = torch.where(junction, s - a, upper)
        xs = torch.stack([x, x], -1)
        ys = torch.stack([lower, upper], -1)
        centre = torch.stack([xs, ys], -1).reshape(n, 2 * columns, 2)
        if not goal_spread:
            return centre
        goal_y = (2 * torch.rand(n, generator=generator, dtype=torch.float64) - 1) * goal_spread
        destination = torch.stack([torch.full_like(goal_y, goal_x), goal_y], -1)
        return SceneLayout(centre=centre, destination=destination)

    start = Region((-1.9, 0.0), (0.3, float(start_spread)))
    sample_start = None
    if side_start_fraction > 0:
        (lane_low, lane_high), tilt = SIDE_LANE, SIDE_LANE_TILT

        def sample_start(k: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
            centre = start.sample(k, generator)
            heading = (2 * torch.rand(k, generator=generator, dtype=torch.float64) - 1) * math.pi
            u = torch.rand(k, 5, generator=generator, dtype=torch.float64)
            side = u[:, 0] < side_start_fraction
            sign = torch.where(u[:, 2] < 0.5, -1.0, 1.0).double()
            lane_y = sign * (lane_low + u[:, 1] * (lane_high - lane_low))
            lane_heading = (2 * u[:, 3] - 1) * tilt + torch.where(u[:, 4] < 0.5, 0.0, math.pi)
            lane_heading = torch.remainder(lane_heading + math.pi, 2 * math.pi) - math.pi
            centre[:, 1] = torch.where(side, lane_y, centre[:, 1])
            return centre, torch.where(side, lane_heading, heading)

    first = sample_layout(1, torch.Generator().manual_seed(0))  # the trees are drawn first
    default = (first.centre if isinstance(first, SceneLayout) else first)[0]
    movable = tuple(
        Obstacle("cylinder", (float(x), float(y)), (tree_radius,), label=f"tree{k}")
        for k, (x, y) in enumerate(default.tolist())
    )
    return TransportScene(
        name="forest",
        obstacles=tuple(obstacles),
        # a replayed hard start stays in the band the starts are drawn from
        start=Region(start.centre, (0.3, max(start_spread, SIDE_LANE[1] if sample_start else 0))),
        sample_start=sample_start,
        waypoint_planner=ForestGapPlanner(columns, tree_radius, half_w, min_gap=NARROW_GAP),
        destination=(goal_x, 0.0),
        bounds=(-start_room, length + goal_room, -half_w, half_w),
        movable=movable,
        sample_layout=sample_layout,
        range_rays=range_rays,
        extras={
            "forest_length": length,
            "forest_width": width,
            "tree_radius": tree_radius,
            "narrow_fraction": narrow_fraction,
            "goal_spread": goal_spread,
            "start_spread": start_spread,
            "side_start_fraction": side_start_fraction,
        },
    )


def _intersect(line_a, line_b) -> tuple[float, float]:
    """Intersection of two lines given as (point, direction)."""
    (px, py), (dx, dy) = line_a
    (qx, qy), (ex, ey) = line_b
    det = dx * (-ey) - dy * (-ex)
    t = ((qx - px) * (-ey) - (qy - py) * (-ex)) / det
    return (px + t * dx, py + t * dy)


#: The scene families, by the name of the scene whose dimensions they draw (the forest
#: redraws its own trees); called with their default ranges or with ``width=(lo, hi)`` etc.
SCENE_FAMILIES: dict[str, Callable[..., TransportScene]] = {
    "gate": gate_family,
    "gate_narrow": gate_family,
    "corridor": corridor_family,
    "forest": forest,
}

#: The named scenes; ``make_scene(name)`` builds one with its default dimensions.
SCENES: dict[str, Callable[[], TransportScene]] = {
    "gate": gate,
    "gate_narrow": gate_narrow,
    "corridor": corridor,
    "forest": forest,
}


def make_scene(scene: str | TransportScene) -> TransportScene:
    """A scene by name (see :data:`SCENES`), or ``scene`` itself if it is a :class:`TransportScene`."""
    if isinstance(scene, TransportScene):
        return scene
    if not isinstance(scene, str) or scene not in SCENES:
        raise ValueError(
            f"scene must be one of {sorted(SCENES)} or a TransportScene, got {scene!r}"
        )
    return SCENES[scene]()


@dataclass(frozen=True)
class ObstacleGeometry:
    """The obstacles as simulated in each of ``B`` envs: what the contact atlas matches against.

    ``K`` obstacles (a scene's static ones, then its movable ones), each a box or
    a cylinder: ``cylinder`` ``[K]`` (bool), ``centre`` ``[B, K, 2]``,
    ``half_size`` ``[B, K, 2]`` (a box's half extents in its own frame, a
    cylinder's radius twice), ``yaw`` ``[B, K]``, ``labels`` ``K`` names
    (:meth:`TransportScene.obstacle_labels`).

    Examples:
        >>> import torch
        >>> geometry = ObstacleGeometry.from_scene(make_scene("gate"))
        >>> geometry.centre.shape, geometry.labels[4]
        (torch.Size([1, 6, 2]), 'gate_lower')
        >>> geometry.nearest(torch.tensor([[-0.4, -1.5]]), torch.tensor([0]))[0].tolist()
        [4]
    """

    cylinder: torch.Tensor
    centre: torch.Tensor
    half_size: torch.Tensor
    yaw: torch.Tensor
    labels: tuple[str, ...]

    @classmethod
    def from_scene(cls, scene: TransportScene) -> ObstacleGeometry:
        """One env's geometry from the scene's own description (movable ones at their defaults)."""
        obstacles = scene.obstacles + scene.movable
        size = [o.size * 2 if o.kind == "cylinder" else o.size for o in obstacles]
        return cls(
            cylinder=torch.tensor([o.kind == "cylinder" for o in obstacles]),
            centre=torch.tensor([[o.centre for o in obstacles]], dtype=torch.float32),
            half_size=torch.tensor([size], dtype=torch.float32),
            yaw=torch.tensor([[o.yaw for o in obstacles]], dtype=torch.float32),
            labels=scene.obstacle_labels(),
        )

    def live_copy(self) -> ObstacleGeometry:
        """A float32 copy with tensors of its own, for a consumer that :meth:`place` updates
        in place (the env shares one between its range finders and its clearance)."""
        return ObstacleGeometry(
            cylinder=self.cylinder.clone(),
            centre=self.centre.to(torch.float32).clone(),
            half_size=self.half_size.to(torch.float32).clone(),
            yaw=self.yaw.to(torch.float32).clone(),
            labels=self.labels,
        )

    def place(
        self,
        ids: torch.Tensor,
        columns: torch.Tensor,
        centre: torch.Tensor,
        half_size: torch.Tensor | None = None,
        yaw: torch.Tensor | None = None,
    ) -> None:
        """Move obstacles ``columns`` ``[M]`` of envs ``ids`` ``[k]``, in place: ``centre``
        ``[k, M, 2]``, and where given their boxes' ``half_size`` ``[k, M, 2]`` and ``yaw``
        ``[k, M]``."""
        rows, cols = ids[:, None], columns[None, :]
        self.centre[rows, cols] = centre.to(self.centre.dtype)
        if half_size is not None:
            self.half_size[rows, cols] = half_size.to(self.half_size.dtype)
        if yaw is not None:
            self.yaw[rows, cols] = yaw.to(self.yaw.dtype)

    def select(self, env: int) -> ObstacleGeometry:
        """The geometry of env ``env`` alone (``B = 1``)."""
        return ObstacleGeometry(
            cylinder=self.cylinder,
            centre=self.centre[env : env + 1],
            half_size=self.half_size[env : env + 1],
            yaw=self.yaw[env : env + 1],
            labels=self.labels,
        )

    def distance(self, points: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """Signed distance ``[E, K]`` from each point ``[E, 2]`` (in env ``env`` ``[E]``) to
        each obstacle's outline, in m (negative inside)."""
        offset = points[:, None, :] - self.centre[env]  # [E, K, 2]
        cos, sin = self.yaw[env].cos(), self.yaw[env].sin()
        local = torch.stack(
            [
                cos * offset[..., 0] + sin * offset[..., 1],
                -sin * offset[..., 0] + cos * offset[..., 1],
            ],
            -1,
        )
        q = local.abs() - self.half_size[env]
        box = q.clamp_min(0).norm(dim=-1) + q.amax(-1).clamp_max(0)
        disc = offset.norm(dim=-1) - self.half_size[env][..., 0]
        return torch.where(self.cylinder, disc, box)

    def nearest(self, points: torch.Tensor, env: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Index ``[E]`` of the obstacle nearest to each point and its distance ``[E]``."""
        if not len(points):
            empty = torch.zeros(0)
            return empty.long(), empty
        distance = self.distance(points.to(self.centre.dtype), env).abs()
        best = distance.min(-1)
        return best.indices, best.values
