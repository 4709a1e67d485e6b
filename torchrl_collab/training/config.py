"""``TrainConfig``: every hyperparameter of a recipe, overridable from the command line.

Each field becomes a ``--kebab-case`` flag (``total_frames`` -> ``--total-frames``);
a recipe passes its own defaults, and the resolved config is saved as
``config.json`` in the run directory, from which ``--resume`` restores it.

Per-scene settings live in one table, :data:`SCENE_DEFAULTS`: for the chosen
``--scene``, :func:`parse_config` applies its entries to every flag the user did
not set on the command line (they take precedence over a recipe's defaults, and
an explicit flag over them), and records what it applied in the config's
``scene_defaults``, so ``config.json`` shows where each value came from. With
``--randomise-scene``, :data:`FAMILY_DEFAULTS` is applied over it the same way.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_collab.allocation.acquisition import ACQUISITIONS
from torchrl_collab.envs.scenes import SCENES, corridor_family, gate_family
from torchrl_collab.envs.team import TEAMS
from torchrl_collab.envs.transport import RANGE_FRAMES, ROBOTS, WAYPOINT_PLANNERS
from torchrl_collab.objectives.sequential import BUDGET_HORIZONS

METHODS = ("safe_happo", "uca", "happo", "mappo", "macpo")
LOGGERS = ("csv", "tensorboard", "wandb", "none")
#: TorchRL ``Collector`` backends the Trainer collects through (``Collector(backend=...)``).
COLLECTOR_BACKENDS = ("direct", "process", "ray")
SCENE_NAMES = tuple(SCENES)
ROBOT_NAMES = ROBOTS
TRACKINGS = ("ideal", "legged")
TEAM_NAMES = tuple(TEAMS)

#: The long rollouts and frames with the gate's margin and hard-start replay: the recipe of
#: every scene but the gate since 2026-12-24. Without them the corridor's seed 0 touched the
#: entrance's lower corner in 1 to 3 % of its trials, with them 0 % on seeds 0 and 1; the
#: forest fell from 11 and 15 % collisions with the replay alone (seeds 0 and 1) and 9 % with
#: the margin alone (seed 0) to 4 % with both on both seeds; the narrow gate, rerun on its
#: old recipe (no margin, uniform starts), touched in 2 % (seed 0) and on the gate's short
#: one in 1 and 0 %, with these 0 % on seeds 0 and 1 (README, *Beyond the gate*).
LONG_TRAINING: dict[str, object] = {"rollout_steps": 100, "total_frames": 8_100_000}

#: Settings of each scene that differ from the recipes' defaults, applied by
#: :func:`parse_config` to the flags a user did not set (see the module's docstring);
#: entries come from training runs (README, *Beyond the gate*). The forest's 24 range
#: finders are its scene's default too; the entry writes the number into the run's
#: config, so that a later change of the scene's default cannot change what a saved run
#: observed. The forest trains without the entropy bonus: with it (0.01) the policy's
#: entropy rose all run (2.17 to 3.5 nats, seed 0) and the training episodes collided far
#: more often than the evaluation; without it the entropy falls (to 0.6) and the
#: evaluation's collisions fell from 20 % to 13 % at the same 8.1M frames.
SCENE_DEFAULTS: dict[str, dict[str, object]] = {
    **{scene: {} for scene in SCENE_NAMES},
    "gate_narrow": dict(LONG_TRAINING),
    "corridor": dict(LONG_TRAINING),
    "forest": {**LONG_TRAINING, "range_rays": 24, "entropy_coeff": 0.0},
}

#: Settings of a scene's *family* (``--randomise-scene``) that differ from the scene's own,
#: applied over :data:`SCENE_DEFAULTS` the same way. The corridor family widens its ranges
#: from the middle corridor over its first 4M frames (:class:`~torchrl_collab.envs.LayoutRamp`):
#: drawn over the whole ranges from the start, every early episode collided at the sharp
#: corners, the multipliers climbed before any arrived, and the team learnt to stop in the
#: first corridor (0 % arrival on every held-out variant, two runs); with the ramp it
#: arrives (README, *Sensing policies on unseen gates*). The gate family trains as the
#: corridor does (``LONG_TRAINING``): on the gate's 2.4M frames of 25-step rollouts it left 0
#: to 3 % of collisions on its variants (seeds 0 and 1), with the long rollouts and frames 0 %
#: on every variant inside its ranges on both seeds. Both families sense their obstacles
#: with 24 range finders, the number every family run was measured with: the fixed
#: scenes' default is none, and a family it cannot see it can only memorise.
FAMILY_DEFAULTS: dict[str, dict[str, object]] = {
    **{scene: {} for scene in SCENE_NAMES},
    "gate": {**LONG_TRAINING, "range_rays": 24},
    "corridor": {"range_rays": 24, "layout_ramp_frames": 4_000_000},
}


#: The forest's training options (:func:`~torchrl_collab.envs.scenes.forest`'s keywords, and
#: the env's :class:`~torchrl_collab.envs.PathStarts`): field, its value when off, its allowed
#: range, the range's unit, what it draws.
FOREST_OPTIONS = (
    ("forest_narrow_fraction", 0.0, (0.0, 1.0), "", "trees"),
    ("forest_goal_spread", 0.0, (0.0, 0.8), " m", "destinations"),
    ("forest_start_spread", 0.5, (0.0, 0.8), " m", "starts"),
    ("forest_side_starts", 0.0, (0.0, 1.0), "", "starts"),
    ("forest_path_starts", 0.0, (0.0, 0.9), "", "starts"),
)


@dataclass
class TrainConfig:
    """Hyperparameters of a training run (defaults: the proposed method on the gate).

    Units: ``cost_limit`` (the paper's ``u``) is in the units of the cost
    estimate ``J_C`` the recipes use: the mean *undiscounted* episode cost of
    the last iteration's finished episodes, so with the paper's weights (5 per
    touching collision point per step) the default limit of 0.5 allows one
    point-step of contact in ten episodes.

    The defaults are the gate's fastest recipe on a 2-core CPU (README, *the time
    to solve*): 2.4M frames of 25-step rollouts (more updates and multiplier steps per
    frame), about 6 minutes (342 to 382 s on four seeds). They depart from the paper in three places: each
    multiplier step is bounded (``lagrangian_max_step``), so a large ``alpha``
    keeps pressing on a small late violation without an early spike of lambda
    that freezes learning; training prices a clearance margin
    (``clearance_margin``, ``clearance_weight``: a team part within 0.1 m of an
    obstacle costs as much as one contact point), which the evaluation does not
    count; and a quarter of the training resets replay the starts of episodes that
    came within 0.1 m of an obstacle (``hard_start_fraction``), where the evaluation's
    starts are uniform. The narrow gate, the corridor and the forest train long rollouts
    and frames with the margin and the replay (:data:`LONG_TRAINING`).
    """

    method: str = field(default="safe_happo", metadata={"cli": False})
    scene: str = field(default="gate", metadata={"help": f"one of {SCENE_NAMES}"})
    robot: str = field(
        default="planar",
        metadata={"help": f"one of {ROBOT_NAMES}: planar velocity bases or Go2 quadrupeds on legs"},
    )
    team: str = field(
        default="default",
        metadata={
            "help": f"one of {TEAM_NAMES}: the paper's two identical robots, or 'hetero' (the "
            "second robot slower, 60 %% of the speed bounds, and less agile, 40 %% of the "
            "force and torque limits), or 'follower' (a weak second robot, half the speed "
            "bounds and 15 %% of the force limits, that the first drags), or 'cart' (a second "
            "robot bolted to the rod with its drive all but off, towed by the first; train it "
            "with --opposing-weight 0): torchrl_collab.envs.TEAMS"
        },
    )
    tracking: str = field(
        default="ideal",
        metadata={
            "help": "planar bases: 'ideal' (track within 0.05 s) or 'legged' (the Go2 trot's "
            "fitted lag and noise, randomised, so the policy learns commands legs follow)"
        },
    )
    init_from: str = field(
        default="",
        metadata={
            "help": "start from the networks (and multipliers) of this checkpoint.pt, "
            "e.g. a planar run to fine-tune on --robot go2"
        },
    )
    total_frames: int = field(default=2_400_000, metadata={"help": "env steps in all"})
    num_envs: int = field(default=300, metadata={"help": "parallel envs (300 in the paper)"})
    rollout_steps: int = field(default=25, metadata={"help": "steps per env per iteration"})
    seed: int = 0
    run_dir: str = field(default="", metadata={"help": "default: runs/<method>_<scene>_s<seed>"})
    resume: str = field(default="", metadata={"help": "continue the run in this directory"})
    device: str = field(
        default="cpu",
        metadata={
            "help": "device of the networks and the update: 'cpu', 'cuda' or 'cuda:N' (the envs "
            "always step on MuJoCo's CPU threads)"
        },
    )
    collector_backend: str = field(
        default="direct",
        metadata={
            "help": f"one of {COLLECTOR_BACKENDS}: TorchRL's Collector in this process, in "
            "--num-collectors worker processes, or in Ray actors"
        },
    )
    num_collectors: int = field(
        default=1,
        metadata={
            "help": "collector workers (process, ray); each steps --num-envs / K envs with its own "
            "seed stream"
        },
    )
    ray_address: str = field(
        default="",
        metadata={
            "help": "address of a running Ray cluster (host:port, ray://host:port or 'auto') for "
            "--collector-backend ray; empty: start a local Ray instance"
        },
    )
    num_threads: int = field(
        default=0,
        metadata={
            "help": "CPU threads of the run: MuJoCo's while collecting, torch's while "
            "updating (0: all CPUs)"
        },
    )
    logger: str = field(default="csv", metadata={"help": f"one of {LOGGERS}"})
    eval_trials: int = field(default=100, metadata={"help": "trials of the final evaluation"})
    eval_seed: int = field(default=-1, metadata={"help": "default: 10_000 + seed (unseen)"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})
    checkpoint_every_s: float = field(
        default=30.0,
        metadata={
            "help": "seconds between checkpoints (0: after every iteration); the last "
            "iteration and a failed run are always checkpointed"
        },
    )

    # what the robots sense, and the scenes they train in
    range_rays: int = field(
        default=-1,
        metadata={
            "help": "range finders per robot, appended to each robot's observation "
            "(-1: the scene's default, 24 in the forest and none elsewhere)"
        },
    )
    range_frame: str = field(
        default="body",
        metadata={
            "help": "where each robot's ray 0 points: 'body', its heading (the rays turn with "
            "the robot), or 'world', the world's +x (every robot sees the scene the same way)"
        },
    )
    waypoints: bool = field(
        default=False,
        metadata={
            "help": "append two waypoints of a planner to each robot's observation (the "
            "forest only; --waypoint-planner: 'gaps', one gap a column, the path of least "
            "lateral travel through gaps at least 0.6 m wide, or 'paths', points ahead on a "
            "planned motion of the team)"
        },
    )
    waypoint_planner: str = field(
        default="gaps",
        metadata={
            "help": "with --waypoints: 'gaps', the forest's gap planner, or 'paths', points "
            "ahead on a collision-free motion of the team (torchrl_collab.envs.ForestPathPlanner"
            ", what the imitation's expert steers for)"
        },
    )
    randomise_scene: bool = field(
        default=False,
        metadata={
            "help": "train on the scene's family: its dimensions drawn per env at every reset "
            "within the ranges below (gate: width, depth, offset; corridor: width, corner; "
            "the forest redraws its trees in any case); with 24 range finders unless "
            "--range-rays says otherwise (FAMILY_DEFAULTS)"
        },
    )
    layout_ramp_frames: int = field(
        default=0,
        metadata={
            "help": "with --randomise-scene: frames over which the family's ranges widen from "
            "their middle variant to the full ranges (torchrl_collab.envs.LayoutRamp; training "
            "only, the evaluation draws over the full ranges; the corridor family: 4M, from "
            "FAMILY_DEFAULTS); on the forest, frames over which --forest-narrow-fraction "
            "grows from 0; 0: the full ranges from the start"
        },
    )
    gate_width_range: tuple[float, float] = field(
        default=(1.2, 2.0), metadata={"help": "gate family: width range, m (> 0.31, a robot)"}
    )
    gate_depth_range: tuple[float, float] = field(
        default=(0.4, 1.4), metadata={"help": "gate family: depth range, m (> 0)"}
    )
    gate_offset_range: tuple[float, float] = field(
        default=(-1.0, 1.0),
        metadata={"help": "gate family: range of the gate centre's y, m (0: the centre line)"},
    )
    corridor_width_range: tuple[float, float] = field(
        default=(1.1, 1.6), metadata={"help": "corridor family: width range, m"}
    )
    corner_deg_range: tuple[float, float] = field(
        default=(90.0, 150.0),
        metadata={"help": "corridor family: corner angle range, degrees, within [60, 180)"},
    )
    forest_narrow_fraction: float = field(
        default=0.0,
        metadata={
            "help": "forest: fraction of the training layouts' tree columns drawn with a middle "
            "gap under 0.6 m, so that the team learns to take a side gap (in [0, 1]; the "
            "evaluation always draws the plain forest)"
        },
    )
    forest_goal_spread: float = field(
        default=0.0,
        metadata={
            "help": "forest: draw each training layout's destination up to this far (m) either "
            "side of the centre line, so that training does not hold the team to one path "
            "down the middle (in [0, 0.8]; the evaluation keeps the paper's centred destination)"
        },
    )
    forest_start_spread: float = field(
        default=0.5,
        metadata={
            "help": "forest: half-width (m) of the band across the strip the training "
            "episodes start in (in [0, 0.8]; the paper's 0.5 and every evaluation's)"
        },
    )
    forest_side_starts: float = field(
        default=0.0,
        metadata={
            "help": "forest: fraction of the training episodes that start towards a side "
            "lane, |y| in 0.7-1.0 m, in line along the strip (in [0, 1]; the evaluation "
            "starts as the paper's)"
        },
    )
    imitation_iterations: int = field(
        default=0,
        metadata={
            "help": "forest: rounds of DAgger from the scripted planner-and-tracker "
            "(torchrl_collab.experts.ForestPathExpert) before reinforcement learning, each "
            "an episode's step limit of env steps (0: none; torchrl_collab.training.imitation)"
        },
    )
    forest_path_starts: float = field(
        default=0.0,
        metadata={
            "help": "forest: fraction of the training resets drawn at poses along "
            "collision-free ways round narrow junctions (torchrl_collab.envs.PathStarts: a "
            "reverse curriculum; in [0, 0.9]; the evaluation starts as the paper's)"
        },
    )
    scene_defaults: dict = field(
        default_factory=dict,
        metadata={"cli": False, "help": "the entries of SCENE_DEFAULTS that parse_config applied"},
    )

    # the constraint and its allocation
    cost_limit: float = field(default=0.5, metadata={"help": "u: limit of the episode cost J_C"})
    opposing_weight: float = field(
        default=1.0,
        metadata={
            "help": "w_m of the opposing-command cost c_m (the paper's 1; 0 drops the term, "
            "e.g. for a team whose second robot cannot push: --team cart)"
        },
    )
    opposing_tolerance: float = field(
        default=0.0,
        metadata={
            "help": "dead band of c_m, m/s: a command within it of zero along the link has no "
            "direction (0, the paper's: any opposed signs count; training only, the "
            "evaluation's opposing_rate keeps the paper's test)"
        },
    )
    fixed_shares: tuple[float, ...] = field(
        default=(),
        metadata={
            "help": "budget shares S_0 .. S_{n-1} (>= 0, summing to 1) that a FixedAllocator "
            "keeps all run, in place of the EI allocator of safe_happo and macpo (a fixed "
            "split; benchmarks/split_sweep.py); empty: the method's allocator"
        },
    )
    allocator_window: int = field(default=10, metadata={"help": "W: GP sliding window"})
    allocator_detrend: bool = field(
        default=False,
        metadata={
            "help": "EI models F net of its linear drift over the window (EIAllocator("
            "detrend=True)): the drift of F as the policies learn is not credited to the "
            "shares tried meanwhile; off: the paper's GP on F"
        },
    )
    allocator_time_aware: bool = field(
        default=False,
        metadata={
            "help": "EI's GP takes the shares and the observation's index t as inputs, with "
            "an additive kernel (F = g(shares) + h(t)), and proposes at the next t "
            "(EIAllocator(time_aware=True)); excludes --allocator-detrend; off: the paper's GP"
        },
    )
    allocator_lag: float = field(
        default=1.0,
        metadata={
            "help": "tau, in iterations: EI is told each held block's mean F at the shares "
            "filtered by a first-order lag of tau iterations, s_bar += (s - s_bar) / tau, "
            "the split the multipliers have reached (HeldAllocator(lag=tau)); 1: at the "
            "shares proposed, the paper's loop"
        },
    )
    allocation_period: int = field(
        default=1,
        metadata={
            "help": "iterations each EI proposal is held for; EI observes the mean F over "
            "them (HeldAllocator; 1: a new proposal every iteration, the paper's loop)"
        },
    )
    acquisition: str = field(default="log_ei", metadata={"help": f"one of {ACQUISITIONS}"})
    min_share: float = field(default=0.1, metadata={"help": "smallest budget share of an agent"})
    reward_weight: float = field(default=1.0, metadata={"help": "w1 of F = w1 J_R - w2 J_C"})
    cost_weight: float = field(default=1.0, metadata={"help": "w2 of F = w1 J_R - w2 J_C"})
    lagrangian_lr: float = field(default=3.0, metadata={"help": "alpha of the lambda update"})
    lagrangian_init: float = 0.0
    lagrangian_max: float = field(default=100.0, metadata={"help": "cap of each lambda"})
    lagrangian_max_step: float = field(
        default=0.05,
        metadata={"help": "bound on each lambda step (0: unbounded, the paper's update)"},
    )
    budget_horizon: str = field(
        default="episode",
        metadata={
            "help": f"one of {BUDGET_HORIZONS}: the per-step budget is c_i / H with "
            "H = (1-gamma^L)/(1-gamma) at the mean episode length L ('episode') or "
            "H = 1/(1-gamma) ('discounted')"
        },
    )
    cost_penalty: float = field(
        default=1.0,
        metadata={"help": "coefficient of the cost folded into the reward (happo, mappo)"},
    )
    clearance_margin: float = field(
        default=0.1,
        metadata={
            "help": "training only: a robot or the payload within this distance (m) of an "
            "obstacle at the end of a step costs --clearance-weight (a safety margin, not "
            "one of the paper's terms; the evaluation counts contacts only); 0: off"
        },
    )
    clearance_weight: float = field(
        default=5.0,
        metadata={
            "help": "w_k: cost of one team part within the margin, per step (5: one contact "
            "point's w_c)"
        },
    )
    hard_start_fraction: float = field(
        default=0.25,
        metadata={
            "help": "training only: share of the resets drawn from the starts of training "
            "episodes that touched an obstacle or came within --hard-start-clearance of one, "
            "jittered (torchrl_collab.envs.starts.HardStartReplay; the evaluation's starts "
            "stay uniform); 0: every start uniform"
        },
    )
    hard_start_clearance: float = field(
        default=0.1,
        metadata={"help": "m: an episode whose team passed this close to an obstacle is hard"},
    )
    hard_start_capacity: int = field(
        default=1024, metadata={"help": "hard starts kept, the oldest dropped first"}
    )
    hard_start_timeouts: bool = field(
        default=False,
        metadata={
            "help": "with --hard-start-fraction: an episode that reached the step limit "
            "without arriving is hard too (the forest's stalls before a narrow column)"
        },
    )

    # optimisation (HARL's defaults where they exist)
    actor_lr: float = 5e-4
    critic_lr: float = 5e-4
    epochs: int = 5
    minibatches: int = 4
    clip_epsilon: float = 0.2
    entropy_coeff: float = field(
        default=0.01,
        metadata={"help": "weight of the entropy bonus (the forest: 0, from SCENE_DEFAULTS)"},
    )
    gamma: float = 0.99
    gae_lambda: float = 0.95
    max_grad_norm: float = 10.0
    hidden: tuple[int, ...] = (128, 128)
    init_log_std: float = field(
        default=math.log(0.5),
        metadata={"help": "log of the actors' initial standard deviation (log 0.5: std 0.5)"},
    )
    target_kl: float = field(default=0.01, metadata={"help": "MACPO's KL bound"})

    def __post_init__(self):
        for f in dataclasses.fields(self):  # JSON and argparse give lists
            if typing.get_origin(_HINTS[f.name]) is tuple:
                setattr(self, f.name, tuple(getattr(self, f.name)))
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field and its allowed values."""
        choices = {
            "method": METHODS,
            "logger": LOGGERS,
            "acquisition": ACQUISITIONS,
            "budget_horizon": BUDGET_HORIZONS,
            "scene": SCENE_NAMES,
            "robot": ROBOT_NAMES,
            "tracking": TRACKINGS,
            "range_frame": RANGE_FRAMES,
            "waypoint_planner": WAYPOINT_PLANNERS,
            "team": TEAM_NAMES,
            "collector_backend": COLLECTOR_BACKENDS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"--{_flag(name)} must be one of {list(allowed)}, got {getattr(self, name)!r}"
                )
        check_device(self.device)
        positive_int = (
            "total_frames",
            "num_envs",
            "rollout_steps",
            "eval_trials",
            "allocator_window",
            "allocation_period",
            "epochs",
            "minibatches",
            "num_collectors",
            "hard_start_capacity",
        )
        for name in positive_int:
            if getattr(self, name) < 1:
                raise ValueError(f"--{_flag(name)} must be >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.allocator_lag) and self.allocator_lag >= 1):
            raise ValueError(
                f"--allocator-lag must be a finite number >= 1 (iterations), "
                f"got {self.allocator_lag}"
            )
        if self.allocator_detrend and self.allocator_time_aware:
            raise ValueError(
                "--allocator-detrend and --allocator-time-aware are two models of F's drift: "
                "choose one"
            )
        if self.allocator_detrend and self.allocator_window < 3:
            raise ValueError(
                "--allocator-detrend fits a line over the window: --allocator-window must be "
                f">= 3, got {self.allocator_window}"
            )
        positive = ("actor_lr", "critic_lr", "clip_epsilon", "max_grad_norm", "target_kl")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"--{_flag(name)} must be > 0, got {getattr(self, name)}")
        non_negative = (
            "entropy_coeff",
            "reward_weight",
            "cost_weight",
            "lagrangian_lr",
            "lagrangian_init",
            "lagrangian_max_step",
            "cost_penalty",
            "num_threads",
            "clearance_margin",
            "clearance_weight",
            "opposing_weight",
            "opposing_tolerance",
            "hard_start_clearance",
            "checkpoint_every_s",
        )
        for name in non_negative:
            if not getattr(self, name) >= 0:
                raise ValueError(f"--{_flag(name)} must be >= 0, got {getattr(self, name)}")
        if not self.lagrangian_max > self.lagrangian_init:
            raise ValueError(
                f"--lagrangian-max must be > --lagrangian-init "
                f"({self.lagrangian_init}), got {self.lagrangian_max}"
            )
        if not 0 <= self.hard_start_fraction < 1:
            raise ValueError(
                f"--hard-start-fraction must be in [0, 1), got {self.hard_start_fraction}"
            )
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"--{_flag(name)} must be in [0, 1], got {getattr(self, name)}")
        self._validate_fixed_shares()
        if not 0 <= self.min_share < 0.5:
            raise ValueError(f"--min-share must be in [0, 0.5), got {self.min_share}")
        if self.tracking == "legged" and self.robot != "planar":
            raise ValueError(
                "--tracking legged makes planar bases follow commands as legs "
                f"do; with --robot {self.robot} the legs are simulated, use "
                "--tracking ideal"
            )
        if self.team != "default" and self.robot != "planar":
            raise ValueError(
                f"--team {self.team} sets per-robot force limits, which the planar bases' "
                f"actuators apply; with --robot {self.robot} use --team default"
            )
        if not math.isfinite(self.init_log_std):
            raise ValueError(f"--init-log-std must be a finite number, got {self.init_log_std}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"--hidden must be one or more sizes >= 1, got {self.hidden}")
        if self.range_rays < -1:
            raise ValueError(
                f"--range-rays must be -1 (the scene's default) or >= 0, got {self.range_rays}"
            )
        self._validate_forest_options()
        if self.imitation_iterations < 0:
            raise ValueError(
                f"--imitation-iterations must be >= 0, got {self.imitation_iterations}"
            )
        if self.imitation_iterations and self.scene != "forest":
            raise ValueError(
                "--imitation-iterations learns from the forest's scripted expert; "
                f"--scene is {self.scene!r}"
            )
        if self.waypoints and self.scene != "forest":
            raise ValueError(
                "--waypoints reads the forest's gap planner (the only scene with one); "
                f"--scene is {self.scene!r}"
            )
        if not self.layout_ramp_frames >= 0:
            raise ValueError(f"--layout-ramp-frames must be >= 0, got {self.layout_ramp_frames}")
        ramps = self.forest_narrow_fraction > 0 if self.scene == "forest" else self.randomise_scene
        if self.layout_ramp_frames and not ramps:
            raise ValueError(
                "--layout-ramp-frames widens a scene family's ranges: it needs "
                "--randomise-scene on a gate or the corridor, or --forest-narrow-fraction "
                f"> 0 on the forest, got --scene {self.scene} with randomise_scene="
                f"{self.randomise_scene}, forest_narrow_fraction={self.forest_narrow_fraction}"
            )
        self.scene_family_kwargs()  # ranges that cannot be built raise here
        self._validate_collector()

    def _validate_forest_options(self) -> None:
        """The forest's training options (:data:`FOREST_OPTIONS`): off unless the scene is
        the forest, and each within its range."""
        for name, off, (low, high), unit, draws in FOREST_OPTIONS:
            value = getattr(self, name)
            if value != off and self.scene != "forest":
                raise ValueError(
                    f"--{_flag(name)} draws the forest's {draws}; --scene is {self.scene!r}"
                )
            if not low <= value <= high:
                raise ValueError(
                    f"--{_flag(name)} must be in [{low:g}, {high:g}]{unit}, got {value}"
                )

    def _validate_fixed_shares(self) -> None:
        """``fixed_shares``: only for the methods with an EI allocator, finite, >= 0, sum 1."""
        shares = self.fixed_shares
        if not shares:
            return
        if self.method not in ("safe_happo", "macpo"):
            why = (
                "UCA is the uniform split already (--fixed-shares 0.5 0.5 with safe_happo)"
                if self.method == "uca"
                else f"{self.method} has no budgets"
            )
            raise ValueError(
                f"--fixed-shares replaces the EI allocator of safe_happo and macpo; {why}"
            )
        if not all(math.isfinite(v) and v >= 0 for v in shares) or abs(sum(shares) - 1) > 1e-6:
            raise ValueError(
                f"--fixed-shares must be numbers >= 0 summing to 1, got {list(shares)}"
            )

    def _validate_collector(self) -> None:
        """The collector flags: backend, workers (dividing the envs), Ray's address."""
        backend, workers = self.collector_backend, self.num_collectors
        if backend == "direct" and workers != 1:
            raise ValueError(
                "--collector-backend direct collects in this process with one collector; "
                f"--num-collectors must be 1 (or use process or ray), got {workers}"
            )
        if self.num_envs % workers:
            raise ValueError(
                f"--num-collectors must divide --num-envs ({self.num_envs}): each worker steps "
                f"num_envs / num_collectors envs; got {workers}"
            )
        if self.ray_address and backend != "ray":
            raise ValueError(
                f"--ray-address is only read by --collector-backend ray, got backend {backend!r}"
            )
        if backend == "ray" and importlib.util.find_spec("ray") is None:
            raise ValueError(
                "--collector-backend ray needs Ray, which is not installed: "
                "pip install 'torchrl-collab[ray]'"
            )

    def scene_family_kwargs(self, scene: str | None = None) -> dict:
        """The ranges of the family of ``scene`` (default: the config's; ``{}`` for the
        forest), validated: a range that cannot be built raises ``ValueError`` naming
        its flag.

        Examples:
            >>> TrainConfig(scene="corridor").scene_family_kwargs()
            {'width': (1.1, 1.6), 'corner_deg': (90.0, 150.0)}
            >>> TrainConfig(gate_width_range=(0.2, 1.0))
            Traceback (most recent call last):
            ...
            ValueError: --gate-width-range: gate_family: width must lie in (0.31 (a robot's width), arena_width=6.0), got (0.2, 1.0)
        """
        scene = self.scene if scene is None else scene
        checks = {
            "gate": (
                gate_family,
                {
                    "width": "gate_width_range",
                    "depth": "gate_depth_range",
                    "offset": "gate_offset_range",
                },
            ),
            "corridor": (
                corridor_family,
                {"width": "corridor_width_range", "corner_deg": "corner_deg_range"},
            ),
        }
        out = {}
        for family, (builder, flags) in checks.items():
            kwargs = {}
            for arg, name in flags.items():  # one at a time, so the error names its flag
                kwargs[arg] = getattr(self, name)
                try:
                    builder(**kwargs)
                except ValueError as err:
                    raise ValueError(f"--{_flag(name)}: {err}") from None
            if family == scene.removesuffix("_narrow"):
                out = kwargs
        return out

    @property
    def frames_per_batch(self) -> int:
        return self.num_envs * self.rollout_steps

    @property
    def evaluation_seed(self) -> int:
        return self.eval_seed if self.eval_seed >= 0 else 10_000 + self.seed

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        """The config saved at ``path``; a field it lacks takes the value such a run had
        (:data:`ADDED_LATER`), else today's default."""
        data = json.loads(Path(path).read_text())
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{**ADDED_LATER, **{k: v for k, v in data.items() if k in known}})


