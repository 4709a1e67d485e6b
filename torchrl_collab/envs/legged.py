"""The legged team: Go2 quadrupeds with a rod fixed to a rotating platform on each trunk.

Each robot is a trunk with twelve leg joints (:mod:`torchrl_collab.envs.go2`) and, on its
back, a platform on a yaw hinge; the rod is fixed to every platform, as in the paper's real
setup. The team is built as **one kinematic tree**, with no closed loop and so no equality
constraint: robot 0's trunk is the free root, its platform turns on a hinge, the rod is a
body of that platform, every other platform is a body of the rod, and every other trunk
hangs below its platform on a yaw hinge. Each hinge's angle is the platform's yaw minus the
trunk's (the other robots' hinges turn about ``-z`` for that). The same assembly with every
trunk free and the rod *welded* to the other platforms (the model until December 2026) has
6 more degrees of freedom per extra robot and 6 constraint rows per weld, which the solver
handled at every step. Gravity is on and the feet stand on a floor.

The env reads the same quantities as for the planar team: a trunk's planar position and
world-frame planar velocity, its heading (yaw of the trunk's x axis) and yaw rate (world z
component of its angular velocity), through :class:`TeamKinematics` (robot 0 from its free
joint, the others along the tree).

A robot has **fallen** when its trunk centre drops below :data:`FALL_HEIGHT` or its trunk
tilts more than :data:`FALL_TILT` from upright; the env ends such an episode as a failure
(termination, no bootstrap).

Contacts: the four collision points of each robot are tall boxes over the quadrants of its
footprint, from the floor to above its platform, so a touch of any part (trunk, leg,
platform) counts; they match only contacts with the obstacles' subtree, and the floor lives
in its own body so that footsteps never count.
"""

from __future__ import annotations

import math

import torch

from torchrl_collab.envs.go2 import GO2, Go2Spec, add_go2, joint_names, leg_ik
from torchrl_collab.envs.team import (
    OBSTACLE_BIT,
    OBSTACLES_BODY,
    TEAM_BIT,
    TeamSpec,
    add_collision_points,
    add_payload_geometry,
)

FLOOR_BIT = 4
#: Walking height of the trunk centre, m (the gait's nominal stance height).
TRUNK_HEIGHT = 0.30
#: Height of the platform body's origin above the trunk centre, m.
PLATFORM_OFFSET = 0.077
#: Rod centre above the trunk centre, m (platform top plus the rod radius of 0.05).
ROD_OFFSET = 0.147
#: A trunk centre below this height (m) is a fall.
FALL_HEIGHT = 0.15
#: A trunk tilted more than this from upright (rad, about 40 degrees) is a fall.
FALL_TILT = 0.7
#: Height of the range-finder rays over the floor, m: above the rod (top at 0.50 m) and
#: below the obstacles' tops (0.6 m), so a ray meets obstacles only. The rays stay
#: horizontal when the trunk tilts (:mod:`~torchrl_collab.envs.ranging`).
LEGGED_RANGE_HEIGHT = 0.55


def quat_yaw(quat: torch.Tensor) -> torch.Tensor:
    """Heading of a body's x axis from its ``(w, x, y, z)`` quaternion, ``[...]``.

    ``yaw = atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))``.

    Examples:
        >>> import math, torch
        >>> q = torch.tensor([math.cos(0.3), 0.0, 0.0, math.sin(0.3)])  # yaw 0.6
        >>> round(float(quat_yaw(q)), 6)
        0.6
    """
    w, x, y, z = quat.unbind(-1)
    return torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_up_z(quat: torch.Tensor) -> torch.Tensor:
    """World z component of the body's z axis (the cosine of its tilt), ``1 - 2 (x^2 + y^2)``."""
    _, x, y, _ = quat.unbind(-1)
    return 1 - 2 * (x * x + y * y)


