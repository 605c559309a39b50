# Any serial arm of revolute joints from a URDF file (pytorch-kinematics parses it; origins kept in float64).
# Use: robot=urdf robot.path=/path/to/arm.urdf robot.end_link=tool0
_target_: ikml.robot.from_urdf
name: ${oc.select:robot.urdf_name,urdf}
path: ???
end_link: ???
root_link: ""
