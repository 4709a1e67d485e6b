"""The transport team as a PyMJCF model: planar robots carrying one rigid payload.

Every body of the team lives at the world origin in the model and is placed by
its joints (``slide x``, ``slide y``, ``hinge z``), so ``qpos`` holds world
coordinates directly. Each robot's centre is tied to an anchor on the payload by
an ``equality/connect`` between two sites: a connect leaves rotation free, which
is exactly the rotating platform of the paper (the robot turns under the payload).

Collision groups (``contype`` / ``conaffinity`` bits) make the team collide with
obstacles only: robot-robot and robot-payload pairs never collide, so the only
contacts in a scene are team-vs-obstacle contacts, which the collision points
sense.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from torchrl_collab.envs._mjcf import mjcf

# Collision bits: the team has contype TEAM and affinity OBSTACLE, obstacles the
# reverse, so team parts collide with obstacles and with nothing else.
TEAM_BIT = 1
OBSTACLE_BIT = 2
#: The body under which the scenes put every obstacle, each in a static body of its own.
OBSTACLES_BODY = "obstacles"

ROBOT_HEIGHT = 0.2
PAYLOAD_HEIGHT = 0.4
OBSTACLE_HEIGHT = 0.6
#: Height of the range-finder rays: above the robots' tops (0.25 m), below the payload's
#: underside (0.35 m) and the obstacles' tops, so a ray meets obstacles only, and only
#: their vertical sides (what :mod:`~torchrl_collab.envs.ranging` casts against).
RANGE_HEIGHT = 0.3


#: How a robot carries the payload (:attr:`RobotSpec.platform`).
PLATFORMS = ("rotating", "fixed")


@dataclass(frozen=True)
class RobotSpec:
    """Footprint, mass and limits of one robot base (defaults: a Unitree Go2 body).

    Args:
        length: body length along its heading, in m.
        width: body width, in m.
        mass: in kg.
        max_speed: bound of the commanded forward/backward speed ``vx``, m/s.
        max_lateral_speed: bound of the commanded sideways speed ``vy``, m/s.
        max_yaw_rate: bound of the commanded yaw rate, rad/s.
        max_force: force limit of each linear velocity actuator of the planar base, N
            (``None``: the controller's, 150 N); with the base's mass it bounds the
            robot's acceleration, ``a <= max_force / mass`` (its agility).
        max_torque: torque limit of its yaw actuator, N m (``None``: the controller's, 30).
        platform: ``"rotating"`` (the paper's: the robot turns freely under the payload,
            an ``equality/connect``) or ``"fixed"`` (the payload is bolted to the robot, an
            ``equality/weld``: the robot's heading is the payload's, in line with the rod).
    """

    length: float = 0.70
    width: float = 0.31
    mass: float = 15.0
    max_speed: float = 1.0
    max_lateral_speed: float = 0.5
    max_yaw_rate: float = 1.5
    max_force: float | None = None
    max_torque: float | None = None
    platform: str = "rotating"

    def __post_init__(self):
        if self.platform not in PLATFORMS:
            raise ValueError(
                f"RobotSpec.platform must be one of {list(PLATFORMS)}, got {self.platform!r}"
            )
        for name in ("length", "width", "mass", "max_speed", "max_lateral_speed", "max_yaw_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RobotSpec.{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_force", "max_torque"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"RobotSpec.{name} must be None or > 0, got {value}")

    @property
    def radius(self) -> float:
        """Distance from the centre to a corner of the footprint."""
        return math.hypot(self.length / 2, self.width / 2)

    @property
    def command_bounds(self) -> np.ndarray:
        """Upper bounds of the (vx, vy, yaw rate) command; the lower bounds are their negatives."""
        return np.array([self.max_speed, self.max_lateral_speed, self.max_yaw_rate])


@dataclass(frozen=True)
class TeamSpec:
    """A team of ``n_robots`` robots under one rigid payload.

    With two robots the payload is the paper's rod (``link_length`` between the
    robots' centres, ``payload_radius`` its radius). With more robots the anchors
    are the vertices of a regular polygon of side ``link_length`` and the payload
    is a frame of rods along its edges.

    The robots are alike (``robot``, the paper's team) or each has its own spec
    (``robots``, one :class:`RobotSpec` per robot in robot order: a heterogeneous team,
    e.g. :data:`TEAMS` ``["hetero"]``); :attr:`robot_specs` gives one per robot either way.

    Args:
        n_robots: number of robots (>= 1; default: ``len(robots)``, else 2).
        robot: the :class:`RobotSpec` of every robot (with ``robots``: the first robot's,
            filled in).
        robots: one :class:`RobotSpec` per robot, instead of ``robot``.
        link_length: distance between neighbouring robots' centres, in m.
        payload_radius: radius of the rod(s), in m.
        payload_mass: in kg.

    Examples:
        >>> TeamSpec().anchors().round(2).tolist()
        [[-0.6, 0.0], [0.6, 0.0]]
        >>> round(TeamSpec().side_by_side_width, 2)  # wider than the 1.5 m gate
        1.51
        >>> team = TeamSpec(robots=(RobotSpec(), RobotSpec(max_speed=0.6)))
        >>> team.n_robots, [r.max_speed for r in team.robot_specs]
        (2, [1.0, 0.6])
    """

    n_robots: int | None = None
    robot: RobotSpec = field(default_factory=RobotSpec)
    link_length: float = 1.2
    payload_radius: float = 0.05
    payload_mass: float = 2.0
    robots: tuple[RobotSpec, ...] | None = None

    def __post_init__(self):
        if self.robots is not None:
            robots = tuple(self.robots)
            if not robots or not all(isinstance(r, RobotSpec) for r in robots):
                raise ValueError(
                    f"TeamSpec.robots must be one or more RobotSpec, got {self.robots!r}"
                )
            if self.robot not in (RobotSpec(), robots[0]):
                raise ValueError(
                    "TeamSpec: give robot (every robot alike) or robots (one per robot), not both"
                )
            if self.n_robots is not None and self.n_robots != len(robots):
                raise ValueError(
                    f"TeamSpec.n_robots ({self.n_robots}) must equal len(robots) ({len(robots)})"
                )
            object.__setattr__(self, "robots", robots)
            object.__setattr__(self, "robot", robots[0])
            object.__setattr__(self, "n_robots", len(robots))
        elif self.n_robots is None:
            object.__setattr__(self, "n_robots", 2)
        if int(self.n_robots) != self.n_robots or self.n_robots < 1:
            raise ValueError(f"TeamSpec.n_robots must be an integer >= 1, got {self.n_robots}")
        if not self.link_length > 0:
            raise ValueError(f"TeamSpec.link_length must be > 0, got {self.link_length}")

    @property
    def robot_specs(self) -> tuple[RobotSpec, ...]:
        """One :class:`RobotSpec` per robot, in robot order."""
        return self.robots if self.robots is not None else (self.robot,) * self.n_robots

    @property
    def command_bounds(self) -> np.ndarray:
        """``[n_robots, 3]``: each robot's (vx, vy, yaw rate) command bounds
        (:attr:`RobotSpec.command_bounds`)."""
        return np.stack([r.command_bounds for r in self.robot_specs])

    def anchors(self) -> np.ndarray:
        """Robot attachment points in the payload frame, shape ``[n_robots, 2]``."""
        n = self.n_robots
        if n == 1:
            return np.zeros((1, 2))
        if n == 2:
            half = self.link_length / 2
            return np.array([[-half, 0.0], [half, 0.0]])
        circumradius = self.link_length / (2 * math.sin(math.pi / n))
        angles = math.pi / 2 + 2 * math.pi * np.arange(n) / n
        return circumradius * np.stack([np.cos(angles), np.sin(angles)], -1)

    @property
    def side_by_side_width(self) -> float:
        """Width of a two-robot team moving perpendicular to its rod, headings along the
        motion: the link plus half of each end robot's width."""
        specs = self.robot_specs
        return self.link_length + (specs[0].width + specs[-1].width) / 2

    @property
    def radius(self) -> float:
        """Radius of the disc around the payload centre that holds the whole team."""
        reach = np.linalg.norm(self.anchors(), axis=-1)
        robots = max(
            float(r) + spec.radius for r, spec in zip(reach, self.robot_specs, strict=True)
        )
        return max(robots, float(reach.max()) + self.payload_radius)


#: The second robot of the ``"hetero"`` team: slower (60 % of the default command
#: bounds: 0.6 m/s forward, 0.3 m/s sideways, 0.9 rad/s) and less agile (40 % of the
#: planar actuators' force and torque limits: 60 N, 12 N m, so at most 4 m/s^2 where the
#: first robot reaches 10 m/s^2); same footprint and mass.
SLOW_ROBOT = RobotSpec(
    max_speed=0.6, max_lateral_speed=0.3, max_yaw_rate=0.9, max_force=60.0, max_torque=12.0
)
#: The second robot of the ``"follower"`` team: half the default command bounds (0.5 m/s,
#: 0.25 m/s, 0.75 rad/s) and 15 % of its force and torque limits (22.5 N, 4.5 N m: at most
#: 1.5 m/s^2 on its own), so the first robot drags the team and sets its path, while the
#: follower still turns its own body under the rod; same footprint and mass.
WEAK_FOLLOWER = RobotSpec(
    max_speed=0.5, max_lateral_speed=0.25, max_yaw_rate=0.75, max_force=22.5, max_torque=4.5
)
#: The second "robot" of the ``"cart"`` team: a cart bolted to the rod (a fixed platform, so
#: its heading is the rod's) whose drive is all but off (1.5 N, 0.3 N m), so whatever it
#: commands, the first robot tows it: the limit of a team in which one robot's actions
#: cannot change the cost. Its commands still enter the opposing-command cost ``c_m``;
#: ``--opposing-weight 0`` drops that term.
CART = RobotSpec(
    max_speed=0.5,
    max_lateral_speed=0.25,
    max_yaw_rate=0.75,
    max_force=1.5,
    max_torque=0.3,
    platform="fixed",
)
#: Named teams (the recipes' ``--team``): ``"default"``, the paper's two identical robots;
#: ``"hetero"``, a default first robot and :data:`SLOW_ROBOT` second; ``"follower"``, a
#: default leader and :data:`WEAK_FOLLOWER`, a team whose robots play different roles;
#: ``"cart"``, a default robot towing :data:`CART`.
TEAMS = {
    "default": TeamSpec(),
    "hetero": TeamSpec(robots=(RobotSpec(), SLOW_ROBOT)),
    "follower": TeamSpec(robots=(RobotSpec(), WEAK_FOLLOWER)),
    "cart": TeamSpec(robots=(RobotSpec(), CART)),
}


def make_team(team: str | TeamSpec) -> TeamSpec:
    """A :data:`TEAMS` entry by name (or a :class:`TeamSpec` as it is).

    Examples:
        >>> make_team("hetero").robot_specs[1].max_speed
        0.6
        >>> [r.platform for r in make_team("cart").robot_specs]
        ['rotating', 'fixed']
        >>> make_team("trio")
        Traceback (most recent call last):
        ...
        ValueError: team must be one of ['default', 'hetero', 'follower', 'cart'] or a TeamSpec, got 'trio'
    """
    if isinstance(team, TeamSpec):
        return team
    if team not in TEAMS:
        raise ValueError(f"team must be one of {list(TEAMS)} or a TeamSpec, got {team!r}")
    return TEAMS[team]


def add_team(root: mjcf.RootElement, team: TeamSpec, controller) -> None:
    """Add the team's bodies, joints, sensors and equalities to ``root``.

    ``controller`` adds the actuators that track the velocity commands (see
    :mod:`torchrl_collab.envs.controllers`).
    """
    for i, robot in enumerate(team.robot_specs):
        half = [robot.length / 2, robot.width / 2, 0.05]
        body = root.worldbody.add("body", name=f"robot{i}", pos=[0, 0, ROBOT_HEIGHT])
        for axis, kind, joint in ((0, "slide", "x"), (1, "slide", "y"), (2, "hinge", "yaw")):
            direction = [0.0, 0.0, 0.0]
            direction[axis] = 1.0
            body.add("joint", name=f"robot{i}_{joint}", type=kind, axis=direction)
        body.add(
            "geom",
            name=f"robot{i}_body",
            type="box",
            size=half,
            mass=robot.mass,
            contype=TEAM_BIT,
            conaffinity=OBSTACLE_BIT,
            rgba=[0.2, 0.4, 0.8, 1],
        )
        body.add("site", name=f"robot{i}_centre", size=[0.02])
        # a little larger than the body so that contact points on its surface fall inside
        add_collision_points(body, f"robot{i}", robot, margin=0.01, half_height=half[2] + 0.02)
        controller.add_actuators(root, body, prefix=f"robot{i}", robot=robot)

    payload = root.worldbody.add("body", name="payload", pos=[0, 0, PAYLOAD_HEIGHT])
    for axis, kind, joint in ((0, "slide", "x"), (1, "slide", "y"), (2, "hinge", "yaw")):
        direction = [0.0, 0.0, 0.0]
        direction[axis] = 1.0
        payload.add("joint", name=f"payload_{joint}", type=kind, axis=direction)
    anchors = team.anchors()
    add_payload_geometry(payload, team)
    for i, (anchor, robot) in enumerate(zip(anchors, team.robot_specs, strict=True)):
        payload.add("site", name=f"payload_anchor{i}", pos=[anchor[0], anchor[1], 0], size=[0.02])
        # a connect leaves the robot's yaw free (a rotating platform); a weld also aligns the
        # two sites' frames, so the robot's heading is the payload's
        root.equality.add(
            "connect" if robot.platform == "rotating" else "weld",
            name=f"platform{i}",
            site1=f"payload_anchor{i}",
            site2=f"robot{i}_centre",
            solref=[0.02, 1],
        )


def add_collision_points(
    body, prefix: str, robot: RobotSpec, *, margin: float, half_height: float, z: float = 0.0
) -> None:
    """Four collision points ``{prefix}_point0..3`` on ``body``: box sites over the quadrants
    of the robot's footprint (FL, FR, RL, RR order: +x+y, +x-y, -x-y, -x+y), each
    ``margin`` wider than its quadrant, ``2 half_height`` tall, centred at height ``z``."""
    quarter = [robot.length / 4 + margin, robot.width / 4 + margin, half_height]
    for q, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, -1), (-1, 1))):
        body.add(
            "site",
            name=f"{prefix}_point{q}",
            type="box",
            size=quarter,
            pos=[sx * robot.length / 4, sy * robot.width / 4, z],
            rgba=[1, 0, 0, 0.1],
        )


