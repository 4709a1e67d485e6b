"""The paper's reward and cost terms, CostPenalty and EpisodeMetrics, on hand-made steps."""

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_collab.envs import (
    CollisionCost,
    CostPenalty,
    DestinationReward,
    EpisodeMetrics,
    MoveForwardReward,
    OpposingCommandCost,
    make_env,
)

B, N = 4, 2


def _pair(
    *,
    position_before=None,
    position_after=None,
    agents_before=None,
    agents_after=None,
    command=None,
    collision=None,
    payload_collision=None,
    step_count=None,
    done=None,
    terminated=None,
    n=N,
    batch=B,
):
    """A (tensordict, next_tensordict) pair for one step with zero team signals."""
    dest = torch.tensor([[2.0, 0.0]]).expand(batch, 2)

    def side(position, agents):
        td = TensorDict(
            {
                "destination": dest.clone(),
                "payload": {
                    "position": position if position is not None else torch.zeros(batch, 2),
                    "collision": torch.zeros(batch, 1),
                },
                "agents": TensorDict(
                    {
                        "reward": torch.zeros(batch, n, 1),
                        "cost": torch.zeros(batch, n, 1),
                        "position": agents if agents is not None else torch.zeros(batch, n, 2),
                        "linear_command": torch.zeros(batch, n, 2),
                        "collision": torch.zeros(batch, n, 4),
                    },
                    batch_size=(batch, n),
                ),
                "step_count": torch.ones(batch, 1, dtype=torch.int64),
                "done": torch.zeros(batch, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, 1, dtype=torch.bool),
            },
            batch_size=(batch,),
        )
        return td

    before, after = side(position_before, agents_before), side(position_after, agents_after)
    if command is not None:
        after["agents", "linear_command"] = command
    if collision is not None:
        after["agents", "collision"] = collision
    if payload_collision is not None:
        after["payload", "collision"] = payload_collision
    if step_count is not None:
        after["step_count"] = step_count
    if done is not None:
        after["done"] = done
    if terminated is not None:
        after["terminated"] = terminated
    return before, after


def test_move_forward_reward_is_an_indicator_of_getting_closer():
    before = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    after = torch.tensor(
        [
            [0.5, 0.0],  # closer: 2 -> 1.5
            [-0.5, 0.0],  # farther
            [0.0, 0.0],  # unchanged: strict inequality, no reward
            [2.0, 1.0],
        ]
    )  # same distance 1 -> 1 on a circle: no reward
    td, nxt = _pair(position_before=before, position_after=after)
    nxt = MoveForwardReward(weight=2.0)._step(td, nxt)
    assert nxt["reward_terms", "move_forward"].squeeze(-1).tolist() == [2.0, 0.0, 0.0, 0.0]
    # the team reward carries the term for every agent
    assert nxt["agents", "reward"].shape == (B, N, 1)
    assert torch.equal(nxt["agents", "reward"][:, 0], nxt["agents", "reward"][:, 1])
    assert nxt["agents", "reward"][0, 0, 0] == 2.0


def test_destination_reward_inside_the_radius_only():
    after = torch.tensor([[2.0, 0.0], [2.0, 0.49], [2.0, 0.5], [0.0, 0.0]])
    td, nxt = _pair(position_after=after)
    nxt = DestinationReward(weight=10.0, radius=0.5)._step(td, nxt)
    assert nxt["reward_terms", "destination"].squeeze(-1).tolist() == [10.0, 10.0, 0.0, 0.0]


def test_destination_reward_hold_pays_the_remaining_steps():
    after = torch.tensor([[2.0, 0.0]] * 4)
    steps = torch.tensor([[1], [50], [200], [250]])  # step count after the arrival step
    td, nxt = _pair(position_after=after, step_count=steps)
    nxt = DestinationReward(weight=10.0, radius=0.5, hold_steps=200)._step(td, nxt)
    # arrival after t = steps - 1 elapsed steps pays w_d * (200 - t): 200, 151, 1, then floored at 1
    assert nxt["reward_terms", "destination"].squeeze(-1).tolist() == [2000.0, 1510.0, 10.0, 10.0]


