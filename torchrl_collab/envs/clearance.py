"""The team's clearance: how far each robot and the payload are from the nearest obstacle.

The contact sensors say *whether* the team touched; a policy trained on them alone is
indifferent between passing a corner by 30 cm and by 1 cm, and a path that grazes by 1 cm
touches in a few trials in a hundred (the gate's last collisions, the forest's narrow
gaps: README, *Beyond the gate*). The clearance is the distance the contact cost does not
see. :class:`~torchrl_collab.envs.transforms.ClearanceCost` turns it into a training
cost for coming within a margin.

Every obstacle is a vertical box or cylinder and every team part a vertical prism over a
plane shape, so the clearance is a 2-D distance, computed in torch once per control step
(at its end) for every env at once. Each part is a rectangle (centre ``p``, heading
``psi``, half extents ``h``) grown by a radius ``s``: a robot is its footprint
(``h = (L/2, W/2)``, ``s = 0``), a rod the segment between two anchors (``h = (l/2, 0)``,
``s`` the rod's radius). Then, per part and obstacle:

- the signed distance of a point ``x`` to a rectangle (centre ``c``, half extents ``e``,
  yaw ``phi``) is, with ``q = |R(-phi)(x - c)| - e`` per axis,
  ``|max(q, 0)| + min(max_axis q, 0)`` (for ``e_y = 0``: the distance to the segment);
- a circle ``(c, rho)``: the part's signed distance at ``c``, minus ``rho`` (exact);
- a box: two separated convex polygons are nearest at a vertex of one of them, so the
  distance is the least of the part's 4 corners' distances to the box and the box's 4
  corners' distances to the part; whether they overlap is the separating-axis test on
  the four edge directions ``a``, ``g_a = |(c - p) . a| - sum over both shapes of
  e_x |u_x . a| + e_y |u_y . a|`` (``u`` a shape's axes): they overlap iff every
  ``g_a < 0``, and then the clearance is ``max_a g_a < 0`` (how far apart the closest
  separating projections are: minus the penetration along that axis);
- minus ``s``; the least over obstacles, up to a ``cutoff``.
"""

from __future__ import annotations

import torch

from torchrl_collab.envs.scenes import ObstacleGeometry

#: Corner signs of a rectangle, counter-clockwise.
_CORNERS = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


