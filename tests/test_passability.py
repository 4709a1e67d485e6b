"""The search over the team's poses that says whether a forest layout can be passed at all."""

import math

import pytest
import torch

from torchrl_collab.envs.passability import free_poses, strip_passable

HALF = (0.95, 0.165)  # the default team in line: 1.9 m x 0.33 m


def _barrier_with_gap(gap: float, x: float = 4.0) -> torch.Tensor:
    """Trees across the whole strip at ``x``, touching, but for one gap of ``gap`` m free
    around y = 0 (trees of radius 0.2 from +-(gap / 2 + 0.2) out to the walls)."""
    ys = []
    y = gap / 2 + 0.2
    while y < 1.65 + 0.2:
        ys += [y, -y]
        y += 0.38  # overlapping trees: no gap between them
    return torch.tensor([[[x, v] for v in ys]])


@pytest.mark.parametrize("margin", [0.025, 0.05])
def test_a_single_gap_passes_the_team_only_if_it_is_wider_than_the_team_and_its_margins(margin):
    needed = 2 * HALF[1] + 2 * margin
    wide = _barrier_with_gap(needed + 2 * 2 * margin)  # room for the grid's step either side
    narrow = _barrier_with_gap(needed - 0.03)
    assert strip_passable(wide, margin=margin).tolist() == [True]
    assert strip_passable(narrow, margin=margin).tolist() == [False]


def test_free_poses_agree_with_points_sampled_over_the_rectangle():
    gen = torch.Generator().manual_seed(0)
    trees = torch.rand(3, 6, 2, generator=gen) * torch.tensor([4.0, 3.0]) - torch.tensor([0.0, 1.5])
    xs, ys = torch.linspace(0.0, 4.0, 21), torch.linspace(-1.2, 1.2, 13)
    headings = torch.linspace(0.0, math.pi, 7)[:-1]
    r, margin = 0.2, 0.03
    free = free_poses(trees, r, 1.65, xs, ys, headings, HALF, margin)
    # the rectangle as a dense grid of points, in its own frame
    u, v = torch.meshgrid(
        torch.linspace(-HALF[0], HALF[0], 77), torch.linspace(-HALF[1], HALF[1], 15), indexing="ij"
    )
    body = torch.stack([u.flatten(), v.flatten()], -1)  # [P, 2]
    worst = 0.0
    for b in range(3):
        for i, x in enumerate(xs):
            for j, y in enumerate(ys):
                for h, th in enumerate(headings):
                    c, s = math.cos(th), math.sin(th)
                    pts = body @ torch.tensor([[c, s], [-s, c]]) + torch.tensor([x, y])
                    tree_clear = torch.cdist(pts, trees[b]).min() - r
                    wall_clear = 1.65 - pts[:, 1].abs().max()
                    clear = min(float(tree_clear), float(wall_clear))
                    if abs(clear - margin) > 0.02:  # away from the boundary the point grid decides
                        assert bool(free[b, i, j, h]) == (clear >= margin), (b, i, j, h, clear)
                    worst = max(worst, abs(clear - margin))
    assert worst > 0.5  # the poses cover both sides of the boundary


def test_a_wall_of_trees_blocks_and_an_open_column_lets_the_team_through():
    wall = [[4.0, y] for y in (-1.4, -0.7, 0.0, 0.7, 1.4)]  # gaps of 0.3 m, the team 0.33 m
    open_column = [[4.0, -1.0], [4.0, 1.0]] * 2 + [[4.0, 1.0]]  # 1.6 m between two trees
    assert strip_passable(torch.tensor([wall, open_column]), margin=0.05).tolist() == [False, True]


def test_a_margin_that_is_no_margin_is_refused():
    with pytest.raises(ValueError, match="margin must be > 0"):
        strip_passable(torch.zeros(1, 2, 2), margin=0.0)
