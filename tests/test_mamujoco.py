"""Multi-Agent MuJoCo (the ``mamujoco`` extra): the env's keys and specs, its bad input, the
HARL benchmark in smoke mode.

The tests that step MaMuJoCo are skipped, with the install command as the reason, when
gymnasium-robotics is absent; it is in the ``test`` extra, so CI runs them.
"""

import importlib.util
import sys

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_collab.envs.mamujoco import (
    MAMUJOCO_INSTALL,
    MAMUJOCO_PARTITIONS,
    check_mamujoco_task,
    make_mamujoco_env,
)

HAS_MAMUJOCO = importlib.util.find_spec("gymnasium_robotics") is not None
needs_mamujoco = pytest.mark.skipif(
    not HAS_MAMUJOCO, reason=f"needs the mamujoco extra: {MAMUJOCO_INSTALL}"
)


@pytest.fixture(scope="module")
def benchmark(load_benchmark):
    return load_benchmark("mamujoco_harl")


def test_unknown_scenario_or_partition_lists_the_valid_ones():
    with pytest.raises(ValueError, match=r"scenario must be one of \['Ant', .*'HalfCheetah'"):
        check_mamujoco_task("Cheetah", "2x3")
    with pytest.raises(ValueError, match=r"agent_conf '2x4'.*'HalfCheetah'.*\['2x3', '6x1'\]"):
        check_mamujoco_task("HalfCheetah", "2x4")
    with pytest.raises(ValueError, match=r"partitions are \['2x4', '2x4d', '4x2'\]"):
        make_mamujoco_env("Ant", "3x3")
    with pytest.raises(ValueError, match="backend must be one of"):
        make_mamujoco_env("Hopper", "3x1", backend="gpu")
    with pytest.raises(ValueError, match="observation must be one of"):
        make_mamujoco_env("Hopper", "3x1", observation="pixels")
    with pytest.raises(ValueError, match="num_envs must be an int >= 1"):
        make_mamujoco_env("Hopper", "3x1", num_envs=0)
    assert all(MAMUJOCO_PARTITIONS[s] for s in MAMUJOCO_PARTITIONS)


def test_missing_extra_gives_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium_robotics", None)  # import fails
    with pytest.raises(ImportError, match=r"pip install \"torchrl-collab\[mamujoco\]\""):
        make_mamujoco_env("HalfCheetah", "2x3")


def test_benchmark_task_argument_lists_the_tasks(benchmark, capsys):
    with pytest.raises(SystemExit):
        benchmark.parse_args(["--tasks", "HalfCheetah"])
    assert "HalfCheetah:2x3, HalfCheetah:6x1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        benchmark.parse_args(["--tasks", "Hopper:2x1"])
    assert "its partitions are ['3x1']" in capsys.readouterr().err


def test_harl_reference_interpolates_between_the_points_read_off_the_figure(benchmark):
    curve = benchmark.HARL_CURVES["HalfCheetah:2x3"]["happo"]
    assert benchmark.harl_reference("HalfCheetah:2x3", "happo", 200_000) == curve[200_000][0]
    mid = benchmark.harl_reference("HalfCheetah:2x3", "happo", 250_000)
    assert mid == pytest.approx((curve[200_000][0] + curve[300_000][0]) / 2)
    low, high = benchmark.harl_band("HalfCheetah:2x3", "happo", 250_000)
    assert low == pytest.approx((curve[200_000][1] + curve[300_000][1]) / 2)
    assert low < mid < high
    assert benchmark.harl_reference("HalfCheetah:2x3", "happo", 10_000_000) is None
    assert benchmark.harl_reference("Walker2d:2x3", "happo", 200_000) is None
    assert benchmark.harl_reference("Hopper:3x1", "mappo", 200_000) is None  # before its first
    assert benchmark.harl_nearest("Hopper:3x1", "mappo", 200_000) == (400_000, 440.0)
    for task in benchmark.HARL_CURVES.values():  # every point: its line inside its band
        for points in task.values():
            assert all(lo <= line <= hi for line, lo, hi in points.values())


