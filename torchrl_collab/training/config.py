"""``TrainConfig``: every hyperparameter of a recipe, overridable from the command line.

Each field becomes a ``--kebab-case`` flag (``total_frames`` -> ``--total-frames``);
a recipe passes its own defaults, and the resolved config is saved as
``config.json`` in the run directory, from which ``--resume`` restores it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_collab.allocation.acquisition import ACQUISITIONS
from torchrl_collab.envs.scenes import SCENES
from torchrl_collab.envs.transport import ROBOTS
from torchrl_collab.objectives.sequential import BUDGET_HORIZONS

METHODS = ("safe_happo", "uca", "happo", "mappo", "macpo")
LOGGERS = ("csv", "tensorboard", "wandb", "none")
SCENE_NAMES = tuple(SCENES)
ROBOT_NAMES = ROBOTS
TRACKINGS = ("ideal", "legged")


@dataclass
class TrainConfig:
    """Hyperparameters of a training run (defaults: the proposed method on the gate).

    Units: ``cost_limit`` (the paper's ``u``) is in the units of the cost
    estimate ``J_C`` the recipes use: the mean *undiscounted* episode cost of
    the last iteration's finished episodes, so with the paper's weights (5 per
    touching collision point per step) the default limit of 0.5 allows one
    point-step of contact in ten episodes.

    The defaults are the ones that solve the gate on a 2-core CPU (see the
    README's results). They depart from the paper's update in one place: each
    multiplier step is bounded (``lagrangian_max_step``), so a large ``alpha``
    keeps pressing on a small late violation without an early spike of lambda
    that freezes learning.
    """

    method: str = field(default="safe_happo", metadata={"cli": False})
    scene: str = field(default="gate", metadata={"help": f"one of {SCENE_NAMES}"})
    robot: str = field(
        default="planar",
        metadata={"help": f"one of {ROBOT_NAMES}: planar velocity bases or Go2 quadrupeds on legs"},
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
    total_frames: int = field(default=8_100_000, metadata={"help": "env steps in all"})
    num_envs: int = field(default=300, metadata={"help": "parallel envs (300 in the paper)"})
    rollout_steps: int = field(default=100, metadata={"help": "steps per env per iteration"})
    seed: int = 0
    run_dir: str = field(default="", metadata={"help": "default: runs/<method>_<scene>_s<seed>"})
    resume: str = field(default="", metadata={"help": "continue the run in this directory"})
    device: str = field(
        default="cpu",
        metadata={
            "help": "device of the networks; only 'cpu' so far (the update builds its tensors on "
            "the CPU)"
        },
    )
    num_threads: int = field(default=0, metadata={"help": "MuJoCo threads (0: all CPUs)"})
    logger: str = field(default="csv", metadata={"help": f"one of {LOGGERS}"})
    eval_trials: int = field(default=100, metadata={"help": "trials of the final evaluation"})
    eval_seed: int = field(default=-1, metadata={"help": "default: 10_000 + seed (unseen)"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})

    # the constraint and its allocation
    cost_limit: float = field(default=0.5, metadata={"help": "u: limit of the episode cost J_C"})
    allocator_window: int = field(default=10, metadata={"help": "W: GP sliding window"})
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

    # optimisation (HARL's defaults where they exist)
    actor_lr: float = 5e-4
    critic_lr: float = 5e-4
    epochs: int = 5
    minibatches: int = 4
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.01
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
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"--{_flag(name)} must be one of {list(allowed)}, got {getattr(self, name)!r}"
                )
        if self.device != "cpu":
            raise ValueError(
                f"--device must be 'cpu' (networks and updates on other devices "
                f"are not supported yet), got {self.device!r}"
            )
        positive_int = (
            "total_frames",
            "num_envs",
            "rollout_steps",
            "eval_trials",
            "allocator_window",
            "epochs",
            "minibatches",
        )
        for name in positive_int:
            if getattr(self, name) < 1:
                raise ValueError(f"--{_flag(name)} must be >= 1, got {getattr(self, name)}")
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
        )
        for name in non_negative:
            if not getattr(self, name) >= 0:
                raise ValueError(f"--{_flag(name)} must be >= 0, got {getattr(self, name)}")
        if not self.lagrangian_max > self.lagrangian_init:
            raise ValueError(
                f"--lagrangian-max must be > --lagrangian-init "
                f"({self.lagrangian_init}), got {self.lagrangian_max}"
            )
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"--{_flag(name)} must be in [0, 1], got {getattr(self, name)}")
        if not 0 <= self.min_share < 0.5:
            raise ValueError(f"--min-share must be in [0, 0.5), got {self.min_share}")
        if self.tracking == "legged" and self.robot != "planar":
            raise ValueError(
                "--tracking legged makes planar bases follow commands as legs "
                f"do; with --robot {self.robot} the legs are simulated, use "
                "--tracking ideal"
            )
        if not math.isfinite(self.init_log_std):
            raise ValueError(f"--init-log-std must be a finite number, got {self.init_log_std}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"--hidden must be one or more sizes >= 1, got {self.hidden}")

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
        data = json.loads(Path(path).read_text())
        data["hidden"] = tuple(data.get("hidden", ()))
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


def _flag(name: str) -> str:
    return name.replace("_", "-")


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
            parser.add_argument(
                f"--{_flag(f.name)}", type=int, nargs="+", default=default, help=help_text
            )
        else:
            parser.add_argument(f"--{_flag(f.name)}", type=kind, default=default, help=help_text)
    return parser


def parse_config(argv: list[str] | None, *, description: str, defaults: TrainConfig) -> TrainConfig:
    """Parse ``argv`` into a validated :class:`TrainConfig` (errors exit with a clear message).

    With ``--resume RUN_DIR`` the saved ``config.json`` of that run is loaded
    instead, so the continued run uses exactly the same hyperparameters.

    Examples:
        >>> cfg = parse_config(["--num-envs", "8", "--hidden", "64", "64"],
        ...                    description="demo", defaults=TrainConfig())
        >>> cfg.num_envs, cfg.hidden
        (8, (64, 64))
    """
    parser = build_parser(description, defaults)
    args = parser.parse_args(argv)
    values = {**vars(args), "method": defaults.method}
    values["hidden"] = tuple(values["hidden"])
    if values["resume"]:
        saved = Path(values["resume"]) / "config.json"
        if not saved.is_file():
            parser.error(f"--resume: no config.json in {values['resume']!r}")
        config = TrainConfig.load(saved)
        config.resume, config.run_dir = values["resume"], values["resume"]
        config.progress = values["progress"]
        return config
    try:
        return TrainConfig(**values)
    except ValueError as err:
        parser.error(str(err))
