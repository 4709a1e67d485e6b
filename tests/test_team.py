"""Heterogeneous teams: per-robot RobotSpec, bounds and force limits reaching the actuators,
the specs, the old single-spec API, bad input, and --team in the recipes."""

import dataclasses
import json

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_collab.envs import (
    ROBOT_FEATURES,
    SLOW_ROBOT,
    TEAMS,
    WEAK_FOLLOWER,
    Region,
    RobotSpec,
    TeamSpec,
    TransportEnv,
    TransportScene,
    make_env,
)
from torchrl_collab.training import TrainConfig, build_env, parse_config

#: Nothing in reach: the robots move freely.
OPEN = TransportScene("open", (), Region((0.0, 0.0), (1.0, 1.0)), (1e3, 0.0), (-20, 20, -20, 20))
YAW_RATE = ROBOT_FEATURES.index("yaw_rate")


def saturate(env, axis: int, steps: int):
    """Command far past every bound on one axis; the robots' observations at each step."""
    td = env.reset()
    action = torch.zeros(env.num_envs, env.n_agents, 3)
    action[..., axis] = 10.0
    out = []
    for _ in range(steps):
        td["agents", "action"] = action
        td = env.step(td)["next"]
        out.append(td["agents"].clone())
    return out


def test_hetero_team_specs_check_and_observations_keep_their_shape():
    hetero = TransportEnv("gate", num_envs=3, seed=0, team="hetero", num_threads=1)
    check_env_specs(hetero)
    check_env_specs(make_env("gate", num_envs=2, seed=0, team=TEAMS["hetero"], num_threads=1))
    same = TransportEnv("gate", num_envs=3, seed=0, num_threads=1)
    assert hetero.observation_spec == same.observation_spec
    high = hetero.action_spec["agents", "action"].space.high[0]
    assert torch.allclose(high, torch.tensor([[1.0, 0.5, 1.5], [0.6, 0.3, 0.9]]))


def team_speed_when_one_pulls(team: str, puller: int, steps: int = 20) -> torch.Tensor:
    """Robot ``puller`` commands full speed ahead, the other robot a standstill; the team's
    speed (the norm of the robots' mean velocity) after ``steps`` steps, ``[num_envs]``."""
    env = TransportEnv(OPEN, num_envs=3, seed=0, team=team, num_threads=1)
    td = env.reset()
    action = torch.zeros(env.num_envs, 2, 3)
    action[:, puller, 0] = 10.0
    for _ in range(steps):
        td["agents", "action"] = action
        td = env.step(td)["next"]
    return td["agents", "velocity"].mean(-2).norm(dim=-1)


def test_the_follower_team_goes_where_its_leader_goes():
    # the weak follower (22.5 N) cannot hold the leader (150 N) back, nor pull it along
    assert TEAMS["follower"].robot_specs == (RobotSpec(), WEAK_FOLLOWER)
    leader = team_speed_when_one_pulls("follower", 0)
    follower = team_speed_when_one_pulls("follower", 1)
    assert (leader > 0.65).all() and (follower < 0.2).all(), (leader, follower)
    # two equal robots: either one pulls the team at half its speed (0.5 m/s)
    equal = torch.stack([team_speed_when_one_pulls("default", i) for i in (0, 1)])
    assert torch.allclose(equal, torch.tensor(0.5), atol=0.02), equal


def payload_path(cart_action: torch.Tensor, steps: int = 12) -> torch.Tensor:
    """The cart team's payload (x, y) over ``steps`` steps from the same reset: robot 0
    drives forward and turns, the cart commands ``cart_action`` ``[3]``; ``[steps, 3, 2]``."""
    env = TransportEnv(OPEN, num_envs=3, seed=0, team="cart", num_threads=1)
    td = env.reset()
    action = torch.zeros(env.num_envs, 2, 3)
    action[:, 0] = torch.tensor([1.0, 0.2, 0.5])
    action[:, 1] = cart_action
    path = []
    for _ in range(steps):
        td["agents", "action"] = action
        td = env.step(td)["next"]
        path.append(td["payload", "position"].clone())
        # the cart's heading is the rod's: a fixed platform
        torch.testing.assert_close(
            td["agents", "yaw"][:, 1], td["payload", "yaw"], atol=2e-3, rtol=0
        )
    return torch.stack(path)


def test_the_cart_is_towed_whatever_it_commands():
    quiet = payload_path(torch.zeros(3))
    loud = payload_path(torch.tensor([-1.0, 1.0, -1.0]) * 10)  # clipped to its bounds
    travel = (quiet[-1] - quiet[0]).norm(dim=-1)
    # its 1.5 N against the tow: a few cm over the metre or more the leader pulls it
    deviation = (loud - quiet).norm(dim=-1).amax(0)
    assert (travel > 1.0).all() and (deviation < 0.1 * travel).all(), (travel, deviation)
    # a robot on a rotating platform keeps its own heading instead
    td = TransportEnv(OPEN, num_envs=3, seed=0, team="follower", num_threads=1).reset()
    assert (td["agents", "yaw"][:, 1] - td["payload", "yaw"]).abs().max() > 0.1
    with pytest.raises(ValueError, match=r"platform must be one of \['rotating', 'fixed'\]"):
        RobotSpec(platform="welded")


