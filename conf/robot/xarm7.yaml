# UFACTORY xArm7 (7-DOF) from the URDF that example-robot-data ships (pip install -e '.[robots]');
# link_base to the flange link_eef, limits from the URDF (±2π on joints 1, 3, 5, 7).
_target_: ikml.robot.from_package_urdf
name: xarm7
package: example-robot-data
urdf: xarm_description/urdf/xarm7.urdf
end_link: link_eef
root_link: link_base
