"""The layout ramp: a scene family's ranges widen from their middle variant over training."""

import pytest
import torch

from torchrl_collab.envs import (
    LayoutRamp,
    TransportEnv,
    corridor,
    corridor_family,
    forest,
    gate_family,
)
from torchrl_collab.envs.curriculum import spread_uniform
from torchrl_collab.envs.scenes import NARROW_GAP
from torchrl_collab.training import (
    TrainConfig,
    Trainer,
    build_allocator,
    build_env,
    build_policy_and_update,
)
from torchrl_collab.training.builders import WorkerEnv

WIDTH, CORNER = (1.2, 1.5), (95.0, 140.0)


def _corridor_dimensions(centre, yaw):
    """Width and corner angle of each corridor from its six walls' centres ``[n, 6, 2]`` and
    headings ``[n, 6]`` (inner walls, outer walls, the room's front)."""
    return centre[:, 0, 1] - centre[:, 2, 1], 180.0 - torch.rad2deg(yaw[:, 1])


def _env_corridors(env):
    geometry = env.obstacle_geometry  # static obstacles first, then the six movable walls
    return _corridor_dimensions(geometry.centre[:, -6:], geometry.yaw[:, -6:])


@pytest.mark.parametrize(
    "steps, start, taken, expected",
    [(100, 0.0, 0, 0.0), (100, 0.0, 25, 0.25), (100, 0.0, 100, 1.0), (100, 0.0, 10**6, 1.0),
     (100, 0.5, 0, 0.5), (100, 0.5, 50, 0.75), (1, 0.0, 1, 1.0)],
)  # fmt: skip
def test_spread_grows_linearly_from_start_to_one_then_stays(steps, start, taken, expected):
    assert LayoutRamp(steps, start).spread(taken) == pytest.approx(expected)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(steps=0), "steps must be an integer >= 1"),
        (dict(steps=2.5), "steps must be an integer >= 1"),
        (dict(steps=True), "steps must be an integer >= 1"),
        (dict(steps=10, start=-0.1), r"start must lie in \[0, 1\]"),
        (dict(steps=10, start=1.5), r"start must lie in \[0, 1\]"),
    ],
)
def test_bad_ramp_settings_name_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LayoutRamp(**kwargs)
    with pytest.raises(ValueError, match="steps_taken must be >= 0"):
        LayoutRamp(10).spread(-1)


def test_spread_shrinks_the_same_draws_towards_the_middle():
    full = spread_uniform(500, 3, torch.Generator().manual_seed(4))
    half = spread_uniform(500, 3, torch.Generator().manual_seed(4), spread=0.5)
    torch.testing.assert_close(half, 0.5 + 0.5 * (full - 0.5))
    # the generator advances by the same draws whatever the spread: the streams stay aligned
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    spread_uniform(7, 2, g1, spread=0.1), spread_uniform(7, 2, g2)
    assert torch.equal(torch.rand(3, generator=g1), torch.rand(3, generator=g2))


def test_spread_zero_draws_the_family_middle_variant():
    scene = corridor_family(width=WIDTH, corner_deg=CORNER)
    layout = scene.sample_layout(5, torch.Generator().manual_seed(0), spread=0.0)
    middle = corridor(width=sum(WIDTH) / 2, corner_deg=sum(CORNER) / 2)
    walls = [o for o in middle.obstacles if o.label in ("inner_wall_1", "outer_wall_2")]
    for k, wall in zip((0, 3), walls, strict=True):
        torch.testing.assert_close(
            layout.centre[:, k], torch.tensor([wall.centre[:2]] * 5, dtype=torch.float64)
        )
    assert torch.allclose(layout.destination, torch.tensor([middle.destination] * 5).double())
    gates = gate_family(width=(1.2, 1.6), depth=(0.6, 1.0), offset=(-0.5, 0.5))
    flat = gates.sample_layout(3, torch.Generator().manual_seed(0), spread=0.0)
    assert torch.equal(flat.centre, flat.centre[:1].expand_as(flat.centre))  # one gate
    assert torch.allclose(flat.half_size[:, 0, 0], torch.full((3,), 0.4, dtype=torch.float64))


def test_spread_draws_on_the_middle_share_of_each_range_and_covers_it():
    scene = corridor_family(width=WIDTH, corner_deg=CORNER)
    layout = scene.sample_layout(3000, torch.Generator().manual_seed(1), spread=0.5)
    width, corner = _corridor_dimensions(layout.centre, layout.yaw)
    for values, (low, high) in ((width, WIDTH), (corner, CORNER)):
        quarter = (high - low) / 4
        assert float(values.min()) >= low + quarter - 1e-9
        assert float(values.max()) <= high - quarter + 1e-9
        assert float(values.max() - values.min()) > 0.95 * 2 * quarter
    with pytest.raises(ValueError, match=r"spread must lie in \[0, 1\]"):
        scene.sample_layout(2, torch.Generator(), spread=-0.5)