#: Fields added after runs were saved, with the value a run saved before them trained with:
#: resuming or evaluating such a run must not switch on what it never had.
ADDED_LATER: dict[str, object] = {"clearance_margin": 0.0, "hard_start_fraction": 0.0}


def check_device(device: str) -> None:
    """Raise ``ValueError`` unless ``device`` is ``'cpu'``, ``'cuda'`` or ``'cuda:N'`` and exists.

    Examples:
        >>> check_device("cpu")
        >>> check_device("tpu")
        Traceback (most recent call last):
        ...
        ValueError: --device must be 'cpu', 'cuda' or 'cuda:N', got 'tpu'
    """
    allowed = "'cpu', 'cuda' or 'cuda:N'"
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"--device must be {allowed}, got {device!r}") from None
    if parsed.type == "cpu":
        if parsed.index not in (None, 0):
            raise ValueError(f"--device must be {allowed}, got {device!r}")
        return
    if parsed.type != "cuda":
        raise ValueError(f"--device must be {allowed}, got {device!r}")
    if not torch.cuda.is_available():
        raise ValueError(
            f"--device {device!r}: no CUDA device on this machine (torch.cuda.is_available() is "
            "False); use --device cpu"
        )
    count = torch.cuda.device_count()
    if parsed.index is not None and parsed.index >= count:
        raise ValueError(
            f"--device {device!r}: this machine has {count} CUDA device(s), cuda:0 to "
            f"cuda:{count - 1}"
        )


