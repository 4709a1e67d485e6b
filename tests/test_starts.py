"""Hard-start replay: its settings, the buffer's draw and the env's record of hard episodes."""

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_collab.envs import HardStartReplay, TransportEnv
from torchrl_collab.envs.scenes import Region
from torchrl_collab.envs.starts import HardStartBuffer
from torchrl_collab.training import TrainConfig
from torchrl_collab.training.builders import build_env

REGION = Region((-2.0, 0.0), (0.5, 1.0))
FULL = (-math.pi, math.pi)


def starts(k: int, x: float = -2.0, heading: float = 0.0) -> TensorDict:
    return TensorDict(
        centre=torch.tensor([[x, 0.0]], dtype=torch.float64).repeat(k, 1),
        heading=torch.full((k,), heading, dtype=torch.float64),
        yaw=torch.full((k, 2), heading, dtype=torch.float64),
        batch_size=[k],
    )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(fraction=1.0), "fraction must lie in"),
        (dict(fraction=-0.1), "fraction must lie in"),
        (dict(fraction=0.2, capacity=0), "capacity must be an integer >= 1"),
        (dict(fraction=0.2, capacity=True), "capacity must be an integer >= 1"),
        (dict(fraction=0.2, clearance=-1.0), "clearance must be a finite number >= 0"),
        (dict(fraction=0.2, jitter_angle=math.nan), "jitter_angle must be a finite"),
        (dict(fraction=0.2, timeouts=1), "timeouts must be True or False"),
    ],
)
def test_settings_reject_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HardStartReplay(**kwargs)


def test_empty_buffer_draws_the_fresh_starts():
    buffer = HardStartBuffer(HardStartReplay(0.9), REGION, FULL, FULL)
    fresh = starts(8)
    drawn, replayed = buffer.draw(fresh, torch.Generator().manual_seed(0))
    assert not replayed.any()
    assert (drawn == fresh).all()


def test_records_only_the_hard_starts_and_drops_the_oldest():
    buffer = HardStartBuffer(HardStartReplay(0.5, capacity=3), REGION, FULL, FULL)
    buffer.record(starts(4, x=-2.1), torch.tensor([True, False, True, False]))
    assert len(buffer) == 2
    buffer.record(starts(2, x=-2.2), torch.tensor([True, True]))
    assert len(buffer) == 3
    # the two oldest went first: one -2.1 is left beside the two -2.2
    kept = sorted(buffer._starts[:]["centre"][:, 0].tolist())
    assert kept == pytest.approx([-2.2, -2.2, -2.1])


def test_draw_replaces_the_fraction_with_recorded_starts():
    settings = HardStartReplay(0.3, jitter_position=0.0, jitter_angle=0.0)
    buffer = HardStartBuffer(settings, REGION, FULL, FULL)
    buffer.record(starts(1, x=-1.75, heading=1.0), torch.tensor([True]))
    drawn, replayed = buffer.draw(starts(20_000), torch.Generator().manual_seed(0))
    assert replayed.float().mean().item() == pytest.approx(0.3, abs=0.015)
    assert (drawn["centre"][replayed, 0] == -1.75).all()
    assert (drawn["heading"][replayed] == 1.0).all() and (drawn["yaw"][replayed] == 1.0).all()
    assert (drawn["centre"][~replayed, 0] == -2.0).all()
    assert (drawn["heading"][~replayed] == 0.0).all()


def test_jitter_keeps_starts_in_the_scene_ranges():
    settings = HardStartReplay(0.99, jitter_position=1.0, jitter_angle=2.0)
    narrow = (-0.5, 0.5)
    buffer = HardStartBuffer(settings, REGION, FULL, narrow)
    buffer.record(starts(1, x=-1.55, heading=3.1), torch.tensor([True]))  # near the edges
    drawn, replayed = buffer.draw(starts(5_000), torch.Generator().manual_seed(1))
    centre = drawn["centre"][replayed]
    assert (centre[:, 0] >= -2.5).all() and (centre[:, 0] <= -1.5).all()
    assert (centre[:, 1] >= -1.0).all() and (centre[:, 1] <= 1.0).all()
    heading, yaw = drawn["heading"][replayed], drawn["yaw"][replayed]
    assert (heading >= -math.pi).all() and (heading < math.pi).all()
    assert (yaw >= -0.5).all() and (yaw <= 0.5).all()
    # the jitter moved them: a full-turn heading wraps (3.1 + noise crosses pi), a range clamps
    assert (heading < 0).any() and (heading > 3.0).any()
    assert centre[:, 0].std() > 0.1


