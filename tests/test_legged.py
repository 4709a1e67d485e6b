"""The Go2 team: model, kinematics, gait controller, falls, contacts, policy adapter."""

import dataclasses
import math

import mujoco
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_collab.envs import (
    GO2,
    LocomotionPolicyController,
    TeamSpec,
    TransportEnv,
    make_env,
)
from torchrl_collab.envs.go2 import joint_names, leg_fk, leg_ik
from torchrl_collab.envs.legged import TRUNK_HEIGHT, quat_rotate, quat_rotate_inverse, quat_yaw
from torchrl_collab.envs.scenes import Obstacle, Region, TransportScene

OPEN = TransportScene(
    "open",
    (),
    Region((0.0, 0.0), (0.2, 0.2)),
    (50.0, 0.0),
    (-5, 5, -5, 5),
    heading_range=(math.pi / 2, math.pi / 2),
    robot_yaw_range=(0.0, 0.0),
)


def legged(scene=OPEN, num_envs=2, **kw):
    return TransportEnv(scene, num_envs=num_envs, robot="go2", seed=0, num_threads=1, **kw)


def run(env, command, steps, td=None):
    """Hold ``command`` ([3] or [B, n, 3]) for ``steps`` from ``td`` (default: a reset);
    returns the stacked rollout."""
    td = env.reset() if td is None else td
    action = torch.as_tensor(command, dtype=torch.float32).expand(env.num_envs, env.n_agents, 3)
    out = []
    for _ in range(steps):
        td = env.step(td.set(("agents", "action"), action.clone()))
        out.append(td["next"].clone())
        td = td["next"]
    return torch.stack(out, 1)


# ------------------------------------------------------------------ model
def test_model_carries_the_published_figures():
    env = legged(num_envs=1)
    m = env.mj_model
    trunk = m.body("robot0").id

    def subtree_mass(name):
        root = m.body(name).id
        return m.body_mass[[b for b in range(m.nbody) if _ancestor(m, b, root)]].sum()

    # robot 0 without what its platform carries (the rod and the other robots); robot 1
    robot_mass = subtree_mass("robot0") - subtree_mass("robot0_platform")
    assert robot_mass == pytest.approx(GO2.mass, abs=1e-6) and 14.5 < robot_mass < 15.5
    assert subtree_mass("robot1") == pytest.approx(GO2.mass, abs=1e-6)
    # one kinematic tree: robot 1 hangs from the rod, no weld closes a loop
    assert m.neq == 0 and m.body_parentid[m.body("robot1").id] == m.body("robot1_platform").id
    assert m.nv == 6 + 2 * 12 + 2  # the root's free joint, the legs, the two platform hinges
    assert m.body_mass[trunk] == pytest.approx(6.921)
    hip = m.body("robot0_FL_hip").pos
    assert hip.tolist() == pytest.approx([0.1934, 0.0465, 0.0])
    assert m.body("robot0_RR_thigh").pos.tolist() == pytest.approx([0.0, -0.0955, 0.0])
    for leg, thigh in (("FL", (-1.5708, 3.4907)), ("RR", (-0.5236, 4.5379))):
        assert m.joint(f"robot0_{leg}_thigh").range.tolist() == pytest.approx(thigh)
        assert m.joint(f"robot0_{leg}_calf").range.tolist() == pytest.approx([-2.7227, -0.83776])
    assert m.actuator("robot1_FR_calf").forcerange.tolist() == pytest.approx([-45.43, 45.43])
    assert m.actuator("robot1_FR_hip").forcerange.tolist() == pytest.approx([-23.7, 23.7])
    # primitive geometry only, and a yaw hinge under each platform
    assert not m.nmesh
    assert m.jnt_type[m.joint("robot1_platform").id] == mujoco.mjtJoint.mjJNT_HINGE
    # robot 0's platform turns on its trunk, robot 1's trunk under its platform (about -z,
    # so that both hinge angles are the platform's yaw minus the trunk's)
    assert m.jnt_axis[m.joint("robot0_platform").id].tolist() == [0, 0, 1]
    assert m.jnt_axis[m.joint("robot1_platform").id].tolist() == [0, 0, -1]
    assert m.opt.timestep == 0.005 and env.frame_skip == 35


