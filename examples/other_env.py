"""The same safe losses on an env this project did not write: VMAS ``joint_passage``.

VMAS (Bettini et al.) is a vectorised 2-D simulator in torch; in ``joint_passage`` two
agents joined by a rigid link must pass a gap in a wall. TorchRL wraps it as
``VmasEnv`` with the group layout this library uses (``(group, "observation")``
``[B, n, obs]``, ``(group, "action")``, ``(group, "reward")``). Five TorchRL transforms
make it a constrained task for ``SequentialHAPPOUpdate``:

    ClipTransform             actions clipped into VMAS's range on their way to the env
                              (the batch keeps the sampled ones, so log-probs stay exact)
    StepCounter               the time limit as *truncation* (VMAS's own max_steps would
                              report it as termination, and GAE would not bootstrap)
    CollisionPenaltyAsCost    (this file) VMAS's collision penalty moved out of the reward
                              into ``(group, "cost")`` (a constraint, not a penalty), plus
                              the episode cost
    RewardSum                 the episode reward, for J_R
    FlattenObservation        ``"state"``: every agent's observation, for the critics

The actors, critics, GAE, HAPPO losses, multipliers, the allocator and the ``Trainer``
(logging, checkpoints, rollback, evaluation, figures) are exactly the ones the transport
recipes use; only the group name and keys are read from the env, and an
``EpisodeSumsAdapter`` tells the Trainer where the episode sums are and how to evaluate.

    pip install vmas                                   # (the ``vmas`` extra)
    python examples/other_env.py                       # 1M frames, 300 envs: ~11 min*
    python examples/other_env.py --smoke

Outputs in ``--run-dir``: ``history.json`` and ``eval.json`` (deterministic policy:
``passed_rate``, ``collision_rate``, ``episode_reward``, ``episode_cost``), and the
Trainer's ``config.json``, ``checkpoint.pt``, ``summary.json``, ``logs/`` and figures.
(*) wall-clock time measured on 2 CPU cores (VMAS steps 300 envs at ~3.4k env-steps/s there).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded
from torchrl.envs import (
    ClipTransform,
    Compose,
    FlattenObservation,
    RewardSum,
    StepCounter,
    Transform,
    TransformedEnv,
)
from torchrl.envs.libs.vmas import VmasEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_collab.modules import make_agent_actors, make_critic
from torchrl_collab.objectives import SequentialHAPPOUpdate
from torchrl_collab.training import EpisodeSumsAdapter, TrainConfig, Trainer, build_allocator


class CollisionPenaltyAsCost(Transform):
    """Moves a penalty term out of the reward into a cost: ``cost = -penalty >= 0``.

    VMAS reports its collision penalty (``collision_reward`` per contact, negative)
    under ``(group, "info", "collision_rew")``; it is already inside the reward. This
    transform takes it out of ``(group, "reward")``, writes it as ``(group, "cost")``
    (an observation entry, the library's convention) and sums it over the episode at
    ``(group, "episode_cost")``.
    """

    def __init__(self, group: str = "agents", *, penalty_key: str = "collision_rew"):
        self.group = group
        self.penalty_key = (group, "info", penalty_key)
        self.cost_key, self.episode_key = (group, "cost"), (group, "episode_cost")
        super().__init__(in_keys=[self.penalty_key], out_keys=[self.cost_key, self.episode_key])

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        penalty = next_tensordict.get(self.penalty_key)  # [*B, n, 1], <= 0
        reward = next_tensordict.get((self.group, "reward"))
        next_tensordict.set((self.group, "reward"), reward - penalty)
        next_tensordict.set(self.cost_key, -penalty)
        so_far = tensordict.get(self.episode_key, None)
        next_tensordict.set(self.episode_key, -penalty if so_far is None else so_far - penalty)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        shape = (*tensordict_reset.get(self.group).batch_size, 1)
        tensordict_reset.set(self.cost_key, torch.zeros(shape))
        tensordict_reset.set(self.episode_key, torch.zeros(shape))
        return tensordict_reset

    def transform_observation_spec(self, spec):
        group = spec[self.group]
        group["cost"] = Unbounded((*group.shape, 1), device=spec.device)
        group["episode_cost"] = Unbounded((*group.shape, 1), device=spec.device)
        return spec


def make_vmas_env(*, num_envs: int, max_steps: int, seed: int) -> TransformedEnv:
    """``joint_passage`` with a collision cost and a ``"state"`` for the critics."""
    # collision_reward: the per-contact penalty VMAS computes (0 by default: none)
    base = VmasEnv(
        "joint_passage",
        num_envs=num_envs,
        continuous_actions=True,
        seed=seed,
        collision_reward=-1.0,
    )
    group = next(iter(base.group_map))  # VMAS names its group "agents"
    bound = base.full_action_spec[group, "action"].space.high.max().item()
    return TransformedEnv(
        base,
        Compose(
            # VMAS rejects out-of-range actions; the Gaussian actors' samples are unbounded
            ClipTransform(in_keys_inv=[(group, "action")], low=-bound, high=bound),
            StepCounter(max_steps=max_steps),
            CollisionPenaltyAsCost(group),
            RewardSum(in_keys=[(group, "reward")], out_keys=[(group, "episode_reward")]),
            FlattenObservation(-2, -1, in_keys=[(group, "observation")], out_keys=["state"]),
        ),
    )


SMOKE = dict(
    total_frames=128,
    num_envs=8,
    rollout_steps=8,
    max_steps=6,
    eval_envs=4,
    epochs=1,
    hidden=[32, 32],
)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--total-frames", type=int, default=1_000_000)
    parser.add_argument("--num-envs", type=int, default=300)
    parser.add_argument("--rollout-steps", type=int, default=100)
    parser.add_argument("--max-steps", type=int, default=200, help="episode length")
    parser.add_argument("--eval-envs", type=int, default=30, help="episodes of the evaluation")
    parser.add_argument("--cost-limit", type=float, default=2.0, help="u: contacts per episode")
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--hidden", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", default="runs/other_env")
    parser.add_argument("--smoke", action="store_true", help="tiny budgets, one thread")
    args = parser.parse_args(argv)
    if args.smoke:
        vars(args).update(SMOKE)
    return args


def evaluate_vmas(policy, *, group: str, episodes: int, max_steps: int, seed: int) -> dict:
    """One deterministic episode in each of ``episodes`` envs: the team's rates and sums."""
    env = make_vmas_env(num_envs=episodes, max_steps=max_steps, seed=seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(max_steps, policy, break_when_any_done=False)
    nxt = rollout["next"]
    first_end = nxt["done"].squeeze(-1).float().argmax(-1)  # [episodes]
    in_episode = torch.arange(rollout.shape[1])[None] <= first_end[:, None]
    ids = torch.arange(episodes)
    team = nxt[group][ids, first_end]  # the episode's last step; team values on every agent
    passed = (nxt[group, "info", "passed"][..., 0, 0] > 0) & in_episode  # [episodes, T]
    return {
        "passed_rate": 100 * passed.any(-1).float().mean().item(),
        "collision_rate": 100 * (team["episode_cost"][:, 0, 0] > 0).float().mean().item(),
        "episode_reward": team["episode_reward"][:, 0, 0].mean().item(),
        "episode_cost": team["episode_cost"][:, 0, 0].mean().item(),
        "episodes": episodes,
    }


def main(argv=None):
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    if args.smoke:
        torch.set_num_threads(1)
    # The run's budget and the update's hyperparameters; TrainConfig's transport-only
    # fields (scene, num_threads, cost_penalty) do not apply to VMAS and stay unused.
    config = TrainConfig(
        method="uca",
        total_frames=args.total_frames,
        num_envs=args.num_envs,
        rollout_steps=args.rollout_steps,
        seed=args.seed,
        run_dir=args.run_dir,
        eval_trials=args.eval_envs,
        progress=not args.smoke,
        cost_limit=args.cost_limit,
        epochs=args.epochs,
        minibatches=2,
        hidden=tuple(args.hidden),
        lagrangian_lr=0.05,
        lagrangian_max=100.0,
        lagrangian_max_step=0.0,
    )

    env = make_vmas_env(num_envs=config.num_envs, max_steps=args.max_steps, seed=config.seed)
    group = next(iter(env.base_env.group_map))
    # The library's modules, on VMAS's group: one actor per agent, critics on "state".
    policy = make_agent_actors(
        env, group=group, num_cells=config.hidden, init_scale=math.exp(config.init_log_std)
    )
    update = SequentialHAPPOUpdate(
        policy,
        make_critic(env, num_cells=config.hidden),
        make_critic(env, value_key="cost_value", num_cells=config.hidden),
        lagrangian=True,
        lr=config.actor_lr,
        critic_lr=config.critic_lr,
        num_epochs=config.epochs,
        num_minibatches=config.minibatches,
        clip_epsilon=config.clip_epsilon,
        entropy_coeff=config.entropy_coeff,
        gamma=config.gamma,
        lmbda=config.gae_lambda,
        max_grad_norm=config.max_grad_norm,
        multiplier_init=config.lagrangian_init,
        multiplier_lr=config.lagrangian_lr,
        multiplier_max=config.lagrangian_max,
        multiplier_max_step=config.lagrangian_max_step or None,
        budget_horizon=config.budget_horizon,
        seed=config.seed,
    )
    # The estimator reads the env's keys; with another group name only these change.
    update.estimator.set_keys(
        reward=(group, "reward"),
        cost=(group, "cost"),
        advantage=(group, "advantage"),
        value_target=(group, "value_target"),
        cost_advantage=(group, "cost_advantage"),
        cost_value_target=(group, "cost_value_target"),
    )
    allocator = build_allocator(config, policy.n_agents)  # "uca": UniformAllocator

    # The library's Trainer runs the loop (as for the transport recipes); the adapter tells
    # it where VMAS keeps the episode sums (team values broadcast per agent) and how to
    # evaluate.
    adapter = EpisodeSumsAdapter(
        (group, "episode_reward"),
        (group, "episode_cost"),
        evaluate=lambda policy, config: evaluate_vmas(
            policy,
            group=group,
            episodes=config.eval_trials,
            max_steps=args.max_steps,
            seed=config.evaluation_seed,
        ),
    )
    trainer = Trainer(config, env, policy, update, allocator=allocator, env_adapter=adapter)
    result = trainer.train()
    history = trainer.history
    for row in history:
        lambdas = [round(row[f"agents/lagrange_multiplier/{i}"], 3) for i in range(policy.n_agents)]
        print(
            f"frames {row['frames']:>8}  J_R {row['J_R']:7.2f}  J_C {row['J_C']:6.2f}  "
            f"lambda {lambdas}"
        )
    (Path(config.run_dir) / "history.json").write_text(json.dumps(history, indent=1) + "\n")
    print(result)
    return result, history


if __name__ == "__main__":
    main()