def add_payload_geometry(payload, team: TeamSpec) -> None:
    """The payload's rods (capsules between neighbouring anchors, colliding with obstacles),
    a collision-point site over each, or a small puck for a single robot."""
    anchors = team.anchors()
    segments = payload_segments(anchors)
    rod_mass = team.payload_mass / max(len(segments), 1)
    for k, (a, b) in enumerate(segments):
        payload.add(
            "geom",
            name=f"payload_rod{k}",
            type="capsule",
            size=[team.payload_radius],
            fromto=[a[0], a[1], 0, b[0], b[1], 0],
            mass=rod_mass,
            contype=TEAM_BIT,
            conaffinity=OBSTACLE_BIT,
            rgba=[0.85, 0.6, 0.1, 1],
        )
        centre, length = (a + b) / 2, float(np.linalg.norm(b - a))
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        payload.add(
            "site",
            name=f"payload_point{k}",
            type="box",
            size=[
                length / 2 + team.payload_radius + 0.02,
                team.payload_radius + 0.02,
                team.payload_radius + 0.02,
            ],
            pos=[centre[0], centre[1], 0],
            euler=[0, 0, yaw],
            rgba=[1, 0, 0, 0.1],
        )
    if not segments:  # a single robot: a small puck so the payload has inertia
        payload.add(
            "geom",
            name="payload_rod0",
            type="sphere",
            size=[team.payload_radius],
            mass=team.payload_mass,
            contype=0,
            conaffinity=0,
        )


