"""The torch range finders: the ray-circle and ray-box formulas, and MuJoCo's own rays."""

import math

import mujoco
import numpy as np
import pytest
import torch

from torchrl_collab.envs import TransportEnv
from torchrl_collab.envs.ranging import PlanarRangeFinders
from torchrl_collab.envs.scenes import ObstacleGeometry, gate_family


def _obstacles(*items):
    """One env's geometry from ``("cylinder" | "box", (x, y), (hx, hy), yaw)`` items."""
    return ObstacleGeometry(
        cylinder=torch.tensor([kind == "cylinder" for kind, *_ in items]),
        centre=torch.tensor([[c for _, c, _, _ in items]], dtype=torch.float32),
        half_size=torch.tensor([[h for _, _, h, _ in items]], dtype=torch.float32),
        yaw=torch.tensor([[y for *_, y in items]], dtype=torch.float32),
        labels=tuple(f"o{k}" for k in range(len(items))),
    )


def _read(rays, x, y, heading):
    return rays(torch.tensor([[[x, y]]]), torch.tensor([[heading]]))[0, 0]


def test_a_turned_box_is_met_at_its_corner():
    # a 1 x 1 box at (3, 0) turned by 45 degrees: its near corner at x = 3 - sqrt(0.5)
    rays = PlanarRangeFinders(4, 5.0, _obstacles(("box", (3.0, 0.0), (0.5, 0.5), math.pi / 4)))
    ahead, left, behind, right = _read(rays, 0.0, 0.0, 0.0).tolist()
    assert ahead == pytest.approx(3 - math.sqrt(0.5), abs=1e-5)
    assert left == behind == right == 5.0
    # facing -x from x = 6, the ray ahead meets the far corner; ray 2 looks back at nothing
    assert _read(rays, 6.0, 0.0, math.pi)[0].item() == pytest.approx(3 - math.sqrt(0.5), abs=1e-5)


def test_rays_parallel_to_a_box_side_meet_it_only_inside_its_slab():
    box = _obstacles(("box", (2.0, 0.0), (0.5, 0.25), 0.0))
    rays = PlanarRangeFinders(1, 5.0, box)
    assert _read(rays, 0.0, 0.2, 0.0).item() == pytest.approx(1.5, abs=1e-6)  # inside y-slab
    assert _read(rays, 0.0, 0.3, 0.0).item() == 5.0  # just outside it: a miss
    assert _read(rays, 2.0, -3.0, math.pi / 2).item() == pytest.approx(2.75, abs=1e-6)


def test_from_inside_the_reading_is_the_way_out_and_behind_is_a_miss():
    tree = _obstacles(("cylinder", (0.0, 0.0), (1.0, 1.0), 0.0))
    rays = PlanarRangeFinders(2, 5.0, tree)
    ahead, behind = _read(rays, 0.5, 0.0, 0.0).tolist()  # inside, 0.5 m from the centre
    assert ahead == pytest.approx(0.5, abs=1e-6) and behind == pytest.approx(1.5, abs=1e-6)
    ahead, behind = _read(rays, 2.0, 0.0, 0.0).tolist()  # outside, the tree behind
    assert ahead == 5.0 and behind == pytest.approx(1.0, abs=1e-6)
    box = PlanarRangeFinders(1, 5.0, _obstacles(("box", (0.0, 0.0), (1.0, 1.0), 0.0)))
    assert _read(box, 0.25, 0.0, 0.0).item() == pytest.approx(0.75, abs=1e-6)


def test_the_nearest_obstacle_wins_and_the_cutoff_caps():
    scene = _obstacles(
        ("cylinder", (4.0, 0.0), (0.5, 0.5), 0.0), ("box", (2.0, 0.0), (0.1, 1.0), 0.0)
    )
    assert _read(PlanarRangeFinders(1, 10.0, scene), 0.0, 0.0, 0.0).item() == pytest.approx(1.9)
    assert _read(PlanarRangeFinders(1, 1.0, scene), 0.0, 0.0, 0.0).item() == 1.0


def test_place_moves_some_envs_obstacles():
    two = ObstacleGeometry(
        cylinder=torch.tensor([True]),
        centre=torch.tensor([[[2.0, 0.0]], [[2.0, 0.0]]]),
        half_size=torch.full((2, 1, 2), 0.5),
        yaw=torch.zeros(2, 1),
        labels=("tree",),
    )
    rays = PlanarRangeFinders(1, 5.0, two)
    two.place(torch.tensor([1]), torch.tensor([0]), torch.tensor([[[3.0, 0.0]]]))  # read live
    readings = rays(torch.zeros(2, 1, 2), torch.zeros(2, 1))
    assert readings.flatten().tolist() == pytest.approx([1.5, 2.5])


