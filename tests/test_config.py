"""TrainConfig: every flag acts; the defaults build what the recipes built before."""

import math

import pytest
import torch

from torchrl_collab.envs import make_env
from torchrl_collab.modules import make_agent_actors
from torchrl_collab.objectives import make_mappo_modules
from torchrl_collab.training import TrainConfig, build_policy_and_update, parse_config


@pytest.fixture(scope="module")
def gate_env():
    return make_env("gate", num_envs=2, seed=0, num_threads=1)


def _state(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


@pytest.mark.parametrize("method", ["safe_happo", "mappo"])
def test_default_init_log_std_reproduces_the_previous_initialisation(gate_env, method):
    # before --init-log-std acted, the builders called these with their default std 0.5
    torch.manual_seed(3)
    if method == "mappo":
        before, _ = make_mappo_modules(gate_env, num_cells=(16,))
    else:
        before = make_agent_actors(gate_env, num_cells=(16,))
    torch.manual_seed(3)
    after, _ = build_policy_and_update(TrainConfig(method=method, hidden=(16,)), gate_env)
    expected, got = _state(before), _state(after)
    assert expected.keys() == got.keys()
    for key in expected:
        assert torch.equal(expected[key], got[key]), key
    assert TrainConfig().init_log_std == math.log(0.5)


@pytest.mark.parametrize("method", ["safe_happo", "mappo"])
def test_init_log_std_sets_the_actors_initial_std(gate_env, method):
    policy, _ = build_policy_and_update(
        TrainConfig(method=method, hidden=(16,), init_log_std=-1.0), gate_env)
    scales = [p for name, p in policy.named_parameters() if "state_independent_scale" in name]
    assert len(scales) == (1 if method == "mappo" else 2)
    for scale in scales:  # the parameter is the log-std (scale_mapping="exp")
        torch.testing.assert_close(scale, torch.full_like(scale, -1.0))
    td = gate_env.reset()
    actor = policy if method == "mappo" else policy.actors[0]
    data = td if method == "mappo" else policy.views[0].select(td, *actor.in_keys)
    std = actor.get_dist(data).base_dist.scale
    torch.testing.assert_close(std, torch.full_like(std, math.exp(-1.0)))


def test_device_other_than_cpu_is_a_clear_error(capsys):
    with pytest.raises(ValueError, match="--device must be 'cpu'.*got 'cuda'"):
        TrainConfig(device="cuda")
    with pytest.raises(SystemExit):
        parse_config(["--device", "cuda:0"], description="", defaults=TrainConfig())
    assert "--device must be 'cpu'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--init-log-std must be a finite number"):
        TrainConfig(init_log_std=float("nan"))
