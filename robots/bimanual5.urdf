<?xml version="1.0"?>
<!-- bimanual5: shared joint0 at the origin, torso link 1.0 along +y; at the torso tip a left arm (joint1, joint2, links 1.0 along -x at x = 0) and a right arm (joint3, joint4, links 1.0 along +x); frames left_hand, right_hand. -->
<robot name="bimanual5">
  <link name="base_link"/>
  <joint name="joint0" type="revolute">
    <parent link="base_link"/>
    <child link="torso"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.1415926535897931" upper="3.1415926535897931" effort="10" velocity="10"/>
  </joint>
  <link name="torso">
    <inertial>
      <origin xyz="0 0.5 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="0.0833333" iyz="0" izz="0.0833333"/>
    </inertial>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="torso"/>
    <child link="left_link1"/>
    <origin xyz="0 1.0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.1415926535897931" upper="3.1415926535897931" effort="10" velocity="10"/>
  </joint>
  <link name="left_link1">
    <inertial>
      <origin xyz="-0.5 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="0.0833333" iyz="0" izz="0.0833333"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="left_link1"/>
    <child link="left_link2"/>
    <origin xyz="-1.0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.1415926535897931" upper="3.1415926535897931" effort="10" velocity="10"/>
  </joint>
  <link name="left_link2">
    <inertial>
      <origin xyz="-0.5 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="0.0833333" iyz="0" izz="0.0833333"/>
    </inertial>
  </link>
  <joint name="left_hand_joint" type="fixed">
    <parent link="left_link2"/>
    <child link="left_hand"/>
    <origin xyz="-1.0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="left_hand"/>
  <joint name="joint3" type="revolute">
    <parent link="torso"/>
    <child link="right_link1"/>
    <origin xyz="0 1.0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.1415926535897931" upper="3.1415926535897931" effort="10" velocity="10"/>
  </joint>
  <link name="right_link1">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="0.0833333" iyz="0" izz="0.0833333"/>
    </inertial>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="right_link1"/>
    <child link="right_link2"/>
    <origin xyz="1.0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.1415926535897931" upper="3.1415926535897931" effort="10" velocity="10"/>
  </joint>
  <link name="right_link2">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="0.0833333" iyz="0" izz="0.0833333"/>
    </inertial>
  </link>
  <joint name="right_hand_joint" type="fixed">
    <parent link="right_link2"/>
    <child link="right_hand"/>
    <origin xyz="1.0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="right_hand"/>
</robot>
