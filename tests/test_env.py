"""TransportEnv: specs, layout, determinism, resets, terminations, bad input, physics failures."""

import math

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_collab.envs import (
    ROBOT_FEATURES,
    Region,
    TeamSpec,
    TransportEnv,
    TransportScene,
    make_env,
    make_scene,
)

SCENE_NAMES = ["gate", "gate_narrow", "corridor", "forest"]


@pytest.mark.parametrize("scene", SCENE_NAMES)
@pytest.mark.parametrize("num_envs", [1, 5])
def test_check_env_specs(scene, num_envs):
    check_env_specs(TransportEnv(scene, num_envs=num_envs, seed=0))


@pytest.mark.parametrize("num_envs", [1, 3])
def test_make_env_specs(num_envs):
    check_env_specs(make_env("gate", num_envs=num_envs, seed=0, cost_penalty=1.0))


def test_unknown_scene_lists_known_ones():
    with pytest.raises(ValueError, match="corridor.*forest.*gate.*gate_narrow"):
        TransportEnv("maze", num_envs=1)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_envs": 0}, "num_envs"),
        ({"num_envs": 2, "max_steps": 0}, "max_steps"),
        ({"num_envs": 2, "control_dt": 0.1}, "control_dt"),
        ({"num_envs": 2, "arrival_radius": 0.0}, "arrival_radius"),
        ({"num_envs": 2, "num_threads": 0}, "num_threads"),
        ({"num_envs": 2, "range_rays": -1}, "range_rays"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TransportEnv("gate", **kwargs)


def test_layout_shapes_and_partner_blocks():
    env = TransportEnv("gate", num_envs=3, seed=1)
    td = env.reset()
    n, F = 2, len(ROBOT_FEATURES)
    obs = td["agents", "observation"]
    assert obs.shape == (3, n, n * F)
    # robot 0 sees (0, 1), robot 1 sees (1, 0): each one's own block is the other's partner block
    assert torch.equal(obs[:, 0, F:], obs[:, 1, :F])
    assert torch.equal(obs[:, 1, F:], obs[:, 0, :F])
    # own position in the block is the raw position entry
    x = ROBOT_FEATURES.index("x")
    assert torch.equal(obs[..., x : x + 2], td["agents", "position"])
    assert td["state"].shape == (3, n * F + 5)
    assert torch.equal(td["state"][:, :F], obs[:, 0, :F])
    # the payload sits halfway between the two robots (rod anchors at its ends)
    middle = td["agents", "position"].mean(-2)
    assert torch.allclose(middle, td["payload", "position"], atol=1e-5)
    spacing = (td["agents", "position"][:, 0] - td["agents", "position"][:, 1]).norm(dim=-1)
    assert torch.allclose(spacing, torch.full((3,), 1.2), atol=1e-5)


def test_initial_states_lie_in_the_start_region_and_are_collision_free():
    env = TransportEnv("gate", num_envs=64, seed=3)
    td = env.reset()
    region = env.scene.start
    centre = td["payload", "position"]
    low = torch.tensor(region.centre) - torch.tensor(region.half_extent)
    high = torch.tensor(region.centre) + torch.tensor(region.half_extent)
    assert ((centre >= low - 1e-5) & (centre <= high + 1e-5)).all()
    assert td["agents", "collision"].sum() == 0 and td["payload", "collision"].sum() == 0
    headings = td["payload", "yaw"].squeeze(-1)
    assert headings.std() > 1.0  # any heading: the team often starts side by side


def _actions(env, steps, seed):
    gen = torch.Generator().manual_seed(seed)
    high = torch.as_tensor(env.team.robot.command_bounds, dtype=torch.float32)
    return [
        (2 * torch.rand(env.num_envs, env.n_agents, 3, generator=gen) - 1) * high
        for _ in range(steps)
    ]


def _run(env, actions):
    td = env.reset()
    out = []
    for action in actions:
        td.set(("agents", "action"), action)
        _, td = env.step_and_maybe_reset(td)
        out.append(td["agents", "observation"].clone())
    return torch.stack(out)


@pytest.mark.parametrize("scene", ["gate", "forest"])
def test_same_seed_same_rollout(scene):
    a = TransportEnv(scene, num_envs=4, seed=7, max_steps=15)
    b = TransportEnv(scene, num_envs=4, seed=7, max_steps=15)
    actions = _actions(a, 40, seed=0)  # crosses two auto-resets
    assert torch.equal(_run(a, actions), _run(b, actions))
    c = TransportEnv(scene, num_envs=4, seed=8, max_steps=15)
    assert not torch.equal(_run(a, actions), _run(c, actions))


def test_set_seed_restarts_the_sampler():
    env = TransportEnv("gate", num_envs=2, seed=0)
    first = env.reset()["payload", "position"]
    env.set_seed(0)
    assert torch.equal(env.reset()["payload", "position"], first)


def test_partial_reset_touches_only_the_requested_envs():
    env = TransportEnv("gate", num_envs=4, seed=0)
    td = env.reset()
    for _ in range(3):
        td.set(("agents", "action"), torch.ones(4, 2, 3) * 0.5)
        td = env.step(td)["next"]
    before = td.clone()
    td.set("_reset", torch.tensor([[True], [False], [True], [False]]))
    after = env.reset(td)
    keep = [1, 3]
    assert torch.equal(after["agents", "observation"][keep], before["agents", "observation"][keep])
    assert torch.equal(after["step_count"][keep], before["step_count"][keep])
    assert (after["step_count"][[0, 2]] == 0).all()
    assert not torch.equal(
        after["payload", "position"][[0, 2]], before["payload", "position"][[0, 2]]
    )
    # the simulations themselves (not only the returned data) were left alone
    qpos = torch.from_numpy(env.batch.bind("qpos"))
    assert torch.allclose(qpos[keep][:, :2].float(), before["agents", "position"][keep, 0])


def test_later_steps_and_resets_never_write_into_earlier_outputs():
    """The env hands out its step count, contact flags and falls uncopied, so it must never
    write them in place afterwards: a rollout's stored steps would change under it."""
    env = make_env("gate", num_envs=4, seed=0, max_steps=3)
    td = env.reset()
    outputs, snapshots = [], []
    for _ in range(7):  # two truncations, each a reset of every env, and partial resets
        td.set(("agents", "action"), torch.rand(4, 2, 3) * 2 - 1)
        step, td = env.step_and_maybe_reset(td)
        outputs.append(step["next"])
        snapshots.append(step["next"].clone())
        if len(outputs) == 2:  # a partial reset between two steps
            td.set("_reset", torch.tensor([[True], [False], [False], [True]]))
            td = env.reset(td)
    keys = [
        "step_count",
        ("agents", "collision"),
        ("agents", "fell"),
        ("payload", "collision"),
        ("episode", "length"),
    ]
    for out, snap in zip(outputs, snapshots, strict=True):
        for key in keys:
            assert torch.equal(out[key], snap[key]), key
    assert [int(o["step_count"][1]) for o in outputs] == [1, 2, 3, 1, 2, 3, 1]
    assert [int(o["step_count"][0]) for o in outputs] == [1, 2, 1, 2, 3, 1, 2]


def test_the_terms_are_signals_of_the_step_not_carried_to_the_next_root():
    env = make_env("gate", num_envs=2, seed=0)
    rewards = set(env.full_reward_spec.keys(True, True))
    assert {("agents", "reward"), ("agents", "cost"), ("reward_terms", "move_forward")} <= rewards
    assert ("agents", "cost") not in env.full_observation_spec.keys(True, True)
    td = env.reset()
    td.set(("agents", "action"), torch.zeros(2, 2, 3))
    step, root = env.step_and_maybe_reset(td)
    assert ("cost_terms", "collision") in step["next"].keys(True, True)
    assert "cost_terms" not in root.keys() and ("agents", "cost") not in root.keys(True, True)


def test_truncation_at_the_step_limit():
    env = TransportEnv("gate", num_envs=2, seed=0, max_steps=5)
    td = env.rollout(5)
    done, trunc, term = (td["next", k].squeeze(-1) for k in ("done", "truncated", "terminated"))
    assert not done[:, :4].any()
    assert done[:, 4].all() and trunc[:, 4].all() and not term.any()


def _scene_starting_at_destination():
    gate = make_scene("gate")
    return TransportScene(
        name="at_goal",
        obstacles=gate.obstacles,
        start=Region(gate.destination, (0.05, 0.05)),
        destination=gate.destination,
        bounds=gate.bounds,
    )


def test_arrival_terminates_without_truncation():
    env = TransportEnv(_scene_starting_at_destination(), num_envs=3, seed=0)
    td = env.rollout(1)
    assert td["next", "terminated"].all() and not td["next", "truncated"].any()
    assert td["next", "done"].all()


def test_non_finite_action_names_the_envs():
    env = TransportEnv("gate", num_envs=4, seed=0)
    td = env.reset()
    action = torch.zeros(4, 2, 3)
    action[1, 0, 2] = float("nan")
    action[3, 1, 0] = float("inf")
    td.set(("agents", "action"), action)
    with pytest.raises(ValueError, match=r"envs \[1, 3\]"):
        env.step(td)


def test_out_of_range_actions_are_clipped():
    env = TransportEnv("gate", num_envs=2, seed=0)
    td = env.reset()
    yaw = td["agents", "yaw"].squeeze(-1)
    td.set(("agents", "action"), torch.tensor([[[5.0, -5.0, 9.0]] * 2] * 2))
    out = env.step(td)["next"]
    vx, vy = 1.0, -0.5  # the RobotSpec bounds
    expected = torch.stack([yaw.cos() * vx - yaw.sin() * vy, yaw.sin() * vx + yaw.cos() * vy], -1)
    assert torch.allclose(out["agents", "linear_command"], expected, atol=1e-6)
    ctrl = env.batch.bind("ctrl")
    assert np.allclose(ctrl[:, 2], 1.5) and np.allclose(ctrl[:, 0], 1.0)


def _drive_forward(heading, steps=40):
    """Drive a team placed at (-2, 0), robots facing +x, straight at the gate."""
    gate = make_scene("gate")
    scene = TransportScene(
        name="gate_fixed",
        obstacles=gate.obstacles,
        start=Region((-2.0, 0.0), (0.0, 0.0)),
        destination=gate.destination,
        bounds=gate.bounds,
        heading_range=(heading, heading),
        robot_yaw_range=(0.0, 0.0),
    )
    env = make_env(scene, num_envs=1, seed=0)
    td = env.reset()
    collided = 0.0
    for _ in range(steps):
        td.set(("agents", "action"), torch.tensor([[[1.0, 0.0, 0.0]] * 2]))
        td = env.step(td)["next"]
        collided += float(td["cost_terms", "collision"].sum())
        if td["done"].all():
            break
    return collided, td


def test_side_by_side_team_is_wider_than_the_gate_and_in_line_team_passes():
    team = TeamSpec()
    assert team.side_by_side_width > 1.5
    collided, _ = _drive_forward(heading=math.pi / 2)  # rod across the motion
    assert collided > 0
    collided, td = _drive_forward(heading=0.0)  # rod along the motion: front-rear
    assert collided == 0
    assert td["terminated"].all()  # and it arrives


def test_collision_points_are_those_that_touched_during_any_substep():
    """The collision entries are 1 where a point's contact sensor found a contact at any of
    the step's substeps (the max over the substeps' records; the env sums them)."""
    gate = make_scene("gate")
    scene = TransportScene(
        name="gate_fixed",
        obstacles=gate.obstacles,
        start=Region((-2.0, -0.5), (-1.0, 0.5)),
        destination=gate.destination,
        bounds=gate.bounds,
        heading_range=(math.pi / 2, math.pi / 2),  # the rod across the gate: it hits the posts
        robot_yaw_range=(0.0, 0.0),
    )
    env = make_env(scene, num_envs=4, seed=0)
    base = env.base_env
    model = base.mj_model
    robot_adr = [
        int(model.sensor(f"robot{i}_point{q}_contact").adr[0]) for i in range(2) for q in range(4)
    ]
    payload_adr = [int(model.sensor("payload_point0_contact").adr[0])]
    td = env.reset()
    touched = 0
    for _ in range(25):
        td.set(("agents", "action"), torch.tensor([[[1.0, 0.0, 0.0]] * 2] * 4))
        td = env.step(td)
        record = torch.from_numpy(base._record["sensordata"])  # [B, substeps, sensors]
        expected = record.amax(1) > 0
        out = td["next"]
        assert torch.equal(out["agents", "collision"], expected[:, robot_adr].float().view(4, 2, 4))
        assert torch.equal(out["payload", "collision"], expected[:, payload_adr].float())
        touched += int(out["agents", "collision"].sum() + out["payload", "collision"].sum())
        td = td["next"]
    assert touched > 0


def test_physics_failure_resets_only_that_env_and_never_leaks_nan():
    env = make_env("gate", num_envs=3, seed=0)
    td = env.reset()
    qvel = env.base_env.batch.bind("qvel")
    qvel[1, 0] = float("nan")
    td.set(("agents", "action"), torch.zeros(3, 2, 3))
    td, root = env.step_and_maybe_reset(td)
    out = td["next"]
    failed = out["physics_failure"].squeeze(-1)
    assert failed.tolist() == [False, True, False]
    assert out["truncated"][1] and out["done"][1] and not out["terminated"][1]
    assert not out["done"][[0, 2]].any()
    for key in out.keys(True, True):
        value = out[key]
        if value.is_floating_point():
            assert torch.isfinite(value).all(), key
    assert out["episode", "physics_failure"][1]
    # the failed env is reset by the usual auto-reset, and the batch keeps running
    assert root["step_count"].squeeze(-1).tolist() == [1, 0, 1]
    root.set(("agents", "action"), torch.zeros(3, 2, 3))
    td, root = env.step_and_maybe_reset(root)
    assert torch.isfinite(td["next", "agents", "observation"]).all()
    assert not td["next", "physics_failure"].any()


def test_huge_velocity_warning_is_a_physics_failure():
    env = TransportEnv("gate", num_envs=2, seed=0)
    td = env.reset()
    env.batch.bind("qvel")[0, :] = 1e12  # beyond MuJoCo's bound: mjWARN_BADQVEL
    td.set(("agents", "action"), torch.zeros(2, 2, 3))
    out = env.step(td)["next"]
    assert out["physics_failure"].squeeze(-1).tolist() == [True, False]
    assert torch.isfinite(out["agents", "observation"]).all()


def test_forest_layouts_differ_between_envs_and_resets():
    env = TransportEnv("forest", num_envs=4, seed=0)
    env.reset()
    first = env.obstacle_layout
    assert first.shape == (4, 6, 2)
    assert not torch.equal(first[0], first[1])
    env.reset()
    assert not torch.equal(env.obstacle_layout, first)
    # range finders see the trees: readings are in (0, cutoff]
    td = env.rollout(2)
    rays = env.range_rays
    assert rays == 24  # the forest's default
    ranges = td["agents", "observation"][..., len(ROBOT_FEATURES) : len(ROBOT_FEATURES) + rays]
    assert (ranges > 0).all() and (ranges <= env.range_cutoff).all() and (ranges < 3.0).any()


def test_three_robot_team():
    env = make_env("gate", num_envs=2, seed=0, team=TeamSpec(n_robots=3))
    check_env_specs(env)
    td = env.rollout(3)
    assert td["agents", "observation"].shape == (2, 3, 3, 3 * len(ROBOT_FEATURES))
    assert td["next", "agents", "cost"].shape == (2, 3, 3, 1)


def test_exposes_model_and_frame_skip_for_benchmarks():
    env = TransportEnv("gate", num_envs=1, control_dt=0.175, physics_timestep=0.0175)
    assert env.frame_skip == 10
    assert env.mj_model.opt.timestep == pytest.approx(0.0175)


def test_the_physics_runs_beside_torch_on_one_thread():
    # torch's OpenMP workers would spin on MuJoCo's cores (torchrl_collab.threads)
    env = TransportEnv("gate", num_envs=2, seed=0)
    seen, advance = [], env.controller.advance

    def counting_advance(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return advance(*args, **kwargs)

    env.controller.advance = counting_advance
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        env.rollout(3)
        assert seen == [1, 1, 1] and torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


def test_collector_runs_the_env():
    from torchrl.collectors import Collector

    env = make_env("gate", num_envs=4, seed=0)
    collector = Collector(env, None, frames_per_batch=40, total_frames=80)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0].batch_size == torch.Size([4, 10])


def _obstacle_geoms(model):
    from torchrl_collab.envs.team import OBSTACLE_BIT

    return [g for g in range(model.ngeom) if model.geom_contype[g] == OBSTACLE_BIT]


def _geom_xy(model):
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return data.geom_xpos[_obstacle_geoms(model), :2].copy()


@pytest.mark.parametrize("robot", ["planar", "go2"])
def test_each_obstacle_is_a_static_body_of_its_own_where_the_layout_puts_it(robot):
    from torchrl_collab.envs.team import OBSTACLES_BODY

    env = TransportEnv("forest", num_envs=2, seed=0, num_threads=1, robot=robot)
    env.reset()
    m = env.mj_model
    bodies = m.geom_bodyid[_obstacle_geoms(m)]
    assert len(set(bodies.tolist())) == len(bodies) == 4 + 6  # the room's walls, 6 trees
    assert (m.body_parentid[bodies] == m.body(OBSTACLES_BODY).id).all()
    assert (m.body_weldid[bodies] == 0).all()  # static: welded to the world
    # each env's drawn trees are where MuJoCo simulates them, in world coordinates
    for e in range(2):
        trees = torch.from_numpy(_geom_xy(env.batch.get_model(e))[4:])
        assert torch.allclose(trees, env.obstacle_layout[e].to(trees.dtype), atol=1e-6)


@pytest.mark.parametrize("robot", ["planar", "go2"])
def test_physics_options_world_body_variant_keeps_every_obstacle_in_place(load_benchmark, robot):
    bench = load_benchmark("physics_options")
    env = TransportEnv("forest", num_envs=1, seed=3, num_threads=1, robot=robot)
    env.reset()
    model = env.batch.get_model(0)
    flat = bench.world_body_obstacles(env, model)
    assert (flat.geom_bodyid[_obstacle_geoms(flat)] == 0).all()  # all in the world body
    assert np.allclose(_geom_xy(flat), _geom_xy(model), atol=1e-9)
    assert flat.nq == model.nq and flat.nu == model.nu  # the same states step in both
    # and the team is the very same: from one state, both models simulate the same motion
    # (a variant that moved the team's geoms once made the Go2 team fall over)
    state = env.batch.get_data(0)
    runs = []
    for m in (model, flat):
        data = mujoco.MjData(m)
        data.qpos[:], data.qvel[:], data.ctrl[:] = state.qpos, state.qvel, state.ctrl
        for _ in range(60):
            mujoco.mj_step(m, data)
        runs.append(data.qpos.copy())
    assert np.allclose(runs[0], runs[1], atol=1e-9)


def test_physics_options_welded_variant_is_the_same_team_in_the_same_state(load_benchmark):
    # the benchmark's welded team (every trunk free, a weld closing the loop) against
    # today's tree: the mapped state puts every body where the tree has it, and a few
    # steps later the two simulations still agree (the weld is soft, so not to the digit)
    bench = load_benchmark("physics_options")
    env = TransportEnv("gate", num_envs=1, seed=0, num_threads=1, robot="go2")
    env.reset()
    model = env.batch.get_model(0)
    welded, convert = bench.welded_team(env, model)
    assert welded.neq == 1 and welded.nv == model.nv + 6
    state = env.batch.get_data(0)
    qpos, qvel, ctrl = convert(state.qpos, state.qvel, state.ctrl)
    runs = []
    for m, q, v, c in ((model, state.qpos, state.qvel, state.ctrl), (welded, qpos, qvel, ctrl)):
        data = mujoco.MjData(m)
        data.qpos[:], data.qvel[:], data.ctrl[:] = q, v, c
        mujoco.mj_forward(m, data)
        start = {b: data.xpos[m.body(b).id].copy() for b in ("robot0", "robot1", "payload")}
        for _ in range(20):
            mujoco.mj_step(m, data)
        end = {b: data.xpos[m.body(b).id].copy() for b in ("robot0", "robot1", "payload")}
        runs.append((start, end))
    for b in ("robot0", "robot1", "payload"):
        assert np.allclose(runs[0][0][b], runs[1][0][b], atol=1e-9)
        assert np.allclose(runs[0][1][b], runs[1][1][b], atol=5e-3)
