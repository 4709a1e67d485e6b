"""``Go2GaitController``: a model-based trot that tracks body-frame ``(vx, vy, yaw rate)``.

Every ``decimation`` physics substeps (67 Hz at the defaults: 3 substeps of 5 ms) the
controller computes, in torch and for every leg of every robot of every env at once:

1. the command the gait executes: ``(c - offset) / gain`` per axis, the inverse of the
   trot's measured open-loop map (``calibration_gain``, ``calibration_offset``), plus a
   slow integral of the error of the low-passed measured velocity;
2. the gait clock: a phase ``phi`` advancing by ``dt / period``; diagonal legs (FL+RR,
   FR+RL) share a phase, half a period apart (a trot), each in stance for ``duty`` of
   the period;
3. each foot's target in the trunk frame: a stance foot stays where it touched down,
   moving under the trunk at the executed velocity, ``p = p_touchdown - v_foot * t``,
   with ``v_foot = (vx, vy) + omega x r`` at the foot's nominal position ``r`` (under the
   robot's centre of mass), and turned by ``-heading_gain * (psi_ref - psi)`` about the
   trunk centre (a heading servo on the integrated yaw-rate command); a swing foot
   travels from lift-off to the Raibert point ``r + v_foot T_stance / 2 + k (v_measured -
   v_foot)`` on a smooth path (``s - sin(2 pi s) / 2 pi``) lifted by
   ``swing_height sin(pi s)``; feet sit ``height`` under the trunk (plus an integral of
   the height error against the legs' sag), and stiff stance legs hold the trunk level.
   A foot at ``(x, y)`` in the trunk frame sits ``R31 x + R32 y`` above the trunk centre in
   the world (``R`` the trunk's rotation), so its target height is lowered by
   ``foot_leveling * (R31 x + R32 y)`` at its foothold: at 1 the feet's targets lie level in
   the world whatever the trunk's tilt (the legs comply with it), at 0 in the trunk's plane
   (the stance legs resist it with their full stiffness);
4. analytic leg IK (:func:`~torchrl_collab.envs.go2.leg_ik`) to joint angles, written to
   MuJoCo position actuators (joint PD, ``kp``/``kd``, the Go2's torque limits), which
   MuJoCo applies at every substep in C.

The clock carries over from one control step to the next, so the inner rate does not have
to divide the env's control step. No per-env Python runs: one torch evaluation per tick
serves the whole batch.
"""

from __future__ import annotations

import math

import mujoco
import mujoco.batch
import numpy as np
import torch

from torchrl_collab.envs.controllers import LowLevelController, read_only_tensor
from torchrl_collab.envs.go2 import GO2, Go2Spec, joint_names, leg_ik_xyz
from torchrl_collab.envs.legged import TRUNK_HEIGHT, TRUNK_SENSORS, stance_pose

#: Trot: the phase offset of each leg (FL, FR, RL, RR).
TROT_OFFSETS = (0.0, 0.5, 0.5, 0.0)