def _flag(name: str) -> str:
    return name.replace("_", "-")


_HINTS = typing.get_type_hints(TrainConfig)


def build_parser(description: str, defaults: TrainConfig) -> argparse.ArgumentParser:
    """A parser with one flag per :class:`TrainConfig` field, defaulting to ``defaults``."""
    parser = argparse.ArgumentParser(
        description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        if not f.metadata.get("cli", True):
            continue  # fixed by the recipe
        kind, default = hints[f.name], getattr(defaults, f.name)
        help_text = f.metadata.get("help", " ")
        if kind is bool:
            parser.add_argument(
                f"--{_flag(f.name)}",
                action=argparse.BooleanOptionalAction,
                default=default,
                help=help_text,
            )
        elif typing.get_origin(kind) is tuple:
            items = typing.get_args(kind)
            parser.add_argument(
                f"--{_flag(f.name)}",
                type=items[0],
                nargs="+" if Ellipsis in items else len(items),
                default=default,
                help=help_text,
            )
        else:
            parser.add_argument(f"--{_flag(f.name)}", type=kind, default=default, help=help_text)
    return parser


def scene_defaults(scene: str, explicit: set[str], table: dict | None = None) -> dict:
    """The entries of ``table`` (default :data:`SCENE_DEFAULTS`) for ``scene`` whose field
    is not in ``explicit`` (the fields set on the command line).

    Examples:
        >>> scene_defaults("forest", {"seed"}, {"forest": {"total_frames": 9, "seed": 3}})
        {'total_frames': 9}
    """
    table = SCENE_DEFAULTS if table is None else table
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    entries = table.get(scene, {})
    unknown = sorted(set(entries) - known)
    if unknown:
        raise ValueError(f"defaults of scene {scene!r}: unknown fields {unknown}")
    return {k: v for k, v in entries.items() if k not in explicit}


#: What ``--resume`` takes from the command line over the saved config: how the run is
#: executed, not what it computes (a batch's simulations give the same states whatever
#: the number of MuJoCo threads; a restarted Ray cluster may listen at a new address;
#: when checkpoints are written changes nothing that is computed).
RESUME_MAY_CHANGE = frozenset({"num_threads", "ray_address", "checkpoint_every_s"})


def _explicit_fields(parser: argparse.ArgumentParser, argv: list[str] | None) -> set[str]:
    """The fields whose flag appears in ``argv`` (parsed onto a namespace of sentinels)."""
    unset = object()
    names = [f.name for f in dataclasses.fields(TrainConfig) if f.metadata.get("cli", True)]
    namespace = parser.parse_args(argv, namespace=argparse.Namespace(**dict.fromkeys(names, unset)))
    return {name for name in names if getattr(namespace, name) is not unset}


def parse_config(argv: list[str] | None, *, description: str, defaults: TrainConfig) -> TrainConfig:
    """Parse ``argv`` into a validated :class:`TrainConfig` (errors exit with a clear message).

    The scene's entries of :data:`SCENE_DEFAULTS` (and with ``--randomise-scene`` of
    :data:`FAMILY_DEFAULTS` over them) replace the recipe's defaults of the flags not
    given in ``argv``; ``config.scene_defaults`` records them.
    With ``--resume RUN_DIR`` the saved ``config.json`` of that run is loaded
    instead, so the continued run uses exactly the same hyperparameters; only how it
    runs may change (:data:`RESUME_MAY_CHANGE`: MuJoCo threads, the Ray address, the
    checkpoint interval; the progress bar is always the command line's), which leaves
    the results as they were.

    Examples:
        >>> cfg = parse_config(["--num-envs", "8", "--hidden", "64", "64"],
        ...                    description="demo", defaults=TrainConfig())
        >>> cfg.num_envs, cfg.hidden, cfg.scene_defaults
        (8, (64, 64), {})
    """
    parser = build_parser(description, defaults)
    args = parser.parse_args(argv)
    values = {**vars(args), "method": defaults.method}
    if not values["resume"]:
        try:
            explicit = _explicit_fields(parser, argv)
            applied = scene_defaults(values["scene"], explicit)
            if values["randomise_scene"]:
                applied.update(scene_defaults(values["scene"], explicit, FAMILY_DEFAULTS))
        except ValueError as err:
            parser.error(str(err))
        values.update(applied, scene_defaults=applied)
    values["hidden"] = tuple(values["hidden"])
    if values["resume"]:
        saved = Path(values["resume"]) / "config.json"
        if not saved.is_file():
            parser.error(f"--resume: no config.json in {values['resume']!r}")
        config = TrainConfig.load(saved)
        config.resume, config.run_dir = values["resume"], values["resume"]
        for name in RESUME_MAY_CHANGE & _explicit_fields(parser, argv):
            setattr(config, name, values[name])
        config.progress = values["progress"]
        try:
            config.validate()
        except ValueError as err:
            parser.error(str(err))
        return config
    try:
        return TrainConfig(**values)
    except ValueError as err:
        parser.error(str(err))
