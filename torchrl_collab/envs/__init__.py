"""Batched MuJoCo transport environments and the paper's reward, cost and metric transforms."""

from torchrl_collab.envs.controllers import LowLevelController, PlanarVelocityController
from torchrl_collab.envs.factory import PAPER_WEIGHTS, make_env
from torchrl_collab.envs.scenes import (
    SCENES,
    Obstacle,
    Region,
    TransportScene,
    corridor,
    forest,
    gate,
    gate_narrow,
    make_scene,
)
from torchrl_collab.envs.team import RobotSpec, TeamSpec
from torchrl_collab.envs.transforms import (
    CollisionCost,
    CostPenalty,
    DestinationReward,
    EpisodeMetrics,
    MoveForwardReward,
    OpposingCommandCost,
)
from torchrl_collab.envs.transport import ROBOT_FEATURES, TransportEnv

__all__ = [
    "CollisionCost",
    "CostPenalty",
    "DestinationReward",
    "EpisodeMetrics",
    "MoveForwardReward",
    "OpposingCommandCost",
    "PAPER_WEIGHTS",
    "make_env",
    "LowLevelController",
    "Obstacle",
    "PlanarVelocityController",
    "ROBOT_FEATURES",
    "Region",
    "RobotSpec",
    "SCENES",
    "TeamSpec",
    "TransportEnv",
    "TransportScene",
    "corridor",
    "forest",
    "gate",
    "gate_narrow",
    "make_scene",
]
