"""Trainer reliability: rollback on a divergent update, stop after repeated ones, J estimates."""

import math

import pytest
import torch

from torchrl_collab.training import (
    TrainConfig,
    Trainer,
    TrainingDiverged,
    build_allocator,
    build_env,
    build_policy_and_update,
)


def _trainer(tmp_path, **overrides):
    config = TrainConfig(
        method="safe_happo",
        num_envs=4,
        rollout_steps=20,
        total_frames=400,
        eval_trials=1,
        hidden=(16,),
        epochs=1,
        progress=False,
        run_dir=str(tmp_path / "run"),
        **overrides,
    )
    env = build_env(config)
    policy, update = build_policy_and_update(config, env)
    return Trainer(
        config, env, policy, update, allocator=build_allocator(config, env.base_env.n_agents)
    ), env


class PoisonOnce:
    """Wraps an update: on the chosen calls, writes NaN into a parameter after updating."""

    def __init__(self, update, poisoned_calls):
        self.update, self.poisoned_calls, self.calls = update, set(poisoned_calls), 0

    def __call__(self, batch, budgets):
        self.calls += 1
        out = self.update(batch, budgets)
        if self.calls in self.poisoned_calls:
            with torch.no_grad():
                next(self.update.parameters()).fill_(float("nan"))
        return out

    def __getattr__(self, name):
        return getattr(self.update, name)


def test_a_divergent_update_is_rolled_back_and_training_goes_on(tmp_path):
    trainer, _ = _trainer(tmp_path)
    trainer.update = PoisonOnce(trainer.update, poisoned_calls={2})
    result = trainer.train()
    assert trainer.rollbacks == 1 and result is not None
    for p in trainer.update.update.parameters():
        assert torch.isfinite(p).all()
    rolled = [r.get("rolled_back", 0.0) for r in trainer.history]
    assert rolled == [0.0, 1.0, 0.0, 0.0, 0.0]


def test_repeated_divergence_stops_with_a_clear_error(tmp_path):
    trainer, _ = _trainer(tmp_path)
    trainer.update = PoisonOnce(trainer.update, poisoned_calls=range(1, 100))
    with pytest.raises(TrainingDiverged, match="consecutive updates"):
        trainer.train()
    assert trainer.rollbacks == trainer.max_rollbacks + 1
    # the checkpoint on disk holds the last good (finite) state
    saved = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert all(
        torch.isfinite(v).all() for v in saved["state"]["update"].values() if v.is_floating_point()
    )


def test_estimates_come_from_finished_episodes(tmp_path):
    trainer, env = _trainer(tmp_path)
    td = env.rollout(200, break_when_any_done=False)  # [4, 200]: every env ends an episode
    # no finished episode: the estimates stay unset
    first = trainer.episode_statistics(td[..., :50])
    assert first["episodes"] == 0 and trainer.estimates["J_C"] is None
    stats = trainer.episode_statistics(td)
    done = td["next", "done"].squeeze(-1)
    expected = td["next", "episode", "cost"][done].mean().item()
    assert stats["episodes"] == done.sum().item()
    assert math.isclose(trainer.estimates["J_C"], expected, rel_tol=1e-6)


def test_an_env_other_than_the_transport_env_needs_an_adapter(tmp_path):
    from torchrl_collab.training import EnvAdapter, TransportEnvAdapter

    trainer, env = _trainer(tmp_path)
    assert isinstance(trainer.env_adapter, TransportEnvAdapter)  # the default
    config = trainer.config
    with pytest.raises(TypeError, match="EnvAdapter"):
        Trainer(config, env.base_env.scene, trainer.policy, trainer.update)

    class Counting(EnvAdapter):  # the smallest adapter: episode metrics only
        def episode_statistics(self, batch):
            return {"episodes": 1.0, "episode/reward": 2.0, "episode/cost": 3.0}

    other = Trainer(config, env, trainer.policy, trainer.update, env_adapter=Counting())
    td = env.rollout(3, break_when_any_done=False)
    assert other.episode_statistics(td)["episode/reward"] == 2.0
    assert other.estimates == {"J_R": 2.0, "J_C": 3.0}
    assert (
        other._state()["env_generator"] is None and other.env_adapter.evaluate(None, config) is None
    )