def _ancestor(m, body, root):
    while body != 0:
        if body == root:
            return True
        body = m.body_parentid[body]
    return False


def test_leg_ik_inverts_fk_over_the_workspace():
    gen = torch.Generator().manual_seed(0)
    q = torch.stack(
        [
            torch.empty(500).uniform_(-0.5, 0.5, generator=gen),
            torch.empty(500).uniform_(0.0, 1.5, generator=gen),
            torch.empty(500).uniform_(-2.5, -0.9, generator=gen),
        ],
        -1,
    ).double()
    for side in (1.0, -1.0):
        s = torch.full((500,), side, dtype=torch.float64)
        foot = leg_fk(q, side=s)
        assert torch.allclose(leg_ik(foot, side=s), q, atol=1e-8)
    # out of reach: clamped to the longest leg, never NaN
    far = leg_ik(torch.tensor([[0.0, 0.0955, -2.0]]), side=torch.tensor([1.0]))
    assert torch.isfinite(far).all() and far[0, 2] > -0.05


def test_leg_ik_refuses_a_calf_longer_than_the_thigh():
    # its one-atan2 thigh angle is exact only while l1 + l2 cos q3 >= 0, i.e. l1 >= l2
    spec = dataclasses.replace(GO2, calf_length=GO2.thigh_length + 0.01)
    with pytest.raises(ValueError, match="calf_length"):
        leg_ik(torch.tensor([[0.0, 0.0955, -0.3]]), side=torch.tensor([1.0]), spec=spec)


def test_leg_fk_matches_mujoco():
    env = legged(num_envs=1)
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    q = torch.tensor([0.3, 0.6, -1.2], dtype=torch.float64)
    for j, name in enumerate(joint_names("robot0")[:3]):  # front left
        d.qpos[m.joint(name).qposadr[0]] = q[j]
    mujoco.mj_kinematics(m, d)
    trunk = d.xpos[m.body("robot0").id]
    foot = d.site_xpos[m.site("robot0_FL_foot").id]
    expected = leg_fk(q[None], side=torch.tensor([1.0], dtype=torch.float64))[0]
    expected = expected + torch.tensor([0.1934, 0.0465, 0.0], dtype=torch.float64)
    assert (foot - trunk).tolist() == pytest.approx(expected.tolist(), abs=1e-6)


def test_quaternion_helpers():
    q = torch.tensor([math.cos(0.4), 0.0, 0.0, math.sin(0.4)])
    assert float(quat_yaw(q)) == pytest.approx(0.8)
    v = torch.tensor([0.3, -0.2, 0.5])
    assert torch.allclose(quat_rotate_inverse(q, quat_rotate(q, v)), v, atol=1e-6)


# ------------------------------------------------------------------ the controller
def test_team_stands_still_for_two_seconds():
    env = legged()
    start = env.reset()
    td = run(env, [0.0, 0.0, 0.0], steps=12, td=start)  # 2.1 s
    start = start["agents", "position"]
    drift = (td["agents", "position"][:, -1] - start).norm(dim=-1)
    assert drift.max() < 0.1
    assert not td["agents", "fell"].any() and not td["terminated"].any()
    height = env.team_model.kinematics.pose(env._qpos)[0][..., 2]
    assert ((height - TRUNK_HEIGHT).abs() < 0.02).all()
    # footsteps never count as collisions
    assert td["agents", "collision"].sum() == 0


