# Any URDF that an installed data package ships (pip install -e '.[robots]' for example-robot-data),
# built as robot=urdf builds a file. Use:
#   robot=package_urdf robot.urdf=pr2_description/urdf/pr2.urdf robot.root_link=base_link
#   robot.end_link=r_wrist_roll_link
# urdf is relative to the package's robots folder; name null: derived from the URDF's robot name and
# the two links (ikml.robot.urdf.default_robot_name); fixed_joints: {joint: value} [rad, m for
# prismatic joints], e.g. robot.fixed_joints='{r_gripper_joint: 0.0}' (null: none).
_target_: ikml.robot.from_package_urdf
name: null
package: example-robot-data
urdf: ???
end_link: ???
root_link: ""
fixed_joints: null
