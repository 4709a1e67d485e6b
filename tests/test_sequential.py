"""SequentialHAPPOUpdate: factor, isolation of the others, order, budgets, numerics, layouts."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_collab.modules import AgentView, MultiAgentPolicy, make_actor, make_critic
from torchrl_collab.objectives import (
    MAPPOUpdate,
    SequentialHAPPOUpdate,
    effective_horizon,
    make_mappo_modules,
)
from torchrl_collab.objectives.synthetic import synthetic_team_batch
from torchrl_collab.training import flatten_diagnostics

OBS, STATE, ACT = 5, 6, 3


def team(n_agents=2, seed=0):
    torch.manual_seed(seed)
    policy = MultiAgentPolicy(
        [make_actor(OBS, ACT, num_cells=[16]) for _ in range(n_agents)],
        [AgentView("agents", i) for i in range(n_agents)],
    )
    return (
        policy,
        make_critic(state_dim=STATE, num_cells=[16]),
        make_critic(state_dim=STATE, value_key="cost_value", num_cells=[16]),
    )


def collect(policy, n_agents=2, B=6, T=10, seed=0):
    batch = synthetic_team_batch(
        B,
        T,
        n_agents=n_agents,
        observation_dim=OBS,
        state_dim=STATE,
        termination_prob=0.05,
        seed=seed,
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        return policy(batch)


def snapshot(module):
    return [p.detach().clone() for p in module.parameters()]


def same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


class RecordingUpdate(SequentialHAPPOUpdate):
    """Records what each agent's step sees, and every actor's parameters around it."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.records = []

    def _update_agent(self, agent, data, budget):
        record = {
            "agent": agent,
            "data": data,
            "factor": data["factor"].clone(),
            "factor_requires_grad": data["factor"].requires_grad,
            "old_log_prob": data["action_log_prob"].clone(),
            "before": [snapshot(a) for a in self.policy.actors],
        }
        row = super()._update_agent(agent, data, budget)
        record["after"] = [snapshot(a) for a in self.policy.actors]
        self.records.append(record)
        return row


def test_factor_first_is_one_then_product_of_earlier_ratios_and_others_bit_identical():
    n = 3
    policy, rc, cc = team(n)
    update = RecordingUpdate(policy, rc, cc, seed=1)
    batch = collect(policy, n)
    for _ in range(2):
        update.records.clear()
        diag = update(batch, budgets=torch.tensor([0.5, 0.3, 0.2]))
        assert [r["agent"] for r in update.records] == diag["order"].tolist()
        first, second, third = update.records
        assert torch.equal(first["factor"], torch.ones_like(first["factor"]))
        with torch.no_grad():
            ratios = [
                (update.log_prob(r["agent"], r["data"]) - r["old_log_prob"]).exp().unsqueeze(-1)
                for r in update.records
            ]
        torch.testing.assert_close(second["factor"], ratios[0])
        torch.testing.assert_close(third["factor"], ratios[0] * ratios[1])
        assert not (second["factor"] == 1).all()  # the first agent did move
        for record in update.records:
            assert not record["factor_requires_grad"]
            i = record["agent"]
            for j in range(n):
                if j == i:
                    assert not same(record["before"][j], record["after"][j])
                else:  # bit-identical, even with Adam's momentum from earlier iterations
                    assert same(record["before"][j], record["after"][j])
        # the log-prob recorded before each agent's update is its current one, not the rollout's
        with torch.no_grad():
            for record in update.records:
                assert torch.equal(record["old_log_prob"], record["data"]["action_log_prob"])
    rollout = batch["agents", "action_log_prob"][..., first["agent"]].reshape(-1)
    assert not torch.allclose(first["old_log_prob"], rollout)  # stale after iteration 1


def test_seeded_permutation_is_reproducible():
    orders = []
    for seed in (7, 7, 8):
        policy, rc, cc = team(3)
        update = SequentialHAPPOUpdate(policy, rc, cc, seed=seed, num_epochs=1, critic_epochs=1)
        batch = collect(policy, 3)
        orders.append(
            [tuple(update(batch, budgets=torch.ones(3))["order"].tolist()) for _ in range(6)]
        )
    assert orders[0] == orders[1]
    assert orders[0] != orders[2]
    assert all(sorted(o) == [0, 1, 2] for o in orders[0])


