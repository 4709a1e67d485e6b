"""Scene families (dimensions drawn per env at reset), range sensing, and their bad input."""

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_collab.envs import (
    ROBOT_FEATURES,
    TransportEnv,
    TransportScene,
    corridor,
    corridor_family,
    gate,
    gate_family,
    make_env,
    make_scene,
)
from torchrl_collab.modules import make_agent_actors
from torchrl_collab.training import TrainConfig, build_env, parse_config


def _gate_dimensions(layout):
    """Width, depth and offset of each drawn gate, from its two wall halves' boxes."""
    lower_top = layout.centre[:, 0, 1] + layout.half_size[:, 0, 1]
    upper_bottom = layout.centre[:, 1, 1] - layout.half_size[:, 1, 1]
    return upper_bottom - lower_top, 2 * layout.half_size[:, 0, 0], (upper_bottom + lower_top) / 2


def _corridor_dimensions(layout):
    """Width and corner angle of each drawn corridor, from its first walls and second inner wall."""
    width = layout.centre[:, 0, 1] - layout.centre[:, 2, 1]
    corner = 180.0 - torch.rad2deg(layout.yaw[:, 1])
    return width, corner


def _within(values, low, high, slack=1e-9):
    return bool((values >= low - slack).all() and (values <= high + slack).all())


def test_gate_family_draws_within_its_ranges_and_covers_them():
    scene = gate_family(width=(1.3, 1.9), depth=(0.5, 1.1), offset=(-0.8, 0.4))
    width, depth, offset = _gate_dimensions(
        scene.sample_layout(4000, torch.Generator().manual_seed(0))
    )
    for values, (low, high) in ((width, (1.3, 1.9)), (depth, (0.5, 1.1)), (offset, (-0.8, 0.4))):
        assert _within(values, low, high)
        assert values.min() < low + 0.02 * (high - low) and values.max() > high - 0.02 * (
            high - low
        )


def test_corridor_family_draws_within_its_ranges():
    scene = corridor_family(width=(1.2, 1.5), corner_deg=(95.0, 140.0))
    layout = scene.sample_layout(2000, torch.Generator().manual_seed(1))
    width, corner = _corridor_dimensions(layout)
    assert _within(width, 1.2, 1.5) and _within(corner, 95.0, 140.0)
    assert corner.max() - corner.min() > 40.0
    # the destination follows the second corridor: 1.2 m beyond its exit
    turn = torch.deg2rad(180.0 - corner)
    exit_ = torch.stack([2.7 + 2.7 * turn.cos(), 2.7 * turn.sin()], -1)
    assert torch.allclose(
        (layout.destination - exit_).norm(dim=-1), torch.tensor(1.2, dtype=torch.float64)
    )


@pytest.mark.parametrize("family", [gate_family, corridor_family])
def test_draws_are_reproducible_under_a_seed(family):
    scene = family()
    a = scene.sample_layout(16, torch.Generator().manual_seed(5))
    b = scene.sample_layout(16, torch.Generator().manual_seed(5))
    c = scene.sample_layout(16, torch.Generator().manual_seed(6))
    assert torch.equal(a.centre, b.centre) and torch.equal(a.half_size, b.half_size)
    assert not torch.equal(a.centre, c.centre)


def test_env_redraws_each_env_at_reset_reproducibly():
    def geometry(seed):
        env = TransportEnv(gate_family(), num_envs=4, seed=seed, num_threads=1)
        env.reset()
        first = env.obstacle_geometry
        env.reset()
        return first, env.obstacle_geometry

    (a, a2), (b, _) = geometry(3), geometry(3)
    assert torch.equal(a.half_size, b.half_size) and torch.equal(a.centre, b.centre)
    halves = a.half_size[:, -2:]  # the two wall halves differ between envs and between resets
    assert len({tuple(h.flatten().tolist()) for h in halves}) == 4
    assert not torch.equal(a.half_size, a2.half_size)