class TeamClearance:
    """Clearance of each robot and of the payload from the obstacles (see the module docstring).

    Args:
        obstacles: every env's obstacles (``B`` envs), read live (the env moves them with
            :meth:`ObstacleGeometry.place` when it redraws a layout).
        half_extents: ``[n, 2]``, each robot's footprint half length and half width, m.
        segments: ``[S, 2, 2]``, the payload's rod segments (end points in the payload
            frame, m); ``S = 0`` for a payload that touches nothing.
        rod_radius: the rods' radius, m.
        cutoff: the largest clearance reported, m (``> 0``): far parts read it.

    Examples:
        >>> import torch
        >>> from torchrl_collab.envs.scenes import ObstacleGeometry
        >>> wall = ObstacleGeometry(  # one env: a box 0.2 m thick, its face at x = 1.0
        ...     cylinder=torch.tensor([False]), centre=torch.tensor([[[1.1, 0.0]]]),
        ...     half_size=torch.tensor([[[0.1, 2.0]]]), yaw=torch.zeros(1, 1), labels=("wall",))
        >>> clearance = TeamClearance(wall, torch.tensor([[0.35, 0.155]]),
        ...                           torch.zeros(0, 2, 2), rod_radius=0.05)
        >>> # a robot 0.7 m long at x = 0.5 facing the wall: its front at 0.85, 0.15 away
        >>> robots, payload = clearance(torch.tensor([[[0.5, 0.0]]]), torch.zeros(1, 1),
        ...                             torch.zeros(1, 2), torch.zeros(1))
        >>> round(robots.item(), 4), payload.item()  # no rod: the cutoff
        (0.15, 1.0)
        >>> # 0.2 m into the wall: minus the penetration
        >>> round(clearance(torch.tensor([[[0.85, 0.0]]]), torch.zeros(1, 1),
        ...                 torch.zeros(1, 2), torch.zeros(1))[0].item(), 4)
        -0.2
    """

    def __init__(
        self,
        obstacles: ObstacleGeometry,
        half_extents: torch.Tensor,
        segments: torch.Tensor,
        *,
        rod_radius: float,
        cutoff: float = 1.0,
    ):
        if not cutoff > 0:
            raise ValueError(f"TeamClearance: cutoff must be > 0, got {cutoff!r}")
        if not rod_radius >= 0:
            raise ValueError(f"TeamClearance: rod_radius must be >= 0, got {rod_radius!r}")
        half_extents = torch.as_tensor(half_extents, dtype=torch.float32)
        segments = torch.as_tensor(segments, dtype=torch.float32)
        if half_extents.ndim != 2 or half_extents.shape[-1] != 2:
            raise ValueError(
                f"TeamClearance: half_extents must be [n, 2], got {tuple(half_extents.shape)}"
            )
        if segments.ndim != 3 or segments.shape[1:] != (2, 2):
            raise ValueError(
                f"TeamClearance: segments must be [S, 2, 2], got {tuple(segments.shape)}"
            )
        self.obstacles, self.cutoff = obstacles, float(cutoff)
        self.n_robots, self.n_rods = half_extents.shape[0], segments.shape[0]
        # the rods as zero-width rectangles in the payload frame
        direction = segments[:, 1] - segments[:, 0]
        rod_half = torch.stack([direction.norm(dim=-1) / 2, torch.zeros(self.n_rods)], -1)
        self._rod_mid = segments.mean(1)  # [S, 2]
        self._rod_angle = torch.atan2(direction[:, 1], direction[:, 0])  # [S]
        self._half = torch.cat([half_extents, rod_half])  # [P, 2]
        self._reach = self._half.norm(dim=-1)  # centre to corner
        self._grow = torch.cat([torch.zeros(self.n_robots), torch.full((self.n_rods,), rod_radius)])
        # a box pair is computed exactly only if it may read under the cutoff
        self._near = self.cutoff + float(rod_radius if self.n_rods else 0.0)
        self._boxes = (~obstacles.cylinder).nonzero().squeeze(-1)
        self._circles = obstacles.cylinder.nonzero().squeeze(-1)

    def __call__(
        self,
        robot_xy: torch.Tensor,
        robot_yaw: torch.Tensor,
        payload_xy: torch.Tensor,
        payload_yaw: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Clearances in m, the robots' ``[B, n]`` and the payload's ``[B]``, of a team with
        robots at ``robot_xy`` ``[B, n, 2]`` heading ``robot_yaw`` ``[B, n]`` and the payload
        at ``payload_xy`` ``[B, 2]`` turned by ``payload_yaw`` ``[B]`` (world frame)."""
        centre, yaw = robot_xy, robot_yaw
        if self.n_rods:
            mid = _rotate(self._rod_mid, payload_yaw.cos()[:, None], payload_yaw.sin()[:, None])
            centre = torch.cat([centre, payload_xy[:, None] + mid], 1)
            yaw = torch.cat([yaw, payload_yaw[:, None] + self._rod_angle], 1)
        cos, sin = yaw.cos()[..., None], yaw.sin()[..., None]  # [B, P, 1]
        geometry = self.obstacles
        distance = torch.full(yaw.shape, torch.inf)
        if len(self._boxes):
            boxes = self._boxes
            distance = torch.minimum(
                distance,
                _box_distance(
                    centre,
                    cos,
                    sin,
                    self._half,
                    self._reach,
                    geometry.centre[:, boxes],
                    geometry.yaw[:, boxes],
                    geometry.half_size[:, boxes],
                    self._near,
                ),
            )
        if len(self._circles):
            circles = self._circles
            to_centre = _rectangle_sdf(geometry.centre[:, circles], centre, cos, sin, self._half)
            disc = to_centre - geometry.half_size[:, None, circles, 0]  # [B, P, Kc]
            distance = torch.minimum(distance, disc.amin(-1))
        clearance = (distance - self._grow).clamp_max(self.cutoff)
        robots = clearance[:, : self.n_robots]
        if not self.n_rods:
            return robots, torch.full(robots.shape[:1], self.cutoff)
        return robots, clearance[:, self.n_robots :].amin(-1)


def _rotate(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """``R(theta) v`` over the last dimension (``cos``, ``sin`` broadcast against ``v[..., 0]``)."""
    return torch.stack([cos * v[..., 0] - sin * v[..., 1], sin * v[..., 0] + cos * v[..., 1]], -1)


def _rectangle_sdf(
    points: torch.Tensor, centre: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, half
) -> torch.Tensor:
    """``[B, P, M]``: signed distance of points ``[B, M, 2]`` to each of ``P`` rectangles
    (centres ``[B, P, 2]``, headings as ``cos``, ``sin`` ``[B, P, 1]``, half extents
    ``[P, 2]``)."""
    offset = points[:, None] - centre[:, :, None]  # [B, P, M, 2]
    local = torch.stack(
        [cos * offset[..., 0] + sin * offset[..., 1], cos * offset[..., 1] - sin * offset[..., 0]],
        -1,
    )
    q = local.abs() - half[:, None, :]
    return q.clamp_min(0).norm(dim=-1) + q.amax(-1).clamp_max(0)


def _box_distance(
    centre, cos, sin, half, reach, box_centre, box_yaw, box_half, cutoff: float
) -> torch.Tensor:
    """``[B, P]``: each part rectangle's signed distance to the nearest box, or ``inf`` where
    every box is more than ``cutoff`` away (see the module docstring: vertex distances where
    separated, the separating-axis gap where not).

    A pair whose lower bound, the box's distance at the part's centre minus the part's
    ``reach`` ``[P]`` (centre to corner), is ``cutoff`` or more is not computed further:
    in a scene most boxes are far from a given part. For the others every quantity is a
    scalar per pair: with ``D = psi - phi`` the part's heading relative to the box, the two
    frames' axes meet at ``cos D`` and ``sin D``.
    """
    B, P, K = centre.shape[0], centre.shape[1], box_centre.shape[1]
    bcos, bsin = box_yaw.cos()[:, None], box_yaw.sin()[:, None]  # [B, 1, K]
    dx = box_centre[:, None, :, 0] - centre[..., 0:1]  # [B, P, K]: box centre - part centre
    dy = box_centre[:, None, :, 1] - centre[..., 1:2]
    bx, by = bcos * dx + bsin * dy, bcos * dy - bsin * dx  # that offset in the box's frame
    ex, ey = box_half[:, None, :, 0], box_half[:, None, :, 1]  # [B, 1, K]
    near = (_outside(bx, by, ex, ey) - reach[None, :, None] < cutoff).view(-1).nonzero()
    distance = torch.full((B * P * K,), torch.inf)
    if not len(near):
        return distance.view(B, P, K).amin(-1)
    pair = near.squeeze(1)
    env, part, box = pair // (P * K), (pair // K) % P, pair % K
    dx, dy, bx, by = dx.view(-1)[pair], dy.view(-1)[pair], bx.view(-1)[pair], by.view(-1)[pair]
    c, s = cos.view(B, P)[env, part], sin.view(B, P)[env, part]
    bc, bs = bcos.view(B, K)[env, box], bsin.view(B, K)[env, box]
    px, py = c * dx + s * dy, c * dy - s * dx  # the offset in the part's frame
    cd, sd = c * bc + s * bs, s * bc - c * bs  # cos D, sin D
    acd, asd = cd.abs(), sd.abs()
    hx, hy = half[part, 0], half[part, 1]
    ex, ey = box_half[env, box, 0], box_half[env, box, 1]
    gap = torch.stack(
        [
            px.abs() - hx - ex * acd - ey * asd,
            py.abs() - hy - ex * asd - ey * acd,
            bx.abs() - ex - hx * acd - hy * asd,
            by.abs() - ey - hx * asd - hy * acd,
        ]
    ).amax(0)
    sx, sy = _CORNERS[:, 0:1], _CORNERS[:, 1:2]  # [4, 1]
    # the part's corners in the box frame: -b + R(D) (+-hx, +-hy)
    cx, cy = sx * hx, sy * hy  # [4, M]
    corner = _outside(cd * cx - sd * cy - bx, sd * cx + cd * cy - by, ex, ey).amin(0)
    # the box's corners in the part frame: p + R(-D) (+-ex, +-ey)
    cx, cy = sx * ex, sy * ey
    box_corner = _outside(cd * cx + sd * cy + px, cd * cy - sd * cx + py, hx, hy).amin(0)
    vertex = torch.minimum(corner, box_corner)
    distance[pair] = torch.where(gap < 0, gap, vertex)
    return distance.view(B, P, K).amin(-1)


def _outside(x: torch.Tensor, y: torch.Tensor, ex, ey) -> torch.Tensor:
    """Signed distance of the points ``(x, y)`` to the rectangle ``|x| <= ex, |y| <= ey``."""
    qx, qy = x.abs() - ex, y.abs() - ey
    return torch.hypot(qx.clamp_min(0), qy.clamp_min(0)) + torch.maximum(qx, qy).clamp_max(0)