def _commands(pairs):
    return torch.tensor(pairs, dtype=torch.float32)


def test_opposing_command_cost_sign_of_the_projections():
    agents = torch.tensor([[[0.0, 0.0], [1.2, 0.0]]] * B)  # link along +x
    command = _commands(
        [
            [[1.0, 0.0], [-1.0, 0.0]],  # opposite along the link: cost
            [[1.0, 0.0], [0.5, 0.0]],  # same direction: no cost
            [[0.0, 1.0], [0.0, -1.0]],  # opposite but perpendicular to the link: no cost
            [[1.0, 0.0], [0.0, 0.0]],  # one robot still: product 0, no cost
        ]
    )
    td, nxt = _pair(agents_before=agents, command=command)
    nxt = OpposingCommandCost(weight=1.0)._step(td, nxt)
    assert nxt["cost_terms", "opposing_command"].squeeze(-1).tolist() == [1.0, 0.0, 0.0, 0.0]
    assert nxt["agents", "cost"][0].squeeze(-1).tolist() == [1.0, 1.0]


def test_opposing_command_cost_uses_the_link_not_the_world_axes():
    angle = math.radians(30)
    link = torch.tensor([math.cos(angle), math.sin(angle)])
    agents = torch.stack([torch.zeros(2), 1.2 * link]).expand(1, 2, 2)
    normal = torch.tensor([-link[1], link[0]])
    # pulling apart along the tilted link, with some perpendicular motion: cost
    command = torch.stack([-link + 0.5 * normal, link + 0.5 * normal]).unsqueeze(0)
    td, nxt = _pair(agents_before=agents, command=command, batch=1)
    nxt = OpposingCommandCost()._step(td, nxt)
    assert nxt["cost_terms", "opposing_command"].item() == 1.0


def test_opposing_command_cost_sums_over_pairs_for_three_robots():
    agents = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    command = torch.tensor([[[1.0, 0.0], [-1.0, 0.0], [-1.0, 0.0]]])  # 0 opposes 1 and 2
    td, nxt = _pair(agents_before=agents, command=command, n=3, batch=1)
    nxt = OpposingCommandCost(weight=1.0)._step(td, nxt)
    assert nxt["cost_terms", "opposing_command"].item() == 2.0


@pytest.mark.parametrize("n", [2, 3, 4])
def test_opposing_command_cost_matches_the_pairwise_definition(n):
    """Random teams: the count of pairs (i < j) whose commands project on the link with
    opposite signs (two robots take a shorter path than more)."""
    g = torch.Generator().manual_seed(n)
    agents = torch.randn(64, n, 2, generator=g)
    command = torch.randn(64, n, 2, generator=g)
    td, nxt = _pair(agents_before=agents, command=command, n=n, batch=64)
    got = OpposingCommandCost(weight=2.0)._step(td, nxt)["cost_terms", "opposing_command"]
    want = torch.zeros(64, 1)
    for i in range(n):
        for j in range(i + 1, n):
            link = agents[:, j] - agents[:, i]
            opposing = (command[:, i] * link).sum(-1) * (command[:, j] * link).sum(-1) < 0
            want += 2.0 * opposing[:, None]
    assert torch.equal(got, want)
    assert want.sum() > 0


