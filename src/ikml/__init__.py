"""ikml: inverse kinematics of redundant arms, a learned first guess + batched Newton refinement."""

from ikml import objectives
from ikml.api import available_methods, get_solver, solve
from ikml.collision.world import World
from ikml.data import IKDataset, ensure_dataset, load_dataset
from ikml.ik import IK, IKArrays
from ikml.models.base import load_predictor
from ikml.problem import IKProblem
from ikml.result import IKResult
from ikml.robot import Robot, load_robot
from ikml.targets import sample_reachable, sample_sphere
from ikml.trajectory import PathResult, solve_path

__all__ = [
    "IK",
    "IKArrays",
    "IKDataset",
    "IKProblem",
    "IKResult",
    "PathResult",
    "Robot",
    "World",
    "available_methods",
    "ensure_dataset",
    "get_solver",
    "load_dataset",
    "load_predictor",
    "load_robot",
    "objectives",
    "sample_reachable",
    "sample_sphere",
    "solve",
    "solve_path",
]
__version__ = "0.1.0"
