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


def test_a_found_path_is_a_chain_of_free_poses_one_grid_step_apart_from_end_to_end():
    from torchrl_collab.envs.passability import strip_paths
    from torchrl_collab.envs.scenes import forest

    trees = forest(narrow_fraction=1.0).sample_layout(6, torch.Generator().manual_seed(2))
    margin = 0.05
    for layout, path in zip(trees, strip_paths(trees, margin=margin), strict=True):
        assert len(path) > 0
        assert path[0, 0] == pytest.approx(-1.2) and path[-1, 0] == pytest.approx(8.0, abs=0.1)
        step = (path[1:] - path[:-1]).abs()
        dtheta = torch.minimum(step[:, 2], math.pi - step[:, 2])  # headings wrap at pi
        moved = torch.stack([step[:, 0] > 1e-6, step[:, 1] > 1e-6, dtheta > 1e-6], -1)
        assert bool((moved.sum(-1) == 1).all())  # one coordinate at a time
        assert float(step[:, :2].max()) <= 2 * margin + 1e-6
        for x, y, th in path.tolist():  # each pose keeps the margin (pose by pose)
            free = free_poses(
                layout[None].float(),
                0.2,
                1.65,
                torch.tensor([x]),
                torch.tensor([y]),
                torch.tensor([th]),
                HALF,
                margin - 1e-4,
            )
            assert bool(free.all()), (x, y, th)


def test_path_starts_put_a_share_of_the_team_on_a_way_round_a_narrow_junction():
    from torchrl_collab.envs import PathStarts, make_env

    env = make_env(
        "forest", num_envs=200, seed=0, path_starts=PathStarts(0.5, layouts=300), clearance=True
    )
    td = env.reset()
    base = env.base_env
    trees = base.obstacle_layout
    pairs = trees[..., 1].reshape(200, -1, 2)
    narrowest = ((pairs[..., 1] - pairs[..., 0]).abs() - 0.4).min(-1).values
    moved = td["payload", "position"][:, 0] > -1.2  # beyond the start region
    assert 0.25 < float(moved.double().mean()) < 0.55  # a share of about half, some on the way in
    assert bool((narrowest[moved] < 0.5).all())  # in the pool's layouts
    clear = torch.minimum(
        td["agents", "clearance"].squeeze(-1).amin(-1), td["payload", "clearance"][:, 0]
    )
    assert float(clear[moved].min()) > 0.05  # the motion's 0.1 m, less the robots' 0.1 rad
    assert td["agents", "collision"].sum() == 0
    again = make_env("forest", num_envs=200, seed=0, path_starts=PathStarts(0.5, layouts=300))
    assert torch.equal(again.reset()["payload", "position"], td["payload", "position"])


def test_path_starts_need_the_forest_and_a_fraction_below_one():
    from torchrl_collab.envs import PathStarts, TransportEnv
    from torchrl_collab.training import TrainConfig

    with pytest.raises(ValueError, match="PathStarts needs the forest"):
        TransportEnv("gate", num_envs=1, path_starts=PathStarts(0.2))
    with pytest.raises(ValueError, match="fraction must lie in"):
        PathStarts(1.0)
    with pytest.raises(ValueError, match="--forest-path-starts draws the forest"):
        TrainConfig(scene="gate", forest_path_starts=0.2)
    with pytest.raises(ValueError, match=r"--forest-path-starts must be in \[0, 0.9\]"):
        TrainConfig(scene="forest", forest_path_starts=0.95)


def test_the_passability_benchmark_splits_policies_and_runs_the_expert(tmp_path, load_benchmark):
    import json

    row = {"outcomes": {"arrived": [True, False, True], "collided": [False, True, False]}}
    (tmp_path / "policy.json").write_text(json.dumps(row))
    out = load_benchmark("forest_passability").main(
        [
            "--trials",
            "3",
            "--seed",
            "60000",
            "--margin",
            "0.1",
            "--expert",
            "--rows",
            str(tmp_path / "policy.json"),
            "--json",
            str(tmp_path / "out.json"),
        ]
    )
    entry = out["margins"]["0.1"]
    assert entry["passable"] == 3 and len(entry["per_trial"]) == 3
    assert entry["policies"]["policy.json"]["passable"] == {
        "trials": 3,
        "arrived": 2,
        "collided": 1,
    }
    assert out["expert"]["collision_rate"] == 0.0 and out["expert"]["arrival_rate"] == 100.0
