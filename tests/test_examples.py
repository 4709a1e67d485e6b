"""Each example in examples/ runs in its smoke mode and does what its docstring says."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_collab.envs import make_env
from torchrl_collab.modules import make_agent_actors

TABLE_KEYS = {"scene", "trials", "collision_rate", "arrival_rate", "straightness", "time_s"}


def test_compose_recipe(tmp_path, load_example, read_json):
    result, history = load_example("compose_recipe").main(["--smoke", "--run-dir", str(tmp_path)])
    assert len(history) == 2
    for row in history:  # the fixed 0.8 / 0.2 split of d, whatever its sign
        assert row["share/0"] == pytest.approx(0.8) and row["share/1"] == pytest.approx(0.2)
        assert row["budget/0"] + row["budget/1"] == pytest.approx(row["d"], abs=1e-5)
        assert row["budget/0"] == pytest.approx(0.8 * row["d"], abs=1e-5)
        for i in range(2):
            lam = row[f"agents/lagrange_multiplier/{i}"]
            assert math.isfinite(lam) and lam >= 0
        assert math.isfinite(row["critic/loss_reward_critic"])
    # smoke episodes are 12 steps: some ended, so d = u - J_C uses the measured J_C
    assert history[-1]["d"] == pytest.approx(5.0 - history[-1]["J_C"])
    assert TABLE_KEYS <= set(read_json(tmp_path / "eval.json"))
    assert result.trials == 2
    assert (tmp_path / "logs" / "compose_recipe" / "scalars" / "d.csv").is_file()
    # the checkpoint restores into a freshly built policy
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    policy = make_agent_actors(make_env("gate", num_envs=1, num_threads=1), num_cells=[32, 32])
    policy.load_state_dict(saved["policy"])


def test_spacing_cost_transform_matches_the_stretch_and_sums_per_episode(load_example):
    extend = load_example("extend_loss")
    env = make_env("gate", num_envs=3, seed=0, max_steps=5, num_threads=1)
    anchors = torch.as_tensor(env.base_env.team.anchors())
    env.append_transform(
        extend.SpacingCost(torch.cdist(anchors, anchors), tolerance=0.002, weight=2.0)
    )
    check_env_specs(env)  # the transform's specs match what it writes
    td = env.rollout(12, break_when_any_done=False)  # episodes of 5 steps, then resets
    nxt = td["next"]
    position = nxt["agents", "position"]
    stretch = ((position[..., 0, :] - position[..., 1, :]).norm(dim=-1) - 1.2).abs()
    term = 2.0 * (stretch > 0.002).float().unsqueeze(-1)
    torch.testing.assert_close(nxt["cost_terms", "spacing"], term)
    torch.testing.assert_close(
        nxt["agents", "cost_spacing"], term.unsqueeze(-2).expand(3, 12, 2, 1)
    )
    assert term.sum() > 0  # the tolerance is tight enough to be hit
    # the episode sum restarts after each episode end (steps 0-4, 5-9, 10-11)
    expected = torch.cat([term[:, a:b].cumsum(1) for a, b in ((0, 5), (5, 10), (10, 12))], 1)
    torch.testing.assert_close(nxt["episode", "cost_spacing"], expected)
    # the paper's cost is untouched by the new one
    paper = nxt["cost_terms", "collision"] + nxt["cost_terms", "opposing_command"]
    torch.testing.assert_close(nxt["agents", "cost"][..., 0, :], paper)


def test_extend_loss(tmp_path, load_example, read_json):
    # an unreachable spacing limit and a slack paper limit: only the spacing multipliers rise
    argv = ["--smoke", "--run-dir", str(tmp_path), "--spacing-limit", "-50", "--cost-limit", "1000"]
    result, history = load_example("extend_loss").main(argv)
    last = history[-1]
    for i in range(2):
        assert last[f"agents/lagrange_multiplier_spacing/{i}"] > 0
        assert last[f"agents/lagrange_multiplier/{i}"] == 0
    for row in history:  # each constraint's budgets sum to its own d
        for name, suffix in (("cost", ""), ("spacing", "_spacing")):
            total = row[f"agents/budget{suffix}/0"] + row[f"agents/budget{suffix}/1"]
            assert total == pytest.approx(row[f"d/{name}"], rel=1e-5)
            horizon = row["budget_horizon"]
            assert 1 <= horizon <= 100
            assert row[f"agents/budget_per_step{suffix}/0"] == pytest.approx(
                row[f"agents/budget{suffix}/0"] / horizon, rel=1e-4
            )
        assert math.isfinite(row["critic/loss_cost_spacing_critic"])
    assert last["J/spacing"] >= 0 and last["d/spacing"] == pytest.approx(-50 - last["J/spacing"])
    assert len(read_json(tmp_path / "history.json")) == len(history)
    assert TABLE_KEYS <= set(read_json(tmp_path / "eval.json"))


def test_three_robots(tmp_path, load_example, read_json):
    result, trainer = load_example("three_robots").main(["--smoke", "--run-dir", str(tmp_path)])
    assert trainer.policy.n_agents == 3 and len(trainer.update.losses) == 3
    assert len(trainer.history) == 4
    for row in trainer.history:  # three budgets on the simplex of d
        shares = [row[f"share/{i}"] for i in range(3)]
        budgets = [row[f"budget/{i}"] for i in range(3)]
        assert sum(shares) == pytest.approx(1.0) and min(shares) >= 0.1 - 1e-9
        assert sum(budgets) == pytest.approx(row["d"], abs=1e-4)
        assert all(row[f"agents/lagrange_multiplier/{i}"] >= 0 for i in range(3))
    # three iterations with finished episodes were observed, so the last round used the GP
    assert trainer.allocator.diagnostics()["observations"] == 3
    assert trainer.allocator.last_reason == "gp"
    assert result.robot_paths.shape[-2] == 3
    assert read_json(tmp_path / "eval.json")["trials"] == 2
    assert (tmp_path / "checkpoint.pt").is_file() and (tmp_path / "config.json").is_file()


def test_collision_penalty_becomes_a_cost(load_example):
    other = load_example("other_env")
    transform = other.CollisionPenaltyAsCost("agents")
    reward = torch.tensor([[0.5], [0.5]]).expand(2, 2, 1).clone()
    penalty = torch.tensor([[-2.0], [0.0]]).expand(2, 2, 1).clone()  # env 0: two contacts
    root = transform._reset(TensorDict(), TensorDict({"agents": TensorDict({}, [2, 2])}, [2]))
    nxt = TensorDict(
        {("agents", "reward"): reward, ("agents", "info", "collision_rew"): penalty}, [2]
    )
    nxt = transform._step(root, nxt)
    torch.testing.assert_close(nxt["agents", "cost"], -penalty)  # a cost, >= 0
    torch.testing.assert_close(nxt["agents", "reward"], reward - penalty)  # no longer a penalty
    again = transform._step(nxt, nxt.clone())
    torch.testing.assert_close(
        again["agents", "episode_cost"], torch.tensor([[4.0], [0.0]]).expand(2, 2, 1)
    )


def test_joint_passage_counts_the_contacts_vmas_counts(load_example):
    vmas = pytest.importorskip("vmas", reason="the VMAS example needs `pip install vmas`")
    from vmas.scenarios import joint_passage

    other = load_example("other_env")
    n, g = 1024, torch.Generator().manual_seed(0)

    def uniform(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand(*shape, generator=g)

    # states across the wall's boxes, its gap and the arena's edges (the entities placed
    # independently: the count reads positions only)
    state = {
        "agent_0": torch.stack([uniform(-1.05, 1.05, n), uniform(-0.3, 0.3, n)], -1),
        "agent_1": torch.stack([uniform(-0.3, 0.3, n), uniform(-1.05, 1.05, n)], -1),
        "mass": torch.stack([uniform(-0.3, 0.3, n), uniform(-0.2, 0.2, n)], -1),
        "rod": torch.stack([uniform(-0.4, 0.4, n), uniform(-0.3, 0.3, n)], -1),
        "rod_angle": uniform(-3.2, 3.2, n, 1),
    }
    rewards, penalties = [], []
    for scenario in (joint_passage.Scenario(), other.JointPassage()):
        env = vmas.make_env(scenario, num_envs=n, seed=0, collision_reward=-1.0)
        env.step([torch.zeros(n, 2), torch.zeros(n, 2)])  # the energy term reads an action
        scenario.world.agents[0].set_pos(state["agent_0"], batch_index=None)
        scenario.world.agents[1].set_pos(state["agent_1"], batch_index=None)
        scenario.mass.set_pos(state["mass"], batch_index=None)
        scenario.joint.landmark.set_pos(state["rod"], batch_index=None)
        scenario.joint.landmark.set_rot(state["rod_angle"], batch_index=None)
        rewards.append(scenario.reward(scenario.world.agents[0]).clone())
        penalties.append(scenario.collision_rew.clone())
    kinds = scenario.contacts()  # the batched count, by kind of contact
    assert set(kinds) == {"sphere_box", "sphere_arena_wall", "rod_box"}
    assert all((v > 0).any() for v in kinds.values())  # the states reach every kind
    torch.testing.assert_close(sum(kinds.values()).float(), -penalties[1])
    vmas_penalty, batched_penalty = penalties
    assert (vmas_penalty < -1).float().mean() > 0.3  # many states touch several obstacles
    torch.testing.assert_close(batched_penalty, vmas_penalty, rtol=0, atol=0)
    torch.testing.assert_close(rewards[1], rewards[0], rtol=0, atol=0)  # shaping untouched


def test_joint_passage_starts_on_the_passage(load_example):
    vmas = pytest.importorskip("vmas", reason="the VMAS example needs `pip install vmas`")
    other = load_example("other_env")
    n = 256
    scenario = other.JointPassage()
    vmas.make_env(scenario, num_envs=n, seed=0, near_gap_fraction=1.0, near_gap_depth=0.2)
    a, b = (agent.state.pos for agent in scenario.world.agents)
    gap = scenario.non_collide_passages[0].state.pos
    rod = scenario.joint.landmark.state
    half = scenario.joint_length / 2
    # the rod upright within 0.1 rad, its centre on the gap's axis within 0.02 m
    upright = (b - a)[:, 1].abs() / (2 * half)
    assert bool((upright >= math.cos(0.1) - 1e-5).all())
    assert bool(((rod.pos[:, 0] - gap[:, 0]).abs() <= 0.02 + 1e-6).all())
    top = torch.maximum(a[:, 1], b[:, 1])
    low = -(scenario.passage_width / 2 + 2 * scenario.agent_radius + 0.2)
    assert bool((top >= low - 1e-5).all())
    # never passed yet (both agents above passage_width / 2), and some starts inside the gap
    bottom = torch.minimum(a[:, 1], b[:, 1])
    assert bool((bottom <= scenario.passage_width / 2 - 0.05 + 1e-5).all())
    assert bool((top > -scenario.passage_width / 2).any())
    # the package rides 0.75 of the half-length towards agent 1
    mass = (a + b) / 2 + scenario.mass_position * (b - a) / 2
    torch.testing.assert_close(scenario.mass.state.pos, mass)
    # the shaping is re-based at the new start: the distance to the gap, as VMAS defines it
    to_gap = torch.linalg.vector_norm(rod.pos - gap, dim=1) * scenario.pos_shaping_factor
    torch.testing.assert_close(scenario.joint.pos_shaping_pre.view(-1), to_gap)
    # no start: VMAS's own draw, the team below the wall
    plain = other.JointPassage()
    vmas.make_env(plain, num_envs=n, seed=0)
    ys = torch.stack([agent.state.pos[:, 1] for agent in plain.world.agents])
    assert bool((ys < -plain.passage_width / 2).all())
    for bad in (dict(near_gap_fraction=1.5), dict(near_gap_depth=-0.1)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            vmas.make_env(other.JointPassage(), num_envs=2, seed=0, **bad)


def test_other_env_vmas(tmp_path, load_example, read_json):
    pytest.importorskip("vmas", reason="the VMAS example needs `pip install vmas`")
    result, history = load_example("other_env").main(["--smoke", "--run-dir", str(tmp_path)])
    assert {"passed_rate", "collision_rate", "episode_reward", "episode_cost"} <= set(
        read_json(tmp_path / "eval.json")
    )
    assert 0 <= result["collision_rate"] <= 100 and result["episode_cost"] >= 0
    for row in history:
        assert row["agents/budget/0"] + row["agents/budget/1"] == pytest.approx(row["d"])
        assert all(row[f"agents/lagrange_multiplier/{i}"] >= 0 for i in range(2))
        assert math.isfinite(row["critic/loss_cost_critic"])
        assert row["order/0"] in (0, 1)
    assert history[-1]["J_C"] is not None  # smoke episodes (6 steps) ended
    assert (tmp_path / "constraint.png").is_file()  # J_C against u over training


def test_other_env_defaults_and_constraint_table(load_example):
    other = load_example("other_env")
    args = other.parse_args([])
    # the recipes' alpha and cap; one whole episode per batch, so J_C is measured every iteration
    assert (args.lagrangian_lr, args.lagrangian_max) == (3.0, 100.0)
    assert args.rollout_steps == args.max_steps
    history = [
        {"frames": 10, "lambda_at_cap": 0.0},  # no episode ended: no row
        {
            "frames": 20,
            "episode/reward": 1.0,
            "episode/cost": 9.0,
            "agents/lagrange_multiplier/0": 0.5,
            "agents/lagrange_multiplier/1": 0.25,
        },
        {
            "frames": 30,
            "episode/reward": 2.0,
            "episode/cost": 1.5,
            "agents/lagrange_multiplier/0": 1.0,
            "agents/lagrange_multiplier/1": 0.75,
        },
    ]
    rows = other.constraint_rows(history, n_agents=2)
    assert [r["J_C"] for r in rows] == [9.0, 1.5] and rows[1]["lambdas"] == [1.0, 0.75]
    lines = other.constraint_table(history, cost_limit=2.0, n_agents=2).splitlines()
    assert [line.split()[4] for line in lines[1:]] == ["n", "y"]  # J_C <= u?
    with pytest.raises(SystemExit):
        other.parse_args(["--num-threads", "0"])
