"""A scripted expert for the forest: a planner on the full layout and a controller that tracks it.

:class:`ForestPathExpert` is what the learnt policies are measured against, and a teacher
for them: at the start of every episode it finds a collision-free motion of the team in
line through that env's layout (:func:`~torchrl_collab.envs.passability.strip_paths`, poses
``(x, y, heading)`` that keep ``margin`` from every tree and wall), and at every step it
commands the robots towards a pose ``lookahead`` grid steps ahead of the nearest one on it:

- the payload's velocity ``v = s (g - p) / max(|g - p|, s)`` towards the target point
  ``g`` (at most ``speed`` m/s; the destination once the motion is done);
- the rod's turn rate ``omega = k_turn * e``, clipped to ``max_turn``, with ``e`` the
  heading error modulo pi (the team is the same either end first);
- each robot's world velocity ``v + omega x (r_i - p)`` (a rigid turn about the payload
  centre), rotated into its body frame, and a yaw rate ``k_yaw * e_i`` that keeps it in
  line with the rod (``e_i`` its heading error to the rod, modulo pi).

It reads the env's privileged state (the trees' positions), so it is a baseline and a
teacher, not a policy the robots could run on their own sensing.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_collab.envs.passability import strip_paths


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.atan2(angle.sin(), angle.cos())


def _half_turn_error(target: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """``target - heading`` modulo pi, in ``[-pi/2, pi/2]``: the nearer way round for a
    body that is the same either end first.

    Examples:
        >>> import math
        >>> round(float(_half_turn_error(torch.tensor(0.1), torch.tensor(math.pi))), 6)
        0.1
    """
    return _wrap(2 * (target - heading)) / 2


class ForestPathExpert:
    """The forest's scripted team: a path through each layout and a feedback law on it.

    Args:
        env: the forest :class:`~torchrl_collab.envs.TransportEnv` (or a ``TransformedEnv``
            on one) whose envs it drives; it reads their layouts at each episode's start.

    Keyword Args:
        margin: clearance (m) the planned motion keeps from trees and walls.
        speed: the payload's speed along the motion, m/s.
        lookahead: grid steps ahead of the nearest pose that the team steers for.
        k_turn, max_turn: the rod's turn-rate gain (1/s) and bound (rad/s).
        k_yaw, max_yaw_rate: the robots' yaw gain (1/s) and bound (rad/s).

    Called on a tensordict of the env (an observation after reset or step), it writes
    ``("agents", "action")`` and returns it, as a TorchRL policy does.
    """

    def __init__(
        self,
        env,
        *,
        margin: float = 0.1,
        speed: float = 0.5,
        lookahead: int = 3,
        k_turn: float = 2.0,
        max_turn: float = 0.8,
        k_yaw: float = 3.0,
        max_yaw_rate: float = 1.5,
    ):
        base = getattr(env, "base_env", env)
        if "tree_radius" not in base.scene.extras:
            raise ValueError(f"ForestPathExpert needs the forest, got scene {base.scene.name!r}")
        if not speed > 0 or lookahead < 1:
            raise ValueError(
                f"ForestPathExpert: speed must be > 0 and lookahead >= 1, got {speed}, {lookahead}"
            )
        self.base, self.margin, self.speed, self.lookahead = base, margin, speed, lookahead
        self.k_turn, self.max_turn, self.k_yaw, self.max_yaw_rate = (
            k_turn,
            max_turn,
            k_yaw,
            max_yaw_rate,
        )
        extras = base.scene.extras
        self._plan_kwargs = dict(
            tree_radius=extras["tree_radius"], half_width=extras["forest_width"] / 2, margin=margin
        )
        B = base.num_envs
        self.paths = torch.zeros(B, 1, 3)  # [B, L, 3], each padded with its last pose
        self.lengths = torch.ones(B, dtype=torch.long)

    def plan(self, ids: torch.Tensor) -> None:
        """Find the motions of envs ``ids`` through their current layouts."""
        found = strip_paths(self.base.obstacle_layout[ids], **self._plan_kwargs)
        length = max(max((len(p) for p in found), default=1), self.paths.shape[1])
        if length > self.paths.shape[1]:  # room for a longer motion: pad the others
            pad = self.paths[:, -1:].expand(-1, length - self.paths.shape[1], 3)
            self.paths = torch.cat([self.paths, pad], 1)
        for i, path in zip(ids.tolist(), found, strict=True):
            if not len(path):  # no way through: stand still where it is
                self.lengths[i] = 0
                continue
            path = path.to(torch.float32)
            self.paths[i, : len(path)] = path
            self.paths[i, len(path) :] = path[-1]
            self.lengths[i] = len(path)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        new = (td["step_count"].reshape(-1) == 0).nonzero().squeeze(-1)
        if len(new):
            self.plan(new)
        p, rod = td["payload", "position"], td["payload", "yaw"][..., 0]
        position, yaw = td["agents", "position"], td["agents", "yaw"][..., 0]
        rows = torch.arange(p.shape[0])
        paths = self.paths
        # the nearest pose, in position and (a little) in heading
        gap = (paths[..., :2] - p[:, None]).norm(dim=-1)
        gap = gap + 0.15 * _half_turn_error(paths[..., 2], rod[:, None]).abs()
        nearest = gap.argmin(-1)
        last = (self.lengths - 1).clamp(min=0)
        target = paths[rows, torch.minimum(nearest + self.lookahead, last)]
        finished = nearest + self.lookahead >= last
        goal = torch.where(finished[:, None], td["destination"], target[:, :2])
        v = goal - p
        v = v * (self.speed / v.norm(dim=-1, keepdim=True).clamp(min=self.speed))
        error = torch.where(finished, 0.0, _half_turn_error(target[:, 2], rod))
        omega = (self.k_turn * error).clamp(-self.max_turn, self.max_turn)
        arm = position - p[:, None]
        world = v[:, None] + omega[:, None, None] * torch.stack([-arm[..., 1], arm[..., 0]], -1)
        c, s = yaw.cos(), yaw.sin()
        body = torch.stack(
            [c * world[..., 0] + s * world[..., 1], c * world[..., 1] - s * world[..., 0]], -1
        )
        yaw_rate = (self.k_yaw * _half_turn_error(rod[:, None], yaw)).clamp(
            -self.max_yaw_rate, self.max_yaw_rate
        )
        action = torch.cat([body, yaw_rate[..., None]], -1)
        stuck = self.lengths == 0
        action = torch.where(stuck[:, None, None], 0.0, action)
        td.set(("agents", "action"), action.to(td["payload", "position"].dtype))
        return td
