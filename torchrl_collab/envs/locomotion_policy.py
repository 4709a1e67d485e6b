"""``LocomotionPolicyController``: run a user's velocity-tracking locomotion policy on the Go2.

Legged-gym-style locomotion policies (legged_gym, robot_lab, walk-these-ways deployments)
share one interface, which this controller reproduces at every inner tick (50 Hz at the
default 5 ms timestep and ``decimation=4``), batched over every robot of every env:

- observation, 45 numbers per robot: body angular velocity ``x obs_scales.ang_vel``,
  projected gravity (the world's ``(0, 0, -1)`` in the trunk frame), the command
  ``(vx, vy, yaw rate) x obs_scales.command``, joint positions minus the default pose
  ``x obs_scales.dof_pos``, joint velocities ``x obs_scales.dof_vel``, and the last action;
  joints in ``joint_order``;
- action (12 numbers, clipped to ``+-clip_actions``) to joint targets:
  ``q_target = default_pose + action_scale * action``, tracked by joint PD (``kp``, ``kd``)
  through MuJoCo position actuators.

The policy is a ``torch.nn.Module`` or a callable on a ``[N, 45]`` float32 tensor, or a
file: TorchScript (``.pt``, ``.ts``), a ``torch.export`` program (``.pt2``) or ONNX
(``.onnx``, needs the optional ``onnxruntime``). No weights ship with this project.

Examples:
    >>> import torch
    >>> from torchrl_collab.envs import TransportEnv
    >>> zero = lambda obs: torch.zeros(obs.shape[0], 12)   # stands in its default pose
    >>> env = TransportEnv("gate", num_envs=2, robot="go2", seed=0,
    ...                    controller=LocomotionPolicyController(zero))
    >>> env.controller.observation().shape
    torch.Size([2, 2, 45])
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from torchrl_collab.envs.gait import JointPDController
from torchrl_collab.envs.go2 import GO2, JOINTS, LEGS, Go2Spec, leg_fk
from torchrl_collab.envs.legged import quat_rotate_inverse

#: Our joint order (leg-major FL, FR, RL, RR; hip, thigh, calf): legged_gym's Go1/Go2 order.
JOINT_ORDER = tuple(f"{leg}_{joint}" for leg in LEGS for joint in JOINTS)


@dataclass(frozen=True)
class ObservationScales:
    """Scales of the observation terms (legged_gym's defaults)."""

    ang_vel: float = 0.25
    command: tuple[float, float, float] = (2.0, 2.0, 0.25)
    dof_pos: float = 1.0
    dof_vel: float = 0.05


class LocomotionPolicyController(JointPDController):
    """Runs a velocity-tracking locomotion policy as the robots' low-level controller.

    Args:
        policy: a module or callable ``[N, 45] -> [N, 12]``, or the path of a
            TorchScript, ``torch.export`` (``.pt2``) or ONNX file.

    Keyword Args:
        spec: the quadruped (its default pose is the policy's reference).
        default_pose: ``(hip, thigh, calf)`` of every leg, or 12 angles in ``joint_order``.
        action_scale: one scale, or ``(hip, thigh, calf)`` (robot_lab's Go2:
            ``(0.125, 0.25, 0.25)``), or 12 numbers in ``joint_order``.
        obs_scales: the :class:`ObservationScales`.
        joint_order: the policy's joint names (``"FL_hip"``, ...), a permutation of
            :data:`JOINT_ORDER`.
        clip_actions: bound of the policy's raw actions.
        kp, kd: joint PD gains (legged_gym's Go2: 20 and 0.5).
        decimation: physics substeps per policy step (4 at 5 ms: 50 Hz).
    """

    def __init__(
        self,
        policy: str | Path | torch.nn.Module | Callable,
        *,
        spec: Go2Spec = GO2,
        default_pose: Sequence[float] | None = None,
        action_scale: float | Sequence[float] = 0.25,
        obs_scales: ObservationScales = ObservationScales(),
        joint_order: Sequence[str] = JOINT_ORDER,
        clip_actions: float = 100.0,
        kp: float = 20.0,
        kd: float = 0.5,
        decimation: int = 4,
    ):
        super().__init__(spec=spec, kp=kp, kd=kd, decimation=decimation)
        if sorted(joint_order) != sorted(JOINT_ORDER):
            raise ValueError(
                f"joint_order must be a permutation of {list(JOINT_ORDER)}, got {list(joint_order)}"
            )
        if not clip_actions > 0:
            raise ValueError(f"clip_actions must be > 0, got {clip_actions}")
        # policy index p is our joint order[p]
        self._order = torch.tensor([JOINT_ORDER.index(j) for j in joint_order])
        self.default_pose = self._per_joint("default_pose", default_pose or spec.default_pose)
        self.action_scale = self._per_joint("action_scale", action_scale)
        self.obs_scales, self.clip_actions = obs_scales, clip_actions
        self.policy = load_policy(policy)

    def _per_joint(self, name: str, value) -> torch.Tensor:
        """``value`` as 12 numbers in *our* joint order."""
        v = torch.as_tensor(value, dtype=torch.float32).flatten()
        if v.numel() == 1:
            return v.expand(12).clone()
        if v.numel() == 3:
            return v.repeat(4)  # per joint type, the same on every leg
        if v.numel() == 12:
            ours = torch.empty(12)
            ours[self._order] = v  # given in the policy's order
            return ours
        raise ValueError(f"{name} must have 1, 3 or 12 numbers, got {v.numel()}")

    def bind(self, batch, model, n_robots: int) -> None:
        self._last_action = torch.zeros(batch.nsim, n_robots, 12)  # in the policy's order
        super().bind(batch, model, n_robots)

    def stance(self) -> tuple[torch.Tensor, float]:
        """The default pose, at the height its lowest foot gives."""
        q = self.default_pose.to(torch.float64).view(4, 3)
        feet = leg_fk(q, side=self.spec.sides().to(torch.float64), spec=self.spec)
        return self.default_pose.clone(), float(-feet[:, 2].min()) + self.spec.foot_radius

    def reset(self, ids: torch.Tensor) -> None:
        super().reset(ids)
        self._last_action[ids] = 0.0

    def observation(self) -> torch.Tensor:
        """The policy's observation of every robot, ``[B, n, 45]`` (see the module docstring)."""
        B, n = self.num_envs, self.n_robots
        quat, _, _, omega = self.trunk_state()
        gravity = quat_rotate_inverse(quat, torch.tensor([0.0, 0.0, -1.0]).expand(B, n, 3))
        q = self._qpos[:, self._joint_q].to(torch.float32).view(B, n, 12)
        qd = self._qvel[:, self._joint_v].to(torch.float32).view(B, n, 12)
        s = self.obs_scales
        return torch.cat(
            [
                omega * s.ang_vel,
                gravity,
                self._command * torch.tensor(s.command),
                ((q - self.default_pose) * s.dof_pos)[..., self._order],
                (qd * s.dof_vel)[..., self._order],
                self._last_action,
            ],
            -1,
        )

    @torch.no_grad()
    def joint_targets(self) -> torch.Tensor:
        B, n = self.num_envs, self.n_robots
        obs = self.observation().reshape(B * n, 45)
        action = torch.as_tensor(self.policy(obs), dtype=torch.float32).reshape(B, n, 12)
        # A simulation gone unstable gives a non-finite observation, hence action: hold the
        # default pose there; the env restores and flags that simulation as a failure.
        action = torch.nan_to_num(action, nan=0.0, posinf=0.0, neginf=0.0).clamp(
            -self.clip_actions, self.clip_actions
        )
        self._last_action = action
        ours = torch.empty_like(action)
        ours[..., self._order] = action
        return self.default_pose + self.action_scale * ours


def load_policy(policy: str | Path | torch.nn.Module | Callable) -> Callable:
    """A callable ``[N, 45] float32 tensor -> [N, 12]`` from a module, callable or file."""
    if isinstance(policy, torch.nn.Module):
        return policy.eval()
    if callable(policy):
        return policy
    path = Path(policy)
    if not path.is_file():
        raise FileNotFoundError(f"policy: no such file {str(path)!r}")
    if path.suffix == ".onnx":
        try:
            import onnxruntime
        except ImportError as err:
            raise ImportError(
                "policy: an ONNX policy needs onnxruntime (pip install 'torchrl-collab[onnx]')"
            ) from err
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        name = session.get_inputs()[0].name

        def run(obs: torch.Tensor) -> torch.Tensor:
            return torch.from_numpy(session.run(None, {name: obs.numpy()})[0])

        return run
    if path.suffix == ".pt2":
        return torch.export.load(str(path)).module()
    return torch.jit.load(str(path)).eval()
