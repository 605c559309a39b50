"""ikml: inverse kinematics of redundant arms, a learned first guess + batched Newton refinement."""

from ikml.api import available_methods, get_solver, solve
from ikml.robot import Robot, load_robot
from ikml.types import IKProblem, IKResult

__all__ = [
    "IKProblem",
    "IKResult",
    "Robot",
    "available_methods",
    "get_solver",
    "load_robot",
    "solve",
]
__version__ = "0.1.0"