@pytest.mark.parametrize("n", [2, 3])
def test_opposing_command_cost_dead_band_is_in_m_per_s_along_the_unit_link(n):
    """With ``tolerance`` tau a pair counts only when both projections on the *unit* link
    exceed tau with opposite signs, whatever the link's length; tau = 0 is the sign test."""
    g = torch.Generator().manual_seed(10 + n)
    agents = 3.0 * torch.randn(256, n, 2, generator=g)  # links of every length
    command = 0.3 * torch.randn(256, n, 2, generator=g)
    td, nxt = _pair(agents_before=agents, command=command, n=n, batch=256)
    tau = 0.1
    got = OpposingCommandCost(tolerance=tau)._step(td, nxt)["cost_terms", "opposing_command"]
    want = torch.zeros(256, 1)
    for i in range(n):
        for j in range(i + 1, n):
            unit = agents[:, j] - agents[:, i]
            unit = unit / unit.norm(dim=-1, keepdim=True)
            a, b = (command[:, i] * unit).sum(-1), (command[:, j] * unit).sum(-1)
            want += ((a * b < 0) & (a.abs() > tau) & (b.abs() > tau))[:, None]
    assert torch.equal(got, want)
    paper = OpposingCommandCost()._step(td, nxt.clone())["cost_terms", "opposing_command"]
    assert 0 < want.sum() < paper.sum()  # the band drops some opposed pairs, not all
    # a tug of war well beyond the band still counts; a sidestep with small noise does not
    agents = torch.tensor([[[0.0, 0.0], [1.2, 0.0]]] * 2)
    command = _commands([[[-0.3, 0.0], [0.3, 0.0]], [[0.05, 0.5], [-0.05, 0.5]]])
    td, nxt = _pair(agents_before=agents, command=command, batch=2)
    got = OpposingCommandCost(tolerance=tau)._step(td, nxt)["cost_terms", "opposing_command"]
    assert got.squeeze(-1).tolist() == [1.0, 0.0]
    with pytest.raises(ValueError, match="tolerance must be a finite number >= 0"):
        OpposingCommandCost(tolerance=-0.1)


def test_collision_cost_counts_points_in_contact():
    collision = torch.zeros(B, N, 4)
    collision[1, 0, 2] = 1.0
    collision[2] = 1.0  # all 8 robot points
    payload = torch.zeros(B, 1)
    payload[3] = 1.0
    payload[2] = 1.0
    td, nxt = _pair(collision=collision, payload_collision=payload)
    nxt = CollisionCost(weight=5.0)._step(td, nxt)
    assert nxt["cost_terms", "collision"].squeeze(-1).tolist() == [0.0, 5.0, 45.0, 5.0]


def test_terms_add_up_in_the_team_signals():
    agents = torch.tensor([[[0.0, 0.0], [1.2, 0.0]]] * B)
    command = _commands([[[1.0, 0.0], [-1.0, 0.0]]] * B)
    collision = torch.zeros(B, N, 4)
    collision[:, 0, 0] = 1.0
    td, nxt = _pair(agents_before=agents, command=command, collision=collision)
    for t in (OpposingCommandCost(1.0), CollisionCost(5.0), CostPenalty(0.5)):
        nxt = t._step(td, nxt)
    assert torch.allclose(nxt["agents", "cost"], torch.full((B, N, 1), 6.0))
    assert torch.allclose(nxt["agents", "reward"], torch.full((B, N, 1), -3.0))


def test_bad_weights_are_rejected():
    for cls in (MoveForwardReward, DestinationReward, OpposingCommandCost, CollisionCost):
        with pytest.raises(ValueError, match="weight"):
            cls(-1.0)
    with pytest.raises(ValueError, match="radius"):
        DestinationReward(10.0, radius=0.0)
    with pytest.raises(ValueError, match="hold_steps"):
        DestinationReward(10.0, hold_steps=0)
    with pytest.raises(ValueError, match="coeff"):
        CostPenalty(float("nan"))
    with pytest.raises(ValueError, match="weights"):
        make_env("gate", num_envs=1, weights={"speed": 1.0})


def _metrics_path(points, *, arrive_at_end=False, collide_at=None, dt=0.5, max_steps=10):
    """Run EpisodeMetrics along a payload path; returns the last step's metrics."""
    metrics = EpisodeMetrics(control_dt=dt, max_steps=max_steps)
    path = torch.tensor(points, dtype=torch.float32)
    td, _ = _pair(position_before=path[0].expand(1, 2), batch=1)
    td = metrics._reset(td, td)
    for k in range(1, len(path)):
        last = k == len(path) - 1
        _, nxt = _pair(
            position_after=path[k].expand(1, 2),
            batch=1,
            done=torch.tensor([[last]]),
            terminated=torch.tensor([[last and arrive_at_end]]),
        )
        nxt["agents", "reward"] += 1.0
        nxt["agents", "cost"] += 0.25
        if collide_at == k:
            nxt["payload", "collision"] += 1.0
        nxt = metrics._step(td, nxt)
        td = nxt
    return td["episode"]


