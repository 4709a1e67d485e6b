"""MACPO: conjugate gradient, CPO cases vs brute force, the KL bound, recovery, isolation."""

import copy
import math

import pytest
import torch
from torch.distributions import kl_divergence
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_collab.modules import AgentView, MultiAgentPolicy, make_actor, make_critic
from torchrl_collab.objectives import MACPOUpdate, conjugate_gradient, cpo_direction
from torchrl_collab.objectives.synthetic import synthetic_team_batch

OBS, STATE, ACT = 5, 6, 3


def test_conjugate_gradient_solves_spd_system():
    torch.manual_seed(0)
    m = torch.randn(6, 6, dtype=torch.float64)
    A = m @ m.T + 0.5 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(6, dtype=torch.float64)
    x = conjugate_gradient(lambda v: A @ v, b, iters=10)
    torch.testing.assert_close(A @ x, b)


def brute_force(g, b, H, c, delta, n=400_000):
    """max g.d s.t. b.d + c <= 0, d.H d / 2 <= delta.

    A linear objective peaks on the boundary of the feasible set: on the feasible arc of the
    trust ellipse or on the constraint's chord.
    """
    L = torch.linalg.cholesky(torch.linalg.inv(H))
    theta = torch.linspace(0, 2 * math.pi, n, dtype=torch.float64)
    arc = math.sqrt(2 * delta) * torch.stack([theta.cos(), theta.sin()], -1) @ L.T
    e = torch.stack([-b[1], b[0]]) / b.norm()
    t = torch.linspace(-1, 1, n, dtype=torch.float64).unsqueeze(-1)
    chord = -c * b / (b @ b) + t * e
    points = torch.cat([arc, chord])
    feasible = (points @ b + c <= 1e-12) & (
        0.5 * ((points @ H) * points).sum(-1) <= delta * (1 + 1e-9)
    )
    return (points[feasible] @ g).max().item()


@pytest.mark.parametrize(
    "c, expected_case",
    [(-5.0, 3), (-0.05, 2), (0.05, 1), (5.0, 0)],
)
def test_cpo_direction_cases_match_brute_force(c, expected_case):
    H = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=torch.float64)
    g = torch.tensor([1.0, 0.4], dtype=torch.float64)
    b = torch.tensor([0.8, -0.6], dtype=torch.float64)
    delta = 0.01
    Hinv = torch.linalg.inv(H)
    x, p = Hinv @ g, Hinv @ b
    d, case = cpo_direction(
        x,
        p,
        float(g @ x),
        float(g @ p),
        float(b @ p),
        c,
        target_kl=delta,
        cost_grad_sq=float(b @ b),
    )
    assert case == expected_case
    assert 0.5 * float(d @ H @ d) <= delta * (1 + 1e-6)  # within the trust region
    if case == 0:  # infeasible: the step only reduces the cost, as fast as the region allows
        assert float(b @ d) < 0
        assert float(b @ d) == pytest.approx(-math.sqrt(2 * delta * float(b @ p)), rel=1e-6)
        return
    assert float(b @ d) + c <= 1e-6  # feasible after the (linearised) step
    best = brute_force(g, b, H, c, delta)
    assert float(g @ d) == pytest.approx(best, rel=1e-4)


