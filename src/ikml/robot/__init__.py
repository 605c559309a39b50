"""The arm: `Robot` (FK, Jacobians, limits, sampling, the compiled chain; `ikml.robot.model`, on
`ikml.robot.compile` and `ikml.robot.kinematics`) and
its builders (`from_dh`, `from_urdf`, `from_package_urdf`, `load_robot` by config name;
`ikml.robot.build`), which read URDFs through `ikml.robot.urdf` (the float64 joint table, the
root-to-end chain and its checks, derived robot names)."""

from ikml.robot.build import (
    find_package_urdf,
    from_dh,
    from_package_urdf,
    from_urdf,
    load_robot,
    robot_config_name,
)
from ikml.robot.model import Robot

__all__ = [
    "Robot",
    "find_package_urdf",
    "from_dh",
    "from_package_urdf",
    "from_urdf",
    "load_robot",
    "robot_config_name",
]
