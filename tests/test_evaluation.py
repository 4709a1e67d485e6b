"""Evaluation (Table II figures) and the figures of a run, on scripted policies."""

import json
import math

import pytest
import torch

from torchrl_collab.envs import Region, TransportScene, make_scene
from torchrl_collab.evaluation import evaluate
from torchrl_collab.plotting import plot_allocation, plot_training_curves, plot_trajectories


def _fixed_gate(heading: float) -> TransportScene:
    """The gate with the team placed at (-2, 0), robots facing +x, rod at ``heading``."""
    gate = make_scene("gate")
    return TransportScene(
        name="gate",
        obstacles=gate.obstacles,
        start=Region((-2.0, 0.0), (0.0, 0.0)),
        destination=gate.destination,
        bounds=gate.bounds,
        heading_range=(heading, heading),
        robot_yaw_range=(0.0, 0.0),
    )


def forward(td):
    action = torch.zeros(*td.batch_size, 2, 3)
    action[..., 0] = 1.0
    return td.set(("agents", "action"), action)


def still(td):
    return td.set(("agents", "action"), torch.zeros(*td.batch_size, 2, 3))


def test_in_line_team_driving_straight_arrives_without_collision():
    result = evaluate(forward, scene=_fixed_gate(0.0), trials=3, seed=0)
    assert result.arrival_rate == 100.0 and result.collision_rate == 0.0
    assert result.straightness == pytest.approx(1.0, abs=1e-3)
    # 4.5 m to go, arrival within 0.5 m, at about 1 m/s: about 4 s, far below the 35 s horizon
    assert 3.5 < result.time_s < 5.0
    # paths start at the start, end inside the destination, and hold still after the end
    assert torch.allclose(result.payload_paths[:, 0], torch.tensor([-2.0, 0.0]), atol=1e-5)
    end = result.payload_paths[:, -1]
    assert ((end - torch.tensor([2.5, 0.0])).norm(dim=-1) < 0.5).all()
    assert torch.equal(result.payload_paths[:, -1], result.payload_paths[:, -2])


def fight(td):
    """Robot 0 drives ahead and robot 1 back: opposite commands along an in-line team's link."""
    action = torch.zeros(*td.batch_size, 2, 3)
    action[..., 0, 0], action[..., 1, 0] = 1.0, -1.0
    return td.set(("agents", "action"), action)


def test_opposing_rate_counts_the_steps_with_opposite_commands_along_the_link():
    # in line along x, robots facing +x: forward commands agree along the link, a fight never
    # does; side by side (link along y) the forward commands have no component along the link
    assert evaluate(forward, scene=_fixed_gate(0.0), trials=2, seed=0).opposing_rate == 0.0
    fighting = evaluate(fight, scene=_fixed_gate(0.0), trials=2, seed=0)
    assert fighting.opposing_rate == 100.0 and fighting.row()["opposing_rate"] == 100.0
    assert fighting.outcomes()["opposing_share"] == [1.0, 1.0]
    assert evaluate(still, trials=2, seed=0).opposing_rate == 0.0
    # whatever weight the evaluation env gives c_m, the indicator is counted
    unpriced = {"weights": {"opposing_command": 0.0}}
    zero_weight = evaluate(fight, scene=_fixed_gate(0.0), trials=2, seed=0, env_kwargs=unpriced)
    assert zero_weight.opposing_rate == 100.0


def test_side_by_side_team_collides_and_never_succeeds():
    result = evaluate(forward, scene=_fixed_gate(math.pi / 2), trials=2, seed=0)
    assert result.collision_rate == 100.0 and result.arrival_rate == 0.0
    assert math.isnan(result.straightness)
    assert result.time_s == pytest.approx(35.0)
    row = result.row()
    assert row["straightness"] is None
    assert "| side | 100.0 | 0.0 | - | 35.0 |" == result.markdown("side")


def test_row_json_has_the_table_keys(tmp_path):
    result = evaluate(still, trials=3, seed=1)
    path = tmp_path / "eval.json"
    result.save(path)
    row = json.loads(path.read_text())
    assert set(row) == {
        "collision_rate",
        "arrival_rate",
        "straightness",
        "time_s",
        "trials",
        "scene",
        "reached_rate",
        "fell_rate",
        "opposing_rate",
        "robot",
        "eval_seed",
        "outcomes",
    }
    assert row["trials"] == 3 and row["scene"] == "gate" and row["time_s"] == pytest.approx(35.0)
    assert row["robot"] == "planar" and row["fell_rate"] == 0.0 and row["eval_seed"] == 1
    # per trial, batched from the result's tensors; the aggregates follow from them
    outcomes = row["outcomes"]
    assert set(outcomes) == {"collided", "arrived", "straightness", "time_s", "opposing_share"}
    assert outcomes["arrived"] == [False] * 3 and outcomes["time_s"] == [35.0] * 3
    assert "outcomes" not in result.row()  # the printed row stays short


def test_closest_approach_is_the_gap_beside_the_posts_of_a_team_in_line():
    # robots 0.31 m wide driving along y = 0 through a 1.5 m gate: 0.75 - 0.155 m from a post
    result = evaluate(forward, scene=_fixed_gate(0.0), trials=2, seed=0, clearance=True)
    assert result.closest_approach == pytest.approx(torch.full((2,), 0.595), abs=0.01)
    row = result.row()
    assert row["closest_approach"]["min_m"] == pytest.approx(0.595, abs=0.01)
    assert row["closest_approach"]["trials_under_10cm"] == 0
    assert result.outcomes()["closest_approach_m"] == pytest.approx([0.595] * 2, abs=0.01)


def test_closest_approach_of_a_colliding_team_is_contact():
    result = evaluate(forward, scene=_fixed_gate(math.pi / 2), trials=2, seed=0, clearance=True)
    assert result.collided.all()
    assert (result.closest_approach < 0.005).all()  # touching (or slightly inside) a post
    assert result.row()["closest_approach"]["trials_under_5cm"] == 2
    with pytest.raises(ValueError, match="clearance=True"):
        evaluate(still, trials=1, seed=0).approach_summary()


def test_bad_trials():
    with pytest.raises(ValueError, match="trials"):
        evaluate(still, trials=0)


def _is_png(path):
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 2000


def test_figures_are_written(tmp_path):
    result = evaluate(forward, scene=_fixed_gate(0.0), trials=2, seed=0)
    assert _is_png(plot_trajectories(result, tmp_path / "paths.png"))
    forest = evaluate(still, scene="forest", trials=2, seed=0)
    assert forest.obstacle_layout.shape == (2, 6, 2)
    assert _is_png(plot_trajectories(forest, tmp_path / "forest.png"))
    curves = {
        "a": {"frames": [0, 10, 20], "reward": [0, 1, 2], "cost": [3, 2, 1]},
        "b": {"frames": [0, 10, 20], "reward": [0, 2, 1], "cost": [1, 1, 1]},
    }
    assert _is_png(plot_training_curves(curves, tmp_path / "curves.png"))
    history = {
        "frames": [0, 10],
        "shares": [[0.5, 0.5], [0.7, 0.3]],
        "lambdas": [[0.0, 0.0], [0.1, 0.2]],
    }
    assert _is_png(plot_allocation(history, tmp_path / "alloc.png"))
