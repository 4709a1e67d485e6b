"""HAPPO and MAPPO on Multi-Agent MuJoCo, beside the returns HARL publishes for them.

Trains ``SequentialHAPPOUpdate(lagrangian=False)`` (plain HAPPO: one actor per
agent, sequential updates in a random order with the correction factor) and
``MAPPOUpdate`` (TorchRL's ``MAPPOLoss``, one shared actor) on MaMuJoCo tasks
(gymnasium-robotics, ``make_mamujoco_env``), with HARL's tuned hyperparameters
for each task (``tuned_configs/mamujoco/<task>/{happo,mappo}/config.json`` of
PKU-MARL/HARL: 20 envs x 200 steps per iteration, one minibatch, three hidden
layers of 128, lr 5e-4, and the task's PPO epochs, clip and entropy below).
Each agent observes the global state and its one-hot index, as in HARL's
MaMuJoCo. The actors' std is HARL's ``0.5 sigmoid(p)`` from ``p = 1`` (0.37,
bounded by 0.5; ``--std free``: the library's unbounded ``exp(p)`` from 0.5).
On HalfCheetah 2x3 the bound is what made the policy walk by 200k steps: with
the free std and the task's entropy bonus it stood still (README).

The table puts our returns beside HARL's at the same number of env steps.
HARL publishes its MaMuJoCo results as learning curves only (the README's
``assets/mamujoco_on_policy_learning_curve.jpg``, the same figure as the paper's,
Zhong et al., *Heterogeneous-Agent Reinforcement Learning*, JMLR 25, 2024):
the HARL columns are read off that figure by pixel (``benchmarks/harl_figure.py``:
each method's line and its shaded spread, at the step counts of :data:`HARL_CURVES`,
interpolated between them). Each panel spans 10M steps, so the budgets here sit in
its first twentieth: one pixel is 33k steps. They are evaluation
returns of the deterministic policy (HARL: 40 episodes); ours are the mean
return of ``--eval-episodes`` deterministic episodes at the end, and the mean
return of the training episodes that ended in the last iterations.

Versions: HARL ran the ``-v2`` MuJoCo tasks (mujoco-py, MuJoCo 2.x, gym 0.21);
gymnasium-robotics 1.4 builds on gymnasium's ``-v5`` tasks and MuJoCo >= 3 (4.0
here). The models and reward terms are the same in kind (forward velocity minus
control cost, plus a healthy bonus for Hopper and Ant) but v5 fixed several v2
details (Hopper's healthy checks, Ant's contact forces, default reset noise), so
returns are comparable in scale, not to the point.

    pip install "torchrl-collab[mamujoco]"
    python benchmarks/mamujoco_harl.py                          # 200k steps per run
    python benchmarks/mamujoco_harl.py --tasks Ant:4x2 --total-frames 1000000
    python benchmarks/mamujoco_harl.py --smoke
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_collab.envs.mamujoco import (
    BACKENDS,
    MAMUJOCO_PARTITIONS,
    check_mamujoco_task,
    make_mamujoco_env,
)
from torchrl_collab.modules import make_agent_actors, make_critic
from torchrl_collab.objectives import MAPPOUpdate, SequentialHAPPOUpdate
from torchrl_collab.objectives.mappo import make_mappo_modules

METHODS = ("happo", "mappo")

#: HARL's tuned per-task values (PKU-MARL/HARL tuned_configs/mamujoco, commit 690fb1d):
#: ppo_epoch (= critic_epoch), clip_param, entropy_coef; the same for HAPPO and MAPPO.
HARL_TUNED = {
    "HalfCheetah:2x3": {"epochs": 15, "clip": 0.05, "entropy": 0.01},
    "Hopper:3x1": {"epochs": 10, "clip": 0.05, "entropy": 0.0},
    "Ant:4x2": {"epochs": 5, "clip": 0.1, "entropy": 0.0},
}
#: For the other tasks: HARL's default MaMuJoCo values (harl/configs/algos_cfgs).
HARL_DEFAULT = {"epochs": 5, "clip": 0.2, "entropy": 0.01}

#: HARL's evaluation returns, read off its on-policy MaMuJoCo figure (README asset
#: ``mamujoco_on_policy_learning_curve.jpg``; the -v2 tasks, 10M steps a panel) by pixel
#: with ``benchmarks/harl_figure.py``: {task: {method: {steps: (line, band low, band
#: high)}}}. One pixel is 33k steps and 18 (Hopper) to 32 (HalfCheetah) of return; the
#: band's edges are approximate where two methods' bands overlap. Points where the
#: method's line is drawn under another's are left out (Hopper MAPPO before 400k).
HARL_CURVES = {
    "HalfCheetah:2x3": {
        "happo": {
            100_000: (110, 0, 290),
            200_000: (560, 430, 760),
            300_000: (880, 680, 1040),
            400_000: (1150, 960, 1290),
            500_000: (1450, 1180, 1710),
            600_000: (1690, 1480, 1870),
            800_000: (2200, 1970, 2370),
            1_000_000: (2700, 2510, 2980),
        },
        "mappo": {
            200_000: (390, 360, 640),
            300_000: (680, 610, 820),
            400_000: (860, 750, 970),
            500_000: (1040, 900, 1240),
            600_000: (1220, 1110, 1320),
            800_000: (1510, 1430, 1650),
            1_000_000: (1830, 1690, 1960),
        },
    },
    "Hopper:3x1": {
        "happo": {
            100_000: (260, 240, 310),
            200_000: (340, 290, 500),
            300_000: (530, 400, 740),
            400_000: (760, 480, 1170),
            500_000: (960, 460, 1510),
            600_000: (1260, 760, 1880),
            800_000: (1750, 1150, 2610),
            1_000_000: (2200, 1980, 2980),
        },
        "mappo": {
            400_000: (440, 430, 500),
            500_000: (530, 470, 640),
            600_000: (660, 560, 870),
            800_000: (1170, 960, 1430),
            1_000_000: (1810, 1520, 2090),
        },
    },
}

SMOKE = dict(total_frames=40, num_envs=2, rollout_steps=10, eval_episodes=1, eval_steps=5)


def parse_task(text: str) -> tuple[str, str]:
    """``"HalfCheetah:2x3"`` -> ``("HalfCheetah", "2x3")``, checked against the partitions."""
    scenario, sep, conf = text.partition(":")
    if not sep:
        raise ValueError(
            f"a task is SCENARIO:PARTITION, e.g. HalfCheetah:2x3, got {text!r}; the tasks are "
            + ", ".join(f"{s}:{c}" for s, cs in MAMUJOCO_PARTITIONS.items() for c in cs)
        )
    check_mamujoco_task(scenario, conf)
    return scenario, conf


def _harl_interpolated(task: str, method: str, steps: int) -> tuple[float, ...] | None:
    curve = HARL_CURVES.get(task, {}).get(method)
    if not curve:
        return None
    xs = sorted(curve)
    if not xs[0] <= steps <= xs[-1]:
        return None
    for lo, hi in zip(xs, xs[1:], strict=False):
        if lo <= steps <= hi:
            w = (steps - lo) / (hi - lo)
            return tuple((1 - w) * a + w * b for a, b in zip(curve[lo], curve[hi], strict=True))
    return tuple(float(v) for v in curve[xs[0]])


def harl_reference(task: str, method: str, steps: int) -> float | None:
    """HARL's line at ``steps``, linearly between the points read off its figure (else None).

    Example:
        >>> harl_reference("Hopper:3x1", "happo", 450_000)
        860.0
    """
    point = _harl_interpolated(task, method, steps)
    return None if point is None else point[0]


def harl_band(task: str, method: str, steps: int) -> tuple[float, float] | None:
    """HARL's shaded spread ``(low, high)`` at ``steps``, interpolated as the line (else None)."""
    point = _harl_interpolated(task, method, steps)
    return None if point is None else (point[1], point[2])