def test_straightness_of_a_straight_and_of_a_bent_path():
    straight = _metrics_path([[0, 0], [0.5, 0], [1.0, 0], [2.0, 0]], arrive_at_end=True)
    assert straight["straightness"].item() == pytest.approx(1.0)
    # a detour: out 1 m sideways, 2 m along, back 1 m: displacement 2, length 4
    bent = _metrics_path([[0, 0], [0, 1], [2, 1], [2, 0]], arrive_at_end=True)
    assert bent["straightness"].item() == pytest.approx(0.5)
    # moving away from the goal counts negative
    back = _metrics_path([[0, 0], [-1, 0]])
    assert back["straightness"].item() == pytest.approx(-1.0)


def test_episode_sums_duration_and_flags():
    arrived = _metrics_path([[0, 0], [0.5, 0], [1.0, 0]], arrive_at_end=True, dt=0.5)
    assert arrived["duration_s"].item() == pytest.approx(1.0)  # 2 steps of 0.5 s
    assert arrived["arrived"].item() and not arrived["collided"].item()
    assert arrived["reward"].item() == pytest.approx(2.0)
    assert arrived["cost"].item() == pytest.approx(0.5)
    assert arrived["length"].item() == 2
    # not arrived: the full horizon, as in the paper's Table II (35 s)
    failed = _metrics_path([[0, 0], [0.5, 0], [1.0, 0]], collide_at=1, dt=0.175, max_steps=200)
    assert failed["duration_s"].item() == pytest.approx(35.0)
    assert failed["collided"].item() and not failed["arrived"].item()


def test_episode_metrics_in_the_env_reset_with_the_episode():
    env = make_env("gate", num_envs=3, seed=0, max_steps=4)
    td = env.rollout(9, break_when_any_done=False)
    length = td["next", "episode", "length"].squeeze(-1)
    assert length[0].tolist() == [1, 2, 3, 4, 1, 2, 3, 4, 1]
    done = td["next", "done"].squeeze(-1)
    assert torch.equal(done[0], length[0] == 4)
    assert torch.allclose(td["next", "episode", "duration_s"][:, 3], torch.full((3, 1), 0.7))
    summed = td["next", "agents", "reward"][:, :4, 0].sum(1)
    assert torch.allclose(td["next", "episode", "reward"][:, 3], summed, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_the_terms_and_metrics_on_cuda_tensors_match_the_cpu():
    """Their constants are 0-dim CPU tensors (``_scalar``): they must mix with CUDA data."""
    agents = torch.tensor([[[0.0, 0.0], [1.2, 0.0]]] * B)
    command = _commands([[[1.0, 0.0], [-1.0, 0.0]]] * B)
    collision = torch.zeros(B, N, 4)
    collision[1, 0, 2] = 1.0
    after = torch.tensor([[0.5, 0.0], [2.0, 0.1], [0.0, 0.0], [2.0, 0.0]])
    done = torch.tensor([[False], [True], [True], [False]])
    terms = [
        MoveForwardReward(2.0),
        DestinationReward(10.0, 0.5, hold_steps=200),
        OpposingCommandCost(1.0),
        CollisionCost(5.0),
        CostPenalty(0.5),
    ]
    metrics = EpisodeMetrics(control_dt=0.175, max_steps=200)
    results = []
    for device in ("cpu", "cuda"):
        td, nxt = _pair(
            agents_before=agents,
            command=command,
            collision=collision,
            position_after=after,
            done=done,
            terminated=done & torch.tensor([[False], [True], [False], [False]]),
        )
        td, nxt = td.to(device), nxt.to(device)
        td = metrics._reset(td, td)
        for t in terms:
            nxt = t._step(td, nxt)
        results.append(metrics._step(td, nxt).exclude("step_count").cpu())
    for key in results[0].keys(True, True):
        torch.testing.assert_close(results[1][key], results[0][key], msg=str(key))