def test_multipliers_rise_over_budget_and_stay_zero_under():
    policy, rc, cc = team()
    batch = collect(policy)
    update = SequentialHAPPOUpdate(policy, rc, cc, seed=0, multiplier_lr=1.0)
    diag = update(batch, budgets=torch.tensor([-100.0, -50.0]))  # J_C far above u
    lam = diag["agents", "lagrange_multiplier"]
    assert (lam > 0).all()
    # per-step budgets: c_i / H with H the discounted length of the batch's mean episode
    length = batch.numel() / batch["next", "done"].sum().item()
    assert diag["budget_horizon"].item() == pytest.approx(effective_horizon(0.99, length))
    per_step = torch.tensor([-100.0, -50.0]) / effective_horizon(0.99, length)
    expected = (diag["agents", "cost_surrogate"] - per_step).clamp_min(0)
    torch.testing.assert_close(lam, expected)
    for _ in range(3):
        diag = update(batch, budgets=torch.tensor([1e4, 1e4]))  # far below: back to 0, not below
    assert (diag["agents", "lagrange_multiplier"] == 0).all()
    torch.testing.assert_close(
        diag["agents", "budget_per_step"],
        torch.tensor([1e4, 1e4]) / effective_horizon(0.99, length),
    )


def test_budgets_agents_and_hyperparameters_are_validated():
    policy, rc, cc = team()
    update = SequentialHAPPOUpdate(policy, rc, cc, seed=0)
    batch = collect(policy)
    with pytest.raises(ValueError, match=r"budgets must have shape \[n_agents\] = \[2\]"):
        update(batch, budgets=torch.ones(3))
    with pytest.raises(ValueError, match="needs budgets"):
        update(batch)
    with pytest.raises(ValueError, match="finite"):
        update(batch, budgets=torch.tensor([1.0, float("inf")]))
    with pytest.raises(ValueError, match="3 agents"):
        update(
            collect(
                MultiAgentPolicy(
                    [make_actor(OBS, ACT) for _ in range(3)],
                    [AgentView("agents", i) for i in range(3)],
                ),
                3,
            ),
            budgets=torch.ones(2),
        )
    with pytest.raises(ValueError, match="non-empty"):
        update(batch[:, :0], budgets=torch.ones(2))
    with pytest.raises(
        ValueError, match=r"num_minibatches \(100\) must be <= the number of samples"
    ):
        SequentialHAPPOUpdate(policy, rc, cc, num_minibatches=100, critic_minibatches=1)(
            batch, budgets=torch.ones(2)
        )
    for kwargs, name in [
        ({"lr": -1e-3}, "lr"),
        ({"critic_lr": 0.0}, "critic_lr"),
        ({"num_epochs": 0}, "num_epochs"),
        ({"gamma": 1.5}, "gamma"),
        ({"multiplier_lr": -1.0}, "multiplier_lr"),
        ({"max_grad_norm": -1.0}, "max_grad_norm"),
    ]:
        with pytest.raises(ValueError, match=name):
            SequentialHAPPOUpdate(policy, rc, cc, **kwargs)
    with pytest.raises(ValueError, match="cost_critic"):
        SequentialHAPPOUpdate(policy, rc, None, lagrangian=True)


def test_non_finite_loss_is_skipped_and_parameters_stay_finite():
    policy, rc, cc = team()
    batch = collect(policy)
    batch["next", "agents", "reward"] = batch["next", "agents", "reward"].clone()
    batch["next", "agents", "reward"][0, 3] = float("nan")
    update = SequentialHAPPOUpdate(policy, rc, cc, seed=0)
    before = snapshot(update)
    diag = update(batch, budgets=torch.ones(2))
    assert diag["agents", "skipped_steps"].tolist() == [5.0, 5.0]  # every actor step had a NaN loss
    assert (
        diag["critic", "skipped_steps"].item() == 5
    )  # the reward critic's; the cost critic trained
    assert diag["skipped_steps"].item() == 15
    for p in update.parameters():
        assert torch.isfinite(p).all()
    assert same(snapshot(policy), before[: len(snapshot(policy))])
    assert torch.isfinite(update.estimator.reward_value_norm.running_mean).all()
    assert torch.isfinite(diag["agents", "lagrange_multiplier"]).all()


