"""Range finders cast in torch against the scene's obstacles, once per control step.

Why not MuJoCo's ``rangefinder`` sensors: MuJoCo evaluates every sensor at every
physics substep, and the env records the substeps' sensor data (the contact sensors
must see every substep), so ``R`` rays per robot cost ``frame_skip`` ray casts per
control step although the observation reads one. With 24 rays per robot in the forest,
those casts were most of the env step. Every obstacle of a scene is a vertical box or
cylinder taller than the robots, and the rays are horizontal, so a reading is a 2-D
intersection: a ray against an oriented rectangle (the slab method) or a circle. The
team is never in the way (MuJoCo's rays ran between the robots' tops and the payload's
underside for that reason), so only obstacles are cast against.

A ray from ``o`` along the unit vector ``u`` (the robot's heading turned by the ray's
angle ``2 pi r / R``) reads ``min(cutoff, min_k t_k)``, where ``t_k >= 0`` is the first
point of obstacle ``k`` on the ray (``cutoff`` where it meets none):

- circle ``(c, rho)``: ``b = (o - c) . u``, ``q = |o - c|^2 - rho^2``; it meets the
  ray if ``b^2 - q >= 0``, at ``t = -b - sqrt(b^2 - q)`` from outside (``q > 0``) and
  ``t = -b + sqrt(b^2 - q)`` from inside;
- box (centre ``c``, half extents ``h``, yaw ``phi``): in its frame, ``o' = R(-phi)(o - c)``
  and ``u' = R(-phi) u``; per axis the slab ``|x| <= h`` is crossed for ``t`` between
  ``(-h - o') / u'`` and ``(h - o') / u'``; ``t_near`` is the largest entry and ``t_far``
  the smallest exit, it meets the ray if ``t_far >= max(t_near, 0)``, at ``t_near`` from
  outside and ``t_far`` from inside (as MuJoCo's own ray functions do).
"""

from __future__ import annotations

import math

import torch

from torchrl_collab.envs.scenes import ObstacleGeometry


class PlanarRangeFinders:
    """``num_rays`` horizontal range finders per robot, evenly spread around its heading.

    ``obstacles`` holds every env's obstacles (``B`` envs, ``K`` of them);
    :meth:`ObstacleGeometry.place` on it rewrites some envs' rows when a layout is
    redrawn, and calling the object casts the rays of every robot of every env in one
    batched pass.

    Args:
        num_rays: rays per robot (``>= 1``); ray ``r`` points ``2 pi r / num_rays``
            from the robot's heading (counter-clockwise), so ray 0 looks ahead.
        cutoff: longest reading, in m (``> 0``): a ray that meets nothing closer reads it.
        obstacles: the obstacles of every env (:class:`ObstacleGeometry`), read live:
            :meth:`ObstacleGeometry.place` on that object moves them.

    Examples:
        >>> import torch
        >>> from torchrl_collab.envs.scenes import ObstacleGeometry
        >>> tree = ObstacleGeometry(  # one env: a tree of radius 0.5 at (2, 0)
        ...     cylinder=torch.tensor([True]), centre=torch.tensor([[[2.0, 0.0]]]),
        ...     half_size=torch.tensor([[[0.5, 0.5]]]), yaw=torch.zeros(1, 1), labels=("tree",))
        >>> rays = PlanarRangeFinders(4, cutoff=3.0, obstacles=tree)
        >>> # one robot at the origin facing +x: ahead 2 - 0.5, the other three see nothing
        >>> rays(torch.zeros(1, 1, 2), torch.zeros(1, 1)).tolist()
        [[[1.5, 3.0, 3.0, 3.0]]]
    """

    def __init__(self, num_rays: int, cutoff: float, obstacles: ObstacleGeometry):
        if isinstance(num_rays, bool) or not isinstance(num_rays, int) or num_rays < 1:
            raise ValueError(f"num_rays must be an integer >= 1, got {num_rays!r}")
        if not cutoff > 0:
            raise ValueError(f"cutoff must be > 0, got {cutoff!r}")
        self.num_rays, self.cutoff = num_rays, float(cutoff)
        self.angles = torch.arange(num_rays, dtype=torch.float32) * (2 * math.pi / num_rays)
        # read live, not copied: its place() moves them, and the env shares one geometry
        # (ObstacleGeometry.live_copy) between its range finders and its clearance
        self.obstacles = obstacles
        self._circles = obstacles.cylinder.nonzero().squeeze(-1)
        self._boxes = (~obstacles.cylinder).nonzero().squeeze(-1)

    def __call__(
        self, origin: torch.Tensor, heading: torch.Tensor, envs: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Readings ``[B, n, R]`` in m of robots at ``origin`` ``[B, n, 2]`` facing ``heading``
        ``[B, n]`` (rad, world frame); with ``envs`` (``[k]`` indices), of those envs only
        (``origin`` ``[k, n, 2]``, ``heading`` ``[k, n]``)."""
        angle = heading[..., None] + self.angles  # [B, n, R]
        ux, uy = angle.cos()[..., None], angle.sin()[..., None]  # [B, n, R, 1]
        reading = torch.full(angle.shape, self.cutoff)
        rows = slice(None) if envs is None else envs
        # what does not depend on the ray is computed per robot and obstacle ([B, n, 1, K])
        for columns, cast in ((self._circles, self._circle), (self._boxes, self._box)):
            if len(columns):
                w = (
                    origin[:, :, None, :] - self.obstacles.centre[rows][:, None, columns]
                )  # [B, n, K, 2]
                t = cast(rows, columns, w[..., 0][:, :, None], w[..., 1][:, :, None], ux, uy)
                torch.minimum(reading, t.amin(-1), out=reading)
        return reading

    def _circle(self, rows, columns, wx, wy, ux, uy) -> torch.Tensor:
        radius = self.obstacles.half_size[rows][:, None, None, columns, 0]  # [B, 1, 1, K]
        q = wx * wx + wy * wy - radius * radius  # > 0 outside
        b = wx * ux + wy * uy  # [B, n, R, K]
        disc = b * b - q
        root = disc.clamp_min(0).sqrt_()
        t = torch.where(q > 0, root.neg(), root).sub_(b)  # the first point on the ray
        return t.masked_fill_((disc < 0) | (t < 0), torch.inf)

    def _box(self, rows, columns, wx, wy, ux, uy) -> torch.Tensor:
        yaw = self.obstacles.yaw[rows][:, None, None, columns]  # [B, 1, 1, K]
        cos, sin = yaw.cos(), yaw.sin()
        half = self.obstacles.half_size[rows][:, None, None, columns]
        near = far = None
        # in the box's own frame, axis by axis; a zero direction component gives +-inf
        # (its slab then spans every t or none, as the limit does)
        for o, u, h in (
            (cos * wx + sin * wy, cos * ux + sin * uy, half[..., 0]),
            (cos * wy - sin * wx, cos * uy - sin * ux, half[..., 1]),
        ):
            inverse = u.reciprocal_()
            t1, t2 = (-h - o) * inverse, (h - o) * inverse
            lo, hi = torch.minimum(t1, t2), torch.maximum(t1, t2)
            near = lo if near is None else torch.maximum(near, lo, out=near)
            far = hi if far is None else torch.minimum(far, hi, out=far)
        t = torch.where(near >= 0, near, far)  # from inside: the way out
        return t.masked_fill_(far < near.clamp_min(0), torch.inf)