def test_env_widens_its_layouts_with_the_steps_it_has_taken():
    scene = corridor_family(width=WIDTH, corner_deg=CORNER)
    env = TransportEnv(scene, num_envs=32, seed=0, num_threads=1, layout_ramp=LayoutRamp(40))
    td = env.reset()
    width, corner = _env_corridors(env)
    torch.testing.assert_close(width, torch.full_like(width, 1.35), atol=1e-5, rtol=0)
    torch.testing.assert_close(corner, torch.full_like(corner, 117.5), atol=1e-3, rtol=0)
    td["agents", "action"] = torch.zeros(32, 2, 3)
    for _ in range(20):
        env.step(td)
    assert env.steps_taken == 20  # one per batched step, not per env
    env.reset()  # spread 0.5: the middle half of each range
    width, corner = _env_corridors(env)
    assert float(width.min()) >= 1.275 - 1e-5 and float(width.max()) <= 1.425 + 1e-5
    assert float(corner.max() - corner.min()) > 5.0
    env.steps_taken = 40  # a resumed run's clock: the full ranges
    env.reset()
    width, _ = _env_corridors(env)
    assert float(width.min()) < 1.275 or float(width.max()) > 1.425


def _narrow_share(env) -> float:
    """Share of the env's tree columns (lower tree, upper tree) with a middle gap under
    ``NARROW_GAP`` free."""
    trees = env.obstacle_geometry.centre[:, -6:]
    gap = trees[:, 1::2, 1] - trees[:, 0::2, 1] - 2 * 0.2
    return float((gap < NARROW_GAP).double().mean())


def test_the_forest_ramp_adds_its_narrow_junctions_as_the_steps_go():
    """On a forest with ``narrow_fraction`` the ramp's spread scales that fraction: at the
    first step only the plain forest's share of narrow middles (about 1 column in 10), at
    the ramp's end nearly all of them with ``narrow_fraction = 1``."""
    env = TransportEnv(
        forest(narrow_fraction=1.0), num_envs=200, seed=0, num_threads=1, layout_ramp=LayoutRamp(40)
    )
    env.reset()
    assert 0.05 < _narrow_share(env) < 0.16
    env.steps_taken = 20
    env.reset()
    assert 0.45 < _narrow_share(env) < 0.65
    env.steps_taken = 40
    env.reset()
    assert _narrow_share(env) == 1.0
    with pytest.raises(ValueError, match=r"forest: spread must lie in \[0, 1\]"):
        env.scene.sample_layout(2, torch.Generator(), spread=1.5)


def test_env_rejects_a_ramp_without_a_family_and_bad_clocks():
    with pytest.raises(ValueError, match="layout_ramp needs a scene family"):
        TransportEnv("corridor", num_envs=2, layout_ramp=LayoutRamp(5))
    with pytest.raises(ValueError, match="or a forest with narrow_fraction > 0"):
        TransportEnv(forest(), num_envs=2, layout_ramp=LayoutRamp(5))  # nothing to ramp
    with pytest.raises(ValueError, match="layout_ramp must be None or a LayoutRamp"):
        TransportEnv(corridor_family(), num_envs=2, layout_ramp=0.5)
    with pytest.raises(ValueError, match="steps_taken must be an integer >= 0"):
        TransportEnv(corridor_family(), num_envs=2, steps_taken=-3)


def test_config_builds_the_ramp_in_steps_of_each_env_and_checks_the_flag():
    config = TrainConfig(
        scene="corridor", randomise_scene=True, num_envs=4, layout_ramp_frames=1000
    )
    assert build_env(config).base_env.layout_ramp == LayoutRamp(250)
    # a collector worker holds num_envs / K envs, each stepping as often as the direct ones
    workers = TrainConfig(**{**vars(config), "num_collectors": 2, "collector_backend": "process"})
    worker = WorkerEnv(workers, 1, start_iteration=3)()
    assert worker.base_env.layout_ramp == LayoutRamp(250)
    assert worker.base_env.steps_taken == 3 * workers.rollout_steps
    assert build_env(TrainConfig(num_envs=4)).base_env.layout_ramp is None
    with pytest.raises(ValueError, match="--layout-ramp-frames widens a scene family"):
        TrainConfig(scene="corridor", layout_ramp_frames=1000)
    with pytest.raises(ValueError, match="--layout-ramp-frames widens a scene family"):
        TrainConfig(scene="forest", randomise_scene=True, layout_ramp_frames=1000)
    ramped = TrainConfig(
        scene="forest", forest_narrow_fraction=0.25, num_envs=4, layout_ramp_frames=1000
    )
    env = build_env(ramped).base_env
    assert env.layout_ramp == LayoutRamp(250) and env.scene.extras["narrow_fraction"] == 0.25
    with pytest.raises(ValueError, match="--layout-ramp-frames must be >= 0"):
        TrainConfig(scene="corridor", randomise_scene=True, layout_ramp_frames=-1)


def test_a_resumed_run_sets_the_ramp_clock_at_its_iteration(tmp_path):
    config = TrainConfig(
        scene="corridor", randomise_scene=True, layout_ramp_frames=400, num_envs=4,
        rollout_steps=10, total_frames=80, eval_trials=1, hidden=(16,), epochs=1,
        logger="none", progress=False, run_dir=str(tmp_path), checkpoint_every_s=0,
    )  # fmt: skip
    env = build_env(config)
    policy, update = build_policy_and_update(config, env)
    Trainer(config, env, policy, update, allocator=build_allocator(config, n_agents=2)).train()
    assert env.base_env.steps_taken == 20  # 2 iterations of 10 steps
    resumed = TrainConfig(**{**vars(config), "resume": str(tmp_path), "total_frames": 120})
    env = build_env(resumed)
    policy, update = build_policy_and_update(resumed, env)
    trainer = Trainer(resumed, env, policy, update, allocator=build_allocator(resumed, n_agents=2))
    assert env.base_env.steps_taken == 20
    trainer.train()
    assert env.base_env.steps_taken == 30