@pytest.mark.parametrize(
    "family, fixed",
    [
        (gate_family((1.2, 1.2), (1.2, 1.2), (0.0, 0.0)), make_scene("gate_narrow")),
        (gate_family((1.0, 1.0), (0.5, 0.5), (0.7, 0.7)), gate(1.0, 0.5, offset=0.7)),
        (corridor_family((1.3, 1.3), (117.0, 117.0)), corridor()),
    ],
)
def test_a_family_at_one_point_is_its_fixed_scene(family, fixed):
    def policy(td):
        action = torch.zeros(*td.batch_size, 2, 3)
        action[..., 0], action[..., 2] = 1.0, 0.3
        return td.set(("agents", "action"), action)

    runs = [
        make_env(scene, num_envs=4, seed=1, num_threads=1).rollout(
            50, policy, break_when_any_done=False
        )
        for scene in (family, fixed)
    ]
    a, b = (r["next"] for r in runs)
    assert torch.allclose(a["agents", "observation"], b["agents", "observation"], atol=1e-5)
    assert torch.equal(a["cost_terms", "collision"], b["cost_terms", "collision"])
    assert a["cost_terms", "collision"].sum() > 0  # the check sees collisions


def test_drawn_sizes_are_what_mujoco_simulates():
    """An env of the family (compiled at other sizes) behaves as the fixed gate it drew."""
    family = gate_family(width=(0.9, 2.0), depth=(0.3, 1.6), offset=(-0.5, 0.5))
    drawn = []

    def recording(n, generator):
        drawn.append(family.sample_layout(n, generator))
        return drawn[-1]

    env = make_env(
        TransportScene(**{**family.__dict__, "sample_layout": recording}),
        num_envs=1,
        seed=4,
        num_threads=1,
    )
    td = env.reset()
    width, depth, offset = (float(v) for v in _gate_dimensions(drawn[-1]))
    assert abs(width - 0.9) > 0.05 and abs(depth - 1.6) > 0.05  # not the compiled sizes
    fixed = gate(width, depth, offset=offset)
    fixed = TransportScene(**{**fixed.__dict__, "start": family.start})  # the family's start
    reference = make_env(fixed, num_envs=1, seed=4, num_threads=1)
    geometry = env.base_env.obstacle_geometry
    assert torch.allclose(geometry.half_size[0, -2:].double(), drawn[-1].half_size[0], atol=1e-6)

    def policy(td):
        action = torch.zeros(*td.batch_size, 2, 3)
        action[..., 0] = 1.0
        action[..., 1] = 0.4 * torch.sin(td["step_count"].float() / 5)[..., None]
        return td.set(("agents", "action"), action)

    a = env.rollout(80, policy, tensordict=td, auto_reset=False, break_when_any_done=False)
    b = reference.rollout(80, policy, break_when_any_done=False)
    assert torch.allclose(
        a["next", "agents", "position"], b["next", "agents", "position"], atol=1e-4
    )
    assert torch.equal(a["next", "agents", "collision"], b["next", "agents", "collision"])
    assert a["next", "agents", "collision"].sum() > 0  # the team touches the drawn gate


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: gate_family(width=(0.2, 1.0)), r"width must lie in \(0.31 \(a robot's width\)"),
        (lambda: gate_family(width=(1.8, 1.2)), "width must be a .* low <= high"),
        (lambda: gate_family(depth=(-0.1, 0.5)), r"depth must lie in \(0, 3.00\)"),
        (lambda: gate_family(offset=(-2.5, 0.0)), "offset must lie in"),
        (lambda: gate_family(width="wide"), "width must be a .*pair"),
        (lambda: gate(width=0.3), "gate: width must lie in"),
        (lambda: gate(depth=0.0), "gate: depth must lie in"),
        (lambda: corridor_family(corner_deg=(0.0, 90.0)), r"corner_deg must lie in \[60, 180\)"),
        (lambda: corridor_family(corner_deg=(90.0, 180.0)), r"corner_deg must lie in \[60, 180\)"),
        (lambda: corridor_family(width=(0.2, 1.0)), "corridor_family: width must lie in"),
        (lambda: corridor(corner_deg=-30.0), r"corridor: corner_deg must lie in \[60, 180\)"),
    ],
)
def test_ranges_that_cannot_be_built_name_the_argument(build, match):
    with pytest.raises(ValueError, match=match):
        build()


