"""The forest's gap planner (ForestGapPlanner) and the waypoints it adds to the observation."""

import itertools
import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_collab.envs import ROBOT_FEATURES, ForestGapPlanner, TransportEnv, forest, make_env
from torchrl_collab.envs.scenes import NARROW_GAP
from torchrl_collab.envs.waypoints import NARROW_PENALTY
from torchrl_collab.training import TrainConfig, build_env, sensing_kwargs

R, HALF = 0.2, 1.65


def _planner(columns=3, **kw):
    return ForestGapPlanner(columns, R, HALF, **kw)


def test_the_three_gaps_of_a_column_span_the_strip_between_the_trees():
    trees = forest().sample_layout(200, torch.Generator().manual_seed(0)).float()
    x, centre, width = _planner().gaps(trees)
    assert x.shape == (200, 3) and centre.shape == width.shape == (200, 3, 3)
    # the forest's trees never overlap: the gaps add up to the strip less the four radii
    torch.testing.assert_close(width.sum(-1), torch.full((200, 3), 2 * HALF - 4 * R))
    assert bool((centre[..., 0] < centre[..., 1]).all() and (centre[..., 1] < centre[..., 2]).all())
    # a gap's centre lies half its width from the tree (or wall) below it
    lower = trees.reshape(200, 3, 2, 2)[..., 1].min(-1).values
    torch.testing.assert_close(centre[..., 1] - width[..., 1] / 2, lower + R)
    torch.testing.assert_close(centre[..., 0] - width[..., 0] / 2, torch.full_like(lower, -HALF))


def _brute_force_first_gap(centre, width, y0, y_dest, min_gap):
    """The first gap of the cheapest of all 3^C paths, by enumeration (one layout)."""
    C = centre.shape[0]
    best, first = float("inf"), None
    for path in itertools.product(range(3), repeat=C):
        ys = [float(centre[j, g]) for j, g in enumerate(path)]
        cost = (
            abs(ys[0] - y0)
            + sum(abs(b - a) for a, b in zip(ys, ys[1:], strict=False))
            + abs(y_dest - ys[-1])
        )
        cost += NARROW_PENALTY * sum(float(width[j, g]) < min_gap for j, g in enumerate(path))
        if cost < best - 1e-6:
            best, first = cost, (path[0], path[1] if C > 1 else None)
    return first


def test_the_planned_gaps_are_those_of_the_cheapest_path_by_enumeration():
    scene = forest(narrow_fraction=0.5)  # many columns whose middle gap is narrow
    trees = scene.sample_layout(300, torch.Generator().manual_seed(1)).float()
    planner = _planner()
    destination = torch.stack([torch.full((300,), 8.4), torch.rand(300) - 0.5], -1)
    plan = planner.plan(trees, destination)
    start = torch.stack([torch.full((300,), -1.9), 2 * torch.rand(300) - 1], -1)
    waypoints = planner.waypoints(plan, start)
    x, centre, width = planner.gaps(trees)
    agree = 0
    for b in range(300):
        g0, g1 = _brute_force_first_gap(
            centre[b], width[b], float(start[b, 1]), float(destination[b, 1]), NARROW_GAP
        )
        agree += bool(
            torch.isclose(waypoints[b, 0, 1], centre[b, 0, g0])
            and torch.isclose(waypoints[b, 1, 1], centre[b, 1, g1])
        )
        assert float(waypoints[b, 0, 0]) == pytest.approx(float(x[b, 0]))
    assert agree == 300
    # a narrow gap is never planned where a column has a wide one
    chosen = (centre[:, 0] - waypoints[:, :1, 1]).abs().argmin(-1)
    assert bool((width[:, 0].gather(1, chosen[:, None]) >= NARROW_GAP).all())


def test_a_narrow_middle_gap_sends_the_team_to_the_nearer_side_and_a_wide_one_through():
    planner = _planner(columns=1)
    trees = torch.tensor([[[2.0, -0.35], [2.0, 0.35]], [[2.0, -0.8], [2.0, 0.8]]])  # 0.3 m, 1.2 m
    plan = planner.plan(trees, torch.tensor([[8.4, 0.0], [8.4, 0.0]]))
    above = planner.waypoints(plan, torch.tensor([[0.0, 0.1], [0.0, 0.1]]))
    below = planner.waypoints(plan, torch.tensor([[0.0, -0.1], [0.0, -0.1]]))
    side = (0.35 + R + HALF) / 2
    torch.testing.assert_close(above[:, 0], torch.tensor([[2.0, side], [2.0, 0.0]]))
    torch.testing.assert_close(below[:, 0], torch.tensor([[2.0, -side], [2.0, 0.0]]))
    # the second waypoint after the last column is the destination
    torch.testing.assert_close(above[:, 1], torch.tensor([[8.4, 0.0], [8.4, 0.0]]))