@needs_mamujoco
@pytest.mark.parametrize("backend", ["pettingzoo", "batched"])
def test_env_keys_and_specs(backend):
    env = make_mamujoco_env("HalfCheetah", "2x3", num_envs=2, seed=0, backend=backend)
    check_env_specs(env)
    obs = env.observation_spec["agents", "observation"]
    assert obs.shape[:2] == (2, 2) and obs.dtype == torch.float32  # [envs, agents, obs]
    assert env.action_spec["agents", "action"].shape == (2, 2, 3)  # three joints each
    assert env.observation_spec["state"].shape == (2, 17)
    rollout = env.rollout(4)
    reward = rollout["next", "agents", "reward"]
    assert reward.shape == (2, 4, 2, 1)
    torch.testing.assert_close(reward[..., 0, :], reward[..., 1, :])  # the team reward
    torch.testing.assert_close(
        rollout["next", "agents", "episode_reward"][:, -1], reward.sum(1)
    )  # RewardSum
    if backend == "pettingzoo":  # ConsistentInfo: the step's infos, kept
        assert "x_velocity" in rollout["next", "agents", "info"].keys()


@needs_mamujoco
def test_torchrl_wrapper_needs_consistent_infos():
    # The upstream failure ConsistentInfo works around: reset infos lack the step's keys.
    from gymnasium_robotics import mamujoco_v1
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    raw = mamujoco_v1.parallel_env("HalfCheetah", "2x3")
    env = PettingZooWrapper(raw, return_state=True, categorical_actions=False)
    with pytest.raises(TypeError):
        env.rollout(2)


@needs_mamujoco
def test_batched_env_steps_as_mamujoco_does():
    from gymnasium_robotics import mamujoco_v1

    env = make_mamujoco_env("Hopper", "3x1", num_envs=1, seed=3, backend="batched")
    raw = mamujoco_v1.parallel_env("Hopper", "3x1")
    obs, _ = raw.reset(seed=3)
    td = env.reset()
    agents = raw.possible_agents
    for _ in range(3):
        action = np.random.default_rng(0).uniform(-1, 1, (3, 1)).astype(np.float32)
        td["agents", "action"] = torch.from_numpy(action)[None]
        td = env.step(td)
        obs, rew, *_ = raw.step({a: action[k] for k, a in enumerate(agents)})
        nxt = td["next"]
        for k, a in enumerate(agents):  # local observations, zero-padded to the largest
            d = obs[a].shape[0]
            np.testing.assert_allclose(nxt["agents", "observation"][0, k, :d], obs[a], rtol=1e-5)
            assert (nxt["agents", "observation"][0, k, d:] == 0).all()
        np.testing.assert_allclose(nxt["agents", "reward"][0, :, 0], [rew[a] for a in agents])
        np.testing.assert_allclose(nxt["state"][0], raw.state(), rtol=1e-5)
        td = env.step_mdp(td)