class JointPDController(LowLevelController):
    """Shared part of the legged controllers: MuJoCo position actuators on the 12 joints
    of every robot, and an inner loop that recomputes the joint targets every
    ``decimation`` substeps (the clock carries over between control steps).

    Subclasses implement :meth:`joint_targets` (``[B, n, 12]`` from the state) and
    :meth:`stance` (the pose the robots stand in at reset), and may override :meth:`reset`.

    Args:
        spec: the quadruped.
        kp: joint stiffness, N m/rad.
        kd: joint damping, N m s/rad.
        decimation: physics substeps per inner control tick (>= 1).
    """

    def __init__(self, *, spec: Go2Spec = GO2, kp: float, kd: float, decimation: int):
        for name, value in (("kp", kp), ("kd", kd)):
            if not value > 0:
                raise ValueError(f"{type(self).__name__}: {name} must be > 0, got {value}")
        if isinstance(decimation, bool) or not isinstance(decimation, int) or decimation < 1:
            raise ValueError(
                f"{type(self).__name__}: decimation must be an integer >= 1, got {decimation!r}"
            )
        self.spec, self.kp, self.kd, self.decimation = spec, kp, kd, decimation
        self._ticks_done = 0  # substeps since the last tick

    # ------------------------------------------------------------------ model
    def add_actuators(self, root, body, *, prefix: str, robot) -> None:
        limits, ranges = self.spec.torque_limits(), self.spec.joint_ranges()
        for j, name in enumerate(joint_names(prefix)):
            root.actuator.add(
                "position",
                name=name,
                joint=name,
                kp=self.kp,
                kv=self.kd,
                forcelimited=True,
                forcerange=[-limits[j].item(), limits[j].item()],
                ctrllimited=True,
                ctrlrange=ranges[j].tolist(),
            )

    def bind(self, batch, model, n_robots: int) -> None:
        ids = [
            model.actuator(name).id for i in range(n_robots) for name in joint_names(f"robot{i}")
        ]
        if ids != list(range(ids[0], ids[0] + 12 * n_robots)):
            raise RuntimeError(f"{type(self).__name__} expects its actuators to be contiguous")
        B = batch.nsim
        self.num_envs, self.n_robots = B, n_robots
        self.timestep = float(model.opt.timestep)
        self.tick_dt = self.decimation * self.timestep
        self._ctrl = torch.from_numpy(batch.bind("ctrl"))[:, ids[0] : ids[0] + 12 * n_robots]
        self._qpos = torch.from_numpy(batch.bind("qpos"))
        self._qvel = torch.from_numpy(batch.bind("qvel"))
        # the trunk sensors' 13 numbers per robot (add_trunk_sensors), in one gather
        self._sensordata = read_only_tensor(batch.bind("sensordata"))
        self._trunk_sensors = torch.tensor(
            [
                int(model.sensor(f"robot{i}_{key}").adr[0]) + k
                for i in range(n_robots)
                for key, _, dim in TRUNK_SENSORS
                for k in range(dim)
            ]
        )
        # the sensors are added robot by robot, so the rows are one range: a view, not a gather
        first = int(self._trunk_sensors[0])
        contiguous = torch.equal(
            self._trunk_sensors, torch.arange(first, first + len(self._trunk_sensors))
        )
        self._trunk_rows = (
            slice(first, first + len(self._trunk_sensors)) if contiguous else self._trunk_sensors
        )
        joints = [model.joint(j) for i in range(n_robots) for j in joint_names(f"robot{i}")]
        self._joint_q = torch.tensor([int(j.qposadr[0]) for j in joints])
        self._joint_v = torch.tensor([int(j.dofadr[0]) for j in joints])
        self._command = torch.zeros(B, n_robots, 3)
        self._chunks: dict[int, dict[str, np.ndarray]] = {}
        self.reset(torch.arange(B))

    def stance(self) -> tuple[torch.Tensor, float]:
        """Joint angles ``[12]`` of the pose the robots stand in at reset, and the trunk
        height over flat ground in that pose (m)."""
        raise NotImplementedError

    def reset(self, ids: torch.Tensor) -> None:
        """Restart the inner state of envs ``ids`` (called by the env at their reset)."""
        self._command[ids] = 0.0
        self._ctrl[ids] = self.stance()[0].to(self._ctrl.dtype).repeat(self.n_robots)

    def apply(self, commands: torch.Tensor) -> None:
        self._command.copy_(commands)

    # ------------------------------------------------------------------ state
    def trunk_state(self):
        """Trunk quaternion ``[B, n, 4]``, height ``[B, n]``, body-frame linear and angular
        velocity ``[B, n, 3]`` each (float32), from the trunk sensors
        (:func:`~torchrl_collab.envs.legged.add_trunk_sensors`: one physics step old)."""
        B, n = self.num_envs, self.n_robots
        state = self._sensordata[:, self._trunk_rows].to(torch.float32)  # a slice or a gather
        quat, pos, v_body, omega = state.view(B, n, 13).split((4, 3, 3, 3), -1)
        return quat, pos[..., 2], v_body, omega

    def joint_targets(self) -> torch.Tensor:
        raise NotImplementedError

    # ------------------------------------------------------------------ loop
    def advance(self, batch, nstep: int, *, record: tuple[str, ...], out: dict | None):
        """Step ``nstep`` substeps in chunks that end at the inner ticks.

        A simulation that raises in a chunk is reported once, at the end, in one
        :class:`mujoco.batch.SimulationError`, after the others finished every chunk.
        """
        out = (
            out
            if out is not None
            else {
                key: np.zeros((self.num_envs, nstep, *_record_shape(batch, key))) for key in record
            }
        )
        failed: list[np.ndarray] = []
        message = ""
        done = 0
        while done < nstep:
            if self._ticks_done == 0:
                self._ctrl.copy_(self.joint_targets().reshape(self.num_envs, -1))
            k = min(self.decimation - self._ticks_done, nstep - done)
            chunk = self._chunk(batch, k, record)
            try:
                batch.rollout(k, record=record, out=chunk)
            except mujoco.batch.SimulationError as err:
                failed.append(np.asarray(err.ids))
                message = message or str(err)
            for key in record:
                out[key][:, done : done + k] = chunk[key]
            done += k
            self._ticks_done = (self._ticks_done + k) % self.decimation
        if failed:
            raise mujoco.batch.SimulationError(np.unique(np.concatenate(failed)), message)
        return out

    def _chunk(self, batch, k: int, record: tuple[str, ...]) -> dict[str, np.ndarray]:
        buffers = self._chunks.get(k)
        if buffers is None or set(buffers) != set(record):
            buffers = {
                key: np.zeros((self.num_envs, k, *_record_shape(batch, key))) for key in record
            }
            self._chunks[k] = buffers
        return buffers