def harl_nearest(task: str, method: str, steps: int) -> tuple[int, float] | None:
    """HARL's point nearest to ``steps``: ``(its steps, its line)`` (else None)."""
    curve = HARL_CURVES.get(task, {}).get(method)
    if not curve:
        return None
    nearest = min(curve, key=lambda s: abs(s - steps))
    return nearest, float(curve[nearest][0])


#: The actors' standard deviation: HARL's ``0.5 sigmoid(p)`` from ``p = 1`` (its
#: ``std_x_coef = 1``, ``std_y_coef = 0.5``), or the library's default free ``exp(p)`` from 0.5.
STD_PARAMETRISATIONS = {
    "harl": dict(init_scale=0.5 / (1 + math.exp(-1.0)), max_scale=0.5),
    "free": dict(init_scale=0.5, max_scale=None),
}


#: The critics' value clip (normalised units): each update's default ("library": HAPPO's
#: 0.2, MAPPO unclipped as TorchRL's ``MAPPOLoss``), or HARL's, which clips the value with
#: the task's PPO ``clip_param`` (``use_clipped_value_loss``).
VALUE_CLIPS = ("library", "harl")


def build(
    method: str,
    env,
    tuned: dict,
    *,
    seed: int,
    hidden=(128, 128, 128),
    std: str = "harl",
    value_clip: str = "library",
):
    """The policy and update of ``method`` with HARL's hyperparameters."""
    scale = STD_PARAMETRISATIONS[std]
    common = dict(
        lr=5e-4,
        num_epochs=tuned["epochs"],
        num_minibatches=1,
        clip_epsilon=tuned["clip"],
        entropy_coeff=tuned["entropy"],
        gamma=0.99,
        lmbda=0.95,
        max_grad_norm=10.0,
        seed=seed,
    )
    if method == "happo":
        policy = make_agent_actors(env, group="agents", num_cells=hidden, **scale)
        update = SequentialHAPPOUpdate(
            policy,
            make_critic(env, num_cells=hidden),
            lagrangian=False,
            critic_lr=5e-4,
            critic_epochs=tuned["epochs"],
            clip_value=tuned["clip"] if value_clip == "harl" else 0.2,
            **common,
        )
        return policy, update
    actor, critic = make_mappo_modules(env, group="agents", num_cells=hidden, **scale)
    clip_value = tuned["clip"] if value_clip == "harl" else None
    return actor, MAPPOUpdate(actor, critic, group="agents", clip_value=clip_value, **common)