def quat_rotate_inverse(quat: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """``R(quat)^T vec``: a world vector in the body frame, ``[..., 3]``."""
    w, u = quat[..., :1], quat[..., 1:]
    t = 2 * torch.linalg.cross(u, vec, dim=-1)
    return vec - w * t + torch.linalg.cross(u, t, dim=-1)


def quat_rotate(quat: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """``R(quat) vec``: a body vector in the world frame, ``[..., 3]``.

    Examples:
        >>> import math, torch
        >>> q = torch.tensor([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
        >>> quat_rotate(q, torch.tensor([1.0, 0.0, 0.0])).round(decimals=6).tolist()
        [0.0, 1.0, 0.0]
        >>> quat_rotate_inverse(q, torch.tensor([0.0, 1.0, 0.0])).round(decimals=6).tolist()
        [1.0, 0.0, 0.0]
    """
    w, u = quat[..., :1], quat[..., 1:]
    t = 2 * torch.linalg.cross(u, vec, dim=-1)
    return vec + w * t + torch.linalg.cross(u, t, dim=-1)


def _quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of ``(w, x, y, z)`` quaternions."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def stance_pose(spec: Go2Spec = GO2, height: float = TRUNK_HEIGHT) -> torch.Tensor:
    """Joint angles ``[12]`` of the standing stance: every foot under its thigh at ``height``."""
    sides = spec.sides()
    feet = torch.stack(
        [torch.zeros(4), sides * spec.thigh_offset, torch.full((4,), -(height - spec.foot_radius))],
        -1,
    )
    return leg_ik(feet, side=sides, spec=spec).reshape(12)


def _quat_z(angle: torch.Tensor) -> torch.Tensor:
    """The ``(w, x, y, z)`` quaternion of a turn by ``angle`` about z, ``[..., 4]``."""
    half = angle / 2
    zero = torch.zeros_like(half)
    return torch.stack([half.cos(), zero, zero, half.sin()], -1)


def _rotate_z(angle: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """``Rz(angle) vec``, broadcasting ``angle [...]`` against ``vec [..., 3]``."""
    c, s = angle.cos(), angle.sin()
    x, y, z = vec.unbind(-1)
    return torch.stack([c * x - s * y, s * x + c * y, z.expand_as(c * x)], -1)


class TeamKinematics:
    """World pose and velocity of every trunk (and the rod) of the legged team's tree.

    Robot 0's trunk has the free joint: position ``p0``, orientation ``R0`` (quaternion
    ``q0``), world linear velocity ``v0`` and body angular velocity ``w0`` (MuJoCo's free
    joint layout; ``omega0 = R0 w0`` in the world). Its platform sits ``h`` above the
    trunk centre on a hinge of angle ``theta_0``; trunk ``i`` sits at ``c_i`` in that
    platform's frame and turns under its own platform by ``theta_i`` (``c_0 = -h``: the
    formulas below give robot 0 itself for ``i = 0``). With ``e = R0 e_z``::

        p_i     = p0 + R0 (h + Rz(theta_0) c_i)
        q_i     = q0 * qz(theta_0 - theta_i)
        omega_i = omega0 + (dtheta_0 - dtheta_i) e
        v_i     = v0 + omega0 x R0 h + (omega0 + dtheta_0 e) x R0 Rz(theta_0) c_i

    The rod's centre is ``p0 + R0 (h + Rz(theta_0) r)`` with ``r`` its offset on platform
    0, its heading the yaw of ``q0 * qz(theta_0)``. Batched over envs and robots in torch;
    the offsets are read from the compiled model.

    Args:
        model: the compiled ``mujoco.MjModel`` of a legged team.
        n_robots: robots in the team.

    Examples:
        >>> import math, torch
        >>> from torchrl_collab.envs import TransportEnv
        >>> env = TransportEnv("gate", num_envs=1, robot="go2", seed=0)
        >>> kin = env.team_model.kinematics
        >>> qpos = torch.from_numpy(env.mj_model.qpos0.copy())[None]
        >>> kin.pose(qpos)[0][0].round(decimals=3).tolist()  # the rod's anchors, trunk height
        [[-0.6, 0.0, 0.3], [0.6, 0.0, 0.3]]
        >>> qpos[0, kin.hinge_q[0]] = math.pi / 2  # robot 0's platform turned a quarter left
        >>> position, quat = kin.pose(qpos)
        >>> position[0, 1].round(decimals=3).tolist(), round(float(quat_yaw(quat)[0, 1]), 3)
        ([-0.6, 1.2, 0.3], 1.571)
    """

    def __init__(self, model, n_robots: int):
        root = model.joint("robot0_root")
        q, v = int(root.qposadr[0]), int(root.dofadr[0])
        self.pos_q, self.quat_q = q + torch.arange(3), q + 3 + torch.arange(4)
        self.lin_v, self.ang_v = v + torch.arange(3), v + 3 + torch.arange(3)
        hinges = [model.joint(f"robot{i}_platform") for i in range(n_robots)]
        self.hinge_q = torch.tensor([int(j.qposadr[0]) for j in hinges])
        self.hinge_v = torch.tensor([int(j.dofadr[0]) for j in hinges])
        body = model.body
        names = ["robot0_platform", "payload"]
        names += [f"robot{i}{part}" for i in range(1, n_robots) for part in ("_platform", "")]
        if any(body(name).quat.tolist() != [1.0, 0.0, 0.0, 0.0] for name in names):
            raise ValueError(
                f"TeamKinematics: the bodies {names} must not be rotated in their parents"
            )
        lift = torch.as_tensor(body("robot0_platform").pos.copy(), dtype=torch.float64)
        rod = torch.as_tensor(body("payload").pos.copy(), dtype=torch.float64)
        offsets = [-lift]
        for i in range(1, n_robots):
            offsets.append(
                rod
                + torch.as_tensor(body(f"robot{i}_platform").pos.copy(), dtype=torch.float64)
                + torch.as_tensor(body(f"robot{i}").pos.copy(), dtype=torch.float64)
            )
        self.lift, self.rod, self.offsets = lift, rod, torch.stack(offsets)

    def pose(self, qpos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every trunk's world position ``[B, n, 3]`` and quaternion ``[B, n, 4]``."""
        q0, theta = qpos[:, self.quat_q], qpos[:, self.hinge_q]
        theta0 = theta[:, :1]
        lift, offsets = self.lift.to(q0.dtype), self.offsets.to(q0.dtype)
        arm = quat_rotate(q0[:, None], lift + _rotate_z(theta0, offsets))
        return qpos[:, None, self.pos_q] + arm, _quat_mul(q0[:, None], _quat_z(theta0 - theta))

    def velocity(self, qpos: torch.Tensor, qvel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every trunk's world linear and angular velocity, ``[B, n, 3]`` each."""
        q0, theta, rate = qpos[:, self.quat_q], qpos[:, self.hinge_q], qvel[:, self.hinge_v]
        omega0 = quat_rotate(q0, qvel[:, self.ang_v])
        up = quat_rotate(q0, torch.tensor([0.0, 0.0, 1.0], dtype=q0.dtype).expand_as(omega0))
        omega = omega0[:, None] + (rate[:, :1] - rate)[..., None] * up[:, None]
        lever = quat_rotate(q0, self.lift.to(q0.dtype).expand_as(omega0))
        arm = quat_rotate(q0[:, None], _rotate_z(theta[:, :1], self.offsets.to(q0.dtype)))
        platform_omega = omega0 + rate[:, :1] * up
        linear = (
            qvel[:, None, self.lin_v]
            + torch.linalg.cross(omega0, lever, dim=-1)[:, None]
            + torch.linalg.cross(platform_omega[:, None].expand_as(arm), arm, dim=-1)
        )
        return linear, omega

    def payload(self, qpos: torch.Tensor) -> torch.Tensor:
        """The rod's planar pose ``(x, y, yaw)``, ``[B, 3]``."""
        q0, theta0 = qpos[:, self.quat_q], qpos[:, self.hinge_q[0]]
        arm = self.lift.to(q0.dtype) + _rotate_z(theta0, self.rod.to(q0.dtype))
        centre = qpos[:, self.pos_q] + quat_rotate(q0, arm)
        platform = _quat_mul(q0, _quat_z(theta0))
        return torch.cat([centre[:, :2], quat_yaw(platform).unsqueeze(-1)], -1)


#: The trunk sensors of :func:`add_trunk_sensors`, per robot, in this order (13 numbers).
TRUNK_SENSORS = (
    ("quat", "framequat", 4),
    ("pos", "framepos", 3),
    ("vel", "velocimeter", 3),
    ("gyro", "gyro", 3),
)


def add_trunk_sensors(root, n_robots: int) -> None:
    """Per robot ``i``: ``robot{i}_quat`` and ``robot{i}_pos`` (the trunk's world pose),
    ``robot{i}_vel`` and ``robot{i}_gyro`` (its linear and angular velocity in the trunk
    frame, at the trunk centre): what a legged controller reads at every tick.

    MuJoCo computes them in C inside every physics step, before it integrates, so they
    describe the state one physics step (5 ms) before the one the step leaves, as an
    on-board estimator would; the env itself reads the exact state through
    :class:`TeamKinematics`.
    """
    for i in range(n_robots):
        for key, kind, _ in TRUNK_SENSORS:
            if kind.startswith("frame"):
                root.sensor.add(kind, name=f"robot{i}_{key}", objtype="body", objname=f"robot{i}")
            else:
                root.sensor.add(kind, name=f"robot{i}_{key}", site=f"robot{i}_centre")


class LeggedTeamModel:
    """Builds the legged team into a PyMJCF root and reads and places it in a batch.

    Args:
        team: the :class:`~torchrl_collab.envs.team.TeamSpec` (footprint, rod, masses).
        spec: the quadruped's :class:`~torchrl_collab.envs.go2.Go2Spec`.
    """

    name = "go2"
    gravity = True
    default_timestep = 0.005
    #: semi-implicit Euler (implicit in the joints' damping only): stable with the joint PD
    #: at 5 ms, and cheaper per step than implicitfast, which also differentiates the
    #: actuators' forces and factors a second mass matrix
    integrator = "euler"
    #: contact sensors match only contacts with the obstacles, not the floor's
    obstacle_body = OBSTACLES_BODY

    def __init__(self, team: TeamSpec, spec: Go2Spec = GO2):
        self.team, self.spec = team, spec
        self.range_height = LEGGED_RANGE_HEIGHT - TRUNK_HEIGHT  # in the trunk frame

    # ------------------------------------------------------------------ model
    def build(self, root, controller) -> None:
        """Robot 0 and the rod (:meth:`build_first_robot`), then each other robot's
        platform as a body of the rod with its trunk hanging below it on the yaw hinge, and
        the trunk sensors."""
        payload = self.build_first_robot(root, controller)
        team, anchors = self.team, self.team.anchors()
        for i in range(1, team.n_robots):
            platform = payload.add(
                "body",
                name=f"robot{i}_platform",
                pos=[float(anchors[i][0]), float(anchors[i][1]), PLATFORM_OFFSET - ROD_OFFSET],
            )
            self.add_platform_geom(platform, i)
            trunk = platform.add("body", name=f"robot{i}", pos=[0, 0, -PLATFORM_OFFSET])
            # about -z: the angle is the platform's yaw minus the trunk's, as robot 0's
            trunk.add(
                "joint", name=f"robot{i}_platform", type="hinge", axis=[0, 0, -1], damping=0.2
            )
            self.add_robot(root, trunk, i, controller)
        add_trunk_sensors(root, team.n_robots)

    def build_first_robot(self, root, controller):
        """The floor, robot 0 (the free root) with its platform, and the rod on that
        platform; returns the rod's body, to which the other robots attach."""
        ground = root.worldbody.add("body", name="ground")
        ground.add(
            "geom",
            name="ground",
            type="plane",
            size=[0, 0, 0.05],
            # only geoms with FLOOR_BIT in their affinity (the feet) touch the floor
            contype=FLOOR_BIT,
            conaffinity=0,
            friction=[0.9, 0.02, 0.01],
            rgba=[0.92, 0.92, 0.92, 1],
        )
        team, anchors = self.team, self.team.anchors()
        trunk = root.worldbody.add(
            "body", name="robot0", pos=[float(anchors[0][0]), float(anchors[0][1]), TRUNK_HEIGHT]
        )
        trunk.add("freejoint", name="robot0_root")
        self.add_robot(root, trunk, 0, controller)
        platform = trunk.add("body", name="robot0_platform", pos=[0, 0, PLATFORM_OFFSET])
        platform.add("joint", name="robot0_platform", type="hinge", axis=[0, 0, 1], damping=0.2)
        self.add_platform_geom(platform, 0)
        # The rod's frame sits at its centre; on the first platform it is offset by
        # -anchor0 (the reference pose has every yaw at zero).
        payload = platform.add(
            "body",
            name="payload",
            pos=[-float(anchors[0][0]), -float(anchors[0][1]), ROD_OFFSET - PLATFORM_OFFSET],
        )
        add_payload_geometry(payload, team)
        return payload

    def add_robot(self, root, body, i: int, controller) -> None:
        """Robot ``i``'s trunk, legs, centre site, collision points and actuators, on
        ``body`` (its trunk body)."""
        robot = self.team.robot_specs[i]
        add_go2(
            body,
            prefix=f"robot{i}",
            spec=self.spec,
            team_bit=TEAM_BIT,
            obstacle_bit=OBSTACLE_BIT,
            floor_bit=FLOOR_BIT,
        )
        body.add("site", name=f"robot{i}_centre", size=[0.02])
        # Four collision points over the footprint's quadrants, floor to above the platform.
        top = PLATFORM_OFFSET + 0.05
        half_z = (TRUNK_HEIGHT + top) / 2
        add_collision_points(
            body, f"robot{i}", robot, margin=0.03, half_height=half_z, z=top - half_z
        )
        controller.add_actuators(root, body, prefix=f"robot{i}", robot=robot)

    @staticmethod
    def add_platform_geom(platform, i: int) -> None:
        """Robot ``i``'s platform: a cylinder on ``platform`` that collides with obstacles."""
        platform.add(
            "geom",
            name=f"robot{i}_platform",
            type="cylinder",
            size=[0.06, 0.02],
            mass=0.3,
            contype=TEAM_BIT,
            conaffinity=OBSTACLE_BIT,
            rgba=[0.4, 0.4, 0.4, 1],
        )

    # ------------------------------------------------------------ binding
    def bind(self, model) -> None:
        n = self.team.n_robots
        self.kinematics = TeamKinematics(model, n)
        self.legs_q = torch.tensor(
            [int(model.joint(j).qposadr[0]) for i in range(n) for j in joint_names(f"robot{i}")]
        )
        self.set_stance(stance_pose(self.spec), TRUNK_HEIGHT)

    def set_stance(self, pose: torch.Tensor, height: float) -> None:
        """Stand the robots in joint pose ``pose`` ``[12]`` at trunk height ``height`` at
        reset (the env passes its controller's :meth:`stance`)."""
        self._stance = torch.as_tensor(pose, dtype=torch.float64).repeat(self.team.n_robots)
        self._height = float(height)

    # ------------------------------------------------------------ reading
    def pose(self, qpos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The trunks' planar position ``[B, n, 2]`` and yaw ``[B, n]``."""
        position, quat = self.kinematics.pose(qpos)
        return position[..., :2], quat_yaw(quat)

    def read(self, qpos: torch.Tensor, qvel: torch.Tensor):
        """Planar position ``[B, n, 2]``, yaw ``[B, n, 1]``, planar velocity ``[B, n, 2]``,
        yaw rate ``[B, n, 1]`` of the trunks and the payload's ``(x, y, yaw)`` ``[B, 3]``."""
        position, quat = self.kinematics.pose(qpos)
        linear, angular = self.kinematics.velocity(qpos, qvel)
        return (
            position[..., :2],
            quat_yaw(quat).unsqueeze(-1),
            linear[..., :2],
            angular[..., 2:],
            self.kinematics.payload(qpos),
        )

    def fallen(self, qpos: torch.Tensor) -> torch.Tensor:
        """``[B, n]``: trunk below :data:`FALL_HEIGHT` or tilted past :data:`FALL_TILT`."""
        position, quat = self.kinematics.pose(qpos)
        return (position[..., 2] < FALL_HEIGHT) | (quat_up_z(quat) < math.cos(FALL_TILT))

    # ------------------------------------------------------------ placing
    def place(
        self,
        qpos: torch.Tensor,
        rows: torch.Tensor,
        robots: torch.Tensor,
        robot_yaw: torch.Tensor,
        centre: torch.Tensor,
        heading: torch.Tensor,
    ) -> None:
        """Stand the team at rest: trunks at the stance height with headings
        ``robot_yaw``, legs in the stance pose, platforms turned so that the rod (heading
        ``heading``) sits on its anchors. ``rows`` index ``qpos`` (already reset to qpos0)."""
        k = robots.shape[0]
        kin = self.kinematics
        qpos[rows, kin.pos_q] = torch.cat(
            [robots[:, 0], torch.full((k, 1), self._height, dtype=qpos.dtype)], -1
        )
        qpos[rows, kin.quat_q] = _quat_z(robot_yaw[:, 0]).to(qpos.dtype)
        # every hinge: the platform's yaw (the rod's heading) minus the trunk's
        turn = heading[:, None] - robot_yaw
        qpos[rows, kin.hinge_q] = torch.atan2(turn.sin(), turn.cos()).to(qpos.dtype)
        qpos[rows, self.legs_q] = self._stance.expand(k, -1)
        # the other trunks and the rod hang from robot 0 along the tree: ``robots`` and
        # ``centre`` are where the tree puts them when they sit on the rod's anchors
        del centre