@pytest.mark.parametrize(
    "flag, value, match",
    [
        ("--gate-width-range", ["0.1", "1.0"], "--gate-width-range: gate_family: width"),
        ("--gate-depth-range", ["-1", "0.5"], "--gate-depth-range: gate_family: depth"),
        ("--corner-deg-range", ["90", "190"], "--corner-deg-range: corridor_family: corner_deg"),
        ("--range-rays", ["-2"], "--range-rays must be -1"),
    ],
)
def test_bad_ranges_on_the_command_line(flag, value, match, capsys):
    with pytest.raises(SystemExit):
        parse_config([flag, *value], description="", defaults=TrainConfig())
    assert match in capsys.readouterr().err


def test_range_finders_are_in_the_observation_and_under_their_key():
    env = TransportEnv("gate", num_envs=3, seed=0, range_rays=6, num_threads=1)
    check_env_specs(env)
    td = env.reset()
    ranges = td["agents", "ranges"]
    assert ranges.shape == (3, 2, 6) and _within(ranges, 0.0, env.range_cutoff)
    F = len(ROBOT_FEATURES) + 6
    own = td["agents", "observation"][..., :F]
    assert torch.equal(own[..., len(ROBOT_FEATURES) :], ranges)
    # the policy's input grows with them
    actors = make_agent_actors(env, num_cells=(8,))
    first = next(m for m in actors.modules() if isinstance(m, torch.nn.Linear))
    assert first.in_features == 2 * F  # own block and the partner's, rays included


def test_the_ray_ahead_sees_the_gate_wall_at_its_distance():
    """A robot facing +x from (-2, -1.5) (payload heading 0) sees the lower gate half ahead."""
    from torchrl_collab.envs import Region

    base = make_scene("gate")
    scene = TransportScene(
        **{
            **base.__dict__,
            "start": Region((-1.4, -1.5), (0.0, 0.0)),
            "heading_range": (0.0, 0.0),
            "robot_yaw_range": (0.0, 0.0),
        }
    )
    env = TransportEnv(scene, num_envs=1, seed=0, range_rays=4, num_threads=1)
    ranges = env.reset()["agents", "ranges"]
    # robot 1 stands at x = -0.8, 0.4 m before the gate's front face at x = -0.4
    assert ranges[0, 1, 0].item() == pytest.approx(0.4, abs=1e-3)


def test_config_builds_the_family_and_the_sensing():
    config = TrainConfig(
        scene="corridor",
        randomise_scene=True,
        range_rays=6,
        corner_deg_range=(100.0, 120.0),
        num_envs=2,
        num_threads=1,
    )
    env = build_env(config).base_env
    assert env.scene.name == "corridor_family" and env.range_rays == 6
    assert env.scene.extras["corridor_corner_deg_range"] == (100.0, 120.0)
    assert build_env(TrainConfig(num_envs=2, num_threads=1)).base_env.scene.name == "gate"


def test_range_tuples_survive_json(tmp_path):
    config = TrainConfig(gate_width_range=(1.3, 1.7))
    config.save(tmp_path / "config.json")
    loaded = TrainConfig.load(tmp_path / "config.json")
    assert loaded.gate_width_range == (1.3, 1.7) and loaded == config
    assert math.isclose(
        parse_config(
            ["--gate-offset-range", "-0.5", "0.5"], description="", defaults=TrainConfig()
        ).gate_offset_range[0],
        -0.5,
    )


def _middle_gaps(layout, radius=0.2):
    """Free width of each column's middle gap, [n, columns], from a forest layout [n, 6, 2]."""
    return layout[:, 1::2, 1] - layout[:, 0::2, 1] - 2 * radius


