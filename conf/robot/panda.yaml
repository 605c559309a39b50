# Franka Emika Panda (7-DOF, offset wrist) from the URDF that example-robot-data ships
# (pip install -e '.[robots]'); joint origins in float64, limits from the URDF. The end link is the
# flange (panda_link8, 107 mm past joint 7); the hand frame is robot.end_link=panda_hand (flange
# turned -45° about z) and its tool centre point robot.end_link=panda_hand_tcp (+103.4 mm). The
# fingers (prismatic joints beyond the end link) are ignored.
_target_: ikml.robot.from_package_urdf
name: panda
package: example-robot-data
urdf: panda_description/urdf/panda.urdf
end_link: panda_link8
root_link: panda_link0
