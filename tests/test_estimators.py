"""RewardCostGAE: hand-computed GAE, truncation vs termination, value norms, keys, bad input."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import PopArtValueNorm

from torchrl_collab.objectives import RewardCostGAE
from torchrl_collab.objectives.synthetic import synthetic_team_batch

GAMMA, LMBDA = 0.9, 0.8


class FirstFeature(nn.Module):
    """V(s) = s[0] (or s[1]): a critic whose values the test knows exactly."""

    def __init__(self, feature):
        super().__init__()
        self.feature = feature

    def forward(self, state):
        return state[..., self.feature : self.feature + 1]


def critic(feature, key):
    return TensorDictModule(FirstFeature(feature), in_keys=["state"], out_keys=[key])


def hand_gae(values, next_values, rewards, done, terminated, gamma=GAMMA, lmbda=LMBDA):
    """Textbook GAE on one trajectory: bootstrap unless terminated, cut the trace at done."""
    T = len(rewards)
    adv = [0.0] * T
    running = 0.0
    for t in reversed(range(T)):
        not_term = 0.0 if terminated[t] else 1.0
        not_done = 0.0 if done[t] else 1.0
        delta = rewards[t] + gamma * next_values[t] * not_term - values[t]
        running = delta + gamma * lmbda * not_done * running
        adv[t] = running
    return torch.tensor(adv), torch.tensor(adv) + torch.tensor(values)


def tiny_batch(n_agents=2):
    # T = 5: a time-limit truncation at t=1 (reset after it), a termination at t=3,
    # then one more step that ends at the rollout boundary (truncated, bootstraps).
    T = 5
    state = torch.tensor([[1.0, 0.5], [2.0, 0.1], [0.5, 0.2], [1.5, 0.3], [0.2, 0.4]])
    next_state = torch.tensor([[2.0, 0.1], [3.0, 0.7], [1.5, 0.3], [9.0, 9.0], [0.7, 0.9]])
    reward = torch.tensor([1.0, -0.5, 0.25, 2.0, 0.5])
    cost = torch.tensor([0.0, 1.0, 0.0, 5.0, 1.0])
    done = torch.tensor([False, True, False, True, True])
    terminated = torch.tensor([False, False, False, True, False])
    td = TensorDict(
        {
            "state": state[None],
            ("next", "state"): next_state[None],
            ("next", "agents", "reward"): reward.view(1, T, 1, 1).expand(1, T, n_agents, 1),
            ("next", "agents", "cost"): cost.view(1, T, 1, 1).expand(1, T, n_agents, 1),
            ("next", "done"): done.view(1, T, 1),
            ("next", "terminated"): terminated.view(1, T, 1),
        },
        [1, T],
    )
    return td, state, next_state, reward, cost, done, terminated


def test_matches_hand_computed_gae_truncation_bootstraps_termination_does_not():
    td, state, next_state, reward, cost, done, terminated = tiny_batch()
    est = RewardCostGAE(critic(0, "state_value"), critic(1, "cost_value"), gamma=GAMMA, lmbda=LMBDA)
    est(td)
    adv_r, target_r = hand_gae(
        state[:, 0].tolist(), next_state[:, 0].tolist(), reward.tolist(), done, terminated
    )
    adv_c, target_c = hand_gae(
        state[:, 1].tolist(), next_state[:, 1].tolist(), cost.tolist(), done, terminated
    )
    for agent in range(2):
        torch.testing.assert_close(td["agents", "advantage"][0, :, agent, 0], adv_r)
        torch.testing.assert_close(td["agents", "value_target"][0, :, agent, 0], target_r)
        torch.testing.assert_close(td["agents", "cost_advantage"][0, :, agent, 0], adv_c)
        torch.testing.assert_close(td["agents", "cost_value_target"][0, :, agent, 0], target_c)
    # Truncated step t=1: delta bootstraps from V(next state) = 3.0.
    assert td["agents", "advantage"][0, 1, 0, 0].item() == pytest.approx(-0.5 + GAMMA * 3.0 - 2.0)
    # Terminated step t=3: no bootstrap, the (huge) next-state value 9.0 is ignored.
    assert td["agents", "advantage"][0, 3, 0, 0].item() == pytest.approx(2.0 - 1.5)
    # If the truncation were treated as a termination, t=1 would not bootstrap: the test can tell.
    td2, *_ = tiny_batch()
    td2["next", "terminated"][0, 1] = True
    est(td2)
    assert td2["agents", "advantage"][0, 1, 0, 0].item() == pytest.approx(-0.5 - 2.0)


def test_values_are_denormalised_with_each_critic_own_norm():
    td, state, next_state, reward, cost, done, terminated = tiny_batch()
    norm_r, norm_c = PopArtValueNorm(shape=1, beta=0.0), PopArtValueNorm(shape=1, beta=0.0)
    norm_r.update(torch.tensor([[10.0], [14.0]]))  # mean 12, std 2
    norm_c.update(torch.tensor([[1.0], [3.0]]))  # mean 2, std 1
    est = RewardCostGAE(
        critic(0, "state_value"),
        critic(1, "cost_value"),
        gamma=GAMMA,
        lmbda=LMBDA,
        reward_value_norm=norm_r,
        cost_value_norm=norm_c,
    )
    est(td)
    v_r, nv_r = norm_r.denormalize(state[:, :1]), norm_r.denormalize(next_state[:, :1])
    v_c, nv_c = norm_c.denormalize(state[:, 1:]), norm_c.denormalize(next_state[:, 1:])
    adv_r, _ = hand_gae(v_r[:, 0].tolist(), nv_r[:, 0].tolist(), reward.tolist(), done, terminated)
    adv_c, target_c = hand_gae(
        v_c[:, 0].tolist(), nv_c[:, 0].tolist(), cost.tolist(), done, terminated
    )
    torch.testing.assert_close(td["agents", "advantage"][0, :, 0, 0], adv_r)
    torch.testing.assert_close(td["agents", "cost_advantage"][0, :, 1, 0], adv_c)
    torch.testing.assert_close(td["agents", "cost_value_target"][0, :, 0, 0], target_c)
    # the critics' raw (normalised) outputs are kept for the value clip
    torch.testing.assert_close(td["state_value"][0], state[:, :1])


def test_shared_value_norm_rejected():
    norm = PopArtValueNorm(shape=1)
    with pytest.raises(ValueError, match="two different ValueNorm"):
        RewardCostGAE(
            critic(0, "state_value"),
            critic(1, "cost_value"),
            reward_value_norm=norm,
            cost_value_norm=norm,
        )
    with pytest.raises(ValueError, match="cost_value"):
        RewardCostGAE(critic(0, "state_value"), critic(1, "state_value"))


def test_three_agents_team_level_and_custom_keys():
    td, state, next_state, reward, *_ = tiny_batch(n_agents=3)
    est = RewardCostGAE(critic(0, "state_value"), critic(1, "cost_value"), gamma=GAMMA, lmbda=LMBDA)
    est(td)
    assert td["agents", "advantage"].shape == (1, 5, 3, 1)
    # team-level signals at the root, custom keys
    team = TensorDict(
        {
            "state": td["state"],
            ("next", "state"): td["next", "state"],
            ("next", "team_reward"): td["next", "agents", "reward"][..., 0, :],
            ("next", "team_cost"): td["next", "agents", "cost"][..., 0, :],
            ("next", "done"): td["next", "done"],
            ("next", "terminated"): td["next", "terminated"],
        },
        [1, 5],
    )
    est.set_keys(
        reward="team_reward",
        cost="team_cost",
        advantage="adv",
        cost_advantage="cadv",
        value_target="vt",
        cost_value_target="cvt",
    )
    est(team)
    assert team["adv"].shape == (1, 5, 1)
    torch.testing.assert_close(team["adv"], td["agents", "advantage"][..., 1, :])
    torch.testing.assert_close(team["cvt"], td["agents", "cost_value_target"][..., 2, :])
    with pytest.raises(ValueError, match="not an accepted key"):
        est.set_keys(rewards="x")


def test_reward_only_and_bad_shapes():
    td, *_ = tiny_batch()
    est = RewardCostGAE(critic(0, "state_value"))
    est(td)
    assert ("agents", "cost_advantage") not in td.keys(True)
    bad = td.clone()
    bad["next", "agents", "reward"] = torch.zeros(1, 5, 2, 3)
    with pytest.raises(ValueError, match="reward"):
        est(bad)
    with pytest.raises(ValueError, match="non-empty"):
        est(td[:, :0])
    with pytest.raises(ValueError, match="gamma"):
        RewardCostGAE(critic(0, "state_value"), gamma=1.0)


def test_next_values_reuse_the_shifted_pass_only_where_inputs_match():
    rows = []

    class Counting(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = nn.Linear(6, 1)

        def forward(self, state):
            rows.append(state.shape[:-1].numel())
            return self.net(state)

    batch = synthetic_team_batch(5, 8, n_agents=2, state_dim=6, termination_prob=0.2, seed=3)
    est = RewardCostGAE(
        TensorDictModule(Counting(), ["state"], ["state_value"]), gamma=GAMMA, lmbda=LMBDA
    )
    est(batch)
    ended = int(batch["next", "done"].sum())
    assert rows == [5 * 8, ended]  # one full pass, then only the episode ends
    with torch.no_grad():
        value = est.reward_critic(batch.select("state"))["state_value"]
        next_value = est.reward_critic(batch["next"].select("state"))["state_value"]
    for b in range(5):
        adv, _ = hand_gae(
            value[b, :, 0].tolist(),
            next_value[b, :, 0].tolist(),
            batch["next", "agents", "reward"][b, :, 0, 0].tolist(),
            batch["next", "done"][b, :, 0],
            batch["next", "terminated"][b, :, 0],
        )
        torch.testing.assert_close(
            batch["agents", "advantage"][b, :, 0, 0], adv, rtol=1e-5, atol=1e-5
        )
