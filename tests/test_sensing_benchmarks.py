"""benchmarks/forest_gap_response.py and benchmarks/range_finders.py: their formulas, tiny runs."""

import json
import math
from types import SimpleNamespace

import pytest
import torch


def _forest_result(gap_centres, crossing_y):
    """Trials with one column each: trees at y = centre -/+ 0.6, paths crossing at ``y``."""
    centres = torch.tensor(gap_centres)
    layout = torch.stack(
        [torch.stack([torch.ones_like(centres), centres + s], -1) for s in (-0.6, 0.6)], 1
    )  # [T, 2, 2]
    y = torch.tensor(crossing_y)
    paths = torch.stack(
        [torch.zeros(len(y), 2), torch.stack([torch.full_like(y, 1.5), y], -1)], 1
    )  # [T, 2 steps, 2]
    return SimpleNamespace(obstacle_layout=layout, payload_paths=paths)


def test_gap_response_is_one_through_the_centres_and_zero_down_the_centre_line(load_benchmark):
    gap = load_benchmark("forest_gap_response").gap_response
    centres = [-0.4, -0.1, 0.2, 0.5]
    through = gap(_forest_result(centres, centres))
    assert through["slope"] == pytest.approx(1.0) and through["correlation"] == pytest.approx(1.0)
    assert through["mean_abs_miss_m"] == pytest.approx(0.0, abs=1e-6)
    blind = gap(_forest_result(centres, [0.0, 0.01, -0.01, 0.0]))
    assert abs(blind["slope"]) < 0.05 and blind["mean_abs_miss_m"] == pytest.approx(0.3, abs=0.01)
    half = gap(_forest_result(centres, [0.5 * c for c in centres]))
    assert half["slope"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="forest"):
        gap(SimpleNamespace(obstacle_layout=None, payload_paths=torch.zeros(1, 2, 2)))


def test_contacts_by_gap_counts_a_contact_on_the_column_of_its_tree(load_benchmark):
    by_gap = load_benchmark("forest_gap_response").contacts_by_gap
    # two trials, two columns; trial 0's first column has a 0.2 m middle gap, trial 1's 1.4 m
    layout = torch.tensor(
        [
            [[1.0, -0.3], [1.0, 0.3], [3.0, -0.6], [3.0, 0.6]],
            [[1.0, -0.9], [1.0, 0.9], [3.0, -0.6], [3.0, 0.6]],
        ]
    )
    labels = ("wall0", "wall1", "tree0", "tree1", "tree2", "tree3")
    # trial 0 touches tree1 (column 0) twice and a wall; trial 1 touches tree2 (column 1)
    atlas = SimpleNamespace(
        trial=torch.tensor([0, 0, 0, 1]),
        obstacle=torch.tensor([3, 3, 0, 4]),
        obstacle_labels=labels,
    )
    result = SimpleNamespace(
        obstacle_layout=layout,
        contacts=atlas,
        scene_spec=SimpleNamespace(extras={"tree_radius": 0.2}),
    )
    rows = {(r["column"], r["gap_m"]): (r["trials"], r["touched"]) for r in by_gap(result)}
    assert rows[(0, (0.0, 0.6))] == (1, 1)  # the narrow gap, touched once per trial
    assert rows[(0, (1.2, None))] == (1, 0)
    assert rows[(1, (0.6, 0.9))] == (2, 1)  # 1.2 - 0.4 = 0.8 m in both trials, trial 1 touched
    assert sum(t for t, _ in rows.values()) == 2 * 2  # every trial in one bin per column
    with pytest.raises(ValueError, match="contacts=True"):
        by_gap(SimpleNamespace(obstacle_layout=layout, contacts=None, scene_spec=None))


def test_range_finder_benchmark_runs_and_mujoco_reads_what_torch_casts(load_benchmark):
    bench = load_benchmark("range_finders")
    from torchrl_collab.envs import TransportEnv

    env = TransportEnv("forest", num_envs=2, seed=0, range_rays=6, num_threads=1)
    td = env.reset()
    model = bench.with_mujoco_range_finders(env)
    assert model.nsensor == env.mj_model.nsensor + 2 * 6
    # the benchmark's MuJoCo sensors read what the env's torch casts read
    import mujoco

    data = mujoco.MjData(model)
    for field in ("geom_pos",):
        getattr(model, field)[:] = env.batch.expanded(field)[0]
    data.qpos[:] = env.batch.bind("qpos")[0]
    mujoco.mj_forward(model, data)
    readings = torch.as_tensor(data.sensordata[env.mj_model.nsensordata :], dtype=torch.float32)
    readings = torch.where(readings < 0, env.range_cutoff, readings)
    torch.testing.assert_close(readings, td["agents", "ranges"][0].flatten(), atol=1e-4, rtol=0)
    row = bench.measure("forest", envs=2, rays=6, rounds=1, steps=1, threads=1)
    assert row["rays_per_robot"] == 6 and row["torch_ray_ms"] > 0