def test_progress_bar_names_the_adapters_env_or_the_scene():
    pytest.importorskip("tqdm")
    from torchrl_collab.training.adapters import EnvAdapter, EpisodeSumsAdapter
    from torchrl_collab.training.trainer import _progress

    config = TrainConfig(method="uca", scene="corridor", total_frames=10)
    assert EnvAdapter.label is None and EpisodeSumsAdapter("r", "c").label is None

    class Named(EpisodeSumsAdapter):
        label = "vmas joint_passage"

    for adapter, desc in (
        (Named("r", "c"), "uca vmas joint_passage"),
        (EnvAdapter(), "uca corridor"),
    ):
        bar = _progress(config, 0, adapter.label)
        assert bar.desc == desc
        bar.close()
    assert _progress(TrainConfig(progress=False), 0, "x") is None


def test_collection_runs_torch_on_one_thread_and_the_update_on_num_threads(tmp_path):
    # torch's idle OpenMP workers spin beside MuJoCo's threads (torchrl_collab.threads)
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        trainer, env = _trainer(tmp_path, num_threads=2)
        seen = {"update": set(), "physics": set()}
        controller = env.base_env.controller
        advance = controller.advance

        class CountingUpdate(PoisonOnce):  # poisons nothing; notes the thread count
            def __call__(self, batch, budgets):
                seen["update"].add(torch.get_num_threads())
                return self.update(batch, budgets)

        def counting_advance(*args, **kwargs):
            seen["physics"].add(torch.get_num_threads())
            return advance(*args, **kwargs)

        trainer.update = CountingUpdate(trainer.update, poisoned_calls=())
        controller.advance = counting_advance
        trainer.train()
        assert seen == {"update": {2}, "physics": {1}}
        assert torch.get_num_threads() == 3  # restored
    finally:
        torch.set_num_threads(before)


def _saved_iterations(trainer, monkeypatch):
    """Record the iteration held by each checkpoint the trainer writes."""
    saved, save = [], trainer.save_checkpoint

    def counting_save():
        saved.append(trainer._last_good["counters"]["iteration"])
        return save()

    monkeypatch.setattr(trainer, "save_checkpoint", counting_save)
    return saved


@pytest.mark.parametrize(("every_s", "expected"), [(0.0, [1, 2, 3, 4, 5]), (1e9, [5])])
def test_checkpoints_every_interval_and_after_the_last_iteration(
    tmp_path, monkeypatch, every_s, expected
):
    trainer, _ = _trainer(tmp_path, checkpoint_every_s=every_s)
    saved = _saved_iterations(trainer, monkeypatch)
    trainer.train()
    assert saved == expected
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["state"]["counters"]["iteration"] == 5 and len(state["history"]) == 5


def test_a_failed_run_is_checkpointed_at_its_last_good_iteration(tmp_path, monkeypatch):
    trainer, _ = _trainer(tmp_path, checkpoint_every_s=1e9)
    trainer.max_rollbacks = 0
    trainer.update = PoisonOnce(trainer.update, poisoned_calls={3})
    saved = _saved_iterations(trainer, monkeypatch)
    with pytest.raises(TrainingDiverged):
        trainer.train()
    assert saved == [2]  # the poisoned third update is not what the checkpoint holds
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["state"]["counters"]["iteration"] == 2
    assert len(state["history"]) == 2
    assert all(
        torch.isfinite(v).all() for v in state["state"]["update"].values() if v.is_floating_point()
    )


def test_the_rollback_snapshot_is_a_deep_copy_of_the_state():
    import copy
    from collections import OrderedDict

    from torchrl_collab.training.trainer import snapshot

    weight = torch.arange(3.0)
    state = {
        "update": OrderedDict(w=weight),
        "optimizers": {"actor": [{"state": {0: {"exp_avg": torch.ones(2)}}, "lr": 0.1}]},
        "last_shares": (torch.tensor([0.5, 0.5]), None),
        "counters": {"iteration": 3, "elapsed": math.inf},
    }
    copied, reference = snapshot(state), copy.deepcopy(state)
    assert type(copied["update"]) is OrderedDict and type(copied["last_shares"]) is tuple
    weight.add_(1.0)  # the live state moves on
    state["optimizers"]["actor"][0]["state"][0]["exp_avg"].mul_(5.0)
    state["optimizers"]["actor"][0]["lr"] = 0.2
    state["counters"]["iteration"] = 4

    def same(a, b):
        if isinstance(a, torch.Tensor):
            return torch.equal(a, b)
        if isinstance(a, dict):
            return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
        if isinstance(a, (list, tuple)):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
        return a == b

    assert same(copied, reference)  # what deepcopy kept, untouched by the changes
    assert not same(copied, state)


def test_the_snapshot_keeps_a_module_state_dicts_versions():
    from torchrl_collab.training.trainer import snapshot

    module = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2))
    state = module.state_dict()
    copied = snapshot(state)
    assert copied._metadata == state._metadata  # load_state_dict reads the versions
    module.load_state_dict(copied)  # loads as the original would
