"""What the robots' range finders cost per control step: MuJoCo's sensors against torch's casts.

Until December 2026 the env read MuJoCo ``rangefinder`` sensors; MuJoCo evaluates every
sensor at every physics substep, so each control step cast ``frame_skip`` times the
rays it read. The env now casts them once per control step in torch
(:class:`~torchrl_collab.envs.ranging.PlanarRangeFinders`). This benchmark measures,
side by side in interleaved rounds on the same compiled scene (``env.mjcf_model``):

- ``mujoco``: ``mujoco.batch`` stepping the env's model with the rays added as
  ``rangefinder`` sensors, minus the same model without them (``frame_skip``
  substeps per control step, in one call);
- ``torch``: one call of the env's range finders on every robot of every env;
- ``env step``: the whole env step with ``R`` rays and with none.

Usage::

    python benchmarks/range_finders.py                       # forest, 300 envs, 24 rays
    python benchmarks/range_finders.py --rays 8 24 --rounds 7 --json out.json
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import mujoco
import mujoco.batch
import numpy as np
import torch

from torchrl_collab.envs import TransportEnv


def with_mujoco_range_finders(env: TransportEnv) -> mujoco.MjModel:
    """The env's model with its rays added as MuJoCo ``rangefinder`` sensors, one site per
    ray on each robot's body (a rangefinder looks along its site's +z axis)."""
    spec = mujoco.MjSpec.from_string(
        env.mjcf_model.to_xml_string(), assets=env.mjcf_model.get_assets()
    )
    z_to_x = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])
    for i in range(env.n_agents):
        body = spec.body(f"robot{i}")
        for r in range(env.range_rays):
            half = math.pi * r / env.range_rays  # half the ray's angle
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, np.array([math.cos(half), 0, 0, math.sin(half)]), z_to_x)
            name = f"robot{i}_ray{r}"
            body.add_site(name=name, pos=[0, 0, env.team_model.range_height], quat=quat)
            spec.add_sensor(
                type=mujoco.mjtSensor.mjSENS_RANGEFINDER,
                objtype=mujoco.mjtObj.mjOBJ_SITE,
                objname=name,
                cutoff=env.range_cutoff,
                intprm=[1, 0, 0],  # the reading: distance only (the XML default)
            )
    return spec.compile()


def _seconds(fn, repeat: int) -> float:
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - start) / repeat


def measure(scene: str, envs: int, rays: int, rounds: int, steps: int, threads: int) -> dict:
    env = TransportEnv(scene, num_envs=envs, seed=0, range_rays=rays, num_threads=threads)
    blind = TransportEnv(scene, num_envs=envs, seed=0, range_rays=0, num_threads=threads)
    models = {"with": with_mujoco_range_finders(env), "without": env.mj_model}
    batches = {k: mujoco.batch.Batch(m, envs, nthread=threads) for k, m in models.items()}
    td, blind_td = env.reset(), blind.reset()
    for batch in batches.values():  # the same start: the env's state after a reset
        batch.state[:] = env.batch.state
        batch.forward()
    action = torch.zeros(envs, env.n_agents, 3)
    action[..., 0] = 0.5
    td["agents", "action"], blind_td["agents", "action"] = action, action.clone()
    position, heading = td["agents", "position"], td["agents", "yaw"].squeeze(-1)

    def env_step(e, state):
        def step():
            out = e.step(state[0])["next"]
            state[0] = out.set(("agents", "action"), action)

        return step

    loops = {
        "mujoco with rays": lambda: batches["with"].step(nstep=env.frame_skip),
        "mujoco without": lambda: batches["without"].step(nstep=env.frame_skip),
        "torch casts": lambda: env.range_finders(position, heading),
        "env step with rays": env_step(env, [td]),
        "env step without": env_step(blind, [blind_td]),
    }
    times = {k: [] for k in loops}
    for _ in range(rounds):
        for name, fn in loops.items():
            times[name].append(_seconds(fn, steps))
    ms = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    return {
        "scene": scene,
        "envs": envs,
        "rays_per_robot": rays,
        "frame_skip": env.frame_skip,
        "threads": threads,
        "rounds": rounds,
        "median_ms": {k: round(v, 3) for k, v in ms.items()},
        "mujoco_ray_ms": round(ms["mujoco with rays"] - ms["mujoco without"], 3),
        "torch_ray_ms": round(ms["torch casts"], 3),
        "env_step_ray_ms": round(ms["env step with rays"] - ms["env step without"], 3),
    }


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="forest")
    parser.add_argument("--envs", type=int, default=300)
    parser.add_argument("--rays", type=int, nargs="+", default=[24])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=10, help="control steps per round")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    for name in ("envs", "rounds", "steps", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if min(args.rays) < 1:
        parser.error(f"--rays must be >= 1, got {args.rays}")
    torch.set_num_threads(args.threads)
    rows = [
        measure(args.scene, args.envs, r, args.rounds, args.steps, args.threads) for r in args.rays
    ]
    print("scene  envs  rays  frame_skip  MuJoCo sensors ms  torch casts ms  ratio")
    for row in rows:
        print(
            f"{row['scene']}  {row['envs']}  {row['rays_per_robot']}  {row['frame_skip']}  "
            f"{row['mujoco_ray_ms']:.2f}  {row['torch_ray_ms']:.2f}  "
            f"{row['mujoco_ray_ms'] / max(row['torch_ray_ms'], 1e-9):.1f}x"
        )
        print("  medians ms per control step:", json.dumps(row["median_ms"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
