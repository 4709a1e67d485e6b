"""Batched MuJoCo transport environments and the paper's reward, cost and metric transforms."""

from torchrl_collab.envs.controllers import LowLevelController, PlanarVelocityController
from torchrl_collab.envs.curriculum import LayoutRamp
from torchrl_collab.envs.factory import PAPER_WEIGHTS, make_env
from torchrl_collab.envs.gait import Go2GaitController, JointPDController
from torchrl_collab.envs.go2 import GO2, Go2Spec
from torchrl_collab.envs.legged import FALL_HEIGHT, FALL_TILT, LeggedTeamModel
from torchrl_collab.envs.locomotion_policy import LocomotionPolicyController, ObservationScales
from torchrl_collab.envs.scenes import (
    SCENE_FAMILIES,
    SCENES,
    Obstacle,
    ObstacleGeometry,
    Region,
    SceneLayout,
    TransportScene,
    corridor,
    corridor_family,
    forest,
    gate,
    gate_family,
    gate_narrow,
    make_scene,
)
from torchrl_collab.envs.starts import HardStartReplay, PathStarts
from torchrl_collab.envs.team import (
    CART,
    SLOW_ROBOT,
    TEAMS,
    WEAK_FOLLOWER,
    PlanarTeamModel,
    RobotSpec,
    TeamSpec,
    make_team,
)
from torchrl_collab.envs.transforms import (
    ClearanceCost,
    CollisionCost,
    CostPenalty,
    DestinationReward,
    EpisodeMetrics,
    MoveForwardReward,
    OpposingCommandCost,
)
from torchrl_collab.envs.transport import ROBOT_FEATURES, ROBOTS, TransportEnv
from torchrl_collab.envs.waypoints import ForestGapPlanner, ForestPathPlanner

__all__ = [
    "ClearanceCost",
    "ForestGapPlanner",
    "ForestPathPlanner",
    "HardStartReplay",
    "PathStarts",
    "LayoutRamp",
    "CollisionCost",
    "CostPenalty",
    "DestinationReward",
    "EpisodeMetrics",
    "MoveForwardReward",
    "OpposingCommandCost",
    "PAPER_WEIGHTS",
    "make_env",
    "FALL_HEIGHT",
    "FALL_TILT",
    "GO2",
    "Go2GaitController",
    "Go2Spec",
    "JointPDController",
    "LeggedTeamModel",
    "LocomotionPolicyController",
    "LowLevelController",
    "ObservationScales",
    "PlanarTeamModel",
    "ROBOTS",
    "Obstacle",
    "ObstacleGeometry",
    "PlanarVelocityController",
    "ROBOT_FEATURES",
    "Region",
    "RobotSpec",
    "SCENES",
    "SCENE_FAMILIES",
    "CART",
    "SLOW_ROBOT",
    "WEAK_FOLLOWER",
    "SceneLayout",
    "TEAMS",
    "TeamSpec",
    "TransportEnv",
    "TransportScene",
    "corridor",
    "corridor_family",
    "forest",
    "gate",
    "gate_family",
    "gate_narrow",
    "make_scene",
    "make_team",
]
