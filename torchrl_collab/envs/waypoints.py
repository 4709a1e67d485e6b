"""Waypoints through a forest's junctions: a planner the policies can read.

In the forest every column of two trees offers the team three gaps (below the lower
tree, between the trees, above the upper one). A policy that only senses the trees
around it never learnt to leave the centre line when the middle gap was too narrow
(README, *Which layouts fail*): the detour is a decision a whole column ahead, which
range readings and the destination alone do not make for it. :class:`ForestGapPlanner`
makes that decision the way a navigation stack's global planner would, batched in
torch over the envs: among the paths that take one gap per column, it picks the one of
least lateral travel,

``cost = sum_j |c_j - c_(j-1)| + |y_d - c_last| + P * #(gaps narrower than min_gap)``

with ``c_j`` the centre of the gap taken at column ``j``, ``c_(-1)`` the payload's
``y``, ``y_d`` the destination's and ``P`` a penalty larger than any lateral path
(:data:`NARROW_PENALTY`), so a narrow gap is taken only where a column has no wide one.
The cost-to-go of every gap is computed once per layout (dynamic programming over the
columns, at each reset); at each step the planner only reads off, for the payload's
position, the next two gaps of the best path (:meth:`ForestGapPlanner.waypoints`).
``TransportEnv(waypoints=True)`` appends them to every robot's observation block.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

#: Added to a path's cost for every gap on it narrower than the planner's ``min_gap``:
#: larger than any lateral path in a strip a few metres wide.
NARROW_PENALTY = 100.0


class ForestGapPlanner:
    """The least-lateral path through a forest's columns of two trees, one gap a column.

    Args:
        columns: columns of trees; a layout holds ``2 * columns`` tree centres, column
            ``j``'s two trees at rows ``2 j`` and ``2 j + 1`` (in either order in y).
        tree_radius: the trees' radius, in m.
        half_width: the strip's walls stand at ``y = +-half_width``, in m.
        min_gap: free width (m) below which a gap counts as narrow (the forest's
            :data:`~torchrl_collab.envs.scenes.NARROW_GAP`, 0.6 m, about twice the team's
            width: the policies arrived in 97 to 99.7 % of the layouts whose middle gaps
            were all at least that wide).
        pass_margin: a column counts as passed once the payload's centre is this far
            beyond its trees' x, in m.

    Examples:
        >>> planner = ForestGapPlanner(columns=2, tree_radius=0.2, half_width=1.65)
        >>> trees = torch.tensor([[[1.0, -0.3], [1.0, 0.3],    # a 0.2 m middle gap
        ...                        [3.0, -0.8], [3.0, 0.9]]])  # a 1.3 m middle gap
        >>> plan = planner.plan(trees, torch.tensor([[5.0, 0.0]]))
        >>> planner.waypoints(plan, torch.tensor([[0.0, 0.2]]))  # above the first column's upper tree
        tensor([[[1.0000, 1.0750],
                 [3.0000, 0.0500]]])
        >>> planner.waypoints(plan, torch.tensor([[0.0, -0.2]]))  # the lower side is as wide: nearer
        tensor([[[ 1.0000, -1.0750],
                 [ 3.0000,  0.0500]]])
        >>> planner.waypoints(plan, torch.tensor([[3.5, 0.0]]))  # every column passed
        tensor([[[5., 0.],
                 [5., 0.]]])
    """

    def __init__(
        self,
        columns: int,
        tree_radius: float,
        half_width: float,
        *,
        min_gap: float = 0.6,
        pass_margin: float = 0.2,
    ):
        if columns < 1:
            raise ValueError(f"ForestGapPlanner: columns must be >= 1, got {columns}")
        if not 0 < tree_radius < half_width:
            raise ValueError(
                f"ForestGapPlanner: tree_radius must be in (0, half_width={half_width}), "
                f"got {tree_radius}"
            )
        if not 0 <= min_gap < 2 * half_width:
            raise ValueError(
                f"ForestGapPlanner: min_gap must be in [0, {2 * half_width:g}), got {min_gap}"
            )
        self.columns, self.tree_radius, self.half_width = columns, tree_radius, half_width
        self.min_gap, self.pass_margin = min_gap, pass_margin

    def gaps(self, trees: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each column's x ``[k, C]``, and its three gaps' centres and free widths in y,
        ``[k, C, 3]`` each (below the lower tree, between the trees, above the upper one)."""
        k, C, r, h = trees.shape[0], self.columns, self.tree_radius, self.half_width
        pair = trees.reshape(k, C, 2, 2)
        low, high = pair[..., 1].min(-1).values, pair[..., 1].max(-1).values
        edges_low = torch.stack([torch.full_like(low, -h), low + r, high + r], -1)
        edges_high = torch.stack([low - r, high - r, torch.full_like(high, h)], -1)
        width = (edges_high - edges_low).clamp(min=0.0)
        return pair[..., 0].mean(-1), (edges_low + edges_high) / 2, width

    def plan(self, trees: torch.Tensor, destination: torch.Tensor) -> TensorDict:
        """The per-layout tables :meth:`waypoints` reads, for ``k`` layouts: ``trees``
        ``[k, 2 C, 2]``, ``destination`` ``[k, 2]``.

        Two columns of the destination are appended after the last column of trees, so
        that the "next two gaps" always exist: ``x`` ``[k, C + 2]``, gap ``centre`` and
        ``cost_to_go`` (the best path's cost from that gap on) ``[k, C + 2, 3]``, and
        ``successor`` ``[k, C + 2, 3]``, the gap the best path takes at the next column.
        """
        x, centre, width = self.gaps(trees.to(torch.float32))
        k, C = x.shape
        dest = destination.to(torch.float32)
        x = torch.cat([x, dest[:, :1].expand(k, 2)], 1)
        centre = torch.cat([centre, dest[:, None, 1:].expand(k, 2, 3)], 1)
        penalty = torch.cat(
            [(width < self.min_gap).to(torch.float32) * NARROW_PENALTY, centre.new_zeros(k, 2, 3)],
            1,
        )
        cost = torch.zeros_like(centre)
        successor = torch.zeros(k, C + 2, 3, dtype=torch.long)
        for j in range(C - 1, -1, -1):  # backwards over the columns, batched over layouts
            # moving from gap g at column j to gap h at column j + 1
            step = (centre[:, j + 1, None, :] - centre[:, j, :, None]).abs() + cost[:, j + 1, None]
            best = step.min(-1)
            cost[:, j] = best.values + penalty[:, j]
            successor[:, j] = best.indices
        return TensorDict(
            {"x": x, "centre": centre, "cost_to_go": cost, "successor": successor},
            batch_size=[k],
        )

    def waypoints(self, plan: TensorDict, payload_position: torch.Tensor) -> torch.Tensor:
        """``[B, 2, 2]``: the next two gaps (x, y) of the best path from the payload's
        position ``[B, 2]`` (the destination once no column is left).

        The first is the gap of the next unpassed column ``j`` (the first whose
        ``x + pass_margin`` is ahead of the payload) that minimises
        ``|c - y_payload| + cost_to_go``; the second, its successor at column ``j + 1``.
        """
        x, centre = plan["x"], plan["centre"]
        px, py = payload_position[:, :1], payload_position[:, 1:]
        j = (x[:, : self.columns] + self.pass_margin < px).sum(-1, keepdim=True)  # [B, 1]
        rows = j[..., None].expand(-1, 1, 3)
        here = centre.gather(1, rows).squeeze(1)  # [B, 3]
        choice = ((here - py).abs() + plan["cost_to_go"].gather(1, rows).squeeze(1)).argmin(
            -1, keepdim=True
        )
        after = plan["successor"].gather(1, rows).squeeze(1).gather(1, choice)  # at j + 1
        then = centre.gather(1, (j + 1)[..., None].expand(-1, 1, 3)).squeeze(1)
        y = torch.cat([here.gather(1, choice), then.gather(1, after)], -1)
        xs = torch.cat([x.gather(1, j), x.gather(1, j + 1)], -1)
        return torch.stack([xs, y], -1)


