"""Actor / critic builders, the joint policy, one update on a rollout of a mock team env."""

import math
import pickle

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_collab.modules import (
    AgentView,
    ExpandAgents,
    MultiAgentPolicy,
    make_actor,
    make_agent_actors,
    make_critic,
    make_mlp,
    row_chunks,
)
from torchrl_collab.objectives import SequentialHAPPOUpdate


class MockTeamEnv(EnvBase):
    """A team of point robots: the TransportEnv key layout, trivial dynamics.

    Reward and cost are team signals broadcast per agent; cost lives in the
    observation spec. An env terminates when its state leaves a box and is
    truncated at ``max_steps``; both reset only that env.
    """

    def __init__(self, num_envs=4, n_agents=3, obs_dim=5, state_dim=6, max_steps=5):
        super().__init__(batch_size=[num_envs])
        B, n = num_envs, n_agents
        self.n_agents, self.obs_dim, self.state_dim, self.max_steps = (
            n,
            obs_dim,
            state_dim,
            max_steps,
        )
        self.full_observation_spec = Composite(
            agents=Composite(
                observation=Unbounded((B, n, obs_dim)), cost=Unbounded((B, n, 1)), shape=(B, n)
            ),
            state=Unbounded((B, state_dim)),
            shape=(B,),
        )
        self.full_action_spec = Composite(
            agents=Composite(action=Bounded(-1.0, 1.0, (B, n, 3)), shape=(B, n)), shape=(B,)
        )
        self.full_reward_spec = Composite(
            agents=Composite(reward=Unbounded((B, n, 1)), shape=(B, n)), shape=(B,)
        )
        self.full_done_spec = Composite(
            done=Categorical(2, (B, 1), dtype=torch.bool),
            terminated=Categorical(2, (B, 1), dtype=torch.bool),
            truncated=Categorical(2, (B, 1), dtype=torch.bool),
            shape=(B,),
        )
        self._state = torch.zeros(B, state_dim)
        self._t = torch.zeros(B, dtype=torch.long)

    def _observe(self, done, terminated, truncated, reward=None, cost=None):
        B, n = self.batch_size[0], self.n_agents
        obs = (
            self._state[:, None, : self.obs_dim].expand(B, n, self.obs_dim)
            + torch.arange(n)[None, :, None]
        )
        out = {
            ("agents", "observation"): obs.clone(),
            ("agents", "cost"): torch.zeros(B, n, 1) if cost is None else cost,
            "state": self._state.clone(),
            "done": done,
            "terminated": terminated,
            "truncated": truncated,
        }
        if reward is not None:
            out[("agents", "reward")] = reward
        return TensorDict(out, self.batch_size)

    def _reset(self, tensordict=None):
        mask = torch.ones(self.batch_size[0], dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(-1)
        self._state[mask] = 0.1 * torch.randn(int(mask.sum()), self.state_dim)
        self._t[mask] = 0
        false = torch.zeros(self.batch_size[0], 1, dtype=torch.bool)
        return self._observe(false, false.clone(), false.clone())

    def _step(self, tensordict):
        action = tensordict["agents", "action"].clamp(-1, 1)
        B, n = self.batch_size[0], self.n_agents
        self._state[:, :3] += 0.3 * action.mean(1)
        self._t += 1
        team_reward = -self._state[:, :2].norm(dim=-1, keepdim=True)
        team_cost = (action[:, 0, :1] * action[:, 1, :1] < 0).float()  # opposite commands
        terminated = (self._state.abs() > 1.0).any(-1, keepdim=True)
        truncated = (self._t >= self.max_steps).unsqueeze(-1) & ~terminated
        return self._observe(
            terminated | truncated,
            terminated,
            truncated,
            reward=team_reward[:, None].expand(B, n, 1).clone(),
            cost=team_cost[:, None].expand(B, n, 1).clone(),
        )

    def _set_seed(self, seed):
        torch.manual_seed(seed)


def test_builders_from_an_env_make_independent_orthogonal_actors():
    env = MockTeamEnv(n_agents=3)
    policy = make_agent_actors(env)
    assert len(policy) == 3 and policy.views == tuple(AgentView("agents", i) for i in range(3))
    params = [list(a.parameters()) for a in policy.actors]
    pointers = {p.data_ptr() for ps in params for p in ps}
    assert len(pointers) == sum(len(ps) for ps in params)  # no tensor shared between agents
    linears = [m for m in policy.actors[0].modules() if isinstance(m, torch.nn.Linear)]
    first, last = linears[0].weight, linears[-1].weight  # [128, 5], [3, 128]
    torch.testing.assert_close(
        first.T @ first, 2.0 * torch.eye(5), atol=1e-4, rtol=0
    )  # relu gain^2 = 2
    torch.testing.assert_close(
        last @ last.T, 1e-4 * torch.eye(3), atol=1e-7, rtol=0
    )  # output gain 0.01
    td = policy.actors[0](TensorDict({"observation": torch.randn(2, 5)}, [2]))
    torch.testing.assert_close(
        td["scale"], torch.full((2, 3), 0.5)
    )  # state-independent initial std
    critic = make_critic(env, value_key="cost_value")
    assert critic(env.reset())["cost_value"].shape == (4, 1)


def test_joint_policy_runs_each_agent_on_its_own_observation():
    torch.manual_seed(0)
    actors = [make_actor(4, 2, num_cells=[8]) for _ in range(2)]
    policy = MultiAgentPolicy(actors, [AgentView("agents", 0), AgentView("agents", 1)])
    obs = torch.randn(5, 2, 4)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy(TensorDict({("agents", "observation"): obs}, [5]))
    for i, actor in enumerate(actors):
        expected = actor(TensorDict({"observation": obs[:, i]}, [5]))
        torch.testing.assert_close(td["agents", "action"][:, i], expected["loc"])
        torch.testing.assert_close(
            td["agents", "action_log_prob"][:, i], expected["action_log_prob"]
        )
    assert ("agents", "action") in policy.out_keys and ("agents", "observation") in policy.in_keys


def test_heterogeneous_groups_from_specs_and_policy_errors():
    obs = Composite(
        robot_a=Composite(observation=Unbounded((7,))),
        robot_b=Composite(observation=Unbounded((4,))),
    )
    act = Composite(
        robot_a=Composite(action=Unbounded((2,))), robot_b=Composite(action=Unbounded((3,)))
    )
    policy = make_agent_actors(
        observation_spec=obs, action_spec=act, group=["robot_a", "robot_b"], num_cells=[8]
    )
    td = policy(
        TensorDict(
            {
                ("robot_a", "observation"): torch.randn(6, 7),
                ("robot_b", "observation"): torch.randn(6, 4),
            },
            [6],
        )
    )
    assert td["robot_a", "action"].shape == (6, 2) and td["robot_b", "action"].shape == (6, 3)
    with pytest.raises(ValueError, match="one view per agent"):
        MultiAgentPolicy([make_actor(4, 2)], [AgentView("agents", 0), AgentView("agents", 1)])
    with pytest.raises(ValueError, match="exactly once"):
        MultiAgentPolicy(
            [make_actor(4, 2), make_actor(4, 2)], [AgentView("agents", 0), AgentView("agents", 0)]
        )
    with pytest.raises(ValueError, match="index"):
        AgentView("agents", -1)
    stacked = MultiAgentPolicy(
        [make_actor(4, 2), make_actor(4, 3)], [AgentView("agents", 0), AgentView("agents", 1)]
    )
    with pytest.raises(ValueError, match="own groups"):
        stacked(TensorDict({("agents", "observation"): torch.randn(3, 2, 4)}, [3]))


def test_expand_agents_is_a_view():
    value = torch.randn(4, 1)
    out = ExpandAgents(3)(value)
    assert out.shape == (4, 3, 1) and out.data_ptr() == value.data_ptr() and out.stride(1) == 0


def test_one_update_on_a_rollout_of_a_team_env():
    torch.manual_seed(0)
    env = MockTeamEnv(num_envs=4, n_agents=3, max_steps=5)
    policy = make_agent_actors(env, num_cells=[16])
    update = SequentialHAPPOUpdate(
        policy,
        make_critic(env, num_cells=[16]),
        make_critic(env, value_key="cost_value", num_cells=[16]),
        seed=0,
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        batch = env.rollout(12, policy, break_when_any_done=False)
    assert batch.batch_size == (4, 12)
    assert batch["next", "truncated"].any()  # the time limit was hit inside the rollout
    diag = update(batch, budgets=torch.tensor([0.5, 0.3, 0.2]))
    assert batch["agents", "cost_advantage"].shape == (4, 12, 3, 1)
    assert sorted(diag["order"].tolist()) == [0, 1, 2]
    assert torch.isfinite(diag["agents", "loss_objective"]).all()
    assert diag["skipped_steps"].item() == 0


@pytest.mark.parametrize("input_norm", [True, False])
def test_row_chunks_give_one_pass_values_and_gradients(input_norm):
    torch.manual_seed(0)
    net = make_mlp(7, 3, num_cells=[16, 16], input_norm=input_norm)
    x = torch.randn(5, 11, 7)  # 55 rows, leading dims kept
    whole = net(x)
    grads = torch.autograd.grad(whole.square().sum(), list(net.parameters()))
    passes = []  # the inputs of the first layer: one per pass
    hook = net[0].register_forward_hook(lambda m, args, out: passes.append(tuple(args[0].shape)))
    with row_chunks(8):
        chunked = net(x)
        chunked_grads = torch.autograd.grad(chunked.square().sum(), list(net.parameters()))
        assert passes == [(8, 7)] * 6 + [(7, 7)]
        passes.clear()
        net(x[0, :8])  # at most the chunk size: one pass
        assert passes == [(8, 7)]
    hook.remove()
    assert chunked.shape == whole.shape == (5, 11, 3)
    torch.testing.assert_close(chunked, whole)
    for g, h in zip(chunked_grads, grads, strict=True):
        torch.testing.assert_close(g, h)
    with pytest.raises(ValueError, match="row_chunks size"):
        with row_chunks(0):
            pass


def test_row_chunks_scope_is_the_block_and_state_dict_keys_are_sequentials():
    net = make_mlp(4, 2, num_cells=[8])
    reference = torch.nn.Sequential(torch.nn.LayerNorm(4), torch.nn.Sequential(*net[1]))
    assert list(net.state_dict()) == list(reference.state_dict())
    passes = []
    hook = net[0].register_forward_hook(lambda m, args, out: passes.append(args[0].shape[0]))
    with row_chunks(2):
        with row_chunks(None):  # nested: the inner setting holds inside
            net(torch.randn(6, 4))
        net(torch.randn(6, 4))
    net(torch.randn(6, 4))
    hook.remove()
    assert passes == [6, 2, 2, 2, 6]


@pytest.mark.parametrize("activation", [torch.nn.ReLU, torch.nn.Tanh])
def test_row_chunks_in_place_activations_change_no_bit(activation, monkeypatch):
    """A chunk's activations run in place on the Linear outputs: the same values and
    gradients, bit for bit, as the chunks with out-of-place activations."""
    from torchrl_collab import modules

    torch.manual_seed(0)
    net = make_mlp(7, 3, num_cells=[16, 16], activation_class=activation)
    x = torch.randn(40, 7)
    results = []
    for in_place in (True, False):
        if not in_place:
            monkeypatch.setattr(modules, "_IN_PLACE", {})
        with row_chunks(16):
            out = net(x)
            grads = torch.autograd.grad(out.square().sum(), list(net.parameters()))
        results.append((out, grads))
    (out, grads), (reference, reference_grads) = results
    assert torch.equal(out, reference)
    assert all(torch.equal(g, h) for g, h in zip(grads, reference_grads, strict=True))


def test_bounded_scale_starts_at_init_scale_and_never_passes_max_scale():
    actor = make_actor(4, 3, max_scale=0.5, init_scale=0.5 / (1 + math.exp(-1.0)))
    td = actor(TensorDict({"observation": torch.randn(6, 4)}, [6]))
    # HARL's initial std: 0.5 sigmoid(1) on every action dimension, for every row
    torch.testing.assert_close(
        td["scale"], torch.full((6, 3), 0.5 * torch.sigmoid(torch.tensor(1.0)).item())
    )
    scale_module = actor.module[0].module[1]
    with torch.no_grad():  # a parameter driven far up (an entropy bonus's pull) saturates
        scale_module.state_independent_scale.fill_(50.0)
    td = actor(TensorDict({"observation": torch.randn(6, 4)}, [6]))
    assert torch.all(td["scale"] <= 0.5) and torch.all(td["scale"] > 0.499)
    # a plain module: it pickles (process and Ray collector workers receive the policy so)
    again = pickle.loads(pickle.dumps(actor))
    torch.testing.assert_close(
        again(TensorDict({"observation": torch.randn(2, 4)}, [2]))["scale"], td["scale"][:2]
    )
    # unbounded by default: exp(p) from init_scale
    free = make_actor(4, 3, init_scale=0.5)
    torch.testing.assert_close(
        free(TensorDict({"observation": torch.randn(2, 4)}, [2]))["scale"], torch.full((2, 3), 0.5)
    )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(max_scale=0.5, init_scale=0.5), r"init_scale must be in \(0, max_scale=0.5\)"),
        (dict(max_scale=0.0), "max_scale must be a finite number > 0"),
        (dict(max_scale=float("inf")), "max_scale must be a finite number > 0"),
    ],
)
def test_bounded_scale_rejects_bad_bounds(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_actor(4, 3, **kwargs)