def _record_shape(batch, key: str) -> tuple[int, ...]:
    return tuple(batch.bind(key).shape[1:])


class Go2GaitController(JointPDController):
    """A trot with Raibert foot placement and analytic leg IK (see the module docstring).

    Keyword Args:
        spec: the quadruped (:data:`~torchrl_collab.envs.go2.GO2`).
        period: gait period, s.
        duty: fraction of the period a foot is in stance.
        swing_height: apex of a swing foot, m.
        height: trunk-centre height to hold, m.
        feedback: Raibert gain ``k`` on the velocity error at touchdown, s.
        max_stride: bound of a foot's offset from its nominal position, m.
        calibration_gain, calibration_offset: open loop, this trot on flat ground
            achieves ``gain * command + offset`` per axis (vx, vy, yaw rate); the gait
            executes ``(command - offset) / gain``. The defaults were fitted over the
            bounds (``python benchmarks/legged_tracking.py --calibrate``) on the welded
            team model integrated with implicitfast: a backward drift of 0.23 m/s,
            0.90 of a forward and 0.83 of a sideways command. Today's model fits 0.80,
            0.66 and 0.20 m/s, but tracks worse in closed loop with that refit (the
            README's design notes), so the integral below absorbs the difference.
        integral: gain (1/s) of the integral of the (low-passed) velocity error that
            shifts the executed command; it removes what the calibration leaves.
        max_correction: bound of that shift, per axis (m/s, rad/s).
        height_integral: gain (1/s) of the integral of the trunk height error.
        heading_gain: stance feet turn by ``-heading_gain * (psi_ref - psi)`` about the
            trunk centre, ``psi_ref`` integrating the commanded yaw rate.
        foot_leveling: the fraction of the trunk's tilt the feet's targets are levelled by
            (``[0, 1]``; above). At 0.3 one robot alone tracks its yaw rate with a third less
            error than at 0 (the README's *Legged tracking*); from about 0.6 robots fall.
        kp, kd: joint PD gains (MuJoCo position actuators).
        decimation: physics substeps per tick (3 at 5 ms: 67 Hz). The trot's torch is the
            controller's cost, once a tick: at 3 it tracks as at 2 (100 Hz; the README's
            *Legged tracking*) for two thirds of the ticks; at 4 (50 Hz) it tracks worse.

    The default period equals the env's 0.175 s control step, so every command the
    high-level policy gives lasts one whole trot cycle and the cycle's sway averages
    out of the velocity it achieves (a real Go2 trots at about 2 to 3 Hz; this one
    steps at 5.7 Hz).

    Examples:
        >>> from torchrl_collab.envs import TransportEnv
        >>> env = TransportEnv("gate", num_envs=2, robot="go2", seed=0)
        >>> type(env.controller).__name__, env.frame_skip
        ('Go2GaitController', 35)
    """

    def __init__(
        self,
        *,
        spec: Go2Spec = GO2,
        period: float = 0.175,
        duty: float = 0.5,
        swing_height: float = 0.06,
        height: float = TRUNK_HEIGHT,
        feedback: float = 0.08,
        max_stride: float = 0.16,
        calibration_gain: tuple[float, float, float] = (0.9, 0.83, 1.0),
        calibration_offset: tuple[float, float, float] = (-0.23, 0.0, 0.0),
        integral: float = 0.25,
        max_correction: float = 0.3,
        height_integral: float = 2.0,
        heading_gain: float = 1.0,
        foot_leveling: float = 0.3,
        kp: float = 120.0,
        kd: float = 3.0,
        decimation: int = 3,
    ):
        super().__init__(spec=spec, kp=kp, kd=kd, decimation=decimation)
        for name, value in (
            ("period", period),
            ("swing_height", swing_height),
            ("height", height),
            ("max_stride", max_stride),
        ):
            if not value > 0:
                raise ValueError(f"Go2GaitController: {name} must be > 0, got {value}")
        if not 0 < duty < 1:
            raise ValueError(f"Go2GaitController: duty must be in (0, 1), got {duty}")
        if not feedback >= 0:
            raise ValueError(f"Go2GaitController: feedback must be >= 0, got {feedback}")
        self.period, self.duty, self.swing_height = period, duty, swing_height
        self.height, self.feedback, self.max_stride = height, feedback, max_stride
        for name, value in (
            ("integral", integral),
            ("max_correction", max_correction),
            ("height_integral", height_integral),
        ):
            if not value >= 0:
                raise ValueError(f"Go2GaitController: {name} must be >= 0, got {value}")
        self.integral, self.max_correction = integral, max_correction
        gain = torch.as_tensor(calibration_gain, dtype=torch.float32)
        offset = torch.as_tensor(calibration_offset, dtype=torch.float32)
        if gain.shape != (3,) or offset.shape != (3,) or not bool((gain > 0).all()):
            raise ValueError(
                "Go2GaitController: calibration_gain must be 3 numbers > 0 and "
                f"calibration_offset 3 numbers, got {calibration_gain} and "
                f"{calibration_offset}"
            )
        self.calibration_gain, self.calibration_offset = gain, offset
        self.height_integral = height_integral
        if not heading_gain >= 0:
            raise ValueError(f"Go2GaitController: heading_gain must be >= 0, got {heading_gain}")
        self.heading_gain = heading_gain
        if not 0 <= foot_leveling <= 1:
            raise ValueError(
                f"Go2GaitController: foot_leveling must be in [0, 1], got {foot_leveling}"
            )
        self.foot_leveling = foot_leveling
        self._offsets = torch.tensor(TROT_OFFSETS)
        hips = spec.hip_positions()
        sides = spec.sides()
        self._hips = hips  # [4, 3] trunk frame
        self._sides = sides
        self._hip_footholds = torch.stack([hips[:, 0], hips[:, 1] + sides * spec.thigh_offset], -1)
        # at bind: the footholds (shifted under the centre of mass) and, for a unit yaw
        # rate, the velocity omega x r of each: (-r_y, r_x)
        self._nominal = self._turn = None

    def stance(self) -> tuple[torch.Tensor, float]:
        """Every foot under its thigh, the trunk at ``height``."""
        return stance_pose(self.spec, self.height), self.height

    def bind(self, batch, model, n_robots: int) -> None:
        B = batch.nsim
        # Centre the footholds under the robot's own centre of mass (the thighs hang
        # behind the hips, so it sits behind the trunk centre): a trot about any other
        # point tips the trunk the same way every step and walks it off.
        self._nominal = self._hip_footholds + torch.tensor(
            [_com_offset(model, self.stance()[0]), 0.0]
        )
        self._turn = torch.stack([-self._nominal[:, 1], self._nominal[:, 0]], -1)
        # constants of the tick: the stride box about each foothold, (-1, 1) to turn a
        # flipped (y, x) into the perpendicular (-y, x), the hips' planar offsets, each
        # foot's height under its hip at zero lift and sag, each leg's thigh offset d
        self._stride_low = self._nominal - self.max_stride
        self._stride_high = self._nominal + self.max_stride
        self._perp_sign = torch.tensor([-1.0, 1.0])
        self._hip_xy = self._hips[:, :2].contiguous()
        self._foot_z = self.spec.foot_radius - self.height - self._hips[:, 2]
        self._leg_offset = self._sides * self.spec.thigh_offset
        # -2 foot_leveling (x, y) of each foothold: times half of R31 and R32 (the
        # quaternion's products, below), the change of each foot's target height
        self._leveling = (-2.0 * self.foot_leveling * self._nominal).unbind(-1)
        self._phase = torch.zeros(B, n_robots)
        self._anchor = self._nominal.expand(B, n_robots, 4, 2).clone()
        self._target = self._anchor.clone()
        self._was_stance = torch.ones(B, n_robots, 4, dtype=torch.bool)
        self._velocity = torch.zeros(B, n_robots, 3)  # low-passed (vx, vy, yaw rate)
        self._correction = torch.zeros(B, n_robots, 3)  # integral of the tracking error
        self._lift = torch.zeros(B, n_robots)  # integral of the height error
        self._heading = torch.zeros(B, n_robots)  # reference heading (integrated command)
        self._heading_set = torch.zeros(B, n_robots, dtype=torch.bool)
        super().bind(batch, model, n_robots)

    def reset(self, ids: torch.Tensor) -> None:
        super().reset(ids)
        self._phase[ids] = 0.0
        self._anchor[ids] = self._nominal
        self._target[ids] = self._nominal
        self._was_stance[ids] = (self._offsets % 1.0) < self.duty
        self._velocity[ids] = 0.0
        self._correction[ids] = 0.0
        self._lift[ids] = 0.0
        self._heading_set[ids] = False

    def joint_targets(self) -> torch.Tensor:
        # In place where a tensor is this tick's own, and constants folded at bind: the tick
        # runs once per 3 substeps for the whole batch, and its cost is its tensor-op count.
        quat, height, v_body, omega = self.trunk_state()
        dt = self.tick_dt
        # Slow loops on top of the gait: the measured velocity low-passed over a gait
        # period; an integral of its error shifts the command the gait executes
        # (cancels the trot's steady drift), and one of the height error extends the legs.
        measured = torch.cat([v_body[..., :2], omega[..., 2:]], -1)
        self._velocity.lerp_(measured, min(1.0, dt / self.period))
        bound = self.max_correction
        self._correction.add_(self._command - self._velocity, alpha=self.integral * dt)
        self._correction.clamp_(-bound, bound)
        self._lift.add_(torch.rsub(height, self.height), alpha=self.height_integral * dt)
        self._lift.clamp_(0.0, 0.08)
        # open loop this trot achieves gain * command + offset (see calibration_gain):
        # execute the command that achieves the requested one, plus the integral's residual
        cmd = (self._command - self.calibration_offset).div_(self.calibration_gain)
        cmd.add_(self._correction)
        # Heading servo: the reference heading integrates the commanded yaw rate; stance
        # feet turn by -heading_gain * error about the trunk centre, so the trunk turns
        # towards the reference within a step (the trot's yaw wobble is corrected at
        # once rather than averaged out by the integral above). The yaw is
        # atan2(2 (w z + x y), 1 - 2 (y^2 + z^2)), both arguments halved.
        w, qx, qy, qz = quat.unbind(-1)
        yaw = torch.atan2((w * qz).addcmul_(qx, qy), torch.rsub((qy * qy).addcmul_(qz, qz), 0.5))
        heading = torch.where(self._heading_set, self._heading, yaw)
        self._heading_set.fill_(True)
        heading.add_(self._command[..., 2], alpha=dt)
        error = heading.sub_(yaw).add_(math.pi).remainder_(2 * math.pi).sub_(math.pi)
        error.clamp_(-0.15, 0.15)
        self._heading = yaw + error
        # phases are >= 0, where the fractional part is the remainder mod 1 (and cheaper)
        self._phase.add_(dt / self.period).frac_()
        leg_phase = (self._phase[..., None] + self._offsets).frac_()  # [B, n, 4]
        stance = leg_phase < self.duty

        v_foot = torch.addcmul(cmd[..., None, :2], cmd[..., None, 2:3], self._turn)  # [B,n,4,2]
        v_meas = torch.addcmul(v_body[..., None, :2], omega[..., None, 2:3], self._turn)
        # a phase change starts the new segment where the last target was
        switched = stance != self._was_stance
        self._anchor = torch.where(switched[..., None], self._target, self._anchor)
        self._was_stance = stance

        # stance: p = anchor - v_foot * t, t = (leg_phase / duty) * duty * period, turned
        # by -heading_gain * error (small angle: p + angle * (-p_y, p_x))
        elapsed = (leg_phase * self.period)[..., None]
        stance_xy = torch.addcmul(self._anchor, v_foot, elapsed, value=-1.0)
        stance_xy.addcmul_(
            stance_xy.flip(-1) * self._perp_sign,
            error[..., None, None],
            value=-self.heading_gain,
        )
        s_swing = (leg_phase - self.duty).div_(1 - self.duty).clamp_(0, 1)  # [B, n, 4]
        touchdown = torch.add(self._nominal, v_foot, alpha=self.duty * self.period / 2)
        touchdown.add_(v_meas.sub_(v_foot), alpha=self.feedback)
        # s - sin(2 pi s) / (2 pi): a smooth start and stop
        blend = torch.sin(s_swing * (2 * math.pi)).div_(-2 * math.pi).add_(s_swing)[..., None]
        swing_xy = (touchdown - self._anchor).mul_(blend).add_(self._anchor)
        xy = torch.where(stance[..., None], stance_xy, swing_xy)
        xy = xy.clamp_(self._stride_low, self._stride_high)  # the stride box about each foothold
        self._target = xy

        # feet sit height (plus the sag integral) under the trunk, swing feet lifted by
        # swing_height sin(pi s): in the hip frame z = lift - height - sag + r_foot - z_hip
        lift = torch.sin(s_swing * math.pi).mul_(self.swing_height).masked_fill_(stance, 0.0)
        z = lift.sub_(self._lift[..., None]).add_(self._foot_z)
        if self.foot_leveling:
            # R31 = 2 (x z - w y), R32 = 2 (y z + w x): how far the trunk's x and y axes rise
            half_r31 = (qx * qz).sub_(w * qy)[..., None]
            half_r32 = (qy * qz).add_(w * qx)[..., None]
            level_x, level_y = self._leveling
            z.addcmul_(half_r31, level_x).addcmul_(half_r32, level_y)
        hip_xy = xy - self._hip_xy
        x, y = hip_xy.unbind(-1)
        q = leg_ik_xyz(x, y, z, offset=self._leg_offset, spec=self.spec)  # [B, n, 4, 3]
        return q.reshape(self.num_envs, self.n_robots, 12)


def _com_offset(model, pose: torch.Tensor) -> float:
    """Forward offset (m, trunk frame) of robot 0's own centre of mass from its trunk
    centre, legs in ``pose``; the platform and what it carries are left out."""
    data = mujoco.MjData(model)
    for j, name in enumerate(joint_names("robot0")):
        data.qpos[model.joint(name).qposadr[0]] = float(pose[j])
    mujoco.mj_kinematics(model, data)
    trunk = model.body("robot0").id
    platform = model.body("robot0_platform").id
    mass, moment = 0.0, np.zeros(3)
    for b in range(model.nbody):
        chain, ours = b, False
        while chain != 0:
            if chain == platform:
                break
            if chain == trunk:
                ours = True
                break
            chain = model.body_parentid[chain]
        if ours:
            mass += model.body_mass[b]
            moment += model.body_mass[b] * data.xipos[b]
    offset = moment / mass - data.xpos[trunk]
    return float(data.xmat[trunk].reshape(3, 3)[:, 0] @ offset)