def add_collision_sensors(
    root: mjcf.RootElement, team: TeamSpec, obstacle_body: str | None = None
) -> list[str]:
    """Contact sensors (count of contacts inside each collision-point site); returns their names.

    The robots' points come first (robot-major, 4 each), then the payload's. With
    ``obstacle_body``, a sensor only matches contacts with the geoms of that body's
    subtree (:data:`OBSTACLES_BODY`, where the scenes put every obstacle: the legged
    team's feet touch a floor that must not count).
    """
    names = []
    for i in range(team.n_robots):
        for q in range(4):
            names.append(f"robot{i}_point{q}")
    names.extend(f"payload_point{k}" for k in range(len(payload_segments(team.anchors()))))
    for name in names:
        match = {} if obstacle_body is None else {"subtree2": obstacle_body}
        root.sensor.add(
            "contact",
            name=f"{name}_contact",
            site=name,
            data="found",
            reduce="mindist",
            num=1,
            **match,
        )
    return names


def add_contact_position_sensors(
    root: mjcf.RootElement, names: list[str], obstacle_body: str | None = None
) -> list[str]:
    """A second contact sensor on each collision-point site, reading where it touched.

    Sensor ``{name}_where`` (``data="pos"``, the contact of smallest distance in the
    site) gives the world position ``(x, y, z)`` of that contact; it reads zeros when
    the site touches nothing. ``names`` are the sites of :func:`add_collision_sensors`;
    returns the new sensors' names, in the same order.

    Examples:
        >>> from torchrl_collab.envs import TransportEnv
        >>> env = TransportEnv("gate", num_envs=1, seed=0, num_threads=1, contact_positions=True)
        >>> int(env.mj_model.sensor("robot0_point1_where").dim[0])  # x, y, z
        3
    """
    out = []
    for name in names:
        match = {} if obstacle_body is None else {"subtree2": obstacle_body}
        out.append(f"{name}_where")
        root.sensor.add(
            "contact", name=out[-1], site=name, data="pos", reduce="mindist", num=1, **match
        )
    return out


