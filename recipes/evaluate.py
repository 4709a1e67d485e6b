"""Evaluate a trained policy: the paper's Table II row over random initial positions.

The policy acts deterministically (its mean action); each trial is one episode
from a random start, on seeds training never used by default.

    python recipes/evaluate.py --checkpoint runs/safe_happo_gate_s0/checkpoint.pt
    python recipes/evaluate.py --checkpoint RUN/checkpoint.pt --trials 100 --seed 123 \\
        --json RUN/eval_100.json --plot RUN/paths.png
    python recipes/evaluate.py --checkpoint RUN/checkpoint.pt --robot go2   # planar -> legs

Prints the row (collision %, arrival %, straightness, time s) and writes it as
JSON with the keys ``collision_rate``, ``arrival_rate``, ``straightness``,
``time_s``, ``trials``, ``scene``, ``robot`` and ``fell_rate`` (a ``fell %`` column is
printed for a legged team).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from torchrl_collab.envs import SCENES
from torchrl_collab.evaluation import evaluate
from torchrl_collab.training import TrainConfig, build_env, build_policy_and_update
from torchrl_collab.training.config import ROBOT_NAMES


def load_policy(checkpoint: str | Path):
    """The policy of a recipe checkpoint and the config it was trained with."""
    saved = torch.load(checkpoint, weights_only=False)
    known = {f for f in TrainConfig.__dataclass_fields__}
    values = {k: v for k, v in saved["config"].items() if k in known}
    config = TrainConfig(
        **{
            **values,
            "hidden": tuple(values["hidden"]),
            "resume": "",
            "run_dir": "",
            "init_from": "",
        }
    )
    env = build_env(config, num_envs=1)
    policy, update = build_policy_and_update(config, env)
    update.load_state_dict(saved["state"]["update"])
    return policy, config


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--checkpoint", required=True, help="a recipe's checkpoint.pt")
    parser.add_argument(
        "--scene",
        default=None,
        choices=sorted(SCENES),
        help="scene to evaluate on (default: the training scene)",
    )
    parser.add_argument(
        "--robot",
        default=None,
        choices=list(ROBOT_NAMES),
        help="team to evaluate on (default: the training team); a planar-"
        "trained policy evaluated with --robot go2 is sim-to-sim transfer",
    )
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed of the initial positions (default: 10_000 + training seed)",
    )
    parser.add_argument(
        "--json",
        default=None,
        help="where to write the row (default: eval_<scene>_<trials>.json beside the checkpoint)",
    )
    parser.add_argument("--plot", default=None, help="also draw the first trials' paths here")
    args = parser.parse_args(argv)
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    if not Path(args.checkpoint).is_file():
        parser.error(f"--checkpoint: no such file {args.checkpoint!r}")

    policy, config = load_policy(args.checkpoint)
    scene = args.scene or config.scene
    seed = config.evaluation_seed if args.seed is None else args.seed
    robot = args.robot or config.robot
    result = evaluate(policy, scene=scene, trials=args.trials, seed=seed, robot=robot)
    suffix = "" if robot == "planar" else f"_{robot}"
    out = (
        Path(args.json)
        if args.json
        else Path(args.checkpoint).parent / f"eval_{scene}{suffix}_{args.trials}.json"
    )
    result.save(out)
    print(result.header())
    print(result.markdown(config.method))
    print(json.dumps(result.row()))
    if args.plot:
        from torchrl_collab.plotting import plot_trajectories

        plot_trajectories(result, args.plot)
    return result


if __name__ == "__main__":
    sys.exit(0 if main() is not None else 1)