def agents_and_batch(n_agents=2, seed=0):
    torch.manual_seed(seed)
    policy = MultiAgentPolicy(
        [make_actor(OBS, ACT, num_cells=[16]) for _ in range(n_agents)],
        [AgentView("agents", i) for i in range(n_agents)],
    )
    batch = synthetic_team_batch(
        8, 16, n_agents=n_agents, observation_dim=OBS, state_dim=STATE, cost_prob=0.3
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        policy(batch)
    rc = make_critic(state_dim=STATE, num_cells=[16])
    cc = make_critic(state_dim=STATE, value_key="cost_value", num_cells=[16])
    return policy, rc, cc, batch


def mean_kl(old_actor, new_actor, batch, agent):
    view = AgentView("agents", agent).select(batch, "observation").reshape(-1)
    with torch.no_grad():
        return kl_divergence(old_actor.get_dist(view), new_actor.get_dist(view)).mean().item()


@pytest.mark.parametrize("fisher_fraction", [1.0, 0.25])
def test_macpo_step_respects_its_kl_bound(fisher_fraction):
    policy, rc, cc, batch = agents_and_batch()
    olds = [copy.deepcopy(a) for a in policy.actors]
    target_kl = 0.005
    update = MACPOUpdate(
        policy, rc, cc, target_kl=target_kl, seed=0, fisher_fraction=fisher_fraction
    )
    diag = update(batch, budgets=torch.tensor([5.0, 5.0]))  # generous budgets: feasible
    agents = diag["agents"]
    assert agents["accepted"].tolist() == [1.0, 1.0]
    assert (agents["optim_case"] >= 1).all()
    assert (agents["surrogate_gain"] > 0).all()
    for i in range(2):
        kl = mean_kl(olds[i], policy.actors[i], batch, i)
        assert 0 < kl <= target_kl * (1 + 1e-5)
        assert kl == pytest.approx(agents["kl_step"][i].item(), rel=1e-4)


def test_macpo_infeasible_budget_takes_a_recovery_step_that_lowers_the_cost():
    policy, rc, cc, batch = agents_and_batch()
    update = MACPOUpdate(policy, rc, cc, target_kl=0.01, seed=0)
    diag = update(batch, budgets=torch.tensor([-500.0, -500.0]))  # J_C far above the limit
    agents = diag["agents"]
    assert agents["optim_case"].tolist() == [0.0, 0.0]
    assert agents["accepted"].tolist() == [1.0, 1.0]
    assert (agents["cost_surrogate"] < 0).all()  # the marginal cost surrogate went down


def test_macpo_leaves_the_other_agents_untouched_and_needs_budgets():
    policy, rc, cc, batch = agents_and_batch(n_agents=3)
    seen = []

    class Recording(MACPOUpdate):
        def _update_agent(self, agent, data, budget):
            before = [[p.clone() for p in a.parameters()] for a in self.policy.actors]
            row = super()._update_agent(agent, data, budget)
            after = [[p.clone() for p in a.parameters()] for a in self.policy.actors]
            seen.append((agent, before, after, row["accepted"].item()))
            return row

    Recording(policy, rc, cc, seed=0)(batch, budgets=torch.ones(3))
    assert len(seen) == 3
    for agent, before, after, accepted in seen:
        for j in range(3):
            unchanged = all(torch.equal(x, y) for x, y in zip(before[j], after[j], strict=True))
            assert unchanged == (j != agent or not accepted)
    with pytest.raises(ValueError, match="needs budgets"):
        MACPOUpdate(policy, rc, cc)(batch)
    with pytest.raises(ValueError, match="target_kl"):
        MACPOUpdate(policy, rc, cc, target_kl=0.0)
    with pytest.raises(ValueError, match="cost_critic"):
        MACPOUpdate(policy, rc, None)


def test_subsampled_fisher_is_a_strided_estimate_of_the_full_one():
    policy, rc, cc, batch = agents_and_batch()
    actor = policy.actors[0]
    data = AgentView("agents", 0).select(batch, "observation").reshape(-1)
    params = [p for p in actor.parameters() if p.requires_grad]
    v = torch.randn(sum(p.numel() for p in params))

    def fvp(update, sample):
        kl = update._fisher_kl(actor, sample, None)
        grad = torch.nn.utils.parameters_to_vector(
            torch.autograd.grad(kl, params, create_graph=True)
        )
        return torch.nn.utils.parameters_to_vector(torch.autograd.grad(grad @ v, params))

    full = MACPOUpdate(policy, rc, cc, fisher_fraction=1.0)
    quarter = MACPOUpdate(policy, rc, cc, fisher_fraction=0.25)
    assert quarter.fisher_stride == 4 and full.fisher_stride == 1
    # the subsampled product is the full-batch formula on every 4th sample ...
    torch.testing.assert_close(fvp(quarter, data[::4]), fvp(full, data[::4]))
    # ... and, Fisher being positive semi-definite, both give v' F v >= 0
    assert float(v @ fvp(full, data)) >= 0 and float(v @ fvp(quarter, data[::4])) >= 0
    with pytest.raises(ValueError, match="fisher_fraction must be in"):
        MACPOUpdate(policy, rc, cc, fisher_fraction=0.0)
