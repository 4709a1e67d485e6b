"""``TransportEnv``: robots carrying a rigid payload through a scene, batched in MuJoCo.

All ``num_envs`` simulations run in one process through :class:`mujoco.batch.Batch`
(C threads, GIL released): one call advances every simulation by ``frame_skip``
physics substeps and records the contact sensors at each substep, so a contact
that lasts a single substep still counts. Observations are computed with torch
on zero-copy views of MuJoCo's state rows; no per-env Python loop runs in
:meth:`~TransportEnv.step` or in a partial :meth:`~TransportEnv.reset`.
"""

from __future__ import annotations

import math

import mujoco
import mujoco.batch
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_collab.envs._mjcf import mjcf
from torchrl_collab.envs.clearance import TeamClearance
from torchrl_collab.envs.controllers import (
    LowLevelController,
    PlanarVelocityController,
    read_only_tensor,
)
from torchrl_collab.envs.curriculum import LayoutRamp
from torchrl_collab.envs.ranging import PlanarRangeFinders
from torchrl_collab.envs.scenes import ObstacleGeometry, SceneLayout, TransportScene, make_scene
from torchrl_collab.envs.starts import HardStartBuffer, HardStartReplay, PathStartPool, PathStarts
from torchrl_collab.envs.team import (
    PlanarTeamModel,
    TeamSpec,
    add_collision_sensors,
    add_contact_position_sensors,
    make_team,
    payload_segments,
)
from torchrl_collab.envs.waypoints import ForestPathPlanner
from torchrl_collab.threads import torch_threads

#: Robot choices: ``"planar"`` velocity bases, or ``"go2"`` quadrupeds on legs.
ROBOTS = ("planar", "go2")

#: Frames the range finders' rays are laid out in: from the robot's heading, or from the
#: world's +x (the same ray then looks the same way whichever way its robot faces).
RANGE_FRAMES = ("body", "world")
#: What ``TransportEnv(waypoints=...)`` observes: the forest's gap planner, or points on a
#: planned motion of the team.
WAYPOINT_PLANNERS = ("gaps", "paths")

#: Features of one robot's observation block, in order (``F = 15 + range_rays``).
ROBOT_FEATURES = (
    "destination_x",
    "destination_y",
    "x",
    "y",
    "last_x",
    "last_y",
    "vx",
    "vy",
    "yaw_rate",
    "cos_yaw",
    "sin_yaw",
    "point0",
    "point1",
    "point2",
    "point3",
)