class ForestPathPlanner:
    """Waypoints on a collision-free motion of the team through a forest layout.

    At each placement it finds the motion (:func:`~torchrl_collab.envs.passability.strip_paths`,
    poses one grid step apart that keep ``margin`` from the trees and walls); at each step
    the waypoints are the positions ``lookahead`` and ``2 lookahead`` grid steps beyond the
    pose nearest the payload (the motion's last pose once it runs out). What
    :class:`~torchrl_collab.experts.ForestPathExpert` steers for, so that a policy observing
    them can imitate it.

    Args:
        tree_radius, half_width: the forest's trees and strip.
        margin: the motion's clearance, m.
        lookahead: grid steps between the waypoints.
        max_poses: poses kept of each motion (a longer one is cut there).

    Examples:
        >>> planner = ForestPathPlanner(0.2, 1.65)
        >>> plan = planner.plan(torch.tensor([[[4.0, 0.3], [4.0, -0.3]]]), torch.tensor([[8.4, 0.0]]))
        >>> wp = planner.waypoints(plan, torch.tensor([[3.0, 0.9]]))  # beside the trees, above
        >>> bool((wp[0, :, 0] > 3.0).all()), bool((wp[0, :, 1].abs() > 0.6).all())
        (True, True)
    """

    def __init__(
        self,
        tree_radius: float,
        half_width: float,
        *,
        margin: float = 0.1,
        lookahead: int = 3,
        max_poses: int = 192,
    ):
        if lookahead < 1 or max_poses < 2:
            raise ValueError(
                f"ForestPathPlanner: lookahead must be >= 1 and max_poses >= 2, got "
                f"{lookahead}, {max_poses}"
            )
        self.tree_radius, self.half_width, self.margin = tree_radius, half_width, margin
        self.lookahead, self.max_poses = lookahead, max_poses

    def plan(self, trees: torch.Tensor, destination: torch.Tensor) -> TensorDict:
        """``poses`` ``[k, max_poses, 2]`` (each motion's positions, padded with its last;
        the destination where there is no motion) and ``length`` ``[k]``."""
        from torchrl_collab.envs.passability import strip_paths

        paths = strip_paths(
            trees, tree_radius=self.tree_radius, half_width=self.half_width, margin=self.margin
        )
        k, L = len(paths), self.max_poses
        poses = destination.to(torch.float32)[:, None].repeat(1, L, 1)
        length = torch.ones(k, dtype=torch.long)
        for i, path in enumerate(paths):
            if len(path):
                xy = path[:L, :2].to(torch.float32)
                poses[i, : len(xy)] = xy
                poses[i, len(xy) :] = xy[-1]
                length[i] = len(xy)
        return TensorDict({"poses": poses, "length": length}, batch_size=[k])

    def waypoints(self, plan: TensorDict, payload_position: torch.Tensor) -> torch.Tensor:
        """``[B, 2, 2]``: the motion's positions ``lookahead`` and ``2 lookahead`` steps
        beyond the pose nearest ``payload_position`` ``[B, 2]``."""
        poses, last = plan["poses"], plan["length"][:, None] - 1
        nearest = (poses - payload_position[:, None]).norm(dim=-1).argmin(-1, keepdim=True)
        ahead = torch.cat([nearest + self.lookahead, nearest + 2 * self.lookahead], -1)
        index = torch.minimum(ahead, last)[..., None].expand(-1, -1, 2)
        return poses.gather(1, index)