@pytest.mark.parametrize("command", [(0.6, 0.0, 0.0), (0.0, 0.4, 0.0), (0.0, 0.0, 1.0)])
def test_constant_command_is_tracked(command):
    env = legged(num_envs=1)
    td = run(env, command, steps=10)
    pos, yaw = td["agents", "position"][0], td["agents", "yaw"][0, :, :, 0]  # [T, n, ...]
    dt = env.control_dt
    late = slice(4, None)
    d = (pos[1:] - pos[:-1])[late]
    heading = (
        yaw[:-1] + 0.5 * torch.remainder(yaw[1:] - yaw[:-1] + math.pi, 2 * math.pi) - 0.5 * math.pi
    )[late]
    vx = (heading.cos() * d[..., 0] + heading.sin() * d[..., 1]) / dt
    vy = (-heading.sin() * d[..., 0] + heading.cos() * d[..., 1]) / dt
    wz = (torch.remainder(yaw[1:] - yaw[:-1] + math.pi, 2 * math.pi) - math.pi)[late] / dt
    achieved = torch.tensor([vx.mean(), vy.mean(), wz.mean()])
    assert achieved.tolist() == pytest.approx(list(command), abs=0.1)
    assert not td["agents", "fell"].any()


def test_shove_that_tips_a_robot_is_a_fall_and_spares_the_other_envs():
    env = make_env(OPEN, num_envs=2, seed=0, robot="go2", num_threads=1)
    base = env.base_env
    td = env.reset()
    force = base.batch.bind("xfrc_applied")
    force[0, base.mj_model.body("robot0").id, 3] = 400.0  # a roll torque on env 0's robot 0
    fell_at = None
    for t in range(12):
        td = env.step(td.set(("agents", "action"), torch.zeros(2, 2, 3)))
        if td["next", "terminated"][0]:
            fell_at = t
            break
        td = td["next"]
    force[:] = 0.0
    assert fell_at is not None
    nxt = td["next"]
    assert nxt["agents", "fell"][0].any() and not nxt["agents", "fell"][1].any()
    assert nxt["episode", "fell"][0] and not nxt["episode", "arrived"][0]
    assert not nxt["terminated"][1] and not nxt["physics_failure"].any()
    # the fallen env resets cleanly; the other one keeps walking
    td = env.reset(nxt.set("_reset", nxt["done"].clone()))
    assert torch.isfinite(td["agents", "observation"]).all()
    assert not td["agents", "fell"].any()


def test_touching_an_obstacle_counts_for_any_team_part():
    wall = TransportScene(
        "wall",
        (Obstacle("box", (0.75, 0.0), (0.05, 2.0)),),
        Region((0.0, 0.0), (0.01, 0.01)),
        (5.0, 0.0),
        (-3, 3, -3, 3),
        heading_range=(math.pi / 2, math.pi / 2),
        robot_yaw_range=(0.0, 0.0),
    )
    env = legged(wall, num_envs=1)
    td = run(env, [0.6, 0.0, 0.0], steps=8)
    assert td["agents", "collision"].sum() > 0
    assert not td["agents", "fell"].any()


def test_only_the_feet_touch_the_floor():
    # MuJoCo pairs two geoms when (contype1 & conaffinity2) | (contype2 & conaffinity1)
    model = legged(num_envs=1).mj_model
    floor = model.geom("ground").id
    touches = {
        model.geom(g).name
        for g in range(model.ngeom)
        if g != floor
        and model.geom_bodyid[g] != 0
        and (
            model.geom_contype[g] & model.geom_conaffinity[floor]
            or model.geom_contype[floor] & model.geom_conaffinity[g]
        )
    }
    feet = {f"robot{i}_{leg}_foot" for i in range(2) for leg in ("FL", "FR", "RL", "RR")}
    assert touches == feet


# ------------------------------------------------------------------ env contract
def test_legged_env_specs_and_keys_match_the_planar_team():
    legs = make_env("gate", num_envs=3, seed=0, robot="go2", num_threads=1)
    check_env_specs(legs)
    flat = make_env("gate", num_envs=3, seed=0, num_threads=1)
    assert set(legs.observation_spec.keys(True, True)) == set(
        flat.observation_spec.keys(True, True)
    )
    assert legs.full_action_spec == flat.full_action_spec


def test_legged_env_is_deterministic_under_a_seed():
    a, b = legged(num_envs=2), legged(num_envs=2)
    command = torch.tensor([0.5, 0.1, 0.3])
    ta, tb = run(a, command, 4), run(b, command, 4)
    assert torch.equal(ta["agents", "observation"], tb["agents", "observation"])


