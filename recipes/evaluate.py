"""Evaluate a trained policy: the paper's Table II row over random initial positions.

The policy acts deterministically (its mean action); each trial is one episode
from a random start, on seeds training never used by default.

    python recipes/evaluate.py --checkpoint runs/safe_happo_gate_s0/checkpoint.pt
    python recipes/evaluate.py --checkpoint RUN/checkpoint.pt --trials 100 --seed 123 \\
        --json RUN/eval_100.json --plot RUN/paths.png
    python recipes/evaluate.py --checkpoint RUN/checkpoint.pt --robot go2   # planar -> legs
    python recipes/evaluate.py --checkpoint RUN/checkpoint.pt --scene gate_narrow --contacts

Variants of a scene, for a policy trained with ``--randomise-scene`` (and
``--range-rays``): ``--scene-args`` sets the scene's dimensions, inside or
outside the training ranges, and ``--family`` evaluates on the scene's family,
each trial with its own draw (the training ranges unless ``--scene-args`` gives
ranges as ``LOW,HIGH``):

    python recipes/evaluate.py --checkpoint RUN/checkpoint.pt --scene gate \
        --scene-args width=1.0 depth=1.6 offset=0.5
    python recipes/evaluate.py --checkpoint RUN/checkpoint.pt --scene corridor --family \
        --scene-args corner_deg=70,85

The robots sense what they sensed in training (``range_rays`` of the training
config, whatever the evaluation scene).

``--contacts [PATH]`` also records the contact atlas: every collision, by team part
(robot and collision point, or the rod), obstacle, place and step, written as CSV
(default: beside the JSON row, ``<json stem>_contacts.csv``) and drawn over the
scene and the payload paths in the PNG of the same name. A path that cannot be
written is an error before the evaluation runs.

Prints the row (collision %, arrival %, straightness, time s) and writes it as
JSON with the keys ``collision_rate``, ``arrival_rate``, ``straightness``,
``time_s``, ``trials``, ``scene``, ``robot``, ``fell_rate`` (a ``fell %`` column is
printed for a legged team) and ``opposing_rate`` (% of control steps with the robots'
commands opposed along the link, the paper's ``c_m``). ``--clearance`` adds ``closest_approach``: quantiles of each
trial's smallest distance from the team to an obstacle, a safety margin that the
collision rate cannot show.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from torchrl_collab.envs import SCENE_FAMILIES, SCENES, make_team
from torchrl_collab.evaluation import evaluate
from torchrl_collab.training import TrainConfig, load_checkpoint_policy, sensing_kwargs
from torchrl_collab.training.config import ROBOT_NAMES


def load_policy(checkpoint: str | Path):
    """The policy of a recipe checkpoint and the config it was trained with."""
    return load_checkpoint_policy(checkpoint)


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
    parser.add_argument(
        "--scene-args",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="the scene's dimensions, e.g. width=1.0 depth=1.6 offset=0.5 (gate) or "
        "width=1.1 corner_deg=95 (corridor); with --family, ranges LOW,HIGH",
    )
    parser.add_argument(
        "--family",
        action="store_true",
        help="evaluate on the scene's family: dimensions drawn per trial (default ranges: "
        "the training config's)",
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
    parser.add_argument("--num-threads", type=int, default=0, help="MuJoCo threads (0: all CPUs)")
    parser.add_argument("--plot", default=None, help="also draw the first trials' paths here")
    parser.add_argument(
        "--contacts",
        nargs="?",
        const="",
        default=None,
        metavar="PATH",
        help="record the contact atlas: CSV here (no PATH: beside the JSON row) and its "
        "figure in the PNG of the same name",
    )
    parser.add_argument(
        "--clearance",
        action="store_true",
        help="also measure each trial's closest approach of the team to an obstacle (m): its "
        "quantiles in the row (closest_approach), every trial's in the JSON's outcomes",
    )
    args = parser.parse_args(argv)
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    if args.num_threads < 0:
        parser.error(f"--num-threads must be >= 0, got {args.num_threads}")
    if not Path(args.checkpoint).is_file():
        parser.error(f"--checkpoint: no such file {args.checkpoint!r}")
    # the scene and robot are needed for the default paths: read them from the config
    saved = torch.load(args.checkpoint, weights_only=False)["config"]
    scene = args.scene or saved["scene"]
    robot = args.robot or saved.get("robot", "planar")
    suffix = "" if robot == "planar" else f"_{robot}"
    variant = "".join(f"_{pair.replace('=', '')}" for pair in args.scene_args)
    variant += "_family" if args.family else ""
    out = (
        Path(args.json)
        if args.json
        else Path(args.checkpoint).parent / f"eval_{scene}{variant}{suffix}_{args.trials}.json"
    )
    contacts = None
    if args.contacts is not None:
        contacts = (
            Path(args.contacts) if args.contacts else out.with_name(f"{out.stem}_contacts.csv")
        )
        for path in (contacts, contacts.with_suffix(".png")):
            problem = unwritable(path)
            if problem:
                parser.error(f"--contacts: cannot write {str(path)!r}: {problem}")

    try:
        scene_args = parse_scene_args(args.scene_args, ranges=args.family)
    except ValueError as err:
        parser.error(f"--scene-args: {err}")

    policy, config = load_policy(args.checkpoint)
    try:
        variant_scene = build_variant(config, scene, scene_args, family=args.family)
    except (TypeError, ValueError) as err:
        parser.error(f"--scene-args: {err}")
    seed = config.evaluation_seed if args.seed is None else args.seed
    result = evaluate(
        policy,
        scene=variant_scene,
        trials=args.trials,
        seed=seed,
        robot=robot,
        env_kwargs={
            "num_threads": args.num_threads or None,
            "team": make_team(config.team),  # the team it was trained with
            **sensing_kwargs(config),
        },
        contacts=bool(contacts),
        clearance=args.clearance,
    )
    result.save(out)
    print(result.header())
    print(result.markdown(config.method))
    print(json.dumps(result.row()))
    if args.plot:
        from torchrl_collab.plotting import plot_trajectories

        plot_trajectories(result, args.plot)
    if contacts:
        from torchrl_collab.plotting import plot_contact_atlas

        result.contacts.to_csv(contacts)
        plot_contact_atlas(result, contacts.with_suffix(".png"))
        print(
            json.dumps(
                {
                    "contact_events": len(result.contacts),
                    "by_part": result.contacts.counts(),
                    "by_obstacle": result.contacts.obstacle_counts(),
                    "csv": str(contacts),
                }
            )
        )
    return result


def parse_scene_args(pairs: list[str], *, ranges: bool) -> dict:
    """``["width=1.0", "depth=0.6,1.2"]`` -> ``{"width": 1.0, "depth": (0.6, 1.2)}``;
    with ``ranges`` a single number ``v`` is the range ``(v, v)``."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"expected KEY=VALUE, got {pair!r}")
        try:
            numbers = tuple(float(v) for v in value.split(","))
        except ValueError:
            raise ValueError(f"{key}: expected a number or LOW,HIGH, got {value!r}") from None
        if len(numbers) > 2 or (len(numbers) == 2 and not ranges):
            raise ValueError(f"{key}: a range LOW,HIGH needs --family, got {value!r}")
        out[key] = numbers if ranges and len(numbers) == 2 else numbers[0]
    return out


def build_variant(config: TrainConfig, scene: str, scene_args: dict, *, family: bool):
    """The evaluation scene: ``scene`` with ``scene_args``, or its family (the training
    config's ranges, replaced by those in ``scene_args``)."""
    if family:
        ranges = config.scene_family_kwargs(scene)
        return SCENE_FAMILIES[scene](**{**ranges, **scene_args})
    return SCENES[scene](**scene_args) if scene_args else scene


def unwritable(path: Path) -> str:
    """Why ``path`` cannot be written (``""`` if it can), checked without leaving a file."""
    if path.is_dir():
        return "it is a directory"
    if not path.parent.is_dir():
        return f"no directory {str(path.parent)!r}"
    existed = path.exists()
    try:
        with path.open("a"):
            pass
    except OSError as err:
        return err.strerror or str(err)
    if not existed:
        path.unlink()
    return ""


if __name__ == "__main__":
    sys.exit(0 if main() is not None else 1)
