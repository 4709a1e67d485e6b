"""Several constraints: extra cost critics, per-constraint budgets and multipliers, validation."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import PopArtValueNorm
from torchrl.objectives import ClipPPOLoss

from torchrl_collab.modules import AgentView, MultiAgentPolicy, make_actor, make_critic
from torchrl_collab.objectives import (
    HAPPOLoss,
    MACPOUpdate,
    RewardCostGAE,
    SequentialHAPPOUpdate,
)
from torchrl_collab.objectives.constraints import budget_table, constraint_key
from torchrl_collab.objectives.synthetic import synthetic_team_batch
from torchrl_collab.training import flatten_diagnostics

OBS, STATE, ACT = 5, 6, 3


def critics():
    return (
        make_critic(state_dim=STATE, num_cells=[16]),
        make_critic(state_dim=STATE, value_key="cost_value", num_cells=[16]),
        make_critic(state_dim=STATE, value_key="cost_value_spacing", num_cells=[16]),
    )


def team_batch(n_agents=2, seed=0, policy=None):
    batch = synthetic_team_batch(
        6,
        10,
        n_agents=n_agents,
        observation_dim=OBS,
        state_dim=STATE,
        termination_prob=0.05,
        seed=seed,
    )
    g = torch.Generator().manual_seed(seed + 1)
    spacing = (torch.rand(6, 10, 1, 1, generator=g) < 0.3).float().expand(6, 10, n_agents, 1)
    batch["next", "agents", "cost_spacing"] = spacing
    if policy is not None:
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            policy(batch)
    return batch


def policy_of(n_agents, seed=0):
    torch.manual_seed(seed)
    return MultiAgentPolicy(
        [make_actor(OBS, ACT, num_cells=[16]) for _ in range(n_agents)],
        [AgentView("agents", i) for i in range(n_agents)],
    )


# -- naming and budgets ---------------------------------------------------------------


def test_constraint_keys_and_budget_table():
    assert constraint_key(("next", "agents", "cost"), "speed") == ("next", "agents", "cost_speed")
    assert constraint_key("cost_value", "cost") == "cost_value"
    names = ("cost", "spacing")
    table = budget_table(torch.tensor([[1.0, 0.5], [2.0, 0.5]]), n_agents=2, constraint_names=names)
    by_name = budget_table(
        {"spacing": [0.5, 0.5], "cost": [1.0, 2.0]}, n_agents=2, constraint_names=names
    )
    assert torch.equal(table, by_name)
    with pytest.raises(ValueError, match=r"\[n_agents, n_constraints\] = \[2, 2\]"):
        budget_table(torch.ones(2), n_agents=2, constraint_names=names)
    with pytest.raises(ValueError, match="one entry per constraint"):
        budget_table({"cost": [1.0, 1.0]}, n_agents=2, constraint_names=names)
    with pytest.raises(ValueError, match=r"budgets\['spacing'\] must have shape"):
        budget_table({"cost": [1.0, 1.0], "spacing": [1.0]}, n_agents=2, constraint_names=names)
    with pytest.raises(ValueError, match="finite"):
        budget_table(
            torch.tensor([[1.0, float("nan")], [1.0, 1.0]]), n_agents=2, constraint_names=names
        )


# -- estimator ------------------------------------------------------------------------


def test_extra_cost_estimate_equals_a_single_cost_estimator_on_that_key():
    rc, cc, sc = critics()
    norms = {k: PopArtValueNorm(shape=1) for k in ("reward", "cost", "spacing")}
    for k, norm in norms.items():  # non-trivial statistics, different per critic
        norm.update(torch.randn(64, 1) * (1 + len(k)) + len(k))
    both = RewardCostGAE(
        rc,
        cc,
        gamma=0.9,
        lmbda=0.8,
        reward_value_norm=norms["reward"],
        cost_value_norm=norms["cost"],
        extra_cost_critics={"spacing": sc},
        extra_cost_value_norms={"spacing": norms["spacing"]},
    )
    paper = RewardCostGAE(
        rc,
        cc,
        gamma=0.9,
        lmbda=0.8,
        reward_value_norm=norms["reward"],
        cost_value_norm=norms["cost"],
    )
    spacing = RewardCostGAE(
        rc,
        sc,
        gamma=0.9,
        lmbda=0.8,
        reward_value_norm=norms["reward"],
        cost_value_norm=norms["spacing"],
    )
    spacing.set_keys(cost=("agents", "cost_spacing"))
    batch = team_batch()
    out, ref_paper, ref_spacing = both(batch.clone()), paper(batch.clone()), spacing(batch.clone())
    for key in ("advantage", "value_target", "cost_advantage", "cost_value_target"):
        torch.testing.assert_close(out["agents", key], ref_paper["agents", key])
    torch.testing.assert_close(
        out["agents", "cost_advantage_spacing"], ref_spacing["agents", "cost_advantage"]
    )
    torch.testing.assert_close(
        out["agents", "cost_value_target_spacing"], ref_spacing["agents", "cost_value_target"]
    )
    assert both.cost_names == ("cost", "spacing")
    assert ("next", "agents", "cost_spacing") in both.in_keys
    assert {"cost_value_spacing", ("agents", "cost_advantage_spacing")} <= set(both.out_keys)


def test_estimator_validates_extra_costs():
    rc, cc, sc = critics()
    with pytest.raises(ValueError, match="give the cost_critic"):
        RewardCostGAE(rc, extra_cost_critics={"spacing": sc})
    with pytest.raises(ValueError, match="paper's constraint"):
        RewardCostGAE(rc, cc, extra_cost_critics={"cost": sc})
    with pytest.raises(ValueError, match="identifiers"):
        RewardCostGAE(rc, cc, extra_cost_critics={"link-stretch": sc})
    with pytest.raises(ValueError, match="its own value key"):
        RewardCostGAE(
            rc,
            cc,
            extra_cost_critics={"spacing": make_critic(state_dim=STATE, value_key="cost_value")},
        )
    with pytest.raises(ValueError, match="no critic for"):
        RewardCostGAE(
            rc,
            cc,
            extra_cost_critics={"spacing": sc},
            extra_cost_value_norms={"speed": PopArtValueNorm(shape=1)},
        )
    shared = PopArtValueNorm(shape=1)
    with pytest.raises(ValueError, match="own ValueNorm"):
        RewardCostGAE(
            rc,
            cc,
            cost_value_norm=shared,
            extra_cost_critics={"spacing": sc},
            extra_cost_value_norms={"spacing": shared},
        )


# -- the loss -------------------------------------------------------------------------


def agent_data(n=64, seed=0):
    torch.manual_seed(seed)
    actor = make_actor(4, 2, num_cells=[16])
    with torch.no_grad():
        td = actor(TensorDict({"observation": torch.randn(n, 4)}, [n]))
    td["advantage"] = torch.randn(n, 1)
    td["cost_advantage"] = torch.randn(n, 1) * 3
    td["cost_advantage_spacing"] = torch.randn(n, 1) + 1
    return actor, td


def test_hybrid_advantage_subtracts_every_constraint_and_rescales_by_their_sum():
    actor, td = agent_data()
    loss = HAPPOLoss(actor, lagrangian=True, extra_costs=["spacing"], multiplier_init=0.5)
    loss.extra_multipliers["spacing"].value.fill_(2.0)
    loss.set_budget({"cost": 3.0, "spacing": 1.0})
    ref = ClipPPOLoss(actor, None, normalize_advantage=False, critic_coeff=None)

    def std(x):
        return (x - x.mean()) / x.std()

    hybrid = (
        std(td["advantage"])
        - 0.5 * std(td["cost_advantage"])
        - 2.0 * std(td["cost_advantage_spacing"])
    ) / (1 + 0.5 + 2.0)
    out = loss(td)
    torch.testing.assert_close(
        out["loss_objective"], ref(td.clone().set("advantage", hybrid))["loss_objective"]
    )
    assert out["lagrange_multiplier"].item() == 0.5
    assert out["lagrange_multiplier_spacing"].item() == 2.0
    assert out["budget"].item() == 3.0 and out["budget_spacing"].item() == 1.0
    # the unit conversion is per constraint: c / H, no episode length: H = 1 / (1 - gamma)
    assert out["budget_per_step"].item() == pytest.approx(0.03)
    assert out["budget_per_step_spacing"].item() == pytest.approx(0.01)
    assert set(loss.out_keys) <= set(out.keys())
    assert "cost_advantage_spacing" in loss.in_keys
    with pytest.raises(KeyError, match="cost_advantage_spacing"):
        loss(td.exclude("cost_advantage_spacing"))


def test_multipliers_rise_and_fall_independently():
    actor, _ = agent_data()
    loss = HAPPOLoss(
        actor, lagrangian=True, gamma=0.9, multiplier_lr=0.5, extra_costs=("spacing", "speed")
    )
    assert loss.constraint_names == ("cost", "spacing", "speed")
    loss.set_budget(torch.tensor([1.0, 2.0, 4.0]))  # per step: 0.1, 0.2, 0.4
    lam = loss.update_multipliers({"cost": 0.3, "spacing": 0.2, "speed": 0.0})
    # cost over its budget rises, spacing exactly at its budget stays, speed under stays at 0
    torch.testing.assert_close(lam, torch.tensor([0.1, 0.0, 0.0]))
    lam = loss.update_multipliers(torch.tensor([0.1, 1.2, 0.0]))
    torch.testing.assert_close(lam, torch.tensor([0.1, 0.5, 0.0]))
    lam = loss.update_multipliers(torch.tensor([-1.0, 1.2, float("nan")]))
    torch.testing.assert_close(lam, torch.tensor([0.0, 1.0, 0.0]))  # projected at 0; nan: kept
    torch.testing.assert_close(loss.lagrange_multipliers, lam)
    assert loss.lagrange_multiplier.item() == 0.0
    # a single-constraint loss keeps its scalar API
    single = HAPPOLoss(actor, lagrangian=True, gamma=0.9, multiplier_lr=0.5)
    single.set_budget(1.0)
    assert single.update_multiplier(torch.tensor(0.3)).item() == pytest.approx(0.1)
    assert "extra_budgets" not in single.state_dict()


def test_loss_validates_extra_costs():
    actor, _ = agent_data()
    with pytest.raises(ValueError, match="need lagrangian=True"):
        HAPPOLoss(actor, extra_costs=["spacing"])
    with pytest.raises(ValueError, match="distinct"):
        HAPPOLoss(actor, lagrangian=True, extra_costs=["spacing", "spacing"])
    loss = HAPPOLoss(actor, lagrangian=True, extra_costs=["spacing"])
    with pytest.raises(ValueError, match=r"2 finite numbers, one per constraint \['cost', 'sp"):
        loss.set_budget(1.0)
    with pytest.raises(ValueError, match="one entry per constraint"):
        loss.set_budget({"spacing": 1.0})
    with pytest.raises(ValueError, match="finite"):
        loss.set_budget([1.0, float("inf")])
    with pytest.raises(ValueError, match="cost_surrogates"):
        loss.update_multipliers(torch.zeros(3))


# -- the sequential update ------------------------------------------------------------


def spacing_update(n_agents=2, **kwargs):
    policy = policy_of(n_agents)
    rc, cc, sc = critics()
    update = SequentialHAPPOUpdate(
        policy, rc, cc, extra_cost_critics={"spacing": sc}, seed=0, num_epochs=2, **kwargs
    )
    return policy, update


def test_sequential_update_keeps_one_budget_and_multiplier_per_agent_and_constraint():
    n = 3
    policy, update = spacing_update(n, multiplier_lr=5.0)
    assert update.cost_names == ("cost", "spacing")
    batch = team_batch(n, policy=policy)
    # the paper's cost: a large budget (slack); spacing: a negative one (over budget)
    budgets = torch.tensor([[50.0, -5.0], [30.0, -3.0], [20.0, -2.0]])
    diag = update(batch, budgets=budgets)
    agents = diag["agents"]
    assert agents["lagrange_multiplier"].shape == (n,)
    assert agents["lagrange_multiplier_spacing"].shape == (n,)
    torch.testing.assert_close(agents["budget"], budgets[:, 0])
    torch.testing.assert_close(agents["budget_spacing"], budgets[:, 1])
    horizon = diag["budget_horizon"].item()
    assert 1 <= horizon < 100  # the synthetic batch has episode ends
    torch.testing.assert_close(agents["budget_per_step_spacing"], budgets[:, 1] / horizon)
    assert (agents["lagrange_multiplier_spacing"] > 0).all()  # over budget: rose
    assert (agents["lagrange_multiplier"] == 0).all()  # slack: stayed at 0
    assert torch.isfinite(agents["cost_surrogate_spacing"]).all()
    for i, loss in enumerate(update.losses):  # the diagnostics are the losses' own multipliers
        torch.testing.assert_close(
            loss.lagrange_multipliers,
            torch.stack(
                [agents["lagrange_multiplier"][i], agents["lagrange_multiplier_spacing"][i]]
            ),
        )
    flat = flatten_diagnostics(diag)
    assert {
        "agents/lagrange_multiplier_spacing/2",
        "critic/loss_cost_spacing_critic",
        "critic/explained_variance_cost_spacing",
    } <= set(flat)
    # the spacing critic has its own optimiser and is trained
    before = [p.detach().clone() for p in update.extra_cost_critics["spacing"].parameters()]
    update(batch, budgets={"cost": budgets[:, 0], "spacing": budgets[:, 1]})
    after = list(update.extra_cost_critics["spacing"].parameters())
    assert any(not torch.equal(a, b) for a, b in zip(after, before, strict=True))
    assert len(update.critic_optimizers) == 3


def test_sequential_update_validates_budgets_and_methods():
    policy, update = spacing_update(2)
    batch = team_batch(2, policy=policy)
    with pytest.raises(ValueError, match=r"\[n_agents, n_constraints\] = \[2, 2\]"):
        update(batch, budgets=torch.tensor([1.0, 1.0]))
    with pytest.raises(ValueError, match=r"\[n_agents, n_constraints\] = \[2, 2\]"):
        update(batch)
    rc, cc, sc = critics()
    with pytest.raises(ValueError, match="need lagrangian=True"):
        SequentialHAPPOUpdate(policy, rc, cc, lagrangian=False, extra_cost_critics={"s": sc})
    with pytest.raises(ValueError, match="one constraint"):
        MACPOUpdate(policy, rc, cc, extra_cost_critics={"spacing": sc})
    estimator = RewardCostGAE(rc, cc)
    with pytest.raises(ValueError, match="same extra_cost_critics"):
        SequentialHAPPOUpdate(
            policy, rc, cc, estimator=estimator, extra_cost_critics={"spacing": sc}
        )


def test_single_constraint_update_is_unchanged():
    policy = policy_of(2)
    rc, cc, _ = critics()
    update = SequentialHAPPOUpdate(policy, rc, cc, seed=0, num_epochs=1)
    assert update.cost_names == ("cost",)
    assert not any("extra" in k for k in update.state_dict())  # old checkpoints still load
    diag = update(team_batch(2, policy=policy), budgets=torch.tensor([1.0, 1.0]))
    assert not any(k.endswith("_spacing") for k in flatten_diagnostics(diag))
    assert diag["agents", "lagrange_multiplier"].shape == (2,)
