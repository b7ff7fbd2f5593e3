<?xml version="1.0"?>
<!-- A simulated humanoid upper body for benchmarks/elastic.py: a 2-joint torso and a 7-axis right arm
     with realistic link masses (kg, centres of mass in each link frame, metres). The left arm and the head
     hang on the chest as fixed branches, so they load the torso joints. Not a real robot. -->
<robot name="torso_arm7">
  <link name="pelvis"/>
  <link name="torso_1">
    <inertial><origin xyz="0 0 0.05" rpy="0 0 0"/><mass value="4.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="torso_yaw" type="revolute">
    <parent link="pelvis"/>
    <child link="torso_1"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.0" upper="1.0" effort="100" velocity="1"/>
  </joint>
  <link name="chest">
    <inertial><origin xyz="0 0 0.22" rpy="0 0 0"/><mass value="14.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="torso_pitch" type="revolute">
    <parent link="torso_1"/>
    <child link="chest"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.3" upper="0.6" effort="100" velocity="1"/>
  </joint>
  <link name="shoulder">
    <inertial><origin xyz="0 -0.05 0" rpy="0 0 0"/><mass value="2.5"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="arm_1" type="revolute">
    <parent link="chest"/>
    <child link="shoulder"/>
    <origin xyz="0 -0.22 0.40" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" effort="100" velocity="1"/>
  </joint>
  <link name="upper_1">
    <inertial><origin xyz="0 0 -0.06" rpy="0 0 0"/><mass value="2.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="arm_2" type="revolute">
    <parent link="shoulder"/>
    <child link="upper_1"/>
    <origin xyz="0 -0.08 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2.5" upper="0.3" effort="100" velocity="1"/>
  </joint>
  <link name="upper_2">
    <inertial><origin xyz="0 0 -0.10" rpy="0 0 0"/><mass value="2.2"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="arm_3" type="revolute">
    <parent link="upper_1"/>
    <child link="upper_2"/>
    <origin xyz="0 0 -0.12" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="100" velocity="1"/>
  </joint>
  <link name="fore_1">
    <inertial><origin xyz="0 0 -0.07" rpy="0 0 0"/><mass value="1.5"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="arm_4" type="revolute">
    <parent link="upper_2"/>
    <child link="fore_1"/>
    <origin xyz="0 0 -0.20" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.4" upper="0.0" effort="100" velocity="1"/>
  </joint>
  <link name="fore_2">
    <inertial><origin xyz="0 0 -0.09" rpy="0 0 0"/><mass value="1.3"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="arm_5" type="revolute">
    <parent link="fore_1"/>
    <child link="fore_2"/>
    <origin xyz="0 0 -0.10" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="100" velocity="1"/>
  </joint>
  <link name="wrist">
    <inertial><origin xyz="0 0 -0.02" rpy="0 0 0"/><mass value="0.6"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="arm_6" type="revolute">
    <parent link="fore_2"/>
    <child link="wrist"/>
    <origin xyz="0 0 -0.18" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" effort="100" velocity="1"/>
  </joint>
  <link name="hand">
    <inertial><origin xyz="0 0 -0.06" rpy="0 0 0"/><mass value="0.8"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="arm_7" type="revolute">
    <parent link="wrist"/>
    <child link="hand"/>
    <origin xyz="0 0 -0.04" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0" upper="2.0" effort="100" velocity="1"/>
  </joint>
  <link name="left_arm">
    <inertial><origin xyz="0 0.05 -0.25" rpy="0 0 0"/><mass value="9.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="left_arm_joint" type="fixed">
    <parent link="chest"/>
    <child link="left_arm"/>
    <origin xyz="0 0.25 0.30" rpy="0 0 0"/>
  </joint>
  <link name="head">
    <inertial><origin xyz="0 0 0.08" rpy="0 0 0"/><mass value="4.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="head_joint" type="fixed">
    <parent link="chest"/>
    <child link="head"/>
    <origin xyz="0 0 0.50" rpy="0 0 0"/>
  </joint>
  <link name="flange"/>
  <joint name="flange_joint" type="fixed">
    <parent link="hand"/>
    <child link="flange"/>
    <origin xyz="0 0 -0.12" rpy="0 0 0"/>
  </joint>
</robot>
