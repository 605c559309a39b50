<?xml version="1.0"?>
<!-- A made-up 7-joint arm for the URDF tests: every joint origin has a non-trivial rpy, joints 3
     and 6 turn about off-axis (not unit, not coordinate) axes, and a fixed tool joint ends it. -->
<robot name="arm7">
  <link name="base"/>
  <link name="l1"/>
  <link name="l2"/>
  <link name="l3"/>
  <link name="l4"/>
  <link name="l5"/>
  <link name="l6"/>
  <link name="l7"/>
  <link name="tool"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0.01 -0.02 0.31" rpy="0.1 -0.05 0.3"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="l1"/><child link="l2"/>
    <origin xyz="0 0.03 0.12" rpy="-1.5707963267948966 0.2 0.1"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="1" velocity="1"/>
  </joint>
  <joint name="j3" type="revolute">
    <parent link="l2"/><child link="l3"/>
    <origin xyz="0.05 0 0.2" rpy="0.7 0.3 -0.4"/>
    <axis xyz="1 2 3"/>
    <limit lower="-2.9" upper="2.9" effort="1" velocity="1"/>
  </joint>
  <joint name="j4" type="revolute">
    <parent link="l3"/><child link="l4"/>
    <origin xyz="0 -0.04 0.21" rpy="1.1 0 0.25"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2.0" upper="2.0" effort="1" velocity="1"/>
  </joint>
  <joint name="j5" type="revolute">
    <parent link="l4"/><child link="l5"/>
    <origin xyz="0.02 0.01 0.19" rpy="-0.3 0.45 0.6"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-2.9" upper="2.9" effort="1" velocity="1"/>
  </joint>
  <joint name="j6" type="revolute">
    <parent link="l5"/><child link="l6"/>
    <origin xyz="0 0.06 0.08" rpy="0.2 -0.9 0.15"/>
    <axis xyz="-0.3 0.7 0.2"/>
    <limit lower="-2.0" upper="2.0" effort="1" velocity="1"/>
  </joint>
  <joint name="j7" type="revolute">
    <parent link="l6"/><child link="l7"/>
    <origin xyz="0.0 0.0 0.07" rpy="0.05 0.05 -1.2"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.0" upper="3.0" effort="1" velocity="1"/>
  </joint>
  <joint name="tool_fixed" type="fixed">
    <parent link="l7"/><child link="tool"/>
    <origin xyz="0.01 0.02 0.045" rpy="0.3 0.2 0.1"/>
  </joint>
</robot>
