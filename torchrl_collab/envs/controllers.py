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


class PlanarVelocityController(LowLevelController):
    """Velocity actuators on the body axes with force limits.

    Args:
        linear_gain: velocity gain of the x and y actuators, N s/m. With a
            15 kg robot, 300 gives a 0.05 s tracking time constant.
        yaw_gain: velocity gain of the yaw actuator, N m s/rad.
        max_force: force limit of each linear actuator, N.
        max_torque: torque limit of the yaw actuator, N m.
    """

    def __init__(self, *, linear_gain: float = 300.0, yaw_gain: float = 15.0,
                 max_force: float = 150.0, max_torque: float = 30.0):
        for name, value in (("linear_gain", linear_gain), ("yaw_gain", yaw_gain),
                            ("max_force", max_force), ("max_torque", max_torque)):
            if not value > 0:
                raise ValueError(f"PlanarVelocityController: {name} must be > 0, got {value}")
        self.linear_gain, self.yaw_gain = linear_gain, yaw_gain
        self.max_force, self.max_torque = max_force, max_torque
        self._ctrl: torch.Tensor | None = None

    def add_actuators(self, root, body, *, prefix: str, robot) -> None:
        site = f"{prefix}_centre"
        for axis, gear, gain, limit in (
            ("vx", [1, 0, 0, 0, 0, 0], self.linear_gain, self.max_force),
            ("vy", [0, 1, 0, 0, 0, 0], self.linear_gain, self.max_force),
            ("yaw_rate", [0, 0, 0, 0, 0, 1], self.yaw_gain, self.max_torque),
        ):
            root.actuator.add("velocity", name=f"{prefix}_{axis}", site=site, gear=gear, kv=gain,
                              forcelimited=True, forcerange=[-limit, limit])

    def bind(self, batch, model, n_robots: int) -> None:
        ids = [model.actuator(f"robot{i}_{axis}").id
               for i in range(n_robots) for axis in ("vx", "vy", "yaw_rate")]
        if ids != list(range(ids[0], ids[0] + 3 * n_robots)):
            raise RuntimeError("PlanarVelocityController expects its actuators to be contiguous")
        ctrl = batch.bind("ctrl")
        self._ctrl = torch.from_numpy(ctrl[:, ids[0]: ids[0] + 3 * n_robots])
        self._shape = (ctrl.shape[0], n_robots, 3)

    def apply(self, commands: torch.Tensor) -> None:
        # One copy into MuJoCo's live control rows (float32 -> float64).
        self._ctrl.copy_(commands.reshape(self._shape[0], -1))