class TransportEnv(EnvBase):
    """A team of robots carrying a rigid payload to a destination, ``num_envs`` at once.

    The robots are planar velocity bases (``robot="planar"``) or Go2 quadrupeds on legs
    (``robot="go2"``); the keys below mean the same for both.

    The robots (group ``"agents"``) track body-frame velocity commands through a
    :class:`~torchrl_collab.envs.controllers.LowLevelController`; the payload
    (a 1.2 m rod for two robots) rides on a rotating platform at each robot's
    centre. The episode ends with *termination* when the payload centre comes
    within ``arrival_radius`` of the destination or when a robot falls (a
    failure: no bootstrap), and with *truncation* after
    ``max_steps`` control steps (or after a physics failure, see below).

    The env itself emits zero reward and zero cost: the paper's terms are
    transforms (:mod:`torchrl_collab.envs.transforms`), and
    :func:`~torchrl_collab.envs.make_env` composes them.

    Layout (``B = num_envs``, ``n = n_agents``, ``F = 15 + range_rays``, 4 more with
    ``waypoints``):

    - ``("agents", "action")``: ``[B, n, 3]``, body-frame target ``(vx, vy, yaw
      rate)`` in m/s and rad/s, bounded by the action spec (each robot's own
      :class:`~torchrl_collab.envs.team.RobotSpec`, ``team.robot_specs[i]``, and the
      force limits of its actuators too, see ``RobotSpec.max_force``). Out-of-range actions are
      clipped to the bounds; a NaN or infinite action raises ``ValueError``
      naming the env indices.
    - ``("agents", "observation")``: ``[B, n, n * F]``: the robot's own block
      first, then its partners' blocks in cyclic order (robot ``i`` sees
      ``i, i+1, ..., i-1``). A block is :data:`ROBOT_FEATURES` (the paper's list:
      destination, position, last position, linear velocity, yaw rate, yaw as
      cos/sin, the four collision points as 0/1), then the range readings in m.
      Positions and velocities are in the world frame, in m and m/s.
    - With ``range_rays = R > 0``: ``("agents", "ranges")`` ``[B, n, R]``, the range
      finders' readings in m, in ``[0, range_cutoff]`` (``range_cutoff`` when nothing
      is in reach), ray ``r`` at ``2 pi r / R`` from the robot's heading (counter-clockwise;
      from the world's +x with ``range_frame="world"``),
      horizontal, cast against the obstacles once per step
      (:class:`~torchrl_collab.envs.ranging.PlanarRangeFinders`): the same values as in
      the observation blocks.
    - With ``waypoints``: ``"waypoints"`` ``[B, 2, 2]``, two waypoints (x, y) in m ahead of
      the payload: the next two gaps of the forest's
      :class:`~torchrl_collab.envs.waypoints.ForestGapPlanner` (``True`` or ``"gaps"``), or
      two points ahead on a planned motion of the team
      (:class:`~torchrl_collab.envs.waypoints.ForestPathPlanner`, ``"paths"``); also the last
      four features of every observation block (after the range readings), world frame.
    - ``"state"``: ``[B, n * F + 5]``: every robot's block in robot order, the
      payload's ``(x, y, cos yaw, sin yaw)`` and the elapsed fraction of the
      step limit (truncation is then predictable for a critic).
    - Raw quantities for transforms: ``("agents", "position")`` ``[B, n, 2]``,
      ``("agents", "velocity")`` ``[B, n, 2]``, ``("agents", "yaw")`` ``[B, n, 1]``,
      ``("agents", "collision")`` ``[B, n, 4]`` (1 where a collision point touched
      an obstacle during the step), ``("agents", "linear_command")`` ``[B, n, 2]``
      (the applied (vx, vy) command rotated into the world frame), ``("agents",
      "fell")`` ``[B, n, 1]`` (bool: the robot's trunk fell, see
      :data:`~torchrl_collab.envs.legged.FALL_HEIGHT`; always False on planar bases),
      ``("payload", "position")`` ``[B, 2]``, ``("payload", "yaw")`` ``[B, 1]``,
      ``("payload", "collision")`` ``[B, 1]``, ``"destination"`` ``[B, 2]``,
      ``"step_count"`` ``[B, 1]`` and ``"physics_failure"`` ``[B, 1]``.
    - With ``contact_positions=True`` (for the contact atlas of
      :mod:`~torchrl_collab.evaluation`): ``("agents", "contact_position")``
      ``[B, n, 4, 2]`` and ``("payload", "contact_position")`` ``[B, P, 2]`` (``P``
      rods, 1 for two robots): the world ``(x, y)`` where each collision point first
      touched an obstacle during the step (at the first physics substep in contact),
      0 where it touched nothing (read it where ``collision`` is 1).
    - ``("agents", "reward")`` and ``("agents", "cost")``, ``[B, n, 1]``, zero here: both in
      the reward spec, signals of the step (so ``env.reward_keys`` lists both, and the
      singular ``env.reward_key`` is ambiguous; TorchRL's collectors and this library's
      losses name their keys).
    - ``"done"``, ``"terminated"``, ``"truncated"``: ``[B, 1]``.

    At reset the payload centre is drawn uniformly in the scene's start region,
    its heading uniformly in the scene's ``heading_range`` (any heading by
    default, so the team often starts side by side) and each robot's heading in
    its ``robot_yaw_range``; scenes with movable obstacles draw a new layout (a
    scene family, e.g. :func:`~torchrl_collab.envs.scenes.gate_family`, also the
    obstacles' sizes and headings and the destination, per env). With ``hard_starts``
    a share of the resets replays, jittered, the start (and layout) of an earlier episode
    that touched an obstacle or passed near one, or (``timeouts``) ran out of time
    (:mod:`~torchrl_collab.envs.starts`).

    Physics failures (a MuJoCo error or warning, or a non-finite state) in some
    simulations restore those simulations to their state before the step,
    report ``physics_failure`` and truncate them; the rest of the batch is
    unaffected and no NaN reaches the observations.

    Args:
        scene: a scene name (``"gate"``, ``"gate_narrow"``, ``"corridor"``,
            ``"forest"``) or a :class:`~torchrl_collab.envs.scenes.TransportScene`.

    Keyword Args:
        num_envs: number of simulations.
        seed: seed of the reset sampler; ``None`` draws one from torch's global RNG.
        device: device of the returned tensors (physics runs on the CPU).
        max_steps: control steps before truncation (200 in the paper).
        control_dt: seconds per control step (0.175 s: 200 steps are 35 s).
        physics_timestep: MuJoCo timestep; ``control_dt`` must be a multiple
            (``None``: the robot's, 0.0175 s planar, 0.005 s for the Go2).
        num_threads: MuJoCo batch threads (``None``: all CPUs).
        robot: ``"planar"`` (velocity-actuated bases) or ``"go2"`` (Unitree Go2
            quadrupeds on legs, :mod:`~torchrl_collab.envs.legged`, whose default
            controller is the trot of :class:`~torchrl_collab.envs.gait.Go2GaitController`).
            The keys and their meaning are the same for both.
        team: the :class:`~torchrl_collab.envs.team.TeamSpec` (two Go2-sized
            robots and a 1.2 m rod by default; a name of
            :data:`~torchrl_collab.envs.team.TEAMS`, e.g. ``"hetero"``, also works).
        controller: the low-level controller (by default :class:`PlanarVelocityController`
            for ``"planar"``, :class:`~torchrl_collab.envs.gait.Go2GaitController` for ``"go2"``).
        arrival_radius: the paper's ``b``, in m.
        range_rays: range finders per robot (``None``: the scene's default).
        range_cutoff: range finders' maximum distance, in m.
        range_frame: where ray 0 points, one of :data:`RANGE_FRAMES`: ``"body"``, the
            robot's heading (the rays turn with the robot), or ``"world"``, the world's +x
            (a robot's platform turns freely, so with body-frame rays a robot facing back
            sees the way ahead on its rear rays; world-frame rays show a scene the same
            way to every robot, whatever its heading).
        waypoints: also observe the next two waypoints of a planner, one of
            :data:`WAYPOINT_PLANNERS` (``True``: ``"gaps"``): ``"gaps"``, the scene's
            ``waypoint_planner`` (the forest's picks one gap a column, the path of least
            lateral travel through gaps at least 0.6 m wide: a global planner's decision at
            each junction), or ``"paths"``, points ahead on a collision-free motion of the
            team through the layout (:class:`~torchrl_collab.envs.waypoints.ForestPathPlanner`,
            what :class:`~torchrl_collab.experts.ForestPathExpert` steers for; one pose search
            per placement).
        contact_positions: also report where each collision point touched (one more
            contact sensor per point, ``data="pos"``, read from the recorded substeps).
        clearance: also report each robot's and the payload's distance to the nearest
            obstacle at the end of the step, ``("agents", "clearance")`` ``[B, n, 1]`` and
            ``("payload", "clearance")`` ``[B, 1]`` in m, up to ``clearance_cutoff``
            (:class:`~torchrl_collab.envs.clearance.TeamClearance`; what
            :class:`~torchrl_collab.envs.transforms.ClearanceCost` reads).
        clearance_cutoff: the largest clearance reported, in m.
        hard_starts: a training-time curriculum,
            :class:`~torchrl_collab.envs.starts.HardStartReplay`: draw a share of the
            resets from the starts of episodes that touched an obstacle or passed near one,
            or with its ``timeouts`` reached the step limit without arriving (``None``:
            every start uniform).
        path_starts: a training-time curriculum for the forest,
            :class:`~torchrl_collab.envs.starts.PathStarts`: draw a share of the resets at
            poses along collision-free ways round the narrow junctions of drawn layouts
            (``None``: none).
        layout_ramp: a training-time curriculum for a scene family,
            :class:`~torchrl_collab.envs.curriculum.LayoutRamp`: draw the layouts on the
            middle ``layout_ramp.spread(steps_taken)`` of the family's ranges (``None``:
            the full ranges); on a forest with a ``narrow_fraction``, that fraction times
            the spread of its columns has a narrow middle gap.
        steps_taken: control steps each env is taken to have run already (a resumed run's);
            :attr:`steps_taken` counts on from it at every step.

    Examples:
        >>> import torch
        >>> from torchrl_collab.envs import TransportEnv
        >>> env = TransportEnv("gate", num_envs=4, seed=0)
        >>> td = env.rollout(3)
        >>> td["agents", "observation"].shape
        torch.Size([4, 3, 2, 30])
        >>> env.frame_skip, env.n_agents
        (10, 2)
    """

    batch_locked = True
    # ``frame_skip`` is native here (physics substeps per control step): tell
    # EnvBase not to wrap the env in a FrameSkipTransform that repeats actions.
    _has_frame_skip = True

    def __init__(
        self,
        scene: str | TransportScene = "gate",
        *,
        num_envs: int,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        max_steps: int = 200,
        control_dt: float = 0.175,
        physics_timestep: float | None = None,
        num_threads: int | None = None,
        robot: str = "planar",
        team: TeamSpec | str | None = None,
        controller: LowLevelController | None = None,
        arrival_radius: float = 0.5,
        range_rays: int | None = None,
        range_cutoff: float = 3.0,
        range_frame: str = "body",
        waypoints: bool = False,
        contact_positions: bool = False,
        clearance: bool = False,
        clearance_cutoff: float = 1.0,
        hard_starts: HardStartReplay | None = None,
        path_starts: PathStarts | None = None,
        layout_ramp: LayoutRamp | None = None,
        steps_taken: int = 0,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        if robot not in ROBOTS:
            raise ValueError(f"robot must be one of {list(ROBOTS)}, got {robot!r}")
        self.team = make_team(team) if team is not None else TeamSpec()
        self.team_model = _team_model(robot, self.team)
        self.robot = robot
        if physics_timestep is None:
            physics_timestep = self.team_model.default_timestep
        if not physics_timestep > 0:
            raise ValueError(f"physics_timestep must be > 0, got {physics_timestep}")
        frame_skip = round(control_dt / physics_timestep)
        if frame_skip < 1 or abs(frame_skip * physics_timestep - control_dt) > 1e-9:
            raise ValueError(
                f"control_dt must be a positive multiple of physics_timestep={physics_timestep}, "
                f"got {control_dt}"
            )
        if not arrival_radius > 0:
            raise ValueError(f"arrival_radius must be > 0, got {arrival_radius}")
        if num_threads is not None and (not isinstance(num_threads, int) or num_threads < 1):
            raise ValueError(f"num_threads must be None or an integer >= 1, got {num_threads!r}")
        self.scene = make_scene(scene)
        self.controller = controller if controller is not None else _default_controller(robot)
        self.range_rays = self.scene.range_rays if range_rays is None else int(range_rays)
        if self.range_rays < 0:
            raise ValueError(f"range_rays must be >= 0, got {range_rays}")
        if not range_cutoff > 0:
            raise ValueError(f"range_cutoff must be > 0, got {range_cutoff}")
        if range_frame not in RANGE_FRAMES:
            raise ValueError(
                f"range_frame must be one of {list(RANGE_FRAMES)}, got {range_frame!r}"
            )
        if not clearance_cutoff > 0:
            raise ValueError(f"clearance_cutoff must be > 0, got {clearance_cutoff}")
        if waypoints not in (False, True, *WAYPOINT_PLANNERS):
            raise ValueError(
                f"waypoints must be False, True or one of {list(WAYPOINT_PLANNERS)}, "
                f"got {waypoints!r}"
            )
        self.waypoints = "gaps" if waypoints is True else (waypoints or False)
        self.planner = None
        if self.waypoints:
            if self.scene.waypoint_planner is None:
                raise ValueError(
                    "waypoints=True needs a scene with a waypoint planner (the forest's "
                    f"ForestGapPlanner), got scene {self.scene.name!r}"
                )
            extras = self.scene.extras
            self.planner = (
                self.scene.waypoint_planner
                if self.waypoints == "gaps"
                else ForestPathPlanner(extras["tree_radius"], extras["forest_width"] / 2)
            )
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_envs = num_envs
        self.n_agents = self.team.n_robots
        self.max_steps = max_steps
        self.control_dt = control_dt
        self.frame_skip = frame_skip
        self.arrival_radius = arrival_radius
        self.range_cutoff, self.range_frame = range_cutoff, range_frame
        self.contact_positions = bool(contact_positions)
        self.report_clearance, self.clearance_cutoff = bool(clearance), float(clearance_cutoff)
        if hard_starts is not None and not isinstance(hard_starts, HardStartReplay):
            raise ValueError(
                f"hard_starts must be None or a HardStartReplay, got {type(hard_starts).__name__}"
            )
        self.hard_starts = (
            HardStartBuffer(
                hard_starts,
                self.scene.start,
                self.scene.heading_range,
                self.scene.robot_yaw_range,
            )
            if hard_starts is not None
            else None
        )
        if path_starts is not None and not isinstance(path_starts, PathStarts):
            raise ValueError(
                f"path_starts must be None or a PathStarts, got {type(path_starts).__name__}"
            )
        self.path_starts = (
            PathStartPool(path_starts, self.scene) if path_starts is not None else None
        )
        if layout_ramp is not None:
            if not isinstance(layout_ramp, LayoutRamp):
                raise ValueError(
                    f"layout_ramp must be None or a LayoutRamp, got {type(layout_ramp).__name__}"
                )
            extras = self.scene.extras
            if "family_of" not in extras and not extras.get("narrow_fraction"):
                raise ValueError(
                    "layout_ramp needs a scene family (gate_family, corridor_family) or a "
                    f"forest with narrow_fraction > 0, got scene {self.scene.name!r}"
                )
        if isinstance(steps_taken, bool) or not isinstance(steps_taken, int) or steps_taken < 0:
            raise ValueError(f"steps_taken must be an integer >= 0, got {steps_taken!r}")
        self.layout_ramp = layout_ramp
        #: control steps each env has run (from ``steps_taken``): the layout ramp's clock
        self.steps_taken = steps_taken
        # the hard-start criterion measures clearances whether or not they are reported
        self._near = hard_starts.clearance if hard_starts is not None else 0.0

        self.mjcf_model = self._build_mjcf(physics_timestep)
        self.mj_model = mujoco.MjModel.from_xml_string(
            self.mjcf_model.to_xml_string(), self.mjcf_model.get_assets()
        )
        self.batch = mujoco.batch.Batch(self.mj_model, num_envs, nthread=num_threads or 0)
        self._bind()
        self._make_specs()
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_(2**62))
        self.set_seed(seed)

    # ------------------------------------------------------------------ model
    def _build_mjcf(self, timestep: float):
        root = mjcf.RootElement(model=f"transport_{self.scene.name}")
        root.compiler.angle = "radian"
        root.option.timestep = timestep
        root.option.integrator = self.team_model.integrator
        if not self.team_model.gravity:
            root.option.flag.gravity = "disable"  # planar: nothing moves along z
            x0, x1, y0, y1 = self.scene.bounds
            root.worldbody.add(
                "geom",
                name="floor",
                type="plane",
                contype=0,
                conaffinity=0,
                pos=[(x0 + x1) / 2, (y0 + y1) / 2, 0],
                size=[(x1 - x0) / 2 + 1, (y1 - y0) / 2 + 1, 0.1],
                rgba=[0.92, 0.92, 0.92, 1],
            )
        self._movable_names = self.scene.add_to(root)
        self.team_model.build(root, self.controller)  # a legged team brings its own floor
        self._point_names = add_collision_sensors(root, self.team, self.team_model.obstacle_body)
        if self.contact_positions:
            add_contact_position_sensors(root, self._point_names, self.team_model.obstacle_body)
        return root

    def _bind(self):
        model, batch, n = self.mj_model, self.batch, self.n_agents
        self.team_model.bind(model)
        stance = getattr(self.controller, "stance", None)
        if stance is not None and hasattr(self.team_model, "set_stance"):
            self.team_model.set_stance(*stance())  # a legged controller's standing pose
        sensors = [int(model.sensor(f"{p}_contact").adr[0]) for p in self._point_names]
        # every collision point in one gather: the robots' 4 n first, then the payload's
        self._contact_points = torch.tensor(sensors)
        self._payload_points = self._contact_points[4 * n :]
        if self.contact_positions:  # (x, y) of each point's "_where" sensor
            where = [int(model.sensor(f"{p}_where").adr[0]) for p in self._point_names]
            self._where_adr = torch.tensor(where)[:, None] + torch.arange(2)
            self._contact_xy = torch.zeros(self.num_envs, len(where), 2)

        self.controller.bind(batch, model, n)
        self._qpos = torch.from_numpy(batch.bind("qpos"))
        self._qvel = torch.from_numpy(batch.bind("qvel"))
        self._sensordata = read_only_tensor(batch.bind("sensordata"))
        self._state_np = batch.state
        self._saved_state = np.empty_like(self._state_np)
        self._warning_np = batch.warning
        self._record = {
            "sensordata": np.zeros(
                (self.num_envs, self.frame_skip, model.nsensordata), dtype=np.float64
            )
        }
        self._recorded = torch.from_numpy(self._record["sensordata"])
        self._expanded_fields: dict[str, torch.Tensor] = {}
        if self._movable_names:
            self._geom_pos = self._expanded("geom_pos")
            self._movable_ids = torch.tensor([model.geom(g).id for g in self._movable_names])
        # the obstacles as torch sees them, moved with every redrawn layout: one geometry
        # for the range finders (cast once per control step; ranging.py says why not
        # MuJoCo's sensors) and the clearance
        self._obstacles = self.obstacle_geometry.live_copy()
        self.range_finders = (
            PlanarRangeFinders(self.range_rays, self.range_cutoff, self._obstacles)
            if self.range_rays
            else None
        )
        self.clearance = (
            TeamClearance(
                self._obstacles,
                torch.tensor([[r.length / 2, r.width / 2] for r in self.team.robot_specs]),
                torch.as_tensor(
                    np.array(payload_segments(self.team.anchors())), dtype=torch.float32
                ).reshape(-1, 2, 2),
                rod_radius=self.team.payload_radius,
                cutoff=self.clearance_cutoff,
            )
            if self.report_clearance or self._near > 0
            else None
        )
        self._movable_columns = len(self.scene.obstacles) + torch.arange(len(self._movable_names))
        self._ranges = torch.full((self.num_envs, n, self.range_rays), self.range_cutoff)

        B = self.num_envs
        self._anchors = torch.as_tensor(self.team.anchors(), dtype=torch.float64)
        # [n, 3]: each robot's own bounds (a heterogeneous team has several)
        self._cpu = torch.device("cpu")
        self._command_high = torch.as_tensor(self.team.command_bounds, dtype=torch.float32)
        self._command_low = -self._command_high
        # per env (a scene family draws it at reset, in place): the views below stay live
        self._destination = torch.tensor(self.scene.destination, dtype=torch.float32).repeat(B, 1)
        self._destination_agents = self._destination[:, None].expand(B, n, 2)
        self._step_count = torch.zeros(B, 1, dtype=torch.int64)
        # 0-dim operands: a Python number is wrapped into a new tensor at every op it enters
        self._one = torch.tensor(1, dtype=torch.int64)
        self._max_steps = torch.tensor(self.max_steps, dtype=torch.int64)
        self._max_steps_float = torch.tensor(float(self.max_steps))
        self._arrival_radius = torch.tensor(float(self.arrival_radius))
        self._no_contact = torch.tensor(0.0, dtype=torch.float64)
        self._last_position = torch.zeros(B, n, 2)
        self._collision = torch.zeros(B, n, 4)
        self._payload_collision = torch.zeros(B, 1)
        self._fell = torch.zeros(B, n, 1, dtype=torch.bool)
        self._start: TensorDict | None = None  # each env's start (with a hard-start replay)
        self._episode_hard = torch.zeros(B, dtype=torch.bool)
        # robot i's observation lists robots i, i+1, ..., i-1: blocks.index_select(1, _cyclic)
        # holds them row after row ([B, n * n, F], viewed as [B, n, n * F])
        self._cyclic = ((torch.arange(n)[:, None] + torch.arange(n)[None, :]) % n).reshape(-1)
        self._features = len(ROBOT_FEATURES) + self.range_rays + 4 * bool(self.waypoints)
        if self.waypoints:  # the planner's tables of each env's layout, redrawn at placement
            trees = self._geom_pos[:, self._movable_ids, :2]
            self._plan = self.planner.plan(trees, self._destination)

    def _make_specs(self):
        B, n, F = self.num_envs, self.n_agents, self._features
        dev = self.device
        high = self._command_high
        agents_obs = Composite(
            observation=Unbounded((B, n, n * F), device=dev),
            position=Unbounded((B, n, 2), device=dev),
            velocity=Unbounded((B, n, 2), device=dev),
            yaw=Unbounded((B, n, 1), device=dev),
            collision=Bounded(0.0, 1.0, (B, n, 4), device=dev),
            linear_command=Unbounded((B, n, 2), device=dev),
            fell=Categorical(2, (B, n, 1), dtype=torch.bool, device=dev),
            shape=(B, n),
            device=dev,
        )
        payload_obs = Composite(
            position=Unbounded((B, 2), device=dev),
            yaw=Unbounded((B, 1), device=dev),
            collision=Bounded(0.0, 1.0, (B, 1), device=dev),
            shape=(B,),
            device=dev,
        )
        if self.range_rays:
            agents_obs["ranges"] = Bounded(
                0.0, self.range_cutoff, (B, n, self.range_rays), device=dev
            )
        if self.report_clearance:
            agents_obs["clearance"] = Bounded(
                -math.inf, self.clearance_cutoff, (B, n, 1), device=dev
            )
            payload_obs["clearance"] = Bounded(-math.inf, self.clearance_cutoff, (B, 1), device=dev)
        if self.contact_positions:
            rods = len(self._payload_points)
            agents_obs["contact_position"] = Unbounded((B, n, 4, 2), device=dev)
            payload_obs["contact_position"] = Unbounded((B, rods, 2), device=dev)
        self.observation_spec = Composite(
            agents=agents_obs,
            payload=payload_obs,
            state=Unbounded((B, n * F + 5), device=dev),
            destination=Unbounded((B, 2), device=dev),
            step_count=Bounded(0, self.max_steps, (B, 1), dtype=torch.int64, device=dev),
            physics_failure=Categorical(2, (B, 1), dtype=torch.bool, device=dev),
            shape=(B,),
            device=dev,
        )
        if self.waypoints:
            self.observation_spec["waypoints"] = Unbounded((B, 2, 2), device=dev)
        self.action_spec = Composite(
            agents=Composite(
                action=Bounded(-high.expand(B, n, 3), high.expand(B, n, 3), (B, n, 3), device=dev),
                shape=(B, n),
                device=dev,
            ),
            shape=(B,),
            device=dev,
        )
        self.reward_spec = Composite(
            agents=Composite(
                reward=Unbounded((B, n, 1), device=dev),
                cost=Unbounded((B, n, 1), device=dev),
                shape=(B, n),
                device=dev,
            ),
            shape=(B,),
            device=dev,
        )
        self.done_spec = Composite(
            done=Categorical(2, (B, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, (B, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, (B, 1), dtype=torch.bool, device=dev),
            shape=(B,),
            device=dev,
        )

    # --------------------------------------------------------------- seeding
    def _set_seed(self, seed: int | None) -> None:
        self._generator = torch.Generator().manual_seed(int(seed))

    # ----------------------------------------------------------------- reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        with torch_threads(1):  # the cores are MuJoCo's (torchrl_collab.threads)
            return self._reset_envs(tensordict)

    def _reset_envs(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            ids = torch.arange(self.num_envs)
        else:
            ids = reset.reshape(self.num_envs, -1).any(-1).nonzero().squeeze(-1).cpu()
        if len(ids):
            self._place(ids)
        return self._observe(reset_ids=ids)

    def _place(self, ids: torch.Tensor) -> None:
        """Reset simulations ``ids`` to new initial states (:meth:`_draw_starts`)."""
        ids_np = ids.numpy()
        self.batch.reset(ids_np, stage=mujoco.mjtStage.mjSTAGE_NONE)
        start = self._draw_starts(ids)
        centre, heading, yaw = start["centre"], start["heading"], start["yaw"]
        cos, sin = heading.cos()[:, None], heading.sin()[:, None]
        ax, ay = self._anchors[:, 0], self._anchors[:, 1]
        robots = torch.stack(
            [centre[:, :1] + cos * ax - sin * ay, centre[:, 1:] + sin * ax + cos * ay], -1
        )  # [k, n, 2]
        rows = ids[:, None]
        self.team_model.place(self._qpos, rows, robots, yaw, centre, heading)
        if self._movable_names:
            self._place_obstacles(ids, SceneLayout(**start["layout"].to_dict()))
        self.batch.forward(ids_np)
        self.controller.reset(ids)
        self._last_position[ids] = robots.to(torch.float32)
        # out of place: earlier steps' tensordicts hold these tensors (see _step_envs)
        self._step_count = self._step_count.index_fill(0, ids, 0)
        robot_contacts, payload_contacts = self._contacts(self._sensordata[ids])
        self._collision = self._collision.index_copy(0, ids, robot_contacts.to(torch.float32))
        self._payload_collision = self._payload_collision.index_copy(
            0, ids, payload_contacts.to(torch.float32)
        )
        self._fell = self._fell.index_fill(0, ids, False)
        if self.contact_positions:
            self._contact_xy[ids] = 0.0

    def _draw_starts(self, ids: torch.Tensor) -> TensorDict:
        """Initial states of simulations ``ids`` (:mod:`~torchrl_collab.envs.starts`): the
        scene's uniform draw, part of it replaced by recorded hard starts when the env has
        a hard-start replay, which first records the hard episodes that end here."""
        k, gen = len(ids), self._generator
        if self.scene.sample_start is None:
            centre = self.scene.start.sample(k, gen)
            heading = _uniform((k,), self.scene.heading_range, gen)
        else:
            centre, heading = self.scene.sample_start(k, gen)
        fields = {
            "centre": centre,
            "heading": heading,
            "yaw": _uniform((k, self.n_agents), self.scene.robot_yaw_range, gen),
        }
        if self._movable_names:
            if self.layout_ramp is None:
                layout = self.scene.sample_layout(k, gen)
            else:
                spread = self.layout_ramp.spread(self.steps_taken)
                layout = self.scene.sample_layout(k, gen, spread=spread)
            if isinstance(layout, torch.Tensor):
                layout = SceneLayout(centre=layout)
            fields["layout"] = TensorDict(
                {f: v for f, v in vars(layout).items() if v is not None}, batch_size=[k]
            )
        start = TensorDict(fields, batch_size=[k])
        if self.path_starts is not None:
            start, _ = self.path_starts.draw(start, gen)
        if self.hard_starts is None:
            return start
        if self._start is None:  # the first reset places every simulation
            self._start = start[torch.zeros(self.num_envs, dtype=torch.long)]  # a copy
        else:
            finished = self._step_count[ids, 0] > 0  # an episode ran since the last reset
            self.hard_starts.record(self._start[ids], self._episode_hard[ids] & finished)
        start, _ = self.hard_starts.draw(start, gen)
        self._start[ids] = start
        self._episode_hard[ids] = False
        return start

    def _place_obstacles(self, ids: torch.Tensor, layout: SceneLayout) -> None:
        """Write a drawn layout into the per-env model values of simulations ``ids``."""
        rows, geoms = ids[:, None], self._movable_ids
        self._geom_pos[rows, geoms, :2] = layout.centre
        if layout.half_size is not None:  # boxes: their collision bounds follow the size
            size = self._expanded("geom_size")
            size[rows, geoms, :2] = layout.half_size
            self._expanded("geom_rbound")[rows, geoms] = size[rows, geoms].norm(dim=-1)
            self._expanded("geom_aabb")[rows, geoms, 3:] = size[rows, geoms]
        if layout.yaw is not None:  # a turn about z
            half = layout.yaw / 2
            zero = torch.zeros_like(half)
            quat = torch.stack([half.cos(), zero, zero, half.sin()], -1)
            self._expanded("geom_quat")[rows, geoms] = quat
        if layout.destination is not None:
            self._destination[ids] = layout.destination.to(torch.float32)
        if self.waypoints:
            self._plan[ids] = self.planner.plan(layout.centre, self._destination[ids])
        self._obstacles.place(
            ids, self._movable_columns, layout.centre, layout.half_size, layout.yaw
        )

    def _expanded(self, field: str) -> torch.Tensor:
        """The per-simulation values of a model field, as a live tensor (expanded once)."""
        if field not in self._expanded_fields:
            self._expanded_fields[field] = torch.from_numpy(self.batch.expand(field))
        return self._expanded_fields[field]

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        # torch's small ops run inline: its idle OpenMP workers would otherwise spin beside
        # the physics on MuJoCo's cores (torchrl_collab.threads)
        with torch_threads(1):
            return self._step_envs(tensordict)

    def _step_envs(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(("agents", "action"))
        if action.shape[-3:] != (self.num_envs, self.n_agents, 3):
            raise ValueError(
                f"('agents', 'action') must have shape {[self.num_envs, self.n_agents, 3]}, "
                f"got {list(action.shape)}"
            )
        if not _all_finite(action):
            finite = torch.isfinite(action).reshape(self.num_envs, -1).all(-1)
            bad = (~finite).nonzero().squeeze(-1).tolist()
            raise ValueError(f"non-finite ('agents', 'action') in envs {bad}")
        command = action.to("cpu", torch.float32).clamp(self._command_low, self._command_high)
        position, yaw = self.team_model.pose(self._qpos)
        yaw = yaw.to(torch.float32)
        self.controller.apply(command)
        self._last_position.copy_(position)

        np.copyto(self._saved_state, self._state_np)
        error_ids = None
        try:
            self.controller.advance(
                self.batch, self.frame_skip, record=("sensordata",), out=self._record
            )
        except mujoco.batch.SimulationError as err:
            error_ids = err.ids
        # Warning counters start at zero at every reset and recovery, so any count is new;
        # the state's row sum is non-finite for a NaN or inf anywhere in the row. The common
        # case, no warning and a finite sum over the whole batch, needs no per-env pass.
        warnings_np = self._warning_np[:, :, 1]
        if error_ids is None and not warnings_np.any() and np.isfinite(self._state_np.sum()):
            failed = np.zeros(self.num_envs, dtype=bool)  # a new array: it becomes an output
        else:
            failed = warnings_np.any(-1) | ~np.isfinite(self._state_np.sum(-1))
            if error_ids is not None:
                failed[error_ids] = True
            if failed.any():
                self._recover(np.flatnonzero(failed))
        # The step count, the contact flags and the falls are new tensors at every step (and
        # every reset), never written in place: the step's output holds them, uncopied, and the
        # tensordicts of earlier steps hold their predecessors.
        self._fell = self.team_model.fallen(self._qpos).unsqueeze(-1)  # planar bases: all False

        # Any contact during the step's substeps: a contact sensor counts the contacts it
        # found (>= 0), so the substeps' sum is > 0 exactly where their max is (NaN: neither),
        # and the sum over the substep dimension is the cheaper reduction.
        robot_contacts, payload_contacts = self._contacts(self._recorded.sum(1))
        self._collision = robot_contacts.to(torch.float32)
        self._payload_collision = payload_contacts.to(torch.float32)
        if self.contact_positions:
            self._contact_xy.copy_(self._first_contact_positions())
        self._step_count = self._step_count + self._one
        self.steps_taken += 1
        c, s = yaw.cos(), yaw.sin()
        vx, vy = command[..., 0], command[..., 1]
        linear_command = torch.stack([c * vx - s * vy, s * vx + c * vy], -1)
        return self._observe(
            linear_command=linear_command, failed=torch.from_numpy(failed)[:, None]
        )

    def _recover(self, ids: np.ndarray) -> None:
        """Put failed simulations back in their state before the step.

        If that state is itself broken (written from outside), draw a fresh one.
        """
        self._state_np[ids] = self._saved_state[ids]
        self._warning_np[ids] = 0
        self.batch.forward(ids)
        self._recorded[torch.from_numpy(ids)] = 0.0
        broken = ids[~np.isfinite(self._state_np[ids]).all(-1)]
        if len(broken):
            self._place(torch.from_numpy(broken))

    # ------------------------------------------------------------ observing
    def _contacts(self, sensordata: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Which collision points touch, as bools: the robots' ``[k, n, 4]``, the payload's
        ``[k, 1]``."""
        hit = sensordata.index_select(1, self._contact_points) > self._no_contact
        robots = hit[:, : 4 * self.n_agents].view(-1, self.n_agents, 4)
        if not len(self._payload_points):
            return robots, torch.zeros(sensordata.shape[0], 1, dtype=torch.bool)
        return robots, hit[:, 4 * self.n_agents :].any(-1, keepdim=True)

    def _first_contact_positions(self) -> torch.Tensor:
        """``[B, points, 2]``: where each collision point first touched during the step
        (0 where it did not), from the recorded substeps."""
        recorded = self._recorded  # [B, S, sensordata]
        B, S = recorded.shape[:2]
        found = recorded.index_select(2, self._contact_points) > 0  # [B, S, P]
        first = found.to(torch.uint8).argmax(1)  # first substep in contact (0 if none)
        where = recorded.index_select(2, self._where_adr.view(-1)).view(B, S, -1, 2)
        index = first[:, None, :, None].expand(-1, 1, -1, 2)
        xy = where.gather(1, index).squeeze(1).to(torch.float32)
        return torch.where(found.any(1, keepdim=True).transpose(1, 2), xy, 0.0)

    def _observe(
        self,
        *,
        linear_command: torch.Tensor | None = None,
        failed: torch.Tensor | None = None,
        reset_ids: torch.Tensor | None = None,
    ) -> TensorDictBase:
        B, n = self.num_envs, self.n_agents
        # one float64 -> float32 conversion of the (small) state rows, then views
        qpos, qvel = self._qpos.to(torch.float32), self._qvel.to(torch.float32)
        position, yaw, velocity, yaw_rate, payload = self.team_model.read(qpos, qvel)
        heading = torch.cat([yaw, payload[:, 2:3, None]], 1)  # robots' yaws, then the payload's
        cos, sin = heading.cos(), heading.sin()  # [B, n + 1, 1]
        parts = [
            self._destination_agents,
            position,
            self._last_position,
            velocity,
            yaw_rate,
            cos[:, :n],
            sin[:, :n],
            self._collision,
        ]
        if self.range_rays:
            # after a step every robot has moved; after a reset only the reset ones have
            ids = slice(None) if reset_ids is None else reset_ids
            heading = yaw[ids].squeeze(-1)
            if self.range_frame == "world":
                heading = torch.zeros_like(heading)
            self._ranges[ids] = self.range_finders(
                position[ids], heading, envs=None if reset_ids is None else ids
            )
            ranges = self._ranges.clone()
            parts.append(ranges)
        if self.waypoints:
            waypoints = self.planner.waypoints(self._plan, payload[:, :2])
            parts.append(waypoints.view(B, 1, 4).expand(B, n, 4))
        blocks = torch.cat(parts, -1)  # [B, n, F]
        observation = blocks.index_select(1, self._cyclic).view(B, n, -1)
        elapsed = self._step_count.to(torch.float32) / self._max_steps_float
        payload_position = payload[:, :2]
        state = torch.cat(
            [blocks.reshape(B, -1), payload_position, cos[:, n], sin[:, n], elapsed], -1
        )

        agents = {
            "observation": observation,
            "position": position,
            "velocity": velocity,
            "yaw": yaw,
            "collision": self._collision,
            "linear_command": linear_command
            if linear_command is not None
            else torch.zeros(B, n, 2),
            "fell": self._fell,
        }
        if self.range_rays:
            agents["ranges"] = ranges
        out = {
            "payload": {
                "position": payload_position,
                "yaw": payload[:, 2:3],
                "collision": self._payload_collision,
            },
            "state": state,
            "destination": self._destination.clone(),
            "step_count": self._step_count,
        }
        if self.waypoints:
            out["waypoints"] = waypoints
        if reset_ids is None:
            arrived = (
                torch.linalg.vector_norm(payload_position - self._destination, dim=-1, keepdim=True)
                < self._arrival_radius
            )
            fell = self._fell.any(1)
            terminated = (arrived | fell) & ~failed
            truncated = ((self._step_count >= self._max_steps) | failed) & ~terminated
            agents["reward"] = torch.zeros(B, n, 1)
            agents["cost"] = torch.zeros(B, n, 1)
            out.update(
                terminated=terminated,
                truncated=truncated,
                done=terminated | truncated,
                physics_failure=failed,
            )
        else:
            false = torch.zeros(B, 1, dtype=torch.bool)
            out.update(
                terminated=false,
                truncated=false.clone(),
                done=false.clone(),
                physics_failure=false.clone(),
            )
        if self.clearance is not None:
            robots_clear, payload_clear = self.clearance(
                position, yaw.squeeze(-1), payload_position, payload[:, 2]
            )
            if self.report_clearance:
                agents["clearance"] = robots_clear.unsqueeze(-1)
                out["payload"]["clearance"] = payload_clear.unsqueeze(-1)
        if self.hard_starts is not None and reset_ids is None:
            hard = (self._collision.flatten(1) > 0).any(-1) | (self._payload_collision[:, 0] > 0)
            if self._near > 0:
                near = torch.minimum(robots_clear.min(-1).values, payload_clear) < self._near
                hard = hard | near
            if self.hard_starts.settings.timeouts:  # the step limit, not arrival, ended it
                hard = hard | ((self._step_count[:, 0] >= self._max_steps) & ~arrived[:, 0])
            self._episode_hard |= hard
        if self.contact_positions:
            robots_xy = self._contact_xy[:, : 4 * n].reshape(B, n, 4, 2).clone()
            agents["contact_position"] = robots_xy
            out["payload"]["contact_position"] = self._contact_xy[:, 4 * n :].clone()
        # Built on the CPU device, not device-less: EnvBase puts the step's output under the
        # input's "next", and a device-less tensordict would be moved there leaf by leaf.
        cpu = self._cpu
        out["agents"] = TensorDict(agents, batch_size=(B, n), device=cpu)
        td = TensorDict(out, batch_size=(B,), device=cpu)
        if self.device != cpu:
            td = td.to(self.device, non_blocking=True)
        return td

    # --------------------------------------------------------------- helpers
    @property
    def obstacle_layout(self) -> torch.Tensor | None:
        """Centres of the movable obstacles in every env, ``[num_envs, k, 2]`` (None if none)."""
        if not self._movable_names:
            return None
        return self._geom_pos[:, self._movable_ids, :2].clone()

    @property
    def obstacle_geometry(self) -> ObstacleGeometry:
        """Every obstacle as MuJoCo simulates it in each env (its own layout and sizes)."""
        model, labels = self.mj_model, self.scene.obstacle_labels()
        names = [f"obstacle{k}" for k in range(len(self.scene.obstacles))] + self._movable_names
        ids = torch.tensor([model.geom(g).id for g in names], dtype=torch.long)

        def per_env(field: str) -> torch.Tensor:
            values = self.batch.expanded(field)
            if values is None:
                values = np.broadcast_to(
                    getattr(model, field), (self.num_envs,) + getattr(model, field).shape
                )
            return torch.as_tensor(np.array(values))[:, ids]

        pos, size, quat = per_env("geom_pos"), per_env("geom_size"), per_env("geom_quat")
        cylinder = torch.as_tensor(model.geom_type[ids.numpy()] == mujoco.mjtGeom.mjGEOM_CYLINDER)
        half = torch.where(cylinder[:, None], size[..., :1].expand(-1, -1, 2), size[..., :2])
        yaw = 2 * torch.atan2(quat[..., 3], quat[..., 0])  # a turn about z only
        return ObstacleGeometry(
            cylinder=cylinder,
            centre=pos[..., :2].to(torch.float32),
            half_size=half.to(torch.float32),
            yaw=yaw.to(torch.float32),
            labels=labels,
        )


def _team_model(robot: str, team: TeamSpec):
    if robot == "go2":
        from torchrl_collab.envs.legged import LeggedTeamModel

        return LeggedTeamModel(team)
    return PlanarTeamModel(team)


def _default_controller(robot: str) -> LowLevelController:
    if robot == "go2":
        from torchrl_collab.envs.gait import Go2GaitController

        return Go2GaitController()
    return PlanarVelocityController()


def _all_finite(tensor: torch.Tensor) -> bool:
    """``bool(torch.isfinite(tensor).all())``; through NumPy for a small CPU float tensor, where
    the check costs a fraction of torch's."""
    if tensor.device.type == "cpu" and tensor.dtype in (torch.float32, torch.float64):
        return bool(np.isfinite(tensor.detach().numpy()).all())
    return bool(torch.isfinite(tensor).all())


def _uniform(
    shape: tuple[int, ...], interval: tuple[float, float], generator: torch.Generator
) -> torch.Tensor:
    low, high = interval
    return low + (high - low) * torch.rand(shape, generator=generator, dtype=torch.float64)
