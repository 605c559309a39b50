# Any serial arm from a URDF file: revolute, continuous and prismatic joints, mimic joints following
# their sources. Read in float64 by ikml.robot.urdf; pytorch-kinematics builds the chain.
# Use: robot=urdf robot.path=/path/to/arm.urdf robot.end_link=tool0 [robot.root_link=base_link]
# name null: derived from the URDF's robot name and the two links (ikml.robot.urdf.default_robot_name),
# so two chains never share datasets/<name>/. fixed_joints: {joint: value} holds movable joints
# [rad, m for prismatic joints], e.g. robot.fixed_joints='{finger_joint: 0.0}' (null: none).
_target_: ikml.robot.from_urdf
name: null
path: ???
end_link: ???
root_link: ""
fixed_joints: null