def evaluate(policy, task: str, *, episodes: int, steps: int, seed: int, backend: str) -> dict:
    """Mean and std of the undiscounted return of ``episodes`` deterministic episodes."""
    scenario, conf = parse_task(task)
    env = make_mamujoco_env(
        scenario, conf, num_envs=episodes, seed=seed, backend=backend, observation="state"
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(steps, policy, break_when_any_done=False)
    reward = rollout["next", "agents", "reward"][..., 0, 0]  # [episodes, T], team reward
    done = rollout["next", "done"][..., 0]
    alive = (done.cumsum(-1) - done.long()) == 0  # up to and including the first end
    returns = (reward * alive).sum(-1)
    return {"mean": returns.mean().item(), "std": returns.std(unbiased=False).item()}


def train(task: str, method: str, args) -> dict:
    """One run: HARL's batch per iteration until ``total_frames``, then the evaluation."""
    scenario, conf = parse_task(task)
    tuned = HARL_TUNED.get(task, HARL_DEFAULT)
    torch.manual_seed(args.seed)
    env = make_mamujoco_env(
        scenario,
        conf,
        num_envs=args.num_envs,
        seed=args.seed,
        backend=args.backend,
        observation="state",
    )
    policy, update = build(
        method, env, tuned, seed=args.seed, std=args.std, value_clip=args.value_clip
    )
    collector = Collector(
        env,
        policy,
        frames_per_batch=args.num_envs * args.rollout_steps,
        total_frames=args.total_frames,
        auto_register_policy_transforms=False,
    )
    curve, frames, start = [], 0, time.perf_counter()
    for batch in collector:
        update(batch)
        frames += batch.numel()
        done = batch["next", "done"][..., 0]
        if done.any():
            returns = batch["next", "agents", "episode_reward"][..., 0, 0][done]
            curve.append({"frames": frames, "train_return": returns.mean().item()})
            if args.progress:
                print(
                    f"  {task} {method} {frames:>8} steps  return {curve[-1]['train_return']:8.1f}"
                )
    collector.shutdown()
    train_s = time.perf_counter() - start
    result = evaluate(
        policy,
        task,
        episodes=args.eval_episodes,
        steps=args.eval_steps,
        seed=10_000 + args.seed,
        backend=args.backend,
    )
    last = [c["train_return"] for c in curve[-3:]]
    return {
        "task": task,
        "method": method,
        "steps": frames,
        "eval_return": result["mean"],
        "eval_std": result["std"],
        "eval_episodes": args.eval_episodes,
        "train_return": sum(last) / len(last) if last else math.nan,
        "harl": harl_reference(task, method, frames),
        "harl_band": harl_band(task, method, frames),
        "harl_nearest": harl_nearest(task, method, frames),
        "train_s": round(train_s, 1),
        "hyperparameters": tuned,
        "std": args.std,
        "value_clip": args.value_clip,
        "seed": args.seed,
        "curve": curve,
    }


def table(rows: list[dict]) -> str:
    """The markdown table: our returns beside HARL's at the same step count."""
    lines = [
        "| task | method | steps | ours: eval return (mean +- std) | ours: training return "
        "| HARL (-v2, line [band], read off its figure) | train s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["harl"] is not None:
            harl = f"{r['harl']:.0f}"
            if r.get("harl_band") is not None:
                harl += " [{:.0f}, {:.0f}]".format(*r["harl_band"])
        elif r["harl_nearest"] is not None:  # outside the plotted range: its nearest point
            at, value = r["harl_nearest"]
            harl = f"~{value:.0f} at {at // 1000}k (its nearest point)"
        else:
            harl = "n/a"
        lines.append(
            f"| {r['task']} | {r['method']} | {r['steps']} | {r['eval_return']:.0f} +- "
            f"{r['eval_std']:.0f} ({r['eval_episodes']} ep.) | {r['train_return']:.0f} | {harl} "
            f"| {r['train_s']} |"
        )
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--tasks", nargs="+", default=["HalfCheetah:2x3", "Hopper:3x1"])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--total-frames", type=int, default=200_000, help="env steps per run")
    parser.add_argument("--num-envs", type=int, default=20, help="HARL: 20 rollout threads")
    parser.add_argument("--rollout-steps", type=int, default=200, help="HARL: 200")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--eval-steps", type=int, default=1000, help="MaMuJoCo's episode limit")
    parser.add_argument("--backend", default="batched", choices=BACKENDS)
    parser.add_argument(
        "--std",
        default="harl",
        choices=tuple(STD_PARAMETRISATIONS),
        help="the actors' std: HARL's bounded 0.5 sigmoid(p), or a free exp(p) from 0.5",
    )
    parser.add_argument(
        "--value-clip",
        default="library",
        choices=VALUE_CLIPS,
        help="the critics' value clip: each update's default (HAPPO 0.2, MAPPO none), or "
        "HARL's (the task's PPO clip)",
    )
    parser.add_argument("--num-threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/mamujoco_harl.json")
    parser.add_argument("--smoke", action="store_true", help="tiny budgets (seconds)")
    args = parser.parse_args(argv)
    if args.smoke:
        vars(args).update(SMOKE)
    try:
        for task in args.tasks:
            parse_task(task)
    except ValueError as err:
        parser.error(f"--tasks: {err}")
    args.progress = not args.smoke
    return args


def main(argv=None) -> list[dict]:
    args = parse_args(argv)
    torch.set_num_threads(args.num_threads)
    rows = []
    for task in args.tasks:
        for method in args.methods:
            rows.append(train(task, method, args))
            out = Path(args.out)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(rows, indent=1) + "\n")
    print(table(rows))
    return rows


if __name__ == "__main__":
    main()
