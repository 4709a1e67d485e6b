"""Hard-start replay: train more often from the starts whose episodes came near an obstacle.

A policy that solves the gate from almost every start can still touch a post from the few
starts per thousand that bring the team at it misaligned (README, *The residual
collisions*). Uniform resets show it such a start once in a few hundred episodes, too
seldom for the cost to shape it. :class:`HardStartReplay` keeps the starts of the
training episodes that touched an obstacle, or passed within ``clearance`` of one, in a
FIFO (TorchRL's :class:`~torchrl.data.ReplayBuffer` on a
:class:`~torchrl.data.LazyTensorStorage`), and :class:`~torchrl_collab.envs.TransportEnv`
draws a ``fraction`` of its resets from it, each jittered a little, so that the policy
learns the neighbourhood of a hard start rather than one point of it. A training-time
curriculum only: evaluations build their envs without it and keep the scene's uniform
starts.

A start is a :class:`~tensordict.TensorDict` of batch ``[k]``: ``"centre"`` ``[k, 2]``
(the payload centre, m), ``"heading"`` ``[k]`` and ``"yaw"`` ``[k, n]`` (rad, float64),
and for scenes with movable obstacles their ``"layout"`` (the fields of
:class:`~torchrl_collab.envs.scenes.SceneLayout` that the scene draws), which a replayed
start keeps exactly.

:class:`PathStarts` is the forest's other curriculum: a share of the resets starts part of
the way along a collision-free motion round a narrow junction, in that layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_collab.envs.scenes import Region


@dataclass(frozen=True)
class HardStartReplay:
    """Settings of the hard-start replay of a training env.

    Args:
        fraction: share of the resets drawn from the recorded hard starts (once there
            are any), in ``[0, 1)``.
        capacity: hard starts kept, the oldest dropped first (``>= 1``).
        clearance: an episode is hard if a team part touched an obstacle or ended a
            step within this distance of one, in m (``>= 0``; 0 counts contacts only).
        jitter_position: standard deviation of the noise added to a replayed payload
            centre, in m, which then stays in the scene's start region.
        jitter_angle: standard deviation of the noise added to a replayed payload
            heading and robot yaws, in rad, which then stay in the scene's ranges.
        timeouts: an episode that reached the step limit without arriving is hard too.
            In the forest the team stalls for the whole episode before a column whose
            middle gap is narrow, never near a tree, so without this those layouts are
            never replayed (replaying them did not remove the stalls: README, *Where the
            forest's timed-out trials stop*).

    Examples:
        >>> HardStartReplay(0.25).capacity
        1024
        >>> HardStartReplay(1.0)
        Traceback (most recent call last):
        ...
        ValueError: HardStartReplay: fraction must lie in [0, 1), got 1.0
    """

    fraction: float
    capacity: int = 1024
    clearance: float = 0.1
    jitter_position: float = 0.05
    jitter_angle: float = 0.1
    timeouts: bool = False

    def __post_init__(self):
        if not 0 <= self.fraction < 1:
            raise ValueError(f"HardStartReplay: fraction must lie in [0, 1), got {self.fraction}")
        if isinstance(self.capacity, bool) or not isinstance(self.capacity, int):
            raise ValueError(
                f"HardStartReplay: capacity must be an integer >= 1, got {self.capacity!r}"
            )
        if self.capacity < 1:
            raise ValueError(
                f"HardStartReplay: capacity must be an integer >= 1, got {self.capacity}"
            )
        if not isinstance(self.timeouts, bool):
            raise ValueError(
                f"HardStartReplay: timeouts must be True or False, got {self.timeouts!r}"
            )
        for name in ("clearance", "jitter_position", "jitter_angle"):
            value = getattr(self, name)
            if not 0 <= value < math.inf:
                raise ValueError(
                    f"HardStartReplay: {name} must be a finite number >= 0, got {value}"
                )


class HardStartBuffer:
    """The recorded hard starts of one env and the draw that mixes them into its resets.

    Args:
        settings: the :class:`HardStartReplay` settings.
        region: the scene's start region (a replayed centre stays in it).
        heading_range: the scene's payload heading range, in rad.
        yaw_range: the scene's robot yaw range, in rad.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_collab.envs.scenes import Region
        >>> buffer = HardStartBuffer(HardStartReplay(0.5, jitter_position=0.0, jitter_angle=0.0),
        ...                          Region((0.0, 0.0), (1.0, 1.0)), (-3.2, 3.2), (-3.2, 3.2))
        >>> start = lambda x: TensorDict(centre=torch.full((4, 2), x, dtype=torch.float64),
        ...     heading=torch.zeros(4, dtype=torch.float64),
        ...     yaw=torch.zeros(4, 2, dtype=torch.float64), batch_size=[4])
        >>> buffer.record(start(0.5), torch.tensor([True, False, False, False]))
        >>> len(buffer)
        1
        >>> drawn, replayed = buffer.draw(start(0.0), torch.Generator().manual_seed(0))
        >>> bool((drawn["centre"][replayed] == 0.5).all() and (drawn["centre"][~replayed] == 0).all())
        True
    """

    def __init__(
        self,
        settings: HardStartReplay,
        region: Region,
        heading_range: tuple[float, float],
        yaw_range: tuple[float, float],
    ):
        self.settings = settings
        centre, half = torch.tensor(region.centre), torch.tensor(region.half_extent)
        self._low, self._high = (centre - half).double(), (centre + half).double()
        self._heading_range, self._yaw_range = heading_range, yaw_range
        self._starts = ReplayBuffer(storage=LazyTensorStorage(settings.capacity))

    def __len__(self) -> int:
        return len(self._starts)

    def record(self, starts: TensorDict, hard: torch.Tensor) -> None:
        """Keep the starts ``starts[hard]`` (of episodes that just ended)."""
        if bool(hard.any()):
            self._starts.extend(starts[hard])  # the storage copies them in

    def draw(
        self, fresh: TensorDict, generator: torch.Generator
    ) -> tuple[TensorDict, torch.Tensor]:
        """``fresh`` with each start replaced, with probability ``fraction``, by a recorded
        one drawn uniformly and jittered; and which were replaced, ``[k]`` bool."""
        k = fresh.batch_size[0]
        replayed = torch.zeros(k, dtype=torch.bool)
        if not len(self._starts) or self.settings.fraction == 0:
            return fresh, replayed
        replayed = torch.rand(k, generator=generator) < self.settings.fraction
        m = int(replayed.sum())
        if not m:
            return fresh, replayed
        index = torch.randint(len(self._starts), (m,), generator=generator)
        chosen = self._starts[index]  # gathered: a copy, not a view of the storage
        s = self.settings
        noise = torch.randn(m, 2, generator=generator, dtype=torch.float64)
        chosen["centre"] = torch.maximum(
            torch.minimum(chosen["centre"] + s.jitter_position * noise, self._high), self._low
        )
        for key, interval in (("heading", self._heading_range), ("yaw", self._yaw_range)):
            angle = chosen[key]
            noisy = angle + s.jitter_angle * torch.randn(
                angle.shape, generator=generator, dtype=torch.float64
            )
            chosen[key] = _into(noisy, interval)
        out = fresh.clone()
        out[replayed] = chosen
        return out, replayed


def _into(angle: torch.Tensor, interval: tuple[float, float]) -> torch.Tensor:
    """``angle`` wrapped into ``interval`` if it spans a full turn, else clamped into it."""
    low, high = interval
    if high - low >= 2 * math.pi - 1e-9:
        return low + torch.remainder(angle - low, 2 * math.pi)
    return angle.clamp(low, high)


@dataclass(frozen=True)
class PathStarts:
    """Settings of a reverse curriculum along known ways through the forest's junctions.

    The forest's policies never leave the centre line where a column's middle gap is too
    narrow, although every layout has a way round it (README, *Every one of those layouts
    can be passed*). :class:`PathStartPool` draws ``layouts`` forest layouts, keeps those
    whose narrowest middle gap is under ``narrow`` m, finds a collision-free motion of the
    team through each (:func:`~torchrl_collab.envs.passability.strip_paths`, keeping
    ``margin`` m from the trees and walls) and replaces a ``fraction`` of the training resets
    by a pose on one of those motions, in its layout: the team then starts part of the
    way round a junction, and learns the rest of the way from there (starts near the goal
    first: reverse curriculum generation, Florensa et al., CoRL 2017).

    Examples:
        >>> PathStarts(0.2).margin
        0.1
        >>> PathStarts(1.0)
        Traceback (most recent call last):
        ...
        ValueError: PathStarts: fraction must lie in [0, 1), got 1.0
    """

    fraction: float
    layouts: int = 2000
    narrow: float = 0.5
    margin: float = 0.1

    def __post_init__(self):
        if not 0.0 <= self.fraction < 1.0:
            raise ValueError(f"PathStarts: fraction must lie in [0, 1), got {self.fraction}")
        if self.layouts < 1:
            raise ValueError(f"PathStarts: layouts must be >= 1, got {self.layouts}")
        if not self.margin > 0:
            raise ValueError(f"PathStarts: margin must be > 0, got {self.margin}")


class PathStartPool:
    """The poses :class:`PathStarts` draws from, for a forest ``scene``: built on the first
    :meth:`draw` (a few seconds: one pose search per kept layout), from ``generator``.

    Args:
        settings: the :class:`PathStarts`.
        scene: a forest (:func:`~torchrl_collab.envs.scenes.forest`).
    """

    def __init__(self, settings: PathStarts, scene):
        if "tree_radius" not in scene.extras:
            raise ValueError(f"PathStarts needs the forest, got scene {scene.name!r}")
        self.settings, self.scene = settings, scene
        self.layouts: TensorDict | None = None  # [M] kept layouts
        self.poses: torch.Tensor | None = None  # [P, 3] every motion's poses, end to end
        self.owner: torch.Tensor | None = None  # [P] the layout of each pose

    def build(self, generator: torch.Generator) -> None:
        from torchrl_collab.envs.passability import strip_paths
        from torchrl_collab.envs.scenes import SceneLayout

        s, extras = self.settings, self.scene.extras
        drawn = self.scene.sample_layout(s.layouts, generator)
        if isinstance(drawn, torch.Tensor):
            drawn = SceneLayout(centre=drawn)
        fields = TensorDict({f: v for f, v in vars(drawn).items() if v is not None}, [s.layouts])
        trees, r = fields["centre"], extras["tree_radius"]
        pairs = trees[..., 1].reshape(s.layouts, -1, 2)
        narrowest = ((pairs[..., 1] - pairs[..., 0]).abs() - 2 * r).min(-1).values
        kept = fields[narrowest < s.narrow]
        last_tree = kept["centre"][..., 0].amax(-1)
        paths = strip_paths(
            kept["centre"],
            tree_radius=r,
            half_width=extras["forest_width"] / 2,
            margin=s.margin,
        )
        poses, owner = [], []
        for m, path in enumerate(paths):
            path = path[path[:, 0] <= last_tree[m] + 0.5]  # something left to do
            poses.append(path)
            owner.append(torch.full((len(path),), m))
        self.layouts = kept
        self.poses, self.owner = torch.cat(poses), torch.cat(owner)

    def __len__(self) -> int:
        return 0 if self.poses is None else len(self.poses)

    def draw(
        self, fresh: TensorDict, generator: torch.Generator
    ) -> tuple[TensorDict, torch.Tensor]:
        """``fresh`` with each start replaced, with probability ``fraction``, by a pose drawn
        uniformly over the pool's motions (either end of the team first, the robots facing
        along the rod), in its layout; and which were replaced, ``[k]`` bool."""
        k = fresh.batch_size[0]
        replaced = torch.zeros(k, dtype=torch.bool)
        if self.settings.fraction == 0:
            return fresh, replaced
        if self.poses is None:
            self.build(generator)
        replaced = torch.rand(k, generator=generator) < self.settings.fraction
        m = int(replaced.sum())
        if not m or not len(self):
            return fresh, torch.zeros(k, dtype=torch.bool)
        index = torch.randint(len(self.poses), (m,), generator=generator)
        pose = self.poses[index]
        flip = torch.rand(m, generator=generator, dtype=torch.float64) < 0.5
        heading = _into(pose[:, 2] + math.pi * flip, (-math.pi, math.pi))
        out = fresh.clone()
        chosen = out[replaced]
        chosen["centre"] = pose[:, :2].to(fresh["centre"].dtype)
        chosen["heading"] = heading.to(fresh["heading"].dtype)
        # the robots in line with the rod (either way round, within 0.1 rad): the motion's
        # clearance is the team's in line, and a robot turned across it is 0.7 m wide
        n = fresh["yaw"].shape[-1]
        u = torch.rand(m, n, 2, generator=generator, dtype=torch.float64)
        yaw = heading[:, None] + math.pi * (u[..., 0] < 0.5) + 0.1 * (2 * u[..., 1] - 1)
        chosen["yaw"] = _into(yaw, (-math.pi, math.pi)).to(fresh["yaw"].dtype)
        chosen["layout"] = self.layouts[self.owner[index]].to(fresh["layout"]["centre"].dtype)
        out[replaced] = chosen
        return out, replaced