def test_collisions_by_start_heading_bins_the_rods_angle_to_the_strip(load_benchmark):
    by_heading = load_benchmark("forest_gap_response").collisions_by_start_heading
    angles = torch.tensor([90.0, 80.0, 55.0, 0.0, 180.0, 10.0]).deg2rad()
    rod = 1.2 * torch.stack([angles.cos(), angles.sin()], -1)
    robots = torch.stack([torch.zeros_like(rod), rod], 1)[:, None]  # [T, 1 step, 2, 2]
    collided = [True, False, True, False, True, True]
    result = SimpleNamespace(robot_paths=robots, outcomes=lambda: {"collided": collided})
    rows = [(r["trials"], r["collided"]) for r in by_heading(result)]
    # side by side (|cos| < 0.33): 90 and 80 degrees; diagonal: 55; in line: 0, 180, 10
    assert rows == [(2, 1), (1, 1), (3, 2)]


def test_stalls_by_gap_bins_the_timed_out_trials_by_the_column_ahead(load_benchmark):
    stalls = load_benchmark("forest_gap_response").stalls_by_gap
    # two columns at x = 1 and 3: column 0's middle gap is 0.8 m free, column 1's 0.2 m
    column = [[1.0, -0.6], [1.0, 0.6], [3.0, -0.3], [3.0, 0.3]]
    layout = torch.tensor([column] * 5)
    last_x = [2.0, 0.5, 4.0, 2.5, 2.0]  # trials 3 and 4 arrived and collided: not stalls
    paths = torch.stack([torch.tensor([[-1.0, 0.0], [x, 0.0]]) for x in last_x])
    result = SimpleNamespace(
        obstacle_layout=layout,
        payload_paths=paths,
        scene_spec=SimpleNamespace(extras={"tree_radius": 0.2}),
        outcomes=lambda: {
            "collided": [False, False, False, False, True],
            "arrived": [False, False, False, True, False],
        },
    )
    rows = {r["gap_m"]: (r["stalled"], r["distance_m"]) for r in stalls(result)}
    assert rows[(0.0, 0.6)] == (1, 1.0)  # trial 0 passed column 0, stopped 1 m before column 1
    assert rows[(0.6, 0.9)] == (1, 0.5)  # trial 1 stopped 0.5 m before column 0
    assert rows[None] == (1, None)  # trial 2 passed both columns and still ran out of time
    assert rows[(0.9, 1.2)] == (0, None) and sum(s for s, _ in rows.values()) == 3
    with pytest.raises(ValueError, match="forest"):
        stalls(SimpleNamespace(obstacle_layout=None, payload_paths=paths))


def _in_line_rollout(steps: int, command_x: torch.Tensor, move: torch.Tensor):
    """An in-line team (link along x) for ``steps`` steps: commands ``[steps, 2]`` along x
    (one per robot; unit speed across), moving by ``move`` ``[steps, 2]`` each step."""
    from tensordict import TensorDict

    start = torch.tensor([[0.0, 0.0], [1.2, 0.0]]).expand(steps, 2, 2)
    command = torch.stack([command_x, torch.ones(steps, 2)], -1)  # [steps, 2 robots, 2]
    return TensorDict(
        {
            ("agents", "position"): start,
            ("next", "agents", "position"): start + move[:, None],
            ("next", "agents", "linear_command"): command,
        },
        [steps],
    )


def test_opposing_by_motion_is_a_coin_flip_across_the_link_and_quiet_along_it(load_benchmark):
    bench = load_benchmark("opposing_by_motion")
    generator = torch.Generator().manual_seed(0)
    n = 4000
    noise = 0.3 * torch.randn(n, 2, generator=generator)
    # sidestepping: zero mean along the link, so the noise's signs disagree half the time
    across = bench.opposing_by_motion(
        _in_line_rollout(n, noise, torch.tensor([0.0, 0.1]).expand(n, 2))
    )
    assert across["bins"][0]["steps"] == n and across["bins"][0]["range"] == [0.0, 0.25]
    assert across["bins"][0]["rate"] == pytest.approx(0.5, abs=0.03)
    assert all(b["steps"] == 0 and b["rate"] is None for b in across["bins"][1:])
    # driving ahead at 1 m/s: the same noise cannot flip the sign of either command
    along = bench.opposing_by_motion(
        _in_line_rollout(n, 1.0 + noise.clamp(-0.9, 0.9), torch.tensor([0.1, 0.0]).expand(n, 2))
    )
    assert along["bins"][-1]["steps"] == n and along["bins"][-1]["rate"] == 0.0
    # standing still is binned apart, with its own rate
    still = bench.opposing_by_motion(_in_line_rollout(n, noise, torch.zeros(n, 2)))
    assert still["still"]["steps"] == n and still["still"]["share"] == 1.0
    assert still["rate"] == pytest.approx(0.5, abs=0.03)
    with pytest.raises(ValueError, match="edges must increase"):
        bench.opposing_by_motion(_in_line_rollout(2, noise[:2], torch.zeros(2, 2)), edges=(0, 0))