def test_per_robot_bounds_and_force_limits_reach_the_actuators():
    env = TransportEnv("gate", num_envs=2, seed=0, team="hetero", num_threads=1)
    model = env.mj_model
    limits = [
        [float(model.actuator(f"robot{i}_{a}").forcerange[1]) for a in ("vx", "vy", "yaw_rate")]
        for i in range(2)
    ]
    assert limits == [[150.0, 150.0, 30.0], [60.0, 60.0, 12.0]]
    # each robot turns freely under its platform: under a saturating yaw command each
    # reaches its own bound and never exceeds it
    rates = torch.stack([td["observation"][..., YAW_RATE] for td in saturate(env, 2, 6)])
    bounds = torch.tensor([1.5, 0.9])
    assert (rates <= bounds + 1e-3).all()
    assert torch.allclose(rates[-1], bounds.expand(2, 2), atol=1e-3)


@pytest.mark.parametrize("spec", [RobotSpec(), SLOW_ROBOT], ids=["default", "slow"])
def test_a_robot_achieved_speed_respects_its_own_limit(spec):
    env = TransportEnv(OPEN, num_envs=2, seed=0, team=TeamSpec(robots=(spec,)), num_threads=1)
    speeds = torch.stack([td["velocity"].norm(dim=-1) for td in saturate(env, 0, 8)])
    assert (speeds <= spec.max_speed + 1e-3).all()
    assert torch.allclose(speeds[-1], torch.full((2, 1), spec.max_speed), atol=1e-3)


def test_the_force_limit_bounds_the_acceleration():
    weak = RobotSpec(max_force=15.0)  # a <= 15 N / 15 kg = 1 m/s^2 (the puck adds mass)
    env = TransportEnv(OPEN, num_envs=1, seed=0, team=TeamSpec(robots=(weak,)), num_threads=1)
    first = saturate(env, 0, 1)[0]["velocity"].norm(dim=-1)
    assert float(first.max()) <= 1.0 * env.control_dt + 1e-3


def test_the_single_spec_api_still_works():
    team = TeamSpec(robot=RobotSpec(max_speed=0.8))
    assert team.n_robots == 2 and team.robot_specs == (team.robot, team.robot)
    assert team.command_bounds[:, 0].tolist() == [0.8, 0.8]
    assert len(TeamSpec(n_robots=3).robot_specs) == 3 and TeamSpec() == TeamSpec(n_robots=2)
    hetero = TEAMS["hetero"]
    assert hetero.robot == RobotSpec() and hetero.robot_specs[1] is SLOW_ROBOT
    wider = dataclasses.replace(hetero, link_length=1.5)  # robot is filled in: still valid
    assert wider.robot_specs == hetero.robot_specs and wider.link_length == 1.5


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"robots": ()}, "one or more RobotSpec"),
        ({"robots": (RobotSpec(), "slow")}, "one or more RobotSpec"),
        ({"robots": (RobotSpec(), SLOW_ROBOT), "n_robots": 3}, r"n_robots \(3\) must equal"),
        ({"robots": (SLOW_ROBOT,), "robot": RobotSpec(mass=20.0)}, "not both"),
    ],
)
def test_bad_team_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TeamSpec(**kwargs)


def test_bad_robot_and_team_names():
    with pytest.raises(ValueError, match="max_force must be None or > 0"):
        RobotSpec(max_force=0.0)
    with pytest.raises(
        ValueError, match=r"team must be one of \['default', 'hetero', 'follower', 'cart'\]"
    ):
        TransportEnv("gate", num_envs=1, team="trio")
    with pytest.raises(ValueError, match="--team must be one of"):
        TrainConfig(team="trio")
    with pytest.raises(ValueError, match="--team hetero .* --robot go2"):
        TrainConfig(team="hetero", robot="go2")


def test_team_flag_builds_the_team(capsys):
    config = parse_config(
        ["--team", "hetero", "--num-envs", "2"], description="t", defaults=TrainConfig()
    )
    assert build_env(config, num_envs=1).base_env.team == TEAMS["hetero"]
    with pytest.raises(SystemExit):
        parse_config(["--team", "trio"], description="t", defaults=TrainConfig())
    assert (
        "--team must be one of ['default', 'hetero', 'follower', 'cart']" in capsys.readouterr().err
    )


@pytest.mark.slow
def test_a_recipe_trains_and_evaluates_the_hetero_team(tmp_path, load_recipe, read_json):
    run = tmp_path / "hetero"
    tiny = ["--num-envs", "4", "--rollout-steps", "25", "--total-frames", "100"]
    tiny += ["--eval-trials", "2", "--no-progress", "--hidden", "8", "--epochs", "1"]
    load_recipe("gate_safe_happo").main(tiny + ["--team", "hetero", "--run-dir", str(run)])
    assert read_json(run / "config.json")["team"] == "hetero"
    assert read_json(run / "summary.json")["trials"] == 2
    out = tmp_path / "eval.json"
    load_recipe("evaluate").main(
        [
            "--checkpoint",
            str(run / "checkpoint.pt"),
            "--trials",
            "2",
            "--json",
            str(out),
            "--num-threads",
            "1",
        ]
    )
    assert json.loads(out.read_text())["trials"] == 2
