"""Time per MuJoCo physics step of the env's model beside variants of its options.

For each scene and team, the shipped model (``make_env(...).base_env.mj_model``) is
stepped beside copies that differ in one choice the env makes:

- ``no-midphase``: MuJoCo's midphase (bounding-volume trees per body) switched off, so
  every body pair the broad phase keeps is tested geom by geom (bounding spheres first);
- ``sparse-jacobian``: the constraint Jacobian sparse (MuJoCo picks dense under 60 dofs);
- ``tolerance-1e-5``: the solver's tolerance 1e-5 instead of 1e-8;
- ``floor-all`` (legged team only): the floor touching every team geom, not only the
  feet (the legged team's floor affinity before the fix that made it match its docs).
- ``world-body-obstacles``: every obstacle a geom of the world body, as the scenes built
  them before each got a static body of its own (the broad phase then keeps every
  obstacle whenever one is near a team body); the same geoms, sizes and per-env layout.

Each variant steps its own ``MjData``, on one thread, from the same start states: the
team after each of the first ``--states`` control steps of an episode in which it walks
forward from a reset, ``--steps`` physics steps from each with its actuator targets held. Rounds of the variants are interleaved (in a shuffled order)
and each variant's *minimum* over rounds is kept, which is the figure least disturbed by
other work on a shared machine. Times come from MuJoCo's own timers (``mjTIMER_*``):
the whole step, collision (broad and narrow phase) and the constraint solver.

Usage::

    python benchmarks/physics_options.py                     # gate and forest, both teams
    python benchmarks/physics_options.py --scenes gate --robots go2 --rounds 20
"""

from __future__ import annotations

import argparse
import copy
import json

TIMERS = ("STEP", "POS_COLLISION", "COL_NARROW", "CONSTRAINT")


def world_body_obstacles(base, model):
    """``model`` compiled with every obstacle geom moved into the world body (same layout)."""
    import mujoco

    from torchrl_collab.envs.team import OBSTACLES_BODY

    root = copy.deepcopy(base.mjcf_model)
    parent = root.find("body", OBSTACLES_BODY)
    for body in list(parent.body):
        for geom in list(body.geom):
            attributes = geom.get_attributes()
            geom.remove()
            root.worldbody.add("geom", **attributes)
    parent.remove()
    for sensor in root.sensor.contact:  # the legged team's sensors matched that subtree
        if sensor.subtree2 is not None:
            sensor.subtree2, sensor.body2 = None, "world"
    flat = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
    for g in range(model.ngeom):  # the per-env layout (e.g. the forest's trees) of ``model``
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
        h = flat.geom(name).id
        flat.geom_pos[h], flat.geom_quat[h], flat.geom_size[h] = (
            model.geom_pos[g] + model.body_pos[model.geom_bodyid[g]],
            model.geom_quat[g],
            model.geom_size[g],
        )
        flat.geom_rbound[h], flat.geom_aabb[h] = model.geom_rbound[g], model.geom_aabb[g]
    return flat


def variants(model, robot: str, base=None) -> dict:
    import mujoco

    out = {"shipped": model}
    if base is not None:
        out["world-body-obstacles"] = world_body_obstacles(base, model)
    no_midphase = copy.deepcopy(model)
    no_midphase.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
    out["no-midphase"] = no_midphase
    sparse = copy.deepcopy(model)
    sparse.opt.jacobian = int(mujoco.mjtJacobian.mjJAC_SPARSE)
    out["sparse-jacobian"] = sparse
    loose = copy.deepcopy(model)
    loose.opt.tolerance = 1e-5
    out["tolerance-1e-5"] = loose
    if robot != "planar":
        floor_all = copy.deepcopy(model)
        floor_all.geom_conaffinity[model.geom("ground").id] = 1  # TEAM_BIT
        out["floor-all"] = floor_all
    return out


def measure(scene: str, robot: str, rounds: int, steps: int, states: int) -> list[dict]:
    import mujoco
    import numpy as np
    import torch

    from torchrl_collab.envs import make_env

    torch.set_num_threads(1)
    env = make_env(scene, num_envs=1, seed=0, num_threads=1, robot=robot)
    base = env.base_env
    # start states along an episode: the team walking forward from a reset (into the
    # obstacles, often), one state per control step
    td = env.reset()
    command = torch.zeros(env.full_action_spec["agents", "action"].shape)
    command[..., 0] = 0.8 * float(base.team.robot.command_bounds[0])
    starts = []
    for _ in range(states):
        td.set(("agents", "action"), command)
        _, td = env.step_and_maybe_reset(td)
        starts.append(
            tuple(np.array(base.batch.bind(f))[0].copy() for f in ("qpos", "qvel", "ctrl"))
        )
    members = list(mujoco.mjtTimer.__members__)
    timer_ids = {t: members.index(f"mjTIMER_{t}") for t in TIMERS}

    runs = {}
    # the per-env model of simulation 0 (its own obstacle layout, e.g. the forest's trees)
    for name, model in variants(base.batch.get_model(0), robot, base).items():
        runs[name] = (model, mujoco.MjData(model), {t: float("inf") for t in TIMERS})

    def step_from_every_start(model, data) -> dict:
        total = dict.fromkeys(TIMERS, 0.0)
        for qpos, qvel, ctrl in starts:
            data.qpos[:], data.qvel[:], data.ctrl[:] = qpos, qvel, ctrl
            mujoco.mj_forward(model, data)
            for i in timer_ids.values():
                data.timer[i].duration, data.timer[i].number = 0.0, 0
            for _ in range(steps):
                mujoco.mj_step(model, data)
            for t, i in timer_ids.items():
                total[t] += data.timer[i].duration
        return {t: v / (steps * len(starts)) * 1e6 for t, v in total.items()}

    order = list(runs.values())
    rng = np.random.default_rng(0)
    for _ in range(rounds):
        rng.shuffle(order)  # no variant always first (caches, frequency)
        for model, data, best in order:
            for t, value in step_from_every_start(model, data).items():
                best[t] = min(best[t], value)
    shipped = runs["shipped"][2]["STEP"]
    return [
        {
            "scene": scene,
            "robot": robot,
            "variant": name,
            **{f"{t.lower()}_us": round(best[t], 2) for t in TIMERS},
            "step_vs_shipped": round(best["STEP"] / shipped, 3),
        }
        for name, (_, data, best) in runs.items()
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", nargs="+", default=["gate", "forest"])
    parser.add_argument("--robots", nargs="+", default=["planar", "go2"])
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--steps", type=int, default=20, help="physics steps from each state")
    parser.add_argument("--states", type=int, default=30, help="start states along an episode")
    parser.add_argument("--json", default=None, help="also write the rows to this file")
    args = parser.parse_args()
    rows = []
    print("| scene | team | variant | step us | collision us | narrow us | solver us | x shipped |")
    print("|---|---|---|---|---|---|---|---|")
    for scene in args.scenes:
        for robot in args.robots:
            for row in measure(scene, robot, args.rounds, args.steps, args.states):
                rows.append(row)
                print(
                    f"| {scene} | {robot} | {row['variant']} | {row['step_us']:.1f} | "
                    f"{row['pos_collision_us']:.1f} | {row['col_narrow_us']:.1f} | "
                    f"{row['constraint_us']:.1f} | {row['step_vs_shipped']:.2f} |",
                    flush=True,
                )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
