"""The forest's scripted expert, DAgger on its actions, and the Trainer's imitation stage."""

import json
import math

import pytest
import torch

from torchrl_collab.envs import make_env
from torchrl_collab.evaluation import evaluate
from torchrl_collab.experts import ForestPathExpert
from torchrl_collab.modules import make_agent_actors
from torchrl_collab.training import TrainConfig, build_env
from torchrl_collab.training.imitation import dagger, imitation_loss


def test_the_expert_passes_unseen_forest_layouts_without_a_contact():
    result = evaluate(
        None,
        scene="forest",
        trials=24,
        seed=12345,
        make_policy=ForestPathExpert,
        env_kwargs={"range_rays": 0, "num_threads": 1},
    )
    assert result.collision_rate == 0.0 and result.arrival_rate == 100.0
    with pytest.raises(ValueError, match="give a policy or make_policy"):
        evaluate(None, scene="forest", trials=1)


def test_the_expert_needs_the_forest():
    with pytest.raises(ValueError, match="ForestPathExpert needs the forest"):
        ForestPathExpert(make_env("gate", num_envs=1))
    with pytest.raises(ValueError, match="speed must be > 0"):
        ForestPathExpert(make_env("forest", num_envs=1, range_rays=0), speed=0.0)


def test_the_loss_is_in_units_of_the_bounds_and_clips_the_labels():
    high = torch.tensor([1.0, 0.5, 1.5])
    action = torch.tensor([[1.0, 0.5, 1.5]])
    assert float(imitation_loss(action, torch.tensor([[9.0, 9.0, 9.0]]), high)) == 0.0
    assert float(imitation_loss(-action, action, high)) == pytest.approx(4.0)


def test_dagger_fits_the_actors_to_the_expert_on_the_states_they_visit():
    env = make_env("gate", num_envs=16, seed=0, num_threads=1)
    policy = make_agent_actors(env)
    target = torch.tensor([0.6, -0.2, 0.4])

    def expert(td):  # a constant command, whatever the state
        return td.set(("agents", "action"), target.expand(*td.batch_size, 2, 3).clone())

    records = dagger(policy, env, expert, iterations=3, steps=12, epochs=30, batch_size=64)
    assert [r["beta"] for r in records] == [1.0, 0.5, 0.25]
    assert [r["samples"] for r in records] == [192, 384, 576]
    assert records[-1]["loss"] < records[0]["loss"]
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = policy(env.reset())["agents", "action"]
    assert float((action - target).abs().max()) < 0.1
    with pytest.raises(ValueError, match="iterations and steps must be >= 1"):
        dagger(policy, env, expert, iterations=0)
    with pytest.raises(ValueError, match="beta must be in"):
        dagger(policy, env, expert, beta=1.5)


def test_the_trainer_imitates_before_it_reinforces(tmp_path):
    from torchrl_collab.training import Trainer, build_policy_and_update

    config = TrainConfig(
        scene="forest",
        imitation_iterations=1,
        num_envs=4,
        rollout_steps=5,
        total_frames=20,
        eval_trials=2,
        run_dir=str(tmp_path / "run"),
        num_threads=1,
        progress=False,
        logger="none",
    )
    env = build_env(config)
    policy, update = build_policy_and_update(config, env)
    before = [p.detach().clone() for p in policy.parameters()]
    trainer = Trainer(config, env, policy, update)
    records = json.loads((tmp_path / "run" / "imitation.json").read_text())
    assert len(records) == 1 and records[0]["samples"] == 4 * 200
    assert any(not torch.equal(a, b) for a, b in zip(before, policy.parameters(), strict=True))
    assert trainer.elapsed > 0 and math.isfinite(records[0]["loss"])
    with pytest.raises(ValueError, match="--imitation-iterations learns from the forest"):
        TrainConfig(scene="gate", imitation_iterations=2)


def test_the_imitation_benchmark_runs_the_stage_and_evaluates_the_student(tmp_path, load_benchmark):
    out = load_benchmark("forest_imitation").main(
        [
            "--trials",
            "2",
            "--imitation-iterations",
            "1",
            "--num-envs",
            "3",
            "--num-threads",
            "1",
            "--waypoints",
            "--waypoint-planner",
            "paths",
            "--json",
            str(tmp_path / "row.json"),
        ]
    )
    saved = json.loads((tmp_path / "row.json").read_text())
    assert saved["imitation"][0]["samples"] == 3 * 200 and saved["trials"] == 2
    assert out["config"]["waypoint_planner"] == "paths" and 0 <= saved["collision_rate"] <= 100
