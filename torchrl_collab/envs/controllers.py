"""Low-level controllers: what turns a robot's velocity command into MuJoCo controls.

The paper's robots run a pretrained locomotion policy that tracks (vx, vy, yaw
rate) commands. :class:`PlanarVelocityController` is our stand-in: velocity
actuators on a site at the robot's centre, whose gear axes are the body's x, y
and yaw axes, so MuJoCo itself tracks *body-frame* commands at every physics
substep (no per-substep Python). A legged controller implements the same three
methods: it adds its actuators in :meth:`add_actuators`, and it may run its own
inner loop in :meth:`advance` (for instance a PD policy every few substeps); see
:class:`~torchrl_collab.envs.gait.Go2GaitController` and
:class:`~torchrl_collab.envs.locomotion_policy.LocomotionPolicyController`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch


class LowLevelController:
    """Interface of a velocity-tracking low-level controller.

    The env calls :meth:`add_actuators` once per robot while building the
    model, :meth:`bind` once with the batch, :meth:`reset` for the envs it
    resets, then :meth:`apply` and :meth:`advance` at every control step.
    """

    def add_actuators(self, root, body, *, prefix: str, robot) -> None:
        raise NotImplementedError

    def bind(self, batch, model, n_robots: int) -> None:
        raise NotImplementedError

    def apply(self, commands: torch.Tensor) -> None:
        """Set the controls for body-frame commands of shape ``[num_envs, n_robots, 3]``."""
        raise NotImplementedError

    def advance(self, batch, nstep: int, *, record: tuple[str, ...], out: dict | None):
        """Advance every simulation by ``nstep`` substeps; returns the recorded fields."""
        return batch.rollout(nstep, record=record, out=out)

    def reset(self, ids: torch.Tensor) -> None:
        """Clear any inner state of envs ``ids``; the env calls it after placing them."""


@dataclass(frozen=True)
class TrackingLag:
    """How a slower low level follows its command: a first-order lag and noise, per axis.

    Applied to the command once per control step of ``dt``:
    ``u_k = u_{k-1} + (1 - exp(-dt / tau)) (c_k - u_{k-1}) + noise``, with ``tau`` drawn
    per env at every reset uniformly in ``time_constants * [1 - randomize, 1 + randomize]``
    and the noise normal with ``noise_std``. The planar actuators then track ``u``.

    :data:`LEGGED_TRACKING` holds the values fitted to the Go2 trot.

    Examples:
        >>> lag = TrackingLag(time_constants=(0.175, 0.175, 0.175))
        >>> round(float(lag.alphas(torch.ones(3), dt=0.175)[0]), 4)   # 1 - e^-1
        0.6321
    """

    time_constants: tuple[float, float, float] = (0.2, 0.15, 0.05)
    noise_std: tuple[float, float, float] = (0.0, 0.0, 0.0)
    randomize: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if len(self.time_constants) != 3 or not all(t > 0 for t in self.time_constants):
            raise ValueError(
                f"TrackingLag.time_constants must be 3 numbers > 0, got {self.time_constants}"
            )
        if len(self.noise_std) != 3 or not all(s >= 0 for s in self.noise_std):
            raise ValueError(f"TrackingLag.noise_std must be 3 numbers >= 0, got {self.noise_std}")
        if not 0 <= self.randomize < 1:
            raise ValueError(f"TrackingLag.randomize must be in [0, 1), got {self.randomize}")

    def alphas(self, scale: torch.Tensor, *, dt: float) -> torch.Tensor:
        """Filter coefficients ``1 - exp(-dt / (tau * scale))``, ``[..., 3]``."""
        tau = torch.tensor(self.time_constants) * scale
        return 1 - torch.exp(-dt / tau)


#: The Go2 trot seen from a high-level policy (``benchmarks/legged_tracking.py --fit-planar``).
LEGGED_TRACKING = TrackingLag(
    time_constants=(0.19, 0.08, 0.02), noise_std=(0.01, 0.01, 0.01), randomize=0.3
)


class PlanarVelocityController(LowLevelController):
    """Velocity actuators on the body axes with force limits.

    The limits are the robot's own where its :class:`~torchrl_collab.envs.team.RobotSpec`
    sets them (``max_force``, ``max_torque``: a heterogeneous team), else the ones below.

    With a :class:`TrackingLag` (``lag=LEGGED_TRACKING``, ``--tracking legged`` in the
    recipes), the actuators track a lagged, noisy copy of the command instead, so that
    a policy trained on planar bases learns commands that legs can follow.

    Args:
        linear_gain: velocity gain of the x and y actuators, N s/m. With a
            15 kg robot, 300 gives a 0.05 s tracking time constant.
        yaw_gain: velocity gain of the yaw actuator, N m s/rad.
        max_force: force limit of each linear actuator, N.
        max_torque: torque limit of the yaw actuator, N m.
        lag: an optional :class:`TrackingLag` between the command and the actuators.
        control_dt: the env's control step, s (the lag's ``dt``).
    """

    def __init__(
        self,
        *,
        linear_gain: float = 300.0,
        yaw_gain: float = 15.0,
        max_force: float = 150.0,
        max_torque: float = 30.0,
        lag: TrackingLag | None = None,
        control_dt: float = 0.175,
    ):
        for name, value in (
            ("linear_gain", linear_gain),
            ("yaw_gain", yaw_gain),
            ("max_force", max_force),
            ("max_torque", max_torque),
        ):
            if not value > 0:
                raise ValueError(f"PlanarVelocityController: {name} must be > 0, got {value}")
        self.linear_gain, self.yaw_gain = linear_gain, yaw_gain
        self.max_force, self.max_torque = max_force, max_torque
        if not control_dt > 0:
            raise ValueError(f"PlanarVelocityController: control_dt must be > 0, got {control_dt}")
        self.lag, self.control_dt = lag, control_dt
        self._ctrl: torch.Tensor | None = None

    def add_actuators(self, root, body, *, prefix: str, robot) -> None:
        site = f"{prefix}_centre"
        force = getattr(robot, "max_force", None) or self.max_force
        torque = getattr(robot, "max_torque", None) or self.max_torque
        for axis, gear, gain, limit in (
            ("vx", [1, 0, 0, 0, 0, 0], self.linear_gain, force),
            ("vy", [0, 1, 0, 0, 0, 0], self.linear_gain, force),
            ("yaw_rate", [0, 0, 0, 0, 0, 1], self.yaw_gain, torque),
        ):
            root.actuator.add(
                "velocity",
                name=f"{prefix}_{axis}",
                site=site,
                gear=gear,
                kv=gain,
                forcelimited=True,
                forcerange=[-limit, limit],
            )

    def bind(self, batch, model, n_robots: int) -> None:
        ids = [
            model.actuator(f"robot{i}_{axis}").id
            for i in range(n_robots)
            for axis in ("vx", "vy", "yaw_rate")
        ]
        if ids != list(range(ids[0], ids[0] + 3 * n_robots)):
            raise RuntimeError("PlanarVelocityController expects its actuators to be contiguous")
        ctrl = batch.bind("ctrl")
        self._ctrl = torch.from_numpy(ctrl[:, ids[0] : ids[0] + 3 * n_robots])
        self._shape = (ctrl.shape[0], n_robots, 3)
        if self.lag is not None:
            self._generator = torch.Generator().manual_seed(self.lag.seed)
            self._lagged = torch.zeros(self._shape)
            self._alpha = (
                self.lag.alphas(torch.ones(1), dt=self.control_dt).expand(self._shape).clone()
            )
            self._noise = torch.tensor(self.lag.noise_std)

    def reset(self, ids: torch.Tensor) -> None:
        if self.lag is None or not len(ids):
            return
        self._lagged[ids] = 0.0
        r = self.lag.randomize
        scale = 1 + r * (2 * torch.rand(len(ids), self._shape[1], 3, generator=self._generator) - 1)
        self._alpha[ids] = self.lag.alphas(scale, dt=self.control_dt)

    def apply(self, commands: torch.Tensor) -> None:
        if self.lag is not None:
            noise = torch.randn(self._shape, generator=self._generator) * self._noise
            self._lagged += self._alpha * (commands - self._lagged) + noise
            commands = self._lagged
        # One copy into MuJoCo's live control rows (float32 -> float64).
        self._ctrl.copy_(commands.reshape(self._shape[0], -1))


def read_only_tensor(array: np.ndarray) -> torch.Tensor:
    """A zero-copy tensor over one of ``mujoco.batch``'s read-only output arrays (e.g.
    ``batch.bind("sensordata")``), never written."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # torch warns about read-only arrays
        return torch.from_numpy(array)