def test_masked_batches_give_no_nan():
    policy, rc, cc = team()
    batch = collect(policy)
    update = SequentialHAPPOUpdate(policy, rc, cc, seed=0, num_minibatches=2, critic_minibatches=2)
    batch["collector", "mask"] = torch.rand(6, 10) < 0.5
    diag = update(batch, budgets=torch.ones(2))
    for name, value in flatten_diagnostics(diag).items():
        assert value == value, name  # not NaN
    before = snapshot(policy)
    batch["collector", "mask"] = torch.zeros(6, 10, dtype=torch.bool)
    diag = update(batch, budgets=torch.ones(2))
    assert diag["agents", "empty_steps"].tolist() == [10.0, 10.0]
    assert same(snapshot(policy), before)
    for name, value in flatten_diagnostics(diag).items():
        assert value == value, name


def test_heterogeneous_agents_in_their_own_groups():
    torch.manual_seed(0)
    sizes = {"robot_a": (4, 2), "robot_b": (7, 3)}
    policy = MultiAgentPolicy(
        [make_actor(o, a, num_cells=[16]) for o, a in sizes.values()], [AgentView(g) for g in sizes]
    )
    batch = synthetic_team_batch(6, 10, n_agents=2, observation_dim=1, state_dim=STATE)
    for group, (obs, _) in sizes.items():
        batch[group] = TensorDict({"observation": torch.randn(6, 10, obs)}, [6, 10])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        policy(batch)
    assert batch["robot_a", "action"].shape == (6, 10, 2) and batch["robot_b", "action"].shape == (
        6,
        10,
        3,
    )
    update = SequentialHAPPOUpdate(
        policy,
        make_critic(state_dim=STATE, num_cells=[16]),
        make_critic(state_dim=STATE, value_key="cost_value", num_cells=[16]),
        seed=0,
    )
    before = [snapshot(a) for a in policy.actors]
    diag = update(batch, budgets=torch.tensor([1.0, 1.0]))
    assert all(not same(b, snapshot(a)) for b, a in zip(before, policy.actors, strict=True))
    assert all(v == v for v in flatten_diagnostics(diag).values())


