"""Three robots under one triangular payload, budgets allocated by EI over the 3-simplex.

Beyond the paper (two robots, one rod): ``TeamSpec(n_robots=3)`` puts three robots at
the corners of an equilateral triangle of side ``link_length`` and builds the payload as
a frame of three rods. Nothing else changes: every robot gets its own actor and its own
Lagrange multiplier, the opposing-command cost sums over the three robot pairs, and the
EI allocator searches the 3-simplex of budget shares (a GP over the full share vector,
maximised by SLSQP under ``sum = 1``), so the three budgets always sum to
``d = u - J_C``.

It runs through the library's ``Trainer`` (logging, checkpoints, ``--resume``, divergence
guard, evaluation, figures) with a ``TrainConfig``: every ``TrainConfig`` field is a flag.

    python examples/three_robots.py                          # 4M frames, 300 envs: ~15 min*
    python examples/three_robots.py --total-frames 1000000 --link-length 1.0
    python examples/three_robots.py --resume runs/three_robots
    python examples/three_robots.py --smoke                  # seconds: checks that it runs

Outputs in ``--run-dir``: ``config.json``, ``checkpoint.pt`` (with the history: budgets,
shares and multipliers of the three robots per iteration), ``logs/``, ``eval.json``,
figures. (*) wall-clock times measured on 2 CPU cores.
"""

from __future__ import annotations

import argparse

import torch

from torchrl_collab.envs import TeamSpec, make_env
from torchrl_collab.training import (
    TrainConfig,
    Trainer,
    build_allocator,
    build_policy_and_update,
    parse_config,
)

DEFAULTS = dict(total_frames=4_000_000, run_dir="runs/three_robots")
# Four tiny iterations with 12-step episodes: enough observations for the GP to be used.
SMOKE = dict(
    total_frames=512,
    num_envs=8,
    rollout_steps=16,
    eval_trials=2,
    epochs=1,
    minibatches=1,
    hidden=(32, 32),
    num_threads=1,
    progress=False,
)
SMOKE_MAX_STEPS = 12


def main(argv=None):
    # Options of this example; everything else is a TrainConfig flag (see --help).
    extra = argparse.ArgumentParser(add_help=False)
    extra.add_argument("--link-length", type=float, default=1.2, help="triangle side, m")
    extra.add_argument("--smoke", action="store_true", help="tiny budgets, one thread")
    options, rest = extra.parse_known_args(argv)
    if options.smoke:
        torch.set_num_threads(1)
    overrides = {**DEFAULTS, **(SMOKE if options.smoke else {})}
    defaults = TrainConfig(method="safe_happo", **overrides)
    config = parse_config(rest, description=__doc__, defaults=defaults)

    team = TeamSpec(n_robots=3, link_length=options.link_length)
    env = make_env(
        config.scene,
        num_envs=config.num_envs,
        seed=config.seed,
        team=team,
        num_threads=config.num_threads or None,
        **({"max_steps": SMOKE_MAX_STEPS} if options.smoke else {}),
    )
    policy, update = build_policy_and_update(config, env)  # 3 actors, 3 multipliers
    allocator = build_allocator(config, n_agents=3)  # EIAllocator over the 3-simplex
    trainer = Trainer(config, env, policy, update, allocator=allocator)
    result = trainer.train()

    for row in trainer.history[-3:]:  # the last budgets: three shares of d, summing to d
        budgets = [row[f"budget/{i}"] for i in range(3)]
        print(
            f"frames {row['frames']:>9}  d {row['d']:7.2f}  budgets "
            f"{' '.join(f'{c:6.2f}' for c in budgets)}  (sum {sum(budgets):.2f})"
        )
    print(result.markdown("HAPPO-L + EI, three robots"))
    return result, trainer


if __name__ == "__main__":
    main()