def test_env_replays_the_starts_of_hard_episodes():
    # clearance 2 m exceeds the reported cutoff (1 m): every episode is hard
    settings = HardStartReplay(0.99, clearance=2.0, jitter_position=0.0, jitter_angle=0.0)
    env = TransportEnv("gate", num_envs=16, seed=0, max_steps=2, hard_starts=settings)
    td = env.reset()
    first = td["payload", "position"].clone()
    assert len(env.hard_starts) == 0  # the first reset records nothing
    for _ in range(2):
        td["agents", "action"] = torch.zeros(16, 2, 3)
        _, td = env.step_and_maybe_reset(td)
    assert len(env.hard_starts) == 16
    second = td["payload", "position"]
    # each new start is one of the recorded ones (or, rarely, fresh)
    matches = (second[:, None] - first[None]).norm(dim=-1).min(-1).values < 1e-5
    assert matches.float().mean() > 0.9


def test_env_records_nothing_far_from_obstacles_and_keeps_the_uniform_draw():
    settings = HardStartReplay(0.5, clearance=0.0)  # contacts only
    env = TransportEnv("gate", num_envs=16, seed=3, max_steps=2, hard_starts=settings)
    plain = TransportEnv("gate", num_envs=16, seed=3, max_steps=2)
    td, td_plain = env.reset(), plain.reset()
    # with an empty buffer the draws are those of an env without the replay
    assert torch.equal(td["agents", "position"], td_plain["agents", "position"])
    for _ in range(4):  # standing still at the start touches nothing
        td["agents", "action"] = torch.zeros(16, 2, 3)
        _, td = env.step_and_maybe_reset(td)
    assert len(env.hard_starts) == 0


@pytest.mark.parametrize("timeouts", [False, True])
def test_env_records_episodes_that_ran_out_of_time_only_with_timeouts(timeouts):
    # standing still at the start touches nothing: only the step limit makes it hard
    settings = HardStartReplay(0.5, clearance=0.0, timeouts=timeouts)
    env = TransportEnv("gate", num_envs=16, seed=3, max_steps=2, hard_starts=settings)
    td = env.reset()
    for _ in range(3):  # two steps to the limit, then the reset that records them
        td["agents", "action"] = torch.zeros(16, 2, 3)
        _, td = env.step_and_maybe_reset(td)
    assert len(env.hard_starts) == (16 if timeouts else 0)


def test_env_does_not_record_episodes_that_arrived_as_timeouts():
    settings = HardStartReplay(0.5, clearance=0.0, timeouts=True)
    # every start lies within 100 m of the destination: each episode arrives at its first step
    env = TransportEnv(
        "gate", num_envs=16, seed=3, max_steps=1, arrival_radius=100.0, hard_starts=settings
    )
    td = env.reset()
    for _ in range(3):
        td["agents", "action"] = torch.zeros(16, 2, 3)
        out, td = env.step_and_maybe_reset(td)
        assert out["next", "terminated"].all()
    assert len(env.hard_starts) == 0


def test_env_rejects_a_bad_hard_starts_argument():
    with pytest.raises(ValueError, match="hard_starts must be None or a HardStartReplay"):
        TransportEnv("gate", num_envs=2, hard_starts=0.25)


def test_training_env_has_the_replay_and_the_config_checks_it():
    env = build_env(TrainConfig(num_envs=4, hard_start_fraction=0.25, hard_start_capacity=7))
    assert env.base_env.hard_starts.settings == HardStartReplay(0.25, capacity=7)
    config = TrainConfig(num_envs=4, hard_start_fraction=0.25, hard_start_timeouts=True)
    assert build_env(config).base_env.hard_starts.settings.timeouts
    assert build_env(TrainConfig(num_envs=4, hard_start_fraction=0.0)).base_env.hard_starts is None
    with pytest.raises(ValueError, match="--hard-start-fraction must be in"):
        TrainConfig(hard_start_fraction=1.0)


def test_env_replays_the_layout_with_the_start_in_a_scene_with_movable_obstacles():
    settings = HardStartReplay(0.99, clearance=2.0, jitter_position=0.0, jitter_angle=0.0)
    env = TransportEnv("forest", num_envs=6, seed=0, max_steps=1, hard_starts=settings)
    td = env.reset()
    first_layout = env.obstacle_layout.clone()  # [6, trees, 2]
    first_start = td["payload", "position"].clone()
    td["agents", "action"] = torch.zeros(6, 2, 3)
    _, td = env.step_and_maybe_reset(td)
    layout, start = env.obstacle_layout, td["payload", "position"]
    for i in range(6):
        j = (start[i] - first_start).norm(dim=-1).argmin()
        if (start[i] - first_start[j]).norm() < 1e-5:  # a replayed start keeps its trees
            assert torch.allclose(layout[i], first_layout[j])
    replayed = (start[:, None] - first_start[None]).norm(dim=-1).min(-1).values < 1e-5
    assert replayed.sum() >= 4
