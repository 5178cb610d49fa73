<?xml version="1.0"?>
<!--
  ABB IRB120 for MPC Lab.

  Kinematics, limits and inertial parameters follow the public IRB120 figures
  (joint table, product specification). Visual geometry is drawn from URDF
  primitives only; no manufacturer mesh is used.

  Units: m, rad, rad/s, kg, kg m^2, N m.
  Limits: degree figures converted to rad and rounded towards zero (never widened).
  effort: joint torque limit [N m] used by the joint-speed PID loops of the plant.
  Sized from this model (max over the joint ranges): at least 2.5 times the torque that
  holds gravity (23.5, 6.5, 0.09, 0.08 N m on joints 2-5) plus the torque that gives the
  default MV-rate bound's acceleration (1000 deg/s^2) to the largest joint inertia
  (1.0, 1.0, 0.18, 0.005, 0.0025, 0.001 kg m^2).
-->
<robot name="abb_irb120">
  <material name="abb_white"><color rgba="0.93 0.93 0.92 1.0"/></material>
  <material name="abb_grey"><color rgba="0.62 0.64 0.66 1.0"/></material>
  <material name="abb_dark"><color rgba="0.16 0.16 0.18 1.0"/></material>

  <!-- ============================== links ============================== -->
  <link name="base_link">
    <inertial>
      <origin xyz="-0.04204 8.01e-05 0.07964" rpy="0 0 0"/>
      <mass value="6.215"/>
      <inertia ixx="0.0247272" ixy="-8.0784e-05" ixz="0.00130902"
               iyy="0.0491285" iyz="-8.0419e-06" izz="0.0472376"/>
    </inertial>
    <visual>
      <origin xyz="-0.03 0 0.02" rpy="0 0 0"/>
      <geometry><box size="0.24 0.18 0.04"/></geometry>
      <material name="abb_grey"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.09" rpy="0 0 0"/>
      <geometry><cylinder radius="0.085" length="0.10"/></geometry>
      <material name="abb_white"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.14"/></geometry>
    </collision>
  </link>

  <link name="link_1">
    <inertial>
      <origin xyz="9.77e-05 -0.00012 0.23841" rpy="0 0 0"/>
      <mass value="3.067"/>
      <inertia ixx="0.0142175" ixy="-1.28579e-05" ixz="-2.31364e-05"
               iyy="0.0144041" iyz="1.93404e-05" izz="0.0104533"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.19" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.14"/></geometry>
      <material name="abb_white"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.29" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.065" length="0.16"/></geometry>
      <material name="abb_white"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.22" rpy="0 0 0"/>
      <geometry><cylinder radius="0.08" length="0.20"/></geometry>
    </collision>
  </link>

  <link name="link_2">
    <inertial>
      <origin xyz="0.00078 -0.00212 0.10124" rpy="0 0 0"/>
      <mass value="3.909"/>
      <inertia ixx="0.0603111" ixy="9.83431e-06" ixz="5.72407e-05"
               iyy="0.041569" iyz="-0.00050497" izz="0.0259548"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.01 0.135" rpy="0 0 0"/>
      <geometry><box size="0.09 0.075 0.27"/></geometry>
      <material name="abb_white"/>
    </visual>
    <visual>
      <origin xyz="0 -0.01 0.0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.062" length="0.09"/></geometry>
      <material name="abb_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.135" rpy="0 0 0"/>
      <geometry><box size="0.10 0.10 0.30"/></geometry>
    </collision>
  </link>

  <link name="link_3">
    <inertial>
      <origin xyz="0.02281 0.00106 0.05791" rpy="0 0 0"/>
      <mass value="2.944"/>
      <inertia ixx="0.00835606" ixy="-8.01545e-05" ixz="0.00142884"
               iyy="0.016713" iyz="-0.000182227" izz="0.0126984"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.058" length="0.12"/></geometry>
      <material name="abb_grey"/>
    </visual>
    <visual>
      <origin xyz="0.02 0 0.06" rpy="0 0 0"/>
      <geometry><box size="0.13 0.11 0.08"/></geometry>
      <material name="abb_white"/>
    </visual>
    <collision>
      <origin xyz="0.02 0 0.04" rpy="0 0 0"/>
      <geometry><box size="0.14 0.12 0.12"/></geometry>
    </collision>
  </link>

  <link name="link_4">
    <inertial>
      <origin xyz="0.2247 0.00015 0.00041" rpy="0 0 0"/>
      <mass value="1.328"/>
      <inertia ixx="0.00284661" ixy="-2.12765e-05" ixz="-1.6435e-05"
               iyy="0.00401346" iyz="1.31336e-05" izz="0.0052535"/>
    </inertial>
    <visual>
      <origin xyz="0.12 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.042" length="0.16"/></geometry>
      <material name="abb_white"/>
    </visual>
    <visual>
      <origin xyz="0.262 0 0" rpy="0 0 0"/>
      <geometry><box size="0.08 0.10 0.06"/></geometry>
      <material name="abb_white"/>
    </visual>
    <collision>
      <origin xyz="0.16 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.05" length="0.28"/></geometry>
    </collision>
  </link>

  <link name="link_5">
    <inertial>
      <origin xyz="-0.00109 3.68e-05 6.22e-05" rpy="0 0 0"/>
      <mass value="0.546"/>
      <inertia ixx="0.000404891" ixy="1.61943e-06" ixz="8.46805e-07"
               iyy="0.000892825" iyz="-1.51792e-08" izz="0.000815468"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.032" length="0.075"/></geometry>
      <material name="abb_grey"/>
    </visual>
    <visual>
      <origin xyz="0.036 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.026" length="0.05"/></geometry>
      <material name="abb_white"/>
    </visual>
    <collision>
      <origin xyz="0.02 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.045"/></geometry>
    </collision>
  </link>

  <link name="link_6">
    <inertial>
      <origin xyz="-0.00706 -0.00017 -1.32e-06" rpy="0 0 0"/>
      <mass value="0.137"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
    <visual>
      <origin xyz="-0.005 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.02" length="0.01"/></geometry>
      <material name="abb_dark"/>
    </visual>
    <collision>
      <origin xyz="-0.005 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.02" length="0.01"/></geometry>
    </collision>
  </link>

  <link name="tool0"/>

  <!-- ============================== joints ============================= -->
  <joint name="joint_1" type="revolute">
    <parent link="base_link"/><child link="link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8797" upper="2.8797" velocity="4.3633" effort="50"/>
  </joint>

  <joint name="joint_2" type="revolute">
    <parent link="link_1"/><child link="link_2"/>
    <origin xyz="0 0 0.29" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.9198" upper="1.9198" velocity="4.3633" effort="100"/>
  </joint>

  <joint name="joint_3" type="revolute">
    <parent link="link_2"/><child link="link_3"/>
    <origin xyz="0 0 0.27" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.9198" upper="1.2217" velocity="4.3633" effort="35"/>
  </joint>

  <joint name="joint_4" type="revolute">
    <parent link="link_3"/><child link="link_4"/>
    <origin xyz="0 0 0.07" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2.7925" upper="2.7925" velocity="5.585" effort="8"/>
  </joint>

  <joint name="joint_5" type="revolute">
    <parent link="link_4"/><child link="link_5"/>
    <origin xyz="0.302 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0943" upper="2.0943" velocity="5.585" effort="8"/>
  </joint>

  <joint name="joint_6" type="revolute">
    <parent link="link_5"/><child link="link_6"/>
    <origin xyz="0.072 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-6.9813" upper="6.9813" velocity="7.3303" effort="4"/>
  </joint>

  <joint name="joint_6-tool0" type="fixed">
    <parent link="link_6"/><child link="tool0"/>
    <origin xyz="0 0 0" rpy="0 1.5707963267948966 0"/>
  </joint>
</robot>