def test_a_column_counts_as_passed_beyond_its_margin():
    planner = _planner(columns=2, pass_margin=0.2)
    trees = torch.tensor([[[1.0, -0.8], [1.0, 0.8], [3.0, -0.8], [3.0, 0.8]]])
    plan = planner.plan(trees, torch.tensor([[5.0, 0.5]]))
    xs = [
        planner.waypoints(plan, torch.tensor([[px, 0.0]]))[0, :, 0].tolist()
        for px in (1.19, 1.21, 3.21)
    ]
    assert xs == [[1.0, 3.0], [3.0, 5.0], [5.0, 5.0]]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(columns=0, tree_radius=R, half_width=HALF), "columns must be >= 1"),
        (dict(columns=3, tree_radius=0.0, half_width=HALF), "tree_radius must be in"),
        (dict(columns=3, tree_radius=R, half_width=HALF, min_gap=-0.1), "min_gap must be in"),
    ],
)
def test_a_planner_that_cannot_be_built_names_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ForestGapPlanner(**kwargs)


def test_the_env_observes_the_waypoints_after_the_ranges_in_every_block():
    env = make_env("forest", num_envs=6, seed=3, waypoints=True)
    check_env_specs(env)
    td = env.rollout(30, break_when_any_done=False)
    F = len(ROBOT_FEATURES) + 24 + 4
    obs = td["next", "agents", "observation"]
    assert obs.shape[-1] == 2 * F
    wp = td["next", "waypoints"].flatten(-2)  # [6, 30, 4]
    for robot in range(2):
        for block in range(2):
            got = obs[..., robot, block * F + F - 4 : (block + 1) * F]
            torch.testing.assert_close(got, wp)
    # recomputed from the layout the simulation holds and the payload's position
    base = env.base_env
    trees = base.obstacle_layout
    plan = base.scene.waypoint_planner.plan(trees, base._destination)
    expected = base.scene.waypoint_planner.waypoints(plan, td["next", "payload", "position"][:, -1])
    torch.testing.assert_close(td["next", "waypoints"][:, -1], expected)
    assert td["next", "state"].shape[-1] == 2 * F + 5


def test_waypoints_need_a_scene_with_a_planner_and_the_config_carries_them():
    with pytest.raises(ValueError, match="waypoints=True needs a scene with a waypoint planner"):
        TransportEnv("gate", num_envs=1, waypoints=True)
    with pytest.raises(ValueError, match="--waypoints reads the forest's gap planner"):
        TrainConfig(scene="corridor", waypoints=True)
    config = TrainConfig(scene="forest", waypoints=True, num_envs=4)
    assert sensing_kwargs(config)["waypoints"] == "gaps"
    assert "waypoints" not in sensing_kwargs(TrainConfig(scene="forest"))
    env = build_env(config)
    assert env.base_env.waypoints and "waypoints" in env.observation_spec.keys()


def test_path_waypoints_lie_ahead_on_a_clear_motion_of_the_team():
    from torchrl_collab.envs import ForestPathPlanner
    from torchrl_collab.envs.passability import free_poses

    env = make_env("forest", num_envs=8, seed=5, waypoints="paths", range_rays=0)
    td = env.reset()
    base = env.base_env
    assert isinstance(base.planner, ForestPathPlanner)
    wp = td["waypoints"]  # [8, 2, 2]
    payload = td["payload", "position"]
    assert bool((wp[:, 1, 0] >= wp[:, 0, 0] - 0.2).all())  # the second one further on
    assert bool(((wp[:, 0] - payload).norm(dim=-1) < 2.5).all())  # ahead (from x = -1.2 on)
    # every waypoint is a position of a free pose: some heading keeps the team clear there
    headings = torch.linspace(0, math.pi, 32)[:-1]
    for b in range(8):
        for x, y in wp[b].tolist():
            free = free_poses(
                base.obstacle_layout[b : b + 1].float(),
                0.2,
                1.65,
                torch.tensor([x]),
                torch.tensor([y]),
                headings,
                (0.95, 0.165),
                0.09,
            )
            assert bool(free.any()), (b, x, y)
    with pytest.raises(ValueError, match="waypoints must be False, True or one of"):
        TransportEnv("forest", num_envs=1, waypoints="roads")
    config = TrainConfig(scene="forest", waypoints=True, waypoint_planner="paths", num_envs=2)
    assert isinstance(build_env(config).base_env.planner, ForestPathPlanner)
    with pytest.raises(ValueError, match=r"--waypoint-planner must be one of \[.gaps., .paths.\]"):
        TrainConfig(scene="forest", waypoints=True, waypoint_planner="roads")
