"""How well do the actors imitate the forest's expert, before any reinforcement learning?

Builds the recipe's forest config (``recipes/gate_safe_happo.py --scene forest`` plus the
flags given, with the scene's defaults), its env and actors, runs
``torchrl_collab.training.imitation.dagger`` from ``torchrl_collab.experts.ForestPathExpert``
for ``--imitation-iterations`` rounds (the Trainer's imitation stage, on the same seed
stream), and evaluates the distilled actors, deterministic, on ``--trials`` unseen layouts.
It prints each round and the Table II row, and writes both to ``--json``.

Usage::

    python benchmarks/forest_imitation.py --seed 0 --waypoints --waypoint-planner paths \
        --imitation-iterations 8 --json runs/imitation_paths_s0.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torchrl_collab.evaluation import evaluate
from torchrl_collab.experts import ForestPathExpert
from torchrl_collab.training import (
    TrainConfig,
    build_env,
    build_policy_and_update,
    parse_config,
    sensing_kwargs,
)
from torchrl_collab.training.builders import worker_seed
from torchrl_collab.training.imitation import dagger
from torchrl_collab.training.trainer import IMITATION_STREAM


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--eval-seed", type=int, default=None, help="default: the config's")
    parser.add_argument("--json", default=None)
    args, rest = parser.parse_known_args(argv)
    config = parse_config(
        ["--scene", "forest", *rest], description="forest imitation", defaults=TrainConfig()
    )
    if not config.imitation_iterations:
        parser.error("give --imitation-iterations K (>= 1)")
    torch.manual_seed(config.seed)
    start = time.perf_counter()
    env = build_env(config, seed=worker_seed(config.seed, IMITATION_STREAM))
    policy, _ = build_policy_and_update(config, env)
    records = dagger(
        policy,
        env,
        ForestPathExpert(env),
        iterations=config.imitation_iterations,
        steps=env.base_env.max_steps,
        generator=torch.Generator().manual_seed(worker_seed(config.seed, IMITATION_STREAM)),
    )
    seconds = time.perf_counter() - start
    for r in records:
        print(r)
    result = evaluate(
        policy,
        scene="forest",
        trials=args.trials,
        seed=config.evaluation_seed if args.eval_seed is None else args.eval_seed,
        env_kwargs={"num_threads": config.num_threads or None, **sensing_kwargs(config)},
    )
    print(result.markdown("actors after imitation, before RL"))
    out = {
        "config": vars(config),
        "imitation": records,
        "imitation_s": round(seconds, 1),
        **result.row(),
        "outcomes": result.outcomes(),
    }
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=str))
    return out


if __name__ == "__main__":
    main()
