"""Where the Python of an env step goes: the same env, wrapped layer by layer, timed inside real steps.

``benchmarks/env_throughput.py`` gives one ratio, env-steps/s over raw ``mujoco.batch``, and
that ratio moves by +-0.02 between runs minutes apart: the host's speed drifts, and the
physics is about nine tenths of a step. This script separates the two. Each env's controller
is timed around its physics call (``advance``), so a step's wall-clock splits into the time
inside the physics and the rest: the Python of the step (the action check, the command, the
observation, TorchRL's plumbing, the transforms), measured on caches the physics has just
swept, as in training. Five envs of the same scene and size, each its own simulations,
stepped through ``step_and_maybe_reset`` with random actions:

- ``base``: the bare :class:`~torchrl_collab.envs.TransportEnv` (``EnvBase.step``,
  ``step_mdp``, the reset check);
- ``wrapper``: the same in a ``TransformedEnv`` with an empty ``Compose``;
- ``terms``: the paper's four reward and cost terms;
- ``metrics``: :class:`~torchrl_collab.envs.transforms.EpisodeMetrics` alone;
- ``full``: ``make_env``'s transforms, what the recipes train on.

Rounds of the five and of a raw ``mujoco.batch`` loop (the env_throughput baseline) run in a
shuffled order, and the medians over rounds are printed: per layer the Python and the
physics in ms per step, and ``raw / (physics + python)``, the ratio env_throughput would
read for that layer. A layer's cost is its Python minus the layer below's (``terms`` and
``metrics`` against ``wrapper``).

Usage::

    python benchmarks/env_overhead.py                          # 300 envs, 2 threads
    python benchmarks/env_overhead.py --rounds 60 --json docs/results/speed/x.json
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import time

LAYERS = ("base", "wrapper", "terms", "metrics", "full")


def build_layers(scene: str, num_envs: int, threads: int) -> dict:
    """The five envs of :data:`LAYERS`, each with its own simulations."""
    from torchrl.envs import Compose, TransformedEnv

    from torchrl_collab.envs import make_env
    from torchrl_collab.envs.transforms import EpisodeMetrics

    def made():
        return make_env(scene, num_envs=num_envs, seed=0, num_threads=threads)

    full = made()
    terms = [t for t in full.transform if not isinstance(t, EpisodeMetrics)]
    metrics = [t for t in full.transform if isinstance(t, EpisodeMetrics)]
    return {
        "base": made().base_env,
        "wrapper": TransformedEnv(made().base_env, Compose()),
        "terms": TransformedEnv(made().base_env, Compose(*[t.clone() for t in terms])),
        "metrics": TransformedEnv(made().base_env, Compose(*[t.clone() for t in metrics])),
        "full": full,
    }


class PhysicsClock:
    """Accumulates the seconds spent in ``controller.advance`` (an instance attribute set on
    this run's controller only)."""

    def __init__(self, controller):
        self.seconds, advance = 0.0, controller.advance

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return advance(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - start

        controller.advance = timed


def measure(scene: str, num_envs: int, threads: int, rounds: int, steps: int) -> dict:
    import mujoco.batch
    import numpy as np
    import torch

    torch.set_num_threads(1)
    envs = build_layers(scene, num_envs, threads)
    bases = {name: getattr(env, "base_env", env) for name, env in envs.items()}
    clocks = {name: PhysicsClock(base.controller) for name, base in bases.items()}
    tds = {name: env.reset() for name, env in envs.items()}
    full_base = bases["full"]
    spec = envs["full"].full_action_spec["agents", "action"]
    low, high = spec.space.low, spec.space.high

    raw = mujoco.batch.Batch(full_base.mj_model, num_envs, nthread=threads)
    raw.state[:] = full_base.batch.state
    raw.forward()
    ctrl, rng = raw.bind("ctrl"), np.random.default_rng(0)
    bounds = np.tile(full_base.team.robot.command_bounds, full_base.n_agents)

    def raw_round() -> float:
        start = time.perf_counter()
        for _ in range(steps):
            ctrl[:] = rng.uniform(-bounds, bounds, size=ctrl.shape)
            raw.step(nstep=full_base.frame_skip)
        return (time.perf_counter() - start) / steps * 1e3

    def env_round(name: str) -> tuple[float, float]:
        env, td, clock = envs[name], tds[name], clocks[name]
        clock.seconds = 0.0
        start = time.perf_counter()
        for _ in range(steps):
            td.set(("agents", "action"), torch.rand(low.shape).mul_(high - low).add_(low))
            _, td = env.step_and_maybe_reset(td)
        total = time.perf_counter() - start
        tds[name] = td
        return (total - clock.seconds) / steps * 1e3, clock.seconds / steps * 1e3

    raw_round()
    for name in LAYERS:  # warm up
        env_round(name)
    raw_ms, python_ms = [], {n: [] for n in LAYERS}
    physics_ms = {n: [] for n in LAYERS}
    order = random.Random(0)
    for _ in range(rounds):
        names = ["raw", *LAYERS]
        order.shuffle(names)
        for name in names:
            if name == "raw":
                raw_ms.append(raw_round())
            else:
                python, physics = env_round(name)
                python_ms[name].append(python)
                physics_ms[name].append(physics)
    raw_median = statistics.median(raw_ms)
    layers = {}
    for name in LAYERS:
        python, physics = statistics.median(python_ms[name]), statistics.median(physics_ms[name])
        layers[name] = {
            "python_ms": python,
            "python_ms_quartiles": statistics.quantiles(python_ms[name], n=4),
            "physics_ms": physics,
            "implied_ratio": raw_median / (physics + python),
        }
    return {
        "scene": scene,
        "num_envs": num_envs,
        "threads": threads,
        "rounds": rounds,
        "steps": steps,
        "raw_ms": raw_median,
        "layers": layers,
        "cost_ms": {
            "torchrl_transformed_env": layers["wrapper"]["python_ms"] - layers["base"]["python_ms"],
            "four_terms": layers["terms"]["python_ms"] - layers["wrapper"]["python_ms"],
            "episode_metrics": layers["metrics"]["python_ms"] - layers["wrapper"]["python_ms"],
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="gate")
    parser.add_argument("--num-envs", type=int, default=300)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--steps", type=int, default=20, help="steps per round")
    parser.add_argument("--json", default="", help="write the result here")
    args = parser.parse_args()
    for name, least in (("num_envs", 1), ("threads", 1), ("rounds", 2), ("steps", 1)):
        if getattr(args, name) < least:
            flag = "--" + name.replace("_", "-")
            parser.error(f"{flag} must be >= {least}, got {getattr(args, name)}")
    result = measure(args.scene, args.num_envs, args.threads, args.rounds, args.steps)
    print(f"raw mujoco.batch: {result['raw_ms']:.2f} ms per step")
    for name, row in result["layers"].items():
        q1, _, q3 = row["python_ms_quartiles"]
        print(
            f"{name:>8}: Python {row['python_ms']:.3f} ms ({q1:.3f}-{q3:.3f}), physics "
            f"{row['physics_ms']:.2f} ms, implied ratio {row['implied_ratio']:.3f}"
        )
    print("  ".join(f"{k} {v:.3f} ms" for k, v in result["cost_ms"].items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
