"""A Unitree Go2 of the project's own: PyMJCF bodies from the published kinematics, and leg IK.

Only facts of the robot are used (link offsets and lengths, masses, joint ranges, torque
limits); the geometry is primitive shapes (a box trunk, capsule legs, sphere feet), so a
team of two steps cheaply in :class:`mujoco.batch.Batch`. No mesh and no third-party model
file is involved.

Frames: the trunk frame has x forward, y left, z up, its origin at the trunk centre, where
the hip (abduction) axes lie. A leg's joints are ``hip`` (about x), ``thigh`` and ``calf``
(about y); a positive thigh angle swings the foot backwards, the calf angle is negative
(the knee bends backwards). Legs are ordered FL, FR, RL, RR and joints hip, thigh, calf
within a leg (12 joints per robot, leg-major).

The kinematics are batched torch functions (:func:`leg_fk`, :func:`leg_ik`) over any
leading shape, so a controller evaluates every leg of every robot of every env at once.

Examples:
    >>> import torch
    >>> q = torch.tensor([[0.0, 0.8, -1.5]], dtype=torch.float64)  # the default pose
    >>> foot = leg_fk(q, side=torch.tensor([1.0]))   # in the hip frame, m
    >>> [round(v, 4) for v in foot[0].tolist()]
    [-0.0156, 0.0955, -0.3113]
    >>> torch.allclose(leg_ik(foot, side=torch.tensor([1.0])), q, atol=1e-9)
    True
    >>> round(GO2.mass, 3), round(GO2.standing_height(), 3)   # kg; m, trunk centre
    (15.017, 0.333)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

LEGS = ("FL", "FR", "RL", "RR")
JOINTS = ("hip", "thigh", "calf")


@dataclass(frozen=True)
class Go2Spec:
    """Published kinematics and inertia of the Go2 (SI units, rad).

    Defaults are the manufacturer's figures: trunk 6.921 kg, hip joints at
    ``(+-hip_x, +-hip_y)`` from the trunk centre, the thigh ``thigh_offset`` to
    the side of the hip, thigh and calf ``thigh_length`` / ``calf_length`` long,
    feet spheres of ``foot_radius``; about 15 kg in all.
    """

    trunk_mass: float = 6.921
    trunk_size: tuple[float, float, float] = (0.3762, 0.0935, 0.114)  # full extents
    trunk_inertia: tuple[float, float, float] = (0.02448, 0.098077, 0.107)
    hip_x: float = 0.1934
    hip_y: float = 0.0465
    thigh_offset: float = 0.0955
    thigh_length: float = 0.213
    calf_length: float = 0.213
    foot_radius: float = 0.022
    hip_mass: float = 0.678
    thigh_mass: float = 1.152
    calf_mass: float = 0.154
    foot_mass: float = 0.04
    hip_range: tuple[float, float] = (-1.0472, 1.0472)
    front_thigh_range: tuple[float, float] = (-1.5708, 3.4907)
    rear_thigh_range: tuple[float, float] = (-0.5236, 4.5379)
    calf_range: tuple[float, float] = (-2.7227, -0.83776)
    hip_torque: float = 23.7
    thigh_torque: float = 23.7
    calf_torque: float = 45.43
    #: the default standing pose of every leg (hip, thigh, calf), as in legged-gym deployments
    default_pose: tuple[float, float, float] = (0.0, 0.8, -1.5)

    @property
    def mass(self) -> float:
        """Total mass, kg."""
        return self.trunk_mass + 4 * (
            self.hip_mass + self.thigh_mass + self.calf_mass + self.foot_mass
        )

    def hip_positions(self) -> torch.Tensor:
        """Hip joint positions in the trunk frame, ``[4, 3]`` (FL, FR, RL, RR)."""
        x, y = self.hip_x, self.hip_y
        return torch.tensor([[x, y, 0.0], [x, -y, 0.0], [-x, y, 0.0], [-x, -y, 0.0]])

    def sides(self) -> torch.Tensor:
        """+1 for the left legs, -1 for the right legs, ``[4]``."""
        return torch.tensor([1.0, -1.0, 1.0, -1.0])

    def torque_limits(self) -> torch.Tensor:
        """Per-joint torque limits ``[12]`` (leg-major), N m."""
        return torch.tensor([self.hip_torque, self.thigh_torque, self.calf_torque] * 4)

    def joint_ranges(self) -> torch.Tensor:
        """Per-joint ranges ``[12, 2]`` (leg-major), rad."""
        rows = []
        for leg in LEGS:
            thigh = self.front_thigh_range if leg[0] == "F" else self.rear_thigh_range
            rows += [self.hip_range, thigh, self.calf_range]
        return torch.tensor(rows)

    def standing_height(self, pose: tuple[float, float, float] | None = None) -> float:
        """Trunk-centre height over flat ground with every leg at ``pose`` (default pose)."""
        q = torch.tensor([pose or self.default_pose], dtype=torch.float64)
        foot = leg_fk(q, side=torch.tensor([1.0], dtype=torch.float64), spec=self)
        return float(-foot[0, 2]) + self.foot_radius


GO2 = Go2Spec()


def leg_fk(q: torch.Tensor, *, side: torch.Tensor, spec: Go2Spec = GO2) -> torch.Tensor:
    """Foot centre in the hip frame for joint angles ``q = (hip, thigh, calf)``, ``[..., 3]``.

    With ``l1, l2`` the thigh and calf lengths and ``d = side * thigh_offset``, the
    foot in the leg's plane is ``x = -l1 sin q2 - l2 sin(q2 + q3)``,
    ``z' = -l1 cos q2 - l2 cos(q2 + q3)``, and the hip turns the plane ``(d, z')``
    about x by ``q1``: ``y = d cos q1 - z' sin q1``, ``z = d sin q1 + z' cos q1``.
    """
    q1, q2, q3 = q.unbind(-1)
    l1, l2 = spec.thigh_length, spec.calf_length
    d = side * spec.thigh_offset
    x = -l1 * torch.sin(q2) - l2 * torch.sin(q2 + q3)
    zp = -l1 * torch.cos(q2) - l2 * torch.cos(q2 + q3)
    y = d * torch.cos(q1) - zp * torch.sin(q1)
    z = d * torch.sin(q1) + zp * torch.cos(q1)
    return torch.stack([x, y, z], -1)


def leg_ik(foot: torch.Tensor, *, side: torch.Tensor, spec: Go2Spec = GO2) -> torch.Tensor:
    """Joint angles ``(hip, thigh, calf)`` that put the foot centre at ``foot`` (hip frame).

    The inverse of :func:`leg_fk` with the knee bent backwards (``q3 < 0``):
    ``z' = -sqrt(y^2 + z^2 - d^2)``, ``q1 = atan2(z, y) - atan2(z', d)`` (wrapped to
    ``(-pi, pi]``), ``q3 = -acos(c)`` with ``c = (D^2 - l1^2 - l2^2) / (2 l1 l2)`` and
    ``D^2 = x^2 + z'^2``, ``q2 = atan2(-x, -z') - atan2(l2 sin q3, l1 + l2 cos q3)``. Targets
    out of reach are brought to the nearest reachable leg length (no NaN).

    It runs in the gait's inner loop for every leg of every env, so each difference of two
    angles is one ``atan2`` of the rotated vector (``atan2(a, b) - atan2(c, e) =
    atan2(a e - b c, b e + a c)``, exact where the difference lies in ``(-pi, pi]``, as both
    do here: ``-z' > 0``, and ``l1 + l2 cos q3 >= 0`` for a thigh at least as long as the
    calf, as on the Go2, where both are 0.213 m; a longer calf raises a ``ValueError``) and
    ``sin q3 = -sqrt(1 - c^2)``, ``cos q3 = c``: two ``atan2`` and no ``sin`` or ``cos`` in
    all.

    >>> q = torch.tensor([[0.2, 0.7, -1.4]], dtype=torch.float64)
    >>> s = torch.tensor([1.0], dtype=torch.float64)
    >>> torch.allclose(leg_ik(leg_fk(q, side=s), side=s), q)
    True
    """
    x, y, z = foot.unbind(-1)
    return leg_ik_xyz(x, y, z, offset=side * spec.thigh_offset, spec=spec)


def leg_ik_xyz(
    x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, *, offset: torch.Tensor, spec: Go2Spec = GO2
) -> torch.Tensor:
    """:func:`leg_ik` on the foot's coordinates given apart, with ``offset = side *
    thigh_offset`` (``d``) precomputed: the gait's inner loop builds them so. The arithmetic
    runs in place on this call's own tensors (the inputs are left as they are).

    >>> q = torch.tensor([[0.2, 0.7, -1.4]], dtype=torch.float64)
    >>> s = torch.tensor([1.0], dtype=torch.float64)
    >>> x, y, z = leg_fk(q, side=s).unbind(-1)
    >>> torch.allclose(leg_ik_xyz(x, y, z, offset=s * GO2.thigh_offset), q)
    True
    """
    l1, l2 = spec.thigh_length, spec.calf_length
    if l2 > l1:
        raise ValueError(
            f"leg_ik: spec.calf_length ({l2}) must not exceed spec.thigh_length ({l1})"
        )
    d = offset
    # z' = -sqrt(y^2 + z^2 - d^2)
    zp = (y * y).addcmul_(z, z).sub_(d * d).clamp_min_(1e-6).sqrt_().neg_()
    q1 = torch.atan2((z * d).sub_(y * zp), (y * d).addcmul_(z, zp))
    # c = (D^2 - l1^2 - l2^2) / (2 l1 l2), D^2 = x^2 + z'^2 clamped to the reachable lengths
    cos_knee = (
        (x * x)
        .addcmul_(zp, zp)
        .clamp_((l1 - l2) ** 2 + 1e-4, (l1 + l2 - 1e-4) ** 2)
        .sub_(l1 * l1 + l2 * l2)
        .div_(2 * l1 * l2)
        .clamp_(-1.0, 1.0)
    )
    q3 = torch.acos(cos_knee).neg_()
    # c = l2 sin q3 = -l2 sqrt(1 - cos^2), e = l1 + l2 cos q3
    c = torch.rsub(cos_knee * cos_knee, 1.0).clamp_min_(0.0).sqrt_().mul_(-l2)
    e = cos_knee.mul_(l2).add_(l1)
    q2 = torch.atan2((zp * c).sub_(x * e), (zp * e).addcmul_(x, c).neg_())
    return torch.stack([q1, q2, q3], -1)


def add_go2(
    body,
    *,
    prefix: str,
    spec: Go2Spec = GO2,
    team_bit: int,
    obstacle_bit: int,
    floor_bit: int,
    rgba=(0.2, 0.4, 0.8, 1),
) -> None:
    """Add a Go2's trunk geom and legs to ``body`` (a PyMJCF trunk body: the free root or one on a hinge).

    Collision bits: every part collides with obstacles, and only the feet with the
    floor (a trunk low enough to touch it is a fall, which ends the episode), so the
    broad phase pairs few geoms. Joints carry the rotor's armature and a little damping;
    the actuators are the controller's (it adds them through ``add_actuators``).
    """
    lx, ly, lz = (s / 2 for s in spec.trunk_size)
    body.add("inertial", pos=[0, 0, 0], mass=spec.trunk_mass, diaginertia=list(spec.trunk_inertia))
    body.add(
        "geom",
        name=f"{prefix}_trunk",
        type="box",
        size=[lx, ly, lz],
        mass=0,
        contype=team_bit,
        conaffinity=obstacle_bit,
        rgba=list(rgba),
    )
    hips, sides, ranges = spec.hip_positions(), spec.sides(), spec.joint_ranges()
    leg_collide = dict(contype=team_bit, conaffinity=obstacle_bit)
    ground_collide = dict(contype=team_bit, conaffinity=obstacle_bit | floor_bit)
    for k, leg in enumerate(LEGS):
        name = f"{prefix}_{leg}"
        hip = body.add("body", name=f"{name}_hip", pos=hips[k].tolist())
        hip.add("inertial", pos=[0, 0, 0], mass=spec.hip_mass, diaginertia=[4e-4, 6e-4, 4e-4])
        hip.add(
            "joint",
            name=f"{name}_hip",
            type="hinge",
            axis=[1, 0, 0],
            range=ranges[3 * k].tolist(),
            armature=0.01,
            damping=0.1,
        )
        thigh = hip.add(
            "body", name=f"{name}_thigh", pos=[0, float(sides[k]) * spec.thigh_offset, 0]
        )
        thigh.add(
            "inertial",
            pos=[0, 0, -spec.thigh_length / 4],
            mass=spec.thigh_mass,
            diaginertia=[5.5e-3, 5.5e-3, 1.2e-3],
        )
        thigh.add(
            "joint",
            name=f"{name}_thigh",
            type="hinge",
            axis=[0, 1, 0],
            range=ranges[3 * k + 1].tolist(),
            armature=0.01,
            damping=0.1,
        )
        thigh.add(
            "geom",
            name=f"{name}_thigh",
            type="capsule",
            size=[0.022],
            mass=0,
            fromto=[0, 0, 0, 0, 0, -spec.thigh_length],
            rgba=list(rgba),
            **leg_collide,
        )
        calf = thigh.add("body", name=f"{name}_calf", pos=[0, 0, -spec.thigh_length])
        calf.add(
            "inertial",
            pos=[0, 0, -spec.calf_length / 2],
            mass=spec.calf_mass + spec.foot_mass,
            diaginertia=[1.5e-3, 1.5e-3, 5e-5],
        )
        calf.add(
            "joint",
            name=f"{name}_calf",
            type="hinge",
            axis=[0, 1, 0],
            range=ranges[3 * k + 2].tolist(),
            armature=0.02,
            damping=0.1,
        )
        calf.add(
            "geom",
            name=f"{name}_calf",
            type="capsule",
            size=[0.013],
            mass=0,
            fromto=[0, 0, -0.02, 0, 0, -spec.calf_length + spec.foot_radius + 0.01],
            rgba=[0.3, 0.3, 0.3, 1],
            **leg_collide,
        )
        calf.add(
            "geom",
            name=f"{name}_foot",
            type="sphere",
            size=[spec.foot_radius],
            mass=0,
            pos=[0, 0, -spec.calf_length],
            friction=[0.9, 0.02, 0.01],
            rgba=[0.1, 0.1, 0.1, 1],
            **ground_collide,
        )
        calf.add("site", name=f"{name}_foot", pos=[0, 0, -spec.calf_length], size=[0.01])


def joint_names(prefix: str) -> list[str]:
    """The 12 joint names of robot ``prefix``, leg-major (FL hip, FL thigh, ..., RR calf)."""
    return [f"{prefix}_{leg}_{joint}" for leg in LEGS for joint in JOINTS]
