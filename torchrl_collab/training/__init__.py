"""Training plumbing shared by the recipes: config and flags, builders, the Trainer."""

from torchrl_collab.training.adapters import EnvAdapter, EpisodeSumsAdapter, TransportEnvAdapter
from torchrl_collab.training.builders import (
    ALLOCATORS,
    PENALTY_METHODS,
    WorkerEnv,
    build_allocator,
    build_env,
    build_policy_and_update,
    build_scene,
    build_worker_envs,
    load_checkpoint_policy,
    sensing_kwargs,
    worker_seed,
)
from torchrl_collab.training.config import (
    COLLECTOR_BACKENDS,
    METHODS,
    TrainConfig,
    build_parser,
    parse_config,
)
from torchrl_collab.training.diagnostics import flatten_diagnostics
from torchrl_collab.training.trainer import (
    CHECKPOINT,
    HISTORY,
    CollectorFailed,
    Trainer,
    TrainingDiverged,
    check_ray_address,
    train_method,
)

__all__ = [
    "ALLOCATORS",
    "CHECKPOINT",
    "HISTORY",
    "COLLECTOR_BACKENDS",
    "CollectorFailed",
    "EnvAdapter",
    "EpisodeSumsAdapter",
    "METHODS",
    "PENALTY_METHODS",
    "TrainConfig",
    "Trainer",
    "TrainingDiverged",
    "TransportEnvAdapter",
    "WorkerEnv",
    "build_allocator",
    "build_env",
    "build_parser",
    "build_policy_and_update",
    "build_scene",
    "sensing_kwargs",
    "build_worker_envs",
    "check_ray_address",
    "flatten_diagnostics",
    "load_checkpoint_policy",
    "parse_config",
    "train_method",
    "worker_seed",
]