@pytest.mark.parametrize(
    "kwargs, match",
    [({"num_rays": 0, "cutoff": 1.0}, "num_rays"), ({"num_rays": 4, "cutoff": 0.0}, "cutoff")],
)
def test_bad_arguments_name_themselves(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PlanarRangeFinders(obstacles=_obstacles(("box", (0, 0), (1, 1), 0.0)), **kwargs)


def _mujoco_ranges(env, k: int, world: bool = False) -> torch.Tensor:
    """Env ``k``'s readings cast by MuJoCo itself (``mj_ray``, as its rangefinder sensor does);
    with ``world``, ray 0 along the world's +x instead of the robot's heading."""
    model = env.mj_model
    saved = {}
    for field in ("geom_pos", "geom_size", "geom_quat", "geom_rbound", "geom_aabb"):
        values = env.batch.expanded(field)
        if values is not None:  # this env's own layout and sizes
            saved[field] = getattr(model, field).copy()
            getattr(model, field)[:] = values[k]
    try:
        data = mujoco.MjData(model)
        data.qpos[:] = env.batch.bind("qpos")[k]
        mujoco.mj_forward(model, data)
        out = torch.empty(env.n_agents, env.range_rays)
        geom = np.zeros(1, dtype=np.int32)
        for i in range(env.n_agents):
            body = model.body(f"robot{i}").id
            origin = data.xpos[body] + data.xmat[body].reshape(3, 3) @ [
                0,
                0,
                env.team_model.range_height,
            ]
            heading = 0.0 if world else math.atan2(data.xmat[body][3], data.xmat[body][0])
            for r in range(env.range_rays):
                angle = heading + 2 * math.pi * r / env.range_rays
                direction = np.array([math.cos(angle), math.sin(angle), 0.0])
                d = mujoco.mj_ray(model, data, origin, direction, None, 1, body, geom)
                out[i, r] = env.range_cutoff if d < 0 or d > env.range_cutoff else d
        return out
    finally:
        for field, values in saved.items():
            getattr(model, field)[:] = values


@pytest.mark.parametrize("scene", ["forest", "corridor", "gate_family"])
def test_readings_match_mujoco_rays_on_every_scene(scene):
    scene = gate_family() if scene == "gate_family" else scene
    env = TransportEnv(scene, num_envs=3, seed=1, range_rays=16, num_threads=1)
    td = env.reset()
    generator = torch.Generator().manual_seed(0)
    for _ in range(4):
        action = torch.rand(3, 2, 3, generator=generator) * 2 - 1
        td = env.step(td.set(("agents", "action"), action))["next"]
        for k in range(3):
            expected = _mujoco_ranges(env, k)
            torch.testing.assert_close(td["agents", "ranges"][k], expected, atol=1e-4, rtol=0)
    assert (td["agents", "ranges"] < env.range_cutoff).any()  # something was in sight
    # a partial reset casts for the reset env (new pose, new layout) and keeps the others'
    reset = env.reset(td.set("_reset", torch.tensor([[True], [False], [False]])))
    for k in range(3):
        torch.testing.assert_close(
            reset["agents", "ranges"][k], _mujoco_ranges(env, k), atol=1e-4, rtol=0
        )


def test_world_frame_rays_point_along_the_world_axes_whichever_way_the_robots_face():
    env = TransportEnv(
        "forest", num_envs=2, seed=3, range_rays=8, num_threads=1, range_frame="world"
    )
    td = env.reset()
    generator = torch.Generator().manual_seed(1)
    for _ in range(3):  # turning at random: the robots' headings move, ray 0 does not
        action = torch.rand(2, 2, 3, generator=generator) * 2 - 1
        td = env.step(td.set(("agents", "action"), action))["next"]
    assert (td["agents", "yaw"].abs() > 0.05).any()
    for k in range(2):
        world = _mujoco_ranges(env, k, world=True)
        torch.testing.assert_close(td["agents", "ranges"][k], world, atol=1e-4, rtol=0)
        assert not torch.allclose(world, _mujoco_ranges(env, k), atol=1e-3)
    with pytest.raises(ValueError, match=r"range_frame must be one of \['body', 'world'\]"):
        TransportEnv("forest", num_envs=1, range_frame="robot")