def test_bad_robot_and_bad_commands():
    with pytest.raises(ValueError, match=r"robot must be one of \['planar', 'go2'\]"):
        TransportEnv("gate", num_envs=1, robot="go3")
    env = legged(num_envs=2)
    td = env.reset()
    bad = torch.zeros(2, 2, 3)
    bad[1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite .* envs \[1\]"):
        env.step(td.set(("agents", "action"), bad))
    big = torch.tensor([9.0, 0.0, 0.0]).expand(2, 2, 3).clone()
    out = env.step(env.reset().set(("agents", "action"), big))["next"]
    # clipped to the command bound before the controller sees it
    assert out["agents", "linear_command"].norm(dim=-1).max() == pytest.approx(1.0, abs=1e-5)


def test_gait_controller_rejects_bad_settings():
    from torchrl_collab.envs import Go2GaitController

    with pytest.raises(ValueError, match="duty must be in"):
        Go2GaitController(duty=1.0)
    with pytest.raises(ValueError, match="decimation must be an integer >= 1"):
        Go2GaitController(decimation=0)
    with pytest.raises(ValueError, match="kp must be > 0"):
        Go2GaitController(kp=0.0)


def test_legged_team_of_one_and_of_three():
    for n in (1, 3):
        env = TransportEnv(
            OPEN, num_envs=1, robot="go2", seed=0, num_threads=1, team=TeamSpec(n_robots=n)
        )
        td = run(env, [0.0, 0.0, 0.0], steps=3)
        assert td["agents", "position"].shape[-2] == n and not td["agents", "fell"].any()


@pytest.mark.parametrize("n_robots", [1, 2, 3])
def test_team_kinematics_match_mujoco_on_random_states(n_robots):
    # the tree's closed-form poses and velocities against MuJoCo's own kinematics
    env = TransportEnv(
        OPEN, num_envs=1, robot="go2", seed=0, num_threads=1, team=TeamSpec(n_robots=n_robots)
    )
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    kin = env.team_model.kinematics
    gen = torch.Generator().manual_seed(n_robots)
    for _ in range(3):
        d.qpos[:] = m.qpos0 + 0.5 * torch.randn(m.nq, generator=gen, dtype=torch.float64).numpy()
        d.qvel[:] = torch.randn(m.nv, generator=gen, dtype=torch.float64).numpy()
        mujoco.mj_normalizeQuat(m, d.qpos)
        mujoco.mj_forward(m, d)
        qpos, qvel = torch.from_numpy(d.qpos.copy())[None], torch.from_numpy(d.qvel.copy())[None]
        position, quat = kin.pose(qpos)
        linear, angular = kin.velocity(qpos, qvel)
        for i in range(n_robots):
            body = m.body(f"robot{i}").id
            velocity = torch.zeros(6, dtype=torch.float64).numpy()
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, velocity, 0)
            assert position[0, i].tolist() == pytest.approx(d.xpos[body].tolist(), abs=1e-9)
            sign = 1.0 if float(quat[0, i] @ torch.from_numpy(d.xquat[body])) > 0 else -1.0
            assert (sign * quat[0, i]).tolist() == pytest.approx(d.xquat[body].tolist(), abs=1e-9)
            assert linear[0, i].tolist() == pytest.approx(velocity[3:].tolist(), abs=1e-9)
            assert angular[0, i].tolist() == pytest.approx(velocity[:3].tolist(), abs=1e-9)
        rod = m.body("payload").id
        yaw = float(quat_yaw(torch.from_numpy(d.xquat[rod])))
        expected = [*d.xpos[rod][:2].tolist(), yaw]
        assert kin.payload(qpos)[0].tolist() == pytest.approx(expected, abs=1e-9)


def test_team_kinematics_refuses_a_model_it_cannot_read():
    import copy

    from torchrl_collab.envs.legged import TeamKinematics

    model = copy.deepcopy(legged(num_envs=1).mj_model)
    model.body("robot1_platform").quat[:] = [math.cos(0.1), 0.0, 0.0, math.sin(0.1)]
    with pytest.raises(ValueError, match="must not be rotated"):
        TeamKinematics(model, 2)