def test_forest_narrow_fraction_draws_that_share_of_narrow_middle_gaps():
    from torchrl_collab.envs.scenes import NARROW_GAP, forest

    plain_layout = forest().sample_layout(4000, torch.Generator().manual_seed(0))
    plain = _middle_gaps(plain_layout)
    half = forest(narrow_fraction=0.5).sample_layout(4000, torch.Generator().manual_seed(0))
    gaps = _middle_gaps(half)
    # plain: P(|lower| + |upper| < 1.0) for two U(0.3, 1.2) = 0.4^2 / (2 * 0.9^2) = 0.099
    assert (plain < NARROW_GAP).double().mean().item() == pytest.approx(0.099, abs=0.01)
    # half: 0.5 + 0.5 * 0.099
    assert (gaps < NARROW_GAP).double().mean().item() == pytest.approx(0.549, abs=0.015)
    # every tree stays in its band (|y| in [0.3, 1.2]) and on its side of the centre line
    y = half[..., 1]
    assert _within(y[:, 0::2], -1.2, -0.3) and _within(y[:, 1::2], 0.3, 1.2)
    # the narrow gaps span (0.2, 0.6) and sit off the centre line as often as on it
    narrow = gaps < NARROW_GAP
    assert gaps[narrow].min() < 0.22 and gaps[narrow].max() > 0.58
    centre = (y[:, 0::2] + y[:, 1::2])[narrow] / 2
    assert centre.abs().max() > 0.15 and abs(centre.mean().item()) < 0.01
    # reproducible under a seed; the x jitter is the plain forest's
    again = forest(narrow_fraction=0.5).sample_layout(4000, torch.Generator().manual_seed(0))
    assert torch.equal(half, again) and torch.equal(half[..., 0], plain_layout[..., 0])


def test_forest_narrow_fraction_is_training_only_and_checked():
    config = TrainConfig(scene="forest", forest_narrow_fraction=0.3, num_envs=2, num_threads=1)
    assert build_env(config).base_env.scene.extras["narrow_fraction"] == 0.3
    with pytest.raises(
        ValueError, match="--forest-narrow-fraction must be in \\[0, 1\\], got -0.1"
    ):
        TrainConfig(scene="forest", forest_narrow_fraction=-0.1)
    with pytest.raises(ValueError, match="--forest-narrow-fraction draws the forest's trees"):
        TrainConfig(scene="gate", forest_narrow_fraction=0.3)


def test_forest_goal_spread_moves_the_destination_each_robot_observes():
    from torchrl_collab.envs import TransportEnv
    from torchrl_collab.envs.scenes import forest

    env = TransportEnv(forest(goal_spread=0.8), num_envs=32, seed=0, num_threads=1)
    td = env.reset()
    goal = td["destination"]
    assert (goal[:, 0] == 7.2 + 1.2).all() and goal[:, 1].abs().max() <= 0.8
    assert goal[:, 1].std() > 0.3  # spread over the range, not on the centre line
    # each robot's block opens with the destination (ROBOT_FEATURES)
    torch.testing.assert_close(td["agents", "observation"][..., :2], goal[:, None].expand(32, 2, 2))
    # the trees are drawn as without the spread: the same seed, the same forest
    plain = TransportEnv("forest", num_envs=32, seed=0, num_threads=1)
    plain.reset()
    torch.testing.assert_close(env.obstacle_layout, plain.obstacle_layout)
    assert (plain.reset()["destination"][:, 1] == 0).all()


def test_forest_side_starts_put_the_team_in_line_in_a_side_lane_clear_of_the_walls():
    from torchrl_collab.envs import TransportEnv
    from torchrl_collab.envs.scenes import SIDE_LANE, forest

    env = TransportEnv(forest(side_start_fraction=1.0), num_envs=200, seed=0, num_threads=1)
    td = env.reset()
    payload_y = td["payload", "position"][:, 1].abs()
    assert bool(
        (payload_y >= SIDE_LANE[0] - 1e-3).all() and (payload_y <= SIDE_LANE[1] + 1e-3).all()
    )
    robots = td["agents", "position"]  # [B, 2, 2]: in line along the strip
    link = robots[:, 1] - robots[:, 0]
    assert bool((link[:, 1].abs() <= 1.2 * math.sin(0.25) + 1e-3).all())
    assert float(robots[..., 1].abs().max()) < 1.65 - 0.25 - 0.1  # a robot's corner, a margin
    assert (link[:, 0] > 0).any() and (link[:, 0] < 0).any()  # either robot in front
    # 0 draws the starts exactly as the plain forest does (the same random numbers)
    plain = TransportEnv("forest", num_envs=32, seed=0, num_threads=1).reset()
    zero = TransportEnv(forest(side_start_fraction=0.0), num_envs=32, seed=0, num_threads=1)
    torch.testing.assert_close(zero.reset()["payload", "position"], plain["payload", "position"])
    with pytest.raises(ValueError, match=r"side_start_fraction must be in \[0, 1\]"):
        forest(side_start_fraction=-0.1)