def test_opposing_by_motion_runs_on_a_checkpoint(tmp_path, capsys, load_recipe, load_benchmark):
    run = tmp_path / "run"
    tiny = "--num-envs 4 --rollout-steps 25 --total-frames 100 --eval-trials 1 --no-progress"
    tiny += " --hidden 16 16 --epochs 1 --minibatches 1"
    load_recipe("gate_happo").main(tiny.split() + ["--run-dir", str(run)])
    out = tmp_path / "cm.json"
    bench = load_benchmark("opposing_by_motion")
    args = ["--checkpoint", str(run / "checkpoint.pt"), "--envs", "3", "--steps", "5"]
    result = bench.main(args + ["--json", str(out)])
    assert sum(b["steps"] for b in result["bins"]) + result["still"]["steps"] == 15
    assert result["mode"] == "stochastic" and json.loads(out.read_text())["envs"] == 3
    assert "| still |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        bench.main(args[:2] + ["--envs", "0"])
    assert "--envs must be >= 1" in capsys.readouterr().err


def test_opposing_by_outcome_averages_each_outcomes_trials(load_benchmark):
    by_outcome = load_benchmark("forest_gap_response").opposing_by_outcome
    outcomes = {
        "collided": [False, True, False, False],
        "arrived": [True, False, False, True],
        "opposing_share": [0.1, 0.2, 0.8, 0.3],
    }
    result = SimpleNamespace(outcomes=lambda: outcomes)
    assert by_outcome(result) == pytest.approx({"arrived": 0.2, "collided": 0.2, "stalled": 0.8})
    outcomes["collided"] = [False, True, True, False]  # the stalled trial collided after all
    assert by_outcome(result)["stalled"] is None


def test_outcomes_by_narrowest_gap_bins_each_trial_by_its_narrowest_column(load_benchmark):
    by_narrowest = load_benchmark("forest_gap_response").outcomes_by_narrowest_gap
    # trial 0: columns of 0.45 and 0.2 m free (its narrowest: 0.2); trial 1: 0.45 and 1.4;
    # trial 2: 1.4 and 1.4
    narrow, mid, wide = [[-0.3, 0.3], [-0.425, 0.425], [-0.9, 0.9]]
    layouts = [(mid, narrow), (mid, wide), (wide, wide)]
    layout = torch.tensor(
        [[[x, y] for x, pair in ((1.0, a), (3.0, b)) for y in pair] for a, b in layouts]
    )
    result = SimpleNamespace(
        obstacle_layout=layout,
        scene_spec=SimpleNamespace(extras={"tree_radius": 0.2}),
        outcomes=lambda: {"collided": [False, True, False], "arrived": [False, False, True]},
    )
    rows = {r["gap_m"]: r for r in by_narrowest(result)}
    assert sum(r["trials"] for r in rows.values()) == 3
    assert rows[(0.0, 0.3)] == {
        "gap_m": (0.0, 0.3),
        "trials": 1,
        "arrived": 0,
        "collided": 0,
        "stalled": 1,
    }
    assert (rows[(0.4, 0.5)]["trials"], rows[(0.4, 0.5)]["collided"]) == (1, 1)
    assert (rows[(0.9, None)]["trials"], rows[(0.9, None)]["arrived"]) == (1, 1)
    coarse = by_narrowest(result, edges=(0.0, 1.0, math.inf))
    assert [r["trials"] for r in coarse] == [2, 1]
    with pytest.raises(ValueError, match="forest"):
        by_narrowest(SimpleNamespace(obstacle_layout=None))


def test_narrow_column_passes_sorts_the_narrow_columns_by_the_way_through(load_benchmark):
    passes = load_benchmark("forest_gap_response").narrow_column_passes
    # column 0 at x = 1 has a 0.2 m middle gap, column 1 at x = 3 a 1.4 m one (not narrow)
    column = [[1.0, -0.3], [1.0, 0.3], [3.0, -0.9], [3.0, 0.9]]
    ends = [(4.0, 0.0), (4.0, 1.1), (-0.5, 0.0), (4.0, -1.0)]  # crossing x = 1 at these y
    paths = torch.stack([torch.tensor([[-1.0, y], [x, y]]) for x, y in ends])
    result = SimpleNamespace(
        obstacle_layout=torch.tensor([column] * 4),
        payload_paths=paths,
        scene_spec=SimpleNamespace(extras={"tree_radius": 0.2}),
        outcomes=lambda: {"collided": [True, False, False, True]},
    )
    counts = passes(result)
    assert (counts["middle"], counts["side"], counts["stopped"]) == (1, 2, 1)
    assert (counts["middle_collided"], counts["side_collided"], counts["stopped_collided"]) == (
        1,
        1,
        0,
    )
    wide_too = passes(result, narrow=2.0)  # column 1 counts too, met as column 0 was
    assert (wide_too["middle"], wide_too["side"], wide_too["stopped"]) == (2, 4, 2)
    with pytest.raises(ValueError, match="forest"):
        passes(SimpleNamespace(obstacle_layout=None, payload_paths=paths))
