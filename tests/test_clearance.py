"""TeamClearance against MuJoCo's own geom distances, and ClearanceCost's count."""

import math

import mujoco
import numpy as np
import pytest
import torch

from torchrl_collab.envs import ClearanceCost, TransportEnv, make_env
from torchrl_collab.envs.clearance import TeamClearance
from torchrl_collab.envs.scenes import ObstacleGeometry


def _mujoco_model_of_env0(env: TransportEnv) -> mujoco.MjModel:
    """The env's model with env 0's own obstacle layout (a redrawn forest) written in."""
    model = env.mj_model.__copy__()
    for field in ("geom_pos", "geom_size", "geom_quat", "geom_rbound", "geom_aabb"):
        values = env.batch.expanded(field)
        if values is not None:
            getattr(model, field)[:] = np.asarray(values)[0]
    return model


@pytest.mark.parametrize("scene", ["gate", "corridor", "forest"])
def test_clearance_matches_mujoco_geom_distance(scene):
    env = TransportEnv(scene, num_envs=1, seed=3, num_threads=1, clearance=True)
    env.reset()
    model = _mujoco_model_of_env0(env)
    data = mujoco.MjData(model)
    obstacles = [
        g
        for g in range(model.ngeom)
        if model.geom(g).name.startswith(("obstacle", "movable", "tree"))
        or model.body(model.geom_bodyid[g]).name.startswith(("obstacle", "movable"))
    ]
    assert len(obstacles) == env.obstacle_geometry.centre.shape[1]
    parts = [
        model.geom("robot0_body").id,
        model.geom("robot1_body").id,
        model.geom("payload_rod0").id,
    ]
    x0, x1, y0, y1 = env.scene.bounds
    rng = np.random.default_rng(0)
    qpos = torch.from_numpy(data.qpos)
    compared = touching = 0
    for _ in range(200):
        # inside the boundary walls, so that no rod crosses a thin wall end to end
        # (MuJoCo's capsule-box test misses that case; ours reads it as an overlap)
        centre = np.array([rng.uniform(x0 + 0.7, x1 - 0.7), rng.uniform(y0 + 0.7, y1 - 0.7)])
        heading = rng.uniform(-math.pi, math.pi)
        robots = centre + np.outer([-0.6, 0.6], [math.cos(heading), math.sin(heading)])
        yaws = heading + rng.uniform(-1.0, 1.0, size=2)
        env.team_model.place(
            qpos[None],
            torch.zeros(1, 1, dtype=torch.long),
            torch.as_tensor(robots)[None],
            torch.as_tensor(yaws)[None],
            torch.as_tensor(centre)[None],
            torch.tensor([heading]),
        )
        mujoco.mj_forward(model, data)
        position, yaw, _, _, payload = env.team_model.read(
            qpos[None].to(torch.float32), torch.zeros(1, model.nv)
        )
        robots_c, payload_c = env.clearance(
            position, yaw.squeeze(-1), payload[:, :2], payload[:, 2]
        )
        ours = robots_c[0].tolist() + payload_c.tolist()
        in_contact = {int(g) for c in data.contact[: data.ncon] for g in c.geom}
        if in_contact:  # overlapping: minus a penetration, for every part MuJoCo finds
            for p, o in zip(parts, ours, strict=True):
                if p in in_contact:
                    assert o < 0
                    touching += 1
            continue
        for p, o in zip(parts, ours, strict=True):  # apart: the formulas are exact
            truth = min(mujoco.mj_geomDistance(model, data, p, g, 1.0, None) for g in obstacles)
            assert o == pytest.approx(min(truth, 1.0), abs=2e-4)
            compared += truth < 1.0
    assert touching > 0
    assert compared > 100


def test_env_reports_clearance_and_the_cost_counts_parts_within_the_margin():
    env = make_env("gate", num_envs=4, seed=0, num_threads=1, clearance_margin=0.3)
    td = env.rollout(5)
    clear_r = td["next", "agents", "clearance"]  # [B, T, n, 1]
    clear_p = td["next", "payload", "clearance"]  # [B, T, 1]
    assert clear_r.shape == (4, 5, 2, 1) and clear_p.shape == (4, 5, 1)
    expected = (clear_r < 0.3).sum((-2, -1)) + (clear_p < 0.3).sum(-1)
    term = td["next", "cost_terms", "clearance"].squeeze(-1)
    assert torch.equal(term, expected.to(term.dtype) * 1.0)
    # the team cost holds the term on top of the paper's terms
    paper = td["next", "cost_terms", "collision"] + td["next", "cost_terms", "opposing_command"]
    team = td["next", "agents", "cost"][:, :, 0]
    assert torch.allclose(team, paper + td["next", "cost_terms", "clearance"])


def test_clearance_off_by_default_and_bad_arguments_name_themselves():
    env = make_env("gate", num_envs=2, seed=0, num_threads=1)
    assert "clearance" not in env.observation_spec["agents"].keys()
    with pytest.raises(ValueError, match="margin"):
        ClearanceCost(-0.1)
    with pytest.raises(ValueError, match="clearance_cutoff"):
        TransportEnv("gate", num_envs=1, clearance=True, clearance_cutoff=0.0)
    wall = ObstacleGeometry(
        cylinder=torch.tensor([False]),
        centre=torch.zeros(1, 1, 2),
        half_size=torch.ones(1, 1, 2),
        yaw=torch.zeros(1, 1),
        labels=("wall",),
    )
    with pytest.raises(ValueError, match="half_extents"):
        TeamClearance(wall, torch.ones(3), torch.zeros(0, 2, 2), rod_radius=0.05)


def test_clearance_follows_a_redrawn_forest():
    env = TransportEnv("forest", num_envs=3, seed=1, num_threads=1, clearance=True)
    env.reset()
    before = env.clearance.obstacles.centre.clone()
    env.reset()  # every env draws a new layout
    assert not torch.equal(before, env.clearance.obstacles.centre)
    assert torch.equal(env.clearance.obstacles.centre, env.obstacle_geometry.centre)
    assert env.range_finders.obstacles is env.clearance.obstacles  # one live geometry


def test_the_training_env_prices_the_margin_unless_it_is_off():
    from torchrl_collab.training import TrainConfig, build_env, parse_config

    env = build_env(TrainConfig(num_envs=2, num_threads=1))  # the gate's default: 0.1 m
    assert ("cost_terms", "clearance") in env.full_reward_spec.keys(True)
    plain = build_env(TrainConfig(clearance_margin=0.0, num_envs=2, num_threads=1))
    assert ("cost_terms", "clearance") not in plain.full_reward_spec.keys(True)
    flag = parse_config(["--clearance-margin", "0"], description="", defaults=TrainConfig())
    assert flag.clearance_margin == 0.0
    with pytest.raises(ValueError, match="--clearance-margin"):
        TrainConfig(clearance_margin=-0.1)
