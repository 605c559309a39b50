# Universal Robots UR5 (6-DOF, no redundancy) from the URDF that example-robot-data ships
# (pip install -e '.[robots]'); base_link to the ROS-Industrial flange frame tool0, limits ±2π
# (±π for the elbow) from the URDF.
_target_: ikml.robot.from_package_urdf
name: ur5
package: example-robot-data
urdf: ur_description/urdf/ur5_robot.urdf
end_link: tool0
root_link: base_link