def test_penalty_happo_and_mappo_share_the_call_signature_and_layout():
    policy, rc, _ = team()
    batch = collect(policy)
    penalty = SequentialHAPPOUpdate(policy, rc, None, lagrangian=False, seed=0)
    d_happo = penalty(batch)
    assert ("agents", "lagrange_multiplier") not in d_happo.keys(True)

    specs = synthetic_team_batch(1, 1, n_agents=2, observation_dim=OBS, state_dim=STATE)[0, 0]
    from torchrl.data import Composite, Unbounded

    obs_spec = Composite(
        agents=Composite(observation=Unbounded((2, OBS)), shape=(2,)), state=Unbounded((STATE,))
    )
    act_spec = Composite(agents=Composite(action=Unbounded((2, ACT)), shape=(2,)))
    actor, critic = make_mappo_modules(
        observation_spec=obs_spec, action_spec=act_spec, num_cells=[16]
    )
    mappo = MAPPOUpdate(actor, critic, seed=0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        mbatch = actor(
            synthetic_team_batch(6, 10, n_agents=2, observation_dim=OBS, state_dim=STATE)
        )
    before = snapshot(actor)
    d_mappo = mappo(mbatch, budgets=torch.ones(2))  # budgets accepted, ignored
    assert not same(before, snapshot(actor))
    assert specs.batch_size == ()
    for key in (
        "order",
        ("agents", "loss_objective"),
        ("agents", "entropy"),
        ("agents", "clip_fraction"),
        ("critic", "loss_reward_critic"),
        ("critic", "explained_variance_reward"),
        "skipped_steps",
    ):
        assert key in d_happo.keys(True) and key in d_mappo.keys(True), key
        assert d_happo[key].shape == d_mappo[key].shape, key
    # the value clip reaches TorchRL's loss (unclipped by default, as TorchRL's)
    assert mappo.loss.clip_value is None
    clipped = MAPPOUpdate(actor, critic, seed=0, clip_value=0.05)
    assert float(clipped.loss.clip_value) == pytest.approx(0.05)
    clipped(mbatch.clone())
    with pytest.raises(ValueError, match="clip_value"):
        MAPPOUpdate(actor, critic, clip_value=-0.1)


def test_budget_horizon_episode_vs_discounted():
    policy, rc, cc = team()
    batch = collect(policy, T=12)
    done = torch.zeros(6, 12, 1, dtype=torch.bool)
    done[:, 3::4] = True  # every env ends an episode every 4 steps: L = 4
    batch["next", "done"] = done
    batch["next", "terminated"] = done.clone()
    budgets = torch.tensor([2.0, 1.0])
    diag = SequentialHAPPOUpdate(policy, rc, cc, seed=0)(batch, budgets=budgets)
    horizon = (1 - 0.99**4) / (1 - 0.99)  # L = 4 steps per episode
    assert diag["budget_horizon"].item() == pytest.approx(horizon)
    torch.testing.assert_close(diag["agents", "budget_per_step"], budgets / horizon)
    discounted = SequentialHAPPOUpdate(policy, rc, cc, seed=0, budget_horizon="discounted")
    diag = discounted(batch, budgets=budgets)
    torch.testing.assert_close(diag["agents", "budget_per_step"], budgets * (1 - 0.99))
    # no episode ended: the infinite-horizon conversion
    batch["next", "done"] = torch.zeros_like(done)
    batch["next", "terminated"] = torch.zeros_like(done)
    diag = SequentialHAPPOUpdate(policy, rc, cc, seed=0)(batch, budgets=budgets)
    assert diag["budget_horizon"].item() == pytest.approx(100.0)
    torch.testing.assert_close(diag["agents", "budget_per_step"], budgets * (1 - 0.99))
    with pytest.raises(ValueError, match="budget_horizon"):
        SequentialHAPPOUpdate(policy, rc, cc, budget_horizon="weekly")


def test_budget_horizon_reads_the_step_counter_when_episodes_outlast_the_batch():
    # Every env resets together and runs 200-step episodes, collected 100 steps at a time:
    # samples per episode end reads 100 (or nothing in the other batch); the step counter
    # (TorchRL's StepCounter writes it) reads the true length.
    policy, rc, cc = team()
    batch = collect(policy, T=12)
    done = torch.zeros(6, 12, 1, dtype=torch.bool)
    done[:, -1] = True  # one end per env, at the last step of the batch
    batch["next", "done"] = done
    batch["next", "terminated"] = torch.zeros_like(done)
    budgets = torch.tensor([2.0, 1.0])
    without = SequentialHAPPOUpdate(policy, rc, cc, seed=0)(batch.clone(), budgets=budgets)
    assert without["budget_horizon"].item() == pytest.approx(effective_horizon(0.99, 12))
    counts = torch.arange(189, 201).expand(6, 12).unsqueeze(-1)  # steps 189..200 of the episode
    batch["next", "step_count"] = counts.clone()
    with_counter = SequentialHAPPOUpdate(policy, rc, cc, seed=0)(batch, budgets=budgets)
    horizon = effective_horizon(0.99, 200)
    assert with_counter["budget_horizon"].item() == pytest.approx(horizon)
    torch.testing.assert_close(with_counter["agents", "budget_per_step"], budgets / horizon)


def test_chunked_passes_give_the_one_pass_update():
    """chunk_size only changes how the networks are evaluated, not the iteration's result."""
    results = []
    for chunk_size in (None, 7):  # 60 samples: 9 chunks of at most 7 rows per pass
        policy, rc, cc = team(3)
        update = SequentialHAPPOUpdate(policy, rc, cc, seed=3, chunk_size=chunk_size)
        batch = collect(policy, 3)
        diags = [update(batch.clone(), budgets=torch.tensor([0.5, 0.3, 0.2])) for _ in range(2)]
        results.append((snapshot(update), [flatten_diagnostics(d) for d in diags]))
    (params, diags), (chunked_params, chunked_diags) = results
    for p, q in zip(chunked_params, params, strict=True):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5)
    for d, e in zip(chunked_diags, diags, strict=True):
        assert d.keys() == e.keys()
        for name in d:
            torch.testing.assert_close(
                torch.as_tensor(d[name]), torch.as_tensor(e[name]), rtol=1e-4, atol=1e-5, msg=name
            )
    with pytest.raises(ValueError, match="chunk_size"):
        SequentialHAPPOUpdate(*team(), chunk_size=0)