def payload_segments(anchors: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The payload's rods as (start, end) anchor pairs in its frame: none for one robot,
    the one rod between two, the polygon's edges for more."""
    n = len(anchors)
    if n < 2:
        return []
    if n == 2:
        return [(anchors[0], anchors[1])]
    return [(anchors[k], anchors[(k + 1) % n]) for k in range(n)]


class PlanarTeamModel:
    """Builds the planar team (:func:`add_team`) and reads and places it in a batch.

    ``qpos`` holds world coordinates directly (slide x, slide y, hinge yaw per body),
    so reading is indexing. The counterpart for legged robots is
    :class:`~torchrl_collab.envs.legged.LeggedTeamModel`; the env only uses the
    methods both share.
    """

    name = "planar"
    gravity = False
    default_timestep = 0.0175
    #: implicit in the actuators' velocity gains: keeps the stiff velocity actuators stable
    #: at the coarse timestep
    integrator = "implicitfast"
    #: the range-finder rays' height in the robot body's frame (above the robots, under
    #: the payload), for a check against MuJoCo's own rays
    range_height = RANGE_HEIGHT - ROBOT_HEIGHT
    #: contact sensors match any contact in their sites (only obstacles can touch the team)
    obstacle_body = None

    def __init__(self, team: TeamSpec):
        self.team = team

    def build(self, root, controller) -> None:
        add_team(root, self.team, controller)

    def bind(self, model) -> None:
        n = self.team.n_robots

        def qadr(name):
            return int(model.joint(name).qposadr[0])

        def vadr(name):
            return int(model.joint(name).dofadr[0])

        self.xy_q = torch.tensor(
            [[qadr(f"robot{i}_x"), qadr(f"robot{i}_y")] for i in range(n)]
        ).reshape(-1)
        self.yaw_q = torch.tensor([qadr(f"robot{i}_yaw") for i in range(n)])
        self.xy_v = torch.tensor(
            [[vadr(f"robot{i}_x"), vadr(f"robot{i}_y")] for i in range(n)]
        ).reshape(-1)
        self.yaw_v = torch.tensor([vadr(f"robot{i}_yaw") for i in range(n)])
        self.payload_q = torch.tensor([qadr("payload_x"), qadr("payload_y"), qadr("payload_yaw")])
        #: [n]: robots on a fixed platform, whose heading :meth:`place` sets to the payload's
        self.fixed = torch.tensor([r.platform == "fixed" for r in self.team.robot_specs])

    # index_select, not qpos[:, index]: the same columns, at a fraction of the cost on small rows
    def pose(self, qpos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The robots' planar position ``[B, n, 2]`` and yaw ``[B, n]``."""
        position = qpos.index_select(1, self.xy_q).view(qpos.shape[0], -1, 2)
        return position, qpos.index_select(1, self.yaw_q)

    def read(self, qpos: torch.Tensor, qvel: torch.Tensor):
        """Planar position ``[B, n, 2]``, yaw ``[B, n, 1]``, velocity ``[B, n, 2]``, yaw
        rate ``[B, n, 1]`` of the robots and the payload's ``(x, y, yaw)`` ``[B, 3]``."""
        B, n = qpos.shape[0], self.team.n_robots
        return (
            qpos.index_select(1, self.xy_q).view(B, n, 2),
            qpos.index_select(1, self.yaw_q).unsqueeze(-1),
            qvel.index_select(1, self.xy_v).view(B, n, 2),
            qvel.index_select(1, self.yaw_v).unsqueeze(-1),
            qpos.index_select(1, self.payload_q),
        )

    def fallen(self, qpos: torch.Tensor) -> torch.Tensor:
        """Planar bases never fall: ``[B, n]`` of False."""
        return torch.zeros(qpos.shape[0], self.team.n_robots, dtype=torch.bool)

    def place(
        self,
        qpos: torch.Tensor,
        rows: torch.Tensor,
        robots: torch.Tensor,
        robot_yaw: torch.Tensor,
        centre: torch.Tensor,
        heading: torch.Tensor,
    ) -> None:
        """Write the robots' and the payload's poses into rows ``rows`` of ``qpos``; a robot
        on a fixed platform takes the payload's ``heading`` instead of its ``robot_yaw``."""
        k = robots.shape[0]
        if self.fixed.any():
            robot_yaw = torch.where(self.fixed, heading[:, None].to(robot_yaw), robot_yaw)
        qpos[rows, self.xy_q] = robots.reshape(k, -1)
        qpos[rows, self.yaw_q] = robot_yaw
        qpos[rows, self.payload_q] = torch.cat([centre, heading[:, None]], -1)
