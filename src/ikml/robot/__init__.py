"""The arm: `Robot` (FK, Jacobians, limits, sampling, the compiled chain; `ikml.robot.model`) and
its builders (`from_dh`, `from_urdf`, `from_package_urdf`, `load_robot` by config name;
`ikml.robot.build`)."""

from ikml.robot.build import find_package_urdf, from_dh, from_package_urdf, from_urdf, load_robot
from ikml.robot.model import Robot

__all__ = [
    "Robot",
    "find_package_urdf",
    "from_dh",
    "from_package_urdf",
    "from_urdf",
    "load_robot",
]
