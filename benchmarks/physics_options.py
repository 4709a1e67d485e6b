"""Time per MuJoCo physics step of the env's model beside variants of its options.

For each scene and team, the shipped model (``make_env(...).base_env.mj_model``) is
stepped beside copies that differ in one choice the env makes:

- ``no-midphase``: MuJoCo's midphase (bounding-volume trees per body) switched off, so
  every body pair the broad phase keeps is tested geom by geom (bounding spheres first);
- ``sparse-jacobian``: the constraint Jacobian sparse (MuJoCo picks dense under 60 dofs);
- ``tolerance-1e-5``: the solver's tolerance 1e-5 instead of 1e-8;
- ``implicitfast`` (legged team only): the integrator of the planar team (implicit in the
  actuators' velocity gains) instead of the legged team's semi-implicit Euler;
- ``floor-all`` (legged team only): the floor touching every team geom, not only the
  feet (the legged team's floor affinity before the fix that made it match its docs).
- ``welded`` (legged team only): the team as built until December 2026, every trunk free
  and the rod welded to the second platform (a closed loop, 6 more degrees of freedom and 6
  constraint rows), from the same states mapped onto its joints (:func:`welded_team`);
  ``welded-implicitfast`` the same integrated with implicitfast: the legged model of before;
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
    copy_obstacle_layout(model, flat)
    return flat


def copy_obstacle_layout(model, other) -> None:
    """Give ``other`` the per-env obstacle layout of ``model`` (e.g. the forest's drawn
    trees): each obstacle geom's world pose, from the kinematics of ``model`` (obstacles
    are static), written to the geom of the same name; only obstacle geoms move."""
    import mujoco

    from torchrl_collab.envs.team import OBSTACLES_BODY

    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    obstacles = model.body(OBSTACLES_BODY).id
    for g in range(model.ngeom):
        if model.body_rootid[model.geom_bodyid[g]] != obstacles:
            continue
        h = other.geom(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)).id
        parent = other.geom_bodyid[h]
        if parent == 0:  # a geom of the world body: its world pose
            other.geom_pos[h] = data.geom_xpos[g]
            mujoco.mju_mat2Quat(other.geom_quat[h], data.geom_xmat[g])
        else:  # a static body of its own under the obstacles body, as in ``model``
            other.body_pos[parent] = model.body_pos[model.geom_bodyid[g]]
            other.body_quat[parent] = model.body_quat[model.geom_bodyid[g]]
            other.geom_pos[h], other.geom_quat[h] = model.geom_pos[g], model.geom_quat[g]
        other.geom_size[h] = model.geom_size[g]
        other.geom_rbound[h], other.geom_aabb[h] = model.geom_rbound[g], model.geom_aabb[g]


def welded_team(base, model):
    """The legged team as built until December 2026, on ``model``'s scene and layout:
    every trunk free and the rod *welded* to the other robots' platforms (a closed loop),
    where today's team is one tree. Returns the compiled model and a function that maps a
    state ``(qpos, qvel, ctrl)`` of today's tree onto it (the same poses and velocities)."""
    import mujoco
    import numpy as np
    import torch

    from torchrl_collab.envs._mjcf import mjcf
    from torchrl_collab.envs.legged import (
        PLATFORM_OFFSET,
        TRUNK_HEIGHT,
        LeggedTeamModel,
        add_trunk_sensors,
        quat_rotate_inverse,
    )
    from torchrl_collab.envs.team import add_collision_sensors

    class Welded(LeggedTeamModel):
        def build(self, root, controller) -> None:
            self.build_first_robot(root, controller)
            for i, (ax, ay) in enumerate(self.team.anchors()[1:], start=1):
                trunk = root.worldbody.add(
                    "body", name=f"robot{i}", pos=[float(ax), float(ay), TRUNK_HEIGHT]
                )
                trunk.add("freejoint", name=f"robot{i}_root")
                self.add_robot(root, trunk, i, controller)
                platform = trunk.add("body", name=f"robot{i}_platform", pos=[0, 0, PLATFORM_OFFSET])
                platform.add(
                    "joint", name=f"robot{i}_platform", type="hinge", axis=[0, 0, 1], damping=0.2
                )
                self.add_platform_geom(platform, i)
                # the weld's reference pose is that of qpos0 (every yaw zero)
                root.equality.add(
                    "weld",
                    name=f"platform{i}",
                    body1="payload",
                    body2=f"robot{i}_platform",
                    solref=[0.01, 1],
                )
            add_trunk_sensors(root, self.team.n_robots)

    team_model = Welded(base.team, base.team_model.spec)
    root = mjcf.RootElement(model="welded")
    root.compiler.angle = "radian"
    root.option.timestep = float(model.opt.timestep)
    root.option.integrator = team_model.integrator
    base.scene.add_to(root)
    team_model.build(root, base.controller)
    add_collision_sensors(root, base.team, team_model.obstacle_body)
    welded = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
    copy_obstacle_layout(model, welded)

    kinematics = base.team_model.kinematics
    joints = [mujoco.mj_id2name(welded, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(welded.njnt)]
    actuators = [welded.actuator(a).name for a in range(welded.nu)]
    ctrl_index = np.array([model.actuator(name).id for name in actuators])

    def convert(qpos, qvel, ctrl):
        q, v = np.zeros(welded.nq), np.zeros(welded.nv)
        tq, tv = torch.from_numpy(qpos)[None], torch.from_numpy(qvel)[None]
        position, quat = kinematics.pose(tq)
        linear, angular = kinematics.velocity(tq, tv)
        for j, name in enumerate(joints):
            a, d = welded.jnt_qposadr[j], welded.jnt_dofadr[j]
            if name.endswith("_root"):
                i = int(name[len("robot") : -len("_root")])
                q[a : a + 3], q[a + 3 : a + 7] = position[0, i], quat[0, i]
                v[d : d + 3] = linear[0, i]
                v[d + 3 : d + 6] = quat_rotate_inverse(quat[0, i], angular[0, i])
            else:
                src = model.joint(name)
                q[a], v[d] = qpos[src.qposadr[0]], qvel[src.dofadr[0]]
        return q, v, ctrl[ctrl_index]

    return welded, convert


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
        implicit = copy.deepcopy(model)
        implicit.opt.integrator = int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)
        out["implicitfast"] = implicit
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
    model0 = base.batch.get_model(0)
    for name, model in variants(model0, robot, base).items():
        runs[name] = (model, mujoco.MjData(model), {t: float("inf") for t in TIMERS}, starts)
    if robot != "planar":  # the welded team steps the same states, in its own layout
        welded, convert = welded_team(base, model0)
        states = [convert(*state) for state in starts]
        runs["welded"] = (welded, mujoco.MjData(welded), {t: float("inf") for t in TIMERS}, states)
        before = copy.deepcopy(welded)  # the whole legged model of before: also implicitfast
        before.opt.integrator = int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)
        runs["welded-implicitfast"] = (
            before,
            mujoco.MjData(before),
            {t: float("inf") for t in TIMERS},
            states,
        )

    def step_from_every_start(model, data, starts) -> dict:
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
        for model, data, best, states in order:
            for t, value in step_from_every_start(model, data, states).items():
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
        for name, (_, _, best, _) in runs.items()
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