def test_foot_leveling_lowers_each_foot_target_by_its_rise_under_the_tilted_trunk():
    """z(leveling c) - z(0) = -c (R31 x + R32 y) at each foothold (x, y), R from MuJoCo."""
    from torchrl_collab.envs import Go2GaitController

    quat = torch.tensor([0.97, 0.12, -0.2, 0.05])
    quat = quat / quat.norm()
    rotation = torch.zeros(9, dtype=torch.float64)
    mujoco.mju_quat2Mat(rotation.numpy(), quat.double().numpy())
    r31, r32 = rotation.view(3, 3)[2, :2].float()

    feet = {}
    for leveling in (0.0, 0.5):
        env = legged(num_envs=1, controller=Go2GaitController(foot_leveling=leveling))
        env.reset()
        controller = env.controller
        still = torch.zeros(1, env.n_agents, 3)
        tilted = (
            quat.expand(1, env.n_agents, 4),
            torch.full((1, env.n_agents), controller.height),
            still,
            still,
        )
        controller.trunk_state = lambda state=tilted: state  # an instance attribute
        q = controller.joint_targets().view(1, env.n_agents, 4, 3)
        feet[leveling] = leg_fk(q, side=controller._sides, spec=GO2)
    x, y = controller._nominal.unbind(-1)  # [4] each, the footholds in the trunk frame
    expected = -0.5 * (r31 * x + r32 * y)
    assert expected.abs().min() > 0.005  # a tilt every foot feels
    torch.testing.assert_close(
        feet[0.5][..., 2] - feet[0.0][..., 2], expected.expand(1, 2, 4), atol=2e-5, rtol=0
    )
    torch.testing.assert_close(feet[0.5][..., :2], feet[0.0][..., :2], atol=2e-5, rtol=0)
    with pytest.raises(ValueError, match=r"foot_leveling must be in \[0, 1\]"):
        Go2GaitController(foot_leveling=1.5)


def test_controller_reads_the_trunk_sensors():
    # after a forward pass the sensors hold the current state: they equal the kinematics
    env = legged(num_envs=2)
    env.reset()
    td = run(env, [0.5, 0.2, 0.5], steps=3)
    assert not td["agents", "fell"].any()
    env.batch.forward()
    quat, height, v_body, omega = env.controller.trunk_state()
    position, expected_quat = env.team_model.kinematics.pose(env._qpos)
    linear, angular = env.team_model.kinematics.velocity(env._qpos, env._qvel)
    expected_quat = expected_quat.float()
    assert torch.allclose(quat, expected_quat, atol=1e-5) or torch.allclose(
        quat, -expected_quat, atol=1e-5
    )
    assert torch.allclose(height, position[..., 2].float(), atol=1e-5)
    assert torch.allclose(v_body, quat_rotate_inverse(expected_quat, linear.float()), atol=1e-4)
    assert torch.allclose(omega, quat_rotate_inverse(expected_quat, angular.float()), atol=1e-4)
    assert v_body[..., 0].abs().max() > 0.1  # a walking state, not a trivial one


# ------------------------------------------------------------------ policy adapter
class _Constant(torch.nn.Module):
    def __init__(self, value: float):
        super().__init__()
        self.value = value

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.full((obs.shape[0], 12), self.value) + 0.0 * obs[:, :12]


