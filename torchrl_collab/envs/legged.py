"""The legged team: Go2 quadrupeds with a rod fixed to a rotating platform on each trunk.

Each robot is a free body (its trunk) with twelve leg joints
(:mod:`torchrl_collab.envs.go2`) and, on its back, a platform on a yaw hinge. The rod is
fixed to every platform, as in the paper's real setup: it is a body of the first robot's
platform (a fixed attachment costs no degree of freedom and no constraint) and is
*welded* to the other platforms, so the team is one rigid assembly in which each trunk
can still turn under the rod. Gravity is on and the feet stand on a floor.

The env reads the same quantities as for the planar team, from the free joints: a trunk's
planar position and world-frame planar velocity, its heading (yaw of the trunk's x axis)
and yaw rate (world z component of its angular velocity).

A robot has **fallen** when its trunk centre drops below :data:`FALL_HEIGHT` or its trunk
tilts more than :data:`FALL_TILT` from upright; the env ends such an episode as a failure
(termination, no bootstrap).

Contacts: the four collision points of each robot are tall boxes over the quadrants of its
footprint, from the floor to above its platform, so a touch of any part (trunk, leg,
platform) counts; they match only contacts with geoms of the world body (the obstacles),
and the floor lives in its own body so that footsteps never count.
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


class LeggedTeamModel:
    """Builds the legged team into a PyMJCF root and reads and places it in a batch.

    Args:
        team: the :class:`~torchrl_collab.envs.team.TeamSpec` (footprint, rod, masses).
        spec: the quadruped's :class:`~torchrl_collab.envs.go2.Go2Spec`.
    """

    name = "go2"
    gravity = True
    default_timestep = 0.005
    #: contact sensors match only contacts with the obstacles, not the floor's
    obstacle_body = OBSTACLES_BODY

    def __init__(self, team: TeamSpec, spec: Go2Spec = GO2):
        self.team, self.spec = team, spec
        self.range_height = LEGGED_RANGE_HEIGHT - TRUNK_HEIGHT  # in the trunk frame

    # ------------------------------------------------------------------ model
    def build(self, root, controller) -> None:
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
        team = self.team
        anchors = team.anchors()
        for i, ((ax, ay), robot) in enumerate(zip(anchors, team.robot_specs, strict=True)):
            body = root.worldbody.add(
                "body", name=f"robot{i}", pos=[float(ax), float(ay), TRUNK_HEIGHT]
            )
            body.add("freejoint", name=f"robot{i}_root")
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
            quarter = [robot.length / 4 + 0.03, robot.width / 4 + 0.03, half_z]
            for q, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, -1), (-1, 1))):
                body.add(
                    "site",
                    name=f"robot{i}_point{q}",
                    type="box",
                    size=quarter,
                    pos=[sx * robot.length / 4, sy * robot.width / 4, top - half_z],
                    rgba=[1, 0, 0, 0.1],
                )
            platform = body.add("body", name=f"robot{i}_platform", pos=[0, 0, PLATFORM_OFFSET])
            platform.add(
                "joint", name=f"robot{i}_platform", type="hinge", axis=[0, 0, 1], damping=0.2
            )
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
            controller.add_actuators(root, body, prefix=f"robot{i}", robot=robot)
            if i == 0:
                first_platform = platform

        # The payload frame sits at the rod's centre; on the first platform it is offset
        # by -anchor0 (its reference pose has every yaw at zero).
        self._payload_offset = (
            -float(anchors[0][0]),
            -float(anchors[0][1]),
            ROD_OFFSET - PLATFORM_OFFSET,
        )
        payload = first_platform.add("body", name="payload", pos=list(self._payload_offset))
        add_payload_geometry(payload, team)
        for i in range(1, team.n_robots):
            # the weld's reference pose is the one of qpos0 (all yaws zero, rod on the anchors)
            root.equality.add(
                "weld",
                name=f"platform{i}",
                body1="payload",
                body2=f"robot{i}_platform",
                solref=[0.01, 1],
            )

    # ------------------------------------------------------------ binding
    def bind(self, model) -> None:
        n = self.team.n_robots

        def qadr(name):
            return int(model.joint(name).qposadr[0])

        def vadr(name):
            return int(model.joint(name).dofadr[0])

        root_q = torch.tensor([qadr(f"robot{i}_root") for i in range(n)])
        root_v = torch.tensor([vadr(f"robot{i}_root") for i in range(n)])
        self.xy_q = (root_q[:, None] + torch.arange(2)).reshape(-1)
        self.z_q = root_q + 2
        self.quat_q = (root_q[:, None] + 3 + torch.arange(4)).reshape(-1)
        self.xy_v = (root_v[:, None] + torch.arange(2)).reshape(-1)
        self.ang_v = (root_v[:, None] + 3 + torch.arange(3)).reshape(-1)
        self.platform_q = torch.tensor([qadr(f"robot{i}_platform") for i in range(n)])
        self.legs_q = torch.tensor([qadr(j) for i in range(n) for j in joint_names(f"robot{i}")])
        self.set_stance(stance_pose(self.spec), TRUNK_HEIGHT)

    def set_stance(self, pose: torch.Tensor, height: float) -> None:
        """Stand the robots in joint pose ``pose`` ``[12]`` at trunk height ``height`` at
        reset (the env passes its controller's :meth:`stance`)."""
        self._stance = torch.as_tensor(pose, dtype=torch.float64).repeat(self.team.n_robots)
        self._height = float(height)

    # ------------------------------------------------------------ reading
    def pose(self, qpos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The trunks' planar position ``[B, n, 2]`` and yaw ``[B, n]``."""
        B = qpos.shape[0]
        return qpos[:, self.xy_q].view(B, -1, 2), quat_yaw(qpos[:, self.quat_q].view(B, -1, 4))

    def read(self, qpos: torch.Tensor, qvel: torch.Tensor):
        """Planar position ``[B, n, 2]``, yaw ``[B, n, 1]``, planar velocity ``[B, n, 2]``,
        yaw rate ``[B, n, 1]`` of the trunks and the payload's ``(x, y, yaw)`` ``[B, 3]``."""
        B, n = qpos.shape[0], self.team.n_robots
        quat = qpos[:, self.quat_q].view(B, n, 4)
        position = qpos[:, self.xy_q].view(B, n, 2)
        yaw = quat_yaw(quat).unsqueeze(-1)
        velocity = qvel[:, self.xy_v].view(B, n, 2)
        w, x, y, z = quat.unbind(-1)
        row = torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
        yaw_rate = (row * qvel[:, self.ang_v].view(B, n, 3)).sum(-1, keepdim=True)
        # the payload rides on the first platform: trunk0 * hinge0, then its offset
        half = qpos[:, self.platform_q[0]] / 2
        zero = torch.zeros_like(half)
        turn = torch.stack([half.cos(), zero, zero, half.sin()], -1)
        trunk0, platform_quat = quat[:, 0], _quat_mul(quat[:, 0], turn)
        offset = torch.tensor(self._payload_offset, dtype=qpos.dtype).expand(B, 3)
        lift = torch.tensor([0.0, 0.0, PLATFORM_OFFSET], dtype=qpos.dtype).expand(B, 3)
        centre = (
            position[:, 0]
            + quat_rotate(trunk0, lift)[:, :2]
            + quat_rotate(platform_quat, offset)[:, :2]
        )
        payload = torch.cat([centre, quat_yaw(platform_quat).unsqueeze(-1)], -1)
        return position, yaw, velocity, yaw_rate, payload

    def fallen(self, qpos: torch.Tensor) -> torch.Tensor:
        """``[B, n]``: trunk below :data:`FALL_HEIGHT` or tilted past :data:`FALL_TILT`."""
        B, n = qpos.shape[0], self.team.n_robots
        height = qpos[:, self.z_q]
        up = quat_up_z(qpos[:, self.quat_q].view(B, n, 4))
        return (height < FALL_HEIGHT) | (up < math.cos(FALL_TILT))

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
        k, n = robots.shape[:2]
        half = robot_yaw / 2
        quat = torch.stack(
            [half.cos(), torch.zeros_like(half), torch.zeros_like(half), half.sin()], -1
        )  # [k, n, 4]
        qpos[rows, self.xy_q] = robots.reshape(k, -1)
        qpos[rows, self.z_q] = torch.full((k, n), self._height, dtype=qpos.dtype)
        qpos[rows, self.quat_q] = quat.reshape(k, -1)
        turn = heading[:, None] - robot_yaw
        qpos[rows, self.platform_q] = torch.atan2(turn.sin(), turn.cos())
        qpos[rows, self.legs_q] = self._stance.expand(k, -1)
        del centre  # the rod rides on the first platform: its pose follows from the above