@needs_mamujoco
def test_batched_env_matches_mamujoco_through_falls_and_resets():
    """Step for step with gymnasium-robotics' own envs, across Hopper's falls (terminations)
    and the automatic resets after them: the same states, rewards and end flags."""
    from gymnasium_robotics import mamujoco_v1

    n = 2
    env = make_mamujoco_env("Hopper", "3x1", num_envs=n, seed=3, backend="batched")
    raws = [mamujoco_v1.parallel_env("Hopper", "3x1") for _ in range(n)]
    for i, raw in enumerate(raws):
        raw.reset(seed=3 + i)
    agents = raws[0].possible_agents
    td = env.reset()
    rng = np.random.default_rng(0)
    falls = 0
    for _ in range(200):
        action = rng.uniform(-1, 1, (n, 3, 1)).astype(np.float32)
        td["agents", "action"] = torch.from_numpy(action)
        out, td = env.step_and_maybe_reset(td)
        for i, raw in enumerate(raws):
            _, rew, term, trunc, _ = raw.step({a: action[i, k] for k, a in enumerate(agents)})
            nxt = out["next"][i]
            np.testing.assert_allclose(nxt["state"], raw.state(), rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(nxt["agents", "reward"][:, 0], [rew[a] for a in agents])
            assert bool(nxt["terminated"]) == any(term.values())
            assert bool(nxt["truncated"]) == (any(trunc.values()) and not any(term.values()))
            if any(term.values()) or any(trunc.values()):
                falls += bool(nxt["terminated"])
                raw.reset()  # the env reset env i from its own RNG; so does this one
                np.testing.assert_allclose(td["state"][i], raw.state(), rtol=1e-5, atol=1e-6)
    assert falls >= 5  # random actions topple the hopper within tens of steps


@needs_mamujoco
def test_batched_env_time_limit_is_a_truncation():
    env = make_mamujoco_env(
        "HalfCheetah", "2x3", num_envs=2, seed=0, backend="batched", max_episode_steps=3
    )
    rollout = env.rollout(3, break_when_any_done=False)
    assert not rollout["next", "terminated"].any()
    assert (
        rollout["next", "truncated"][:, -1].all() and not rollout["next", "truncated"][:, 0].any()
    )


@needs_mamujoco
def test_state_observation_is_state_and_one_hot():
    env = make_mamujoco_env(
        "Hopper", "3x1", num_envs=2, seed=0, observation="state", backend="batched"
    )
    check_env_specs(env)
    td = env.reset()
    obs = td["agents", "observation"]  # [2, 3, 11 + 3]
    assert obs.shape == (2, 3, 14)
    torch.testing.assert_close(obs[..., :11], td["state"].unsqueeze(1).expand(2, 3, 11))
    torch.testing.assert_close(obs[0, :, 11:], torch.eye(3))


@needs_mamujoco
def test_benchmark_smoke(benchmark, tmp_path):
    rows = benchmark.main(["--smoke", "--tasks", "Hopper:3x1", "--out", str(tmp_path / "r.json")])
    assert [r["method"] for r in rows] == ["happo", "mappo"]
    for row in rows:
        assert row["steps"] == 40 and np.isfinite(row["eval_return"])
        assert row["hyperparameters"] == benchmark.HARL_TUNED["Hopper:3x1"]
    assert (tmp_path / "r.json").is_file()


@needs_mamujoco
@pytest.mark.parametrize("method", ["happo", "mappo"])
def test_benchmark_actors_use_harls_bounded_std(benchmark, method):
    env = make_mamujoco_env(
        "Hopper", "3x1", num_envs=2, seed=0, backend="batched", observation="state"
    )
    tuned = benchmark.HARL_TUNED["Hopper:3x1"]
    harl_init = 0.5 * torch.sigmoid(torch.tensor(1.0)).item()  # HARL: sigmoid(1) * 0.5
    for std, first, bound in (("harl", harl_init, 0.5), ("free", 0.5, None)):
        policy, _ = benchmark.build(method, env, tuned, seed=0, std=std)
        heads = [m for m in policy.modules() if hasattr(m, "state_independent_scale")]
        assert len(heads) == (3 if method == "happo" else 1)  # one actor per agent, or shared
        for head in heads:
            scale = head(torch.zeros(1))[1]
            torch.testing.assert_close(scale, torch.full_like(scale, first))
            if bound is not None:  # the parameter pushed far up saturates at the bound
                with torch.no_grad():
                    head.state_independent_scale.fill_(30.0)
                assert 0.4999 < head(torch.zeros(1))[1].item() <= bound


@needs_mamujoco
def test_benchmark_value_clip_reaches_both_critics(benchmark):
    env = make_mamujoco_env(
        "Hopper", "3x1", num_envs=2, seed=0, backend="batched", observation="state"
    )
    tuned = benchmark.HARL_TUNED["Hopper:3x1"]  # HARL clips the value with clip_param 0.05

    def radius(method, value_clip):
        _, update = benchmark.build(method, env, tuned, seed=0, value_clip=value_clip)
        clip = update.clip_value if method == "happo" else update.loss.clip_value
        return None if clip is None else pytest.approx(float(clip))

    assert radius("happo", "harl") == tuned["clip"] and radius("mappo", "harl") == tuned["clip"]
    assert radius("happo", "library") == 0.2 and radius("mappo", "library") is None
