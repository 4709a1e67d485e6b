"""A complete safe multi-agent training loop, composed by hand from the library's objects.

The shipped recipe (``recipes/gate_safe_happo.py``) hides the loop inside ``Trainer``.
Here it is written out, so you can see what each object does and swap any of them:

    make_env("gate")           TransportEnv + the paper's reward/cost terms + episode metrics
    make_agent_actors(env)     one independent Gaussian actor per robot (MultiAgentPolicy)
    make_critic(env) x 2       centralised V_R(s) and V_C(s)
    SequentialHAPPOUpdate      RewardCostGAE inside; random agent order, correction factor,
                               one Lagrange multiplier and one budget per robot
    FixedAllocator([0.8, 0.2]) a hand-set budget split instead of the paper's EI search:
                               robot 0 may spend 80% of the team's remaining cost budget
    Collector (TorchRL)        batches of [num_envs, rollout_steps] frames
    evaluate                   the paper's Table II row on unseen initial positions

Each iteration: collect -> J_R, J_C from the episodes that ended -> d = u - J_C ->
budgets c_i = share_i * d -> update(batch, budgets) -> log.

The loop is written out once here on purpose. The same objects run under the library's
``Trainer`` (logging, atomic checkpoints, ``--resume``, rollback on divergence, evaluation,
figures) with ``Trainer(config, env, policy, update, allocator=allocator).train()``; for an
env other than the transport env, give it an ``EnvAdapter`` (``examples/other_env.py``).

    python examples/compose_recipe.py                      # 3M frames, 300 envs: ~10 min*
    python examples/compose_recipe.py --total-frames 600000 --num-envs 100
    python examples/compose_recipe.py --smoke              # seconds: checks that it runs

Outputs in ``--run-dir``: ``logs/`` (TorchRL CSV logger), ``checkpoint.pt``, ``eval.json``.
(*) wall-clock times measured on 2 CPU cores.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.record.loggers import CSVLogger

from torchrl_collab.allocation import FixedAllocator
from torchrl_collab.envs import make_env
from torchrl_collab.evaluation import evaluate
from torchrl_collab.modules import make_agent_actors, make_critic
from torchrl_collab.objectives import SequentialHAPPOUpdate
from torchrl_collab.training import flatten_diagnostics

# Short episodes in the smoke run, so that some end within its two batches.
SMOKE = dict(
    total_frames=256,
    num_envs=8,
    rollout_steps=16,
    max_steps=12,
    eval_trials=2,
    epochs=1,
    hidden=[32, 32],
)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--total-frames", type=int, default=3_000_000)
    parser.add_argument("--num-envs", type=int, default=300, help="300 in the paper")
    parser.add_argument("--rollout-steps", type=int, default=100, help="steps per env per batch")
    parser.add_argument("--max-steps", type=int, default=200, help="episode length (paper: 200)")
    parser.add_argument("--eval-trials", type=int, default=30, help="30 in the paper")
    parser.add_argument("--cost-limit", type=float, default=5.0, help="u, episode-cost units")
    parser.add_argument("--shares", type=float, nargs="+", default=[0.8, 0.2])
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--hidden", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", default="runs/compose_recipe")
    parser.add_argument("--smoke", action="store_true", help="tiny budgets, one thread")
    args = parser.parse_args(argv)
    if args.smoke:
        vars(args).update(SMOKE)
    return args


def main(argv=None):
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    if args.smoke:
        torch.set_num_threads(1)
    run_dir = Path(args.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)

    # The env: batched MuJoCo + r_f, r_d, c_m, c_c + ("episode", ...) metrics.
    env = make_env(
        "gate",
        num_envs=args.num_envs,
        seed=args.seed,
        max_steps=args.max_steps,
        num_threads=1 if args.smoke else None,
    )
    # The networks: decentralised actors, centralised critics reading "state".
    policy = make_agent_actors(env, num_cells=args.hidden)
    reward_critic = make_critic(env, num_cells=args.hidden)
    cost_critic = make_critic(env, value_key="cost_value", num_cells=args.hidden)
    # The update: GAE for reward and cost, then each agent in a random order.
    update = SequentialHAPPOUpdate(
        policy,
        reward_critic,
        cost_critic,
        lagrangian=True,
        num_epochs=args.epochs,
        num_minibatches=2,
        multiplier_lr=0.05,
        multiplier_max=100.0,
        seed=args.seed,
    )
    # The allocator: how the team's budget d = u - J_C is split between the robots.
    allocator = FixedAllocator(args.shares)
    collector = Collector(
        env,
        policy,
        frames_per_batch=args.num_envs * args.rollout_steps,
        total_frames=args.total_frames,
        auto_register_policy_transforms=False,
    )
    logger = CSVLogger(exp_name="compose_recipe", log_dir=str(run_dir / "logs"))

    J_R = J_C = None  # mean episode reward and cost of the last finished episodes
    shares, history, frames = None, [], 0
    for batch in collector:
        frames += batch.numel()
        # 1. The team's returns, from the episode metrics at the steps where episodes ended.
        done = batch["next", "done"].squeeze(-1)
        if done.any():
            episodes = batch["next", "episode"][done]
            J_R, J_C = episodes["reward"].mean().item(), episodes["cost"].mean().item()
        # 2. The budgets: shares of what is left of the limit (negative when over it).
        #    A learning allocator (EIAllocator) first hears how the last shares did,
        #    F = w1 J_R - w2 J_C; for FixedAllocator observe() only counts.
        if shares is not None and J_R is not None:
            allocator.observe(shares, allocator.objective(J_R, J_C))
        shares = allocator.propose()
        d = args.cost_limit - (J_C if J_C is not None else 0.0)
        budgets = allocator.budgets(d)
        # 3. One sequential HAPPO-Lagrangian iteration (it also trains both critics).
        diagnostics = update(batch, budgets)
        # 4. Log.
        row = {"frames": frames, "d": d, **flatten_diagnostics(diagnostics)}
        row.update({f"share/{i}": s.item() for i, s in enumerate(shares)})
        row.update({f"budget/{i}": c.item() for i, c in enumerate(budgets)})
        if J_R is not None:
            row.update(J_R=J_R, J_C=J_C)
        for name, value in row.items():
            logger.log_scalar(name, float(value), step=frames)
        history.append(row)
        lambdas = [row[f"agents/lagrange_multiplier/{i}"] for i in range(len(shares))]
        print(
            f"frames {frames:>9}  J_R {row.get('J_R', float('nan')):7.2f}  "
            f"J_C {row.get('J_C', float('nan')):7.2f}  d {d:7.2f}  "
            f"lambda {' '.join(f'{v:.3f}' for v in lambdas)}"
        )
    collector.shutdown()
    torch.save(
        {"policy": policy.state_dict(), "update": update.state_dict(), "args": vars(args)},
        run_dir / "checkpoint.pt",
    )

    # Table II on initial positions training never saw (deterministic actions).
    result = evaluate(policy, scene="gate", trials=args.eval_trials, seed=10_000 + args.seed)
    result.save(run_dir / "eval.json")
    print("| method | collision % | arrival % | straightness | time s |")
    print(result.markdown(f"HAPPO-L, fixed split {args.shares}"))
    return result, history


if __name__ == "__main__":
    main()