def test_policy_adapter_observation_layout():
    controller = LocomotionPolicyController(_Constant(0.0))
    env = legged(num_envs=2, controller=controller)
    env.reset()
    controller.apply(torch.tensor([0.4, -0.2, 0.8]).expand(2, 2, 3))
    obs = controller.observation()
    assert obs.shape == (2, 2, 45)
    assert torch.allclose(obs[..., 3:6], torch.tensor([0.0, 0.0, -1.0]), atol=1e-6)
    assert obs[0, 0, 6:9].tolist() == pytest.approx([0.8, -0.4, 0.2])  # legged_gym scales
    assert obs[..., 33:45].abs().max() == 0  # no action yet
    # joints start in the default pose: positions minus defaults are zero
    assert obs[..., 9:21].abs().max() < 1e-6


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
@pytest.mark.filterwarnings("ignore:You are using the legacy TorchScript-based ONNX export")
@pytest.mark.filterwarnings("ignore:The feature will be removed:DeprecationWarning")
@pytest.mark.parametrize("kind", ["torchscript", "export", "onnx"])
def test_policy_adapter_runs_an_exported_policy(tmp_path, kind):
    """A policy file as robot_lab deployments ship them (TorchScript) or as torch.export."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(45, 16), torch.nn.Tanh(), torch.nn.Linear(16, 12))
    with torch.no_grad():
        net[-1].weight.mul_(0.01)
        net[-1].bias.zero_()
    if kind == "torchscript":
        path = tmp_path / "walk.pt"
        torch.jit.save(torch.jit.trace(net, torch.zeros(1, 45)), str(path))
    elif kind == "onnx":
        pytest.importorskip("onnxruntime", reason="the optional 'onnx' extra is not installed")
        pytest.importorskip("onnx", reason="torch.onnx.export needs the onnx package")
        path = tmp_path / "walk.onnx"
        torch.onnx.export(
            net,
            (torch.zeros(4, 45),),
            str(path),
            input_names=["obs"],
            dynamic_axes={"obs": {0: "batch"}},
            dynamo=False,
        )
    else:
        path = tmp_path / "walk.pt2"
        batch = torch.export.Dim("batch", min=1)
        torch.export.save(
            torch.export.export(net, (torch.zeros(4, 45),), dynamic_shapes={"input": {0: batch}}),
            str(path),
        )
    controller = LocomotionPolicyController(path, action_scale=(0.125, 0.25, 0.25))
    env = legged(num_envs=2, controller=controller)
    td = run(env, [0.3, 0.0, 0.0], steps=3)
    assert torch.isfinite(td["agents", "observation"]).all()
    obs = controller.observation().reshape(-1, 45)
    with torch.no_grad():
        action = net(obs)
    # the targets it writes are default + scale * action, in the policy's joint order
    targets = controller.joint_targets().reshape(-1, 12)
    scale = torch.tensor([0.125, 0.25, 0.25]).repeat(4)
    expected = torch.tensor(GO2.default_pose).repeat(4) + scale * action
    assert torch.allclose(targets, expected, atol=1e-5)


def test_policy_adapter_joint_order_and_bad_input(tmp_path):
    order = [f"{leg}_{j}" for j in ("hip", "thigh", "calf") for leg in ("FL", "FR", "RL", "RR")]
    controller = LocomotionPolicyController(
        _Constant(1.0), joint_order=order, action_scale=list(range(1, 13))
    )
    env = legged(num_envs=1, controller=controller)
    env.reset()
    targets = controller.joint_targets()[0, 0]
    # the policy's k-th joint is order[k]; its scale is k + 1
    ours = [f"{leg}_{j}" for leg in ("FL", "FR", "RL", "RR") for j in ("hip", "thigh", "calf")]
    default = torch.tensor(GO2.default_pose).repeat(4)
    for k, name in enumerate(order):
        i = ours.index(name)
        assert float(targets[i]) == pytest.approx(float(default[i]) + (k + 1))
    with pytest.raises(ValueError, match="joint_order must be a permutation"):
        LocomotionPolicyController(_Constant(0.0), joint_order=ours[:11] + ["FL_hip"])
    with pytest.raises(ValueError, match="action_scale must have 1, 3 or 12 numbers"):
        LocomotionPolicyController(_Constant(0.0), action_scale=[1.0, 2.0])
    with pytest.raises(FileNotFoundError, match="policy: no such file"):
        LocomotionPolicyController(tmp_path / "missing.pt")


# ------------------------------------------------------------------ the planar stand-in
def test_tracking_lag_filters_the_command_per_control_step():
    from torchrl_collab.envs.controllers import PlanarVelocityController, TrackingLag

    lag = TrackingLag(time_constants=(0.175, 0.35, 0.175), noise_std=(0.0, 0.0, 0.0))
    controller = PlanarVelocityController(lag=lag)
    env = TransportEnv(OPEN, num_envs=2, seed=0, num_threads=1, controller=controller)
    td = env.reset()
    command = torch.tensor([0.8, 0.4, 1.0]).expand(2, 2, 3).clone()
    env.step(td.set(("agents", "action"), command))
    # u_1 = (1 - e^{-dt/tau}) c: 1 - e^-1 of the command for tau = dt, 1 - e^-0.5 for 2 dt
    ctrl = controller._ctrl.view(2, 2, 3).float()
    expected = command * torch.tensor([1 - math.exp(-1), 1 - math.exp(-0.5), 1 - math.exp(-1)])
    assert torch.allclose(ctrl, expected, atol=1e-5)


def test_tracking_lag_randomises_per_env_at_reset_and_checks_its_input():
    from torchrl_collab.envs.controllers import LEGGED_TRACKING, TrackingLag
    from torchrl_collab.envs.controllers import PlanarVelocityController as Planar

    controller = Planar(lag=LEGGED_TRACKING)
    TransportEnv(OPEN, num_envs=8, seed=0, num_threads=1, controller=controller).reset()
    alpha = controller._alpha
    nominal = LEGGED_TRACKING.alphas(torch.ones(1), dt=0.175)
    assert alpha.std(0).min() > 0  # differs between envs
    low = LEGGED_TRACKING.alphas(torch.full((1,), 1 + LEGGED_TRACKING.randomize), dt=0.175)
    high = LEGGED_TRACKING.alphas(torch.full((1,), 1 - LEGGED_TRACKING.randomize), dt=0.175)
    assert bool(((alpha >= low - 1e-6) & (alpha <= high + 1e-6)).all())
    assert not torch.allclose(alpha, nominal.expand_as(alpha))
    with pytest.raises(ValueError, match="time_constants must be 3 numbers > 0"):
        TrackingLag(time_constants=(0.1, 0.0, 0.1))
    with pytest.raises(ValueError, match=r"randomize must be in \[0, 1\)"):
        TrackingLag(randomize=1.0)


def test_tracking_flag_builds_the_lagged_planar_team_and_refuses_legs():
    from torchrl_collab.envs.controllers import LEGGED_TRACKING
    from torchrl_collab.training import TrainConfig, build_env

    env = build_env(TrainConfig(num_envs=2, tracking="legged"))
    assert env.base_env.controller.lag == LEGGED_TRACKING and env.base_env.robot == "planar"
    with pytest.raises(ValueError, match="--tracking legged"):
        TrainConfig(robot="go2", tracking="legged")
    with pytest.raises(ValueError, match="--tracking must be one of"):
        TrainConfig(tracking="wheels")


@pytest.mark.parametrize("adapter", [False, True])
def test_unstable_legged_simulation_is_restored_flagged_and_spares_the_others(adapter):
    controller = LocomotionPolicyController(_Constant(0.0)) if adapter else None
    env = make_env(OPEN, num_envs=3, seed=0, robot="go2", num_threads=1, controller=controller)
    td = env.reset()
    env.base_env.batch.bind("qvel")[1, 0] = float("nan")
    td.set(("agents", "action"), torch.zeros(3, 2, 3))
    td, root = env.step_and_maybe_reset(td)
    out = td["next"]
    assert out["physics_failure"].squeeze(-1).tolist() == [False, True, False]
    for key in out.keys(True, True):
        if out[key].is_floating_point():
            assert torch.isfinite(out[key]).all(), key
    for _ in range(3):  # the failed env was reset; every env walks on
        td, root = env.step_and_maybe_reset(root.set(("agents", "action"), torch.zeros(3, 2, 3)))
        assert not td["next", "physics_failure"].any()
        assert torch.isfinite(td["next", "agents", "observation"]).all()


def test_training_logs_the_fall_rate_of_finished_episodes():
    from torchrl_collab.training.adapters import TransportEnvAdapter

    env = make_env(OPEN, num_envs=2, seed=0, robot="go2", num_threads=1, max_steps=3)
    stats = TransportEnvAdapter(env).episode_statistics(env.rollout(3, break_when_any_done=False))
    assert stats["episodes"] == 2.0 and stats["episode/fell"] == 0.0
