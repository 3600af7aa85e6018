<?xml version="1.0"?>
<!--
  KUKA LBR iiwa 14 R820, primitive-geometry model for drake_svgd.

  Kinematics (joint origins, axes, position/velocity/effort limits) and the
  inertial parameters are the numbers published in Drake's
  manipulation/models/iiwa_description/urdf/iiwa14_primitive_collision.urdf
  (RobotLocomotion/drake). Geometry is our own approximation: visual
  cylinders/spheres sized to the real links, collision spheres along each link
  (sphere-box signed distance is analytic in SceneGraph, so clearance values and
  gradients are exact). No meshes, no package:// URIs. See models/README.md.

  End effector: link "iiwa_link_ee", 0.045 m past the link-7 joint frame along
  its +z (the flange face), same orientation as iiwa_link_7, so the approach
  axis is +z of iiwa_link_ee. (Drake's own iiwa_link_ee is rotated so that its
  +x is the approach axis; ours deliberately is not.)
-->
<robot name="iiwa14" xmlns:drake="http://drake.mit.edu">
  <material name="Grey"><color rgba="0.4 0.4 0.4 1.0"/></material>
  <material name="Orange"><color rgba="1.0 0.4235 0.0392 1.0"/></material>
  <material name="Silver"><color rgba="0.6 0.6 0.6 1.0"/></material>

  <link name="world"/>
  <joint name="iiwa_weld_world" type="fixed">
    <parent link="world"/>
    <child link="iiwa_link_0"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <!-- ==================== link 0 (base) ==================== -->
  <link name="iiwa_link_0">
    <inertial>
      <origin xyz="-0.1 0 0.07" rpy="0 0 0"/>
      <mass value="5"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.03"/>
    </inertial>
    <visual>
      <origin xyz="-0.015 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.139" length="0.14"/></geometry>
      <material name="Grey"/>
    </visual>
    <collision name="iiwa_link_0_c0">
      <origin xyz="-0.015 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.139" length="0.14"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_1" type="revolute">
    <parent link="iiwa_link_0"/>
    <child link="iiwa_link_1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" effort="320" velocity="1.4835298641951802"/>
    <dynamics damping="0.5"/>
  </joint>

  <!-- ==================== link 1 ==================== -->
  <link name="iiwa_link_1">
    <inertial>
      <origin xyz="0 -0.03 0.12" rpy="0 0 0"/>
      <mass value="5.76"/>
      <inertia ixx="0.033" ixy="0" ixz="0" iyy="0.0333" iyz="0" izz="0.0123"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.014 0.09" rpy="0 0 0"/>
      <geometry><cylinder radius="0.095" length="0.18"/></geometry>
      <material name="Grey"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.2025" rpy="1.570796326794897 0 0"/>
      <geometry><cylinder radius="0.095" length="0.19"/></geometry>
      <material name="Grey"/>
    </visual>
    <collision name="iiwa_link_1_c0">
      <origin xyz="0 -0.014 0.07" rpy="0 0 0"/>
      <geometry><sphere radius="0.10"/></geometry>
    </collision>
    <collision name="iiwa_link_1_c1">
      <origin xyz="0 -0.01 0.19" rpy="0 0 0"/>
      <geometry><sphere radius="0.10"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_2" type="revolute">
    <parent link="iiwa_link_1"/>
    <child link="iiwa_link_2"/>
    <origin xyz="0 0 0.2025" rpy="1.570796326794897 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.09439510239" upper="2.09439510239" effort="320" velocity="1.4835298641951802"/>
    <dynamics damping="0.5"/>
  </joint>

  <!-- ==================== link 2 ==================== -->
  <link name="iiwa_link_2">
    <inertial>
      <origin xyz="0.0003 0.059 0.042" rpy="0 0 0"/>
      <mass value="6.35"/>
      <inertia ixx="0.0305" ixy="0" ixz="0" iyy="0.0304" iyz="0" izz="0.011"/>
    </inertial>
    <visual>
      <origin xyz="0 0.10 0.02" rpy="1.570796326794897 0 0"/>
      <geometry><cylinder radius="0.095" length="0.20"/></geometry>
      <material name="Orange"/>
    </visual>
    <collision name="iiwa_link_2_c0">
      <origin xyz="0 0.04 0.03" rpy="0 0 0"/>
      <geometry><sphere radius="0.10"/></geometry>
    </collision>
    <collision name="iiwa_link_2_c1">
      <origin xyz="0 0.14 0.02" rpy="0 0 0"/>
      <geometry><sphere radius="0.095"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_3" type="revolute">
    <parent link="iiwa_link_2"/>
    <child link="iiwa_link_3"/>
    <origin xyz="0 0.2045 0" rpy="1.570796326794897 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" effort="176" velocity="1.7453292519943295"/>
    <dynamics damping="0.5"/>
  </joint>

  <!-- ==================== link 3 ==================== -->
  <link name="iiwa_link_3">
    <inertial>
      <origin xyz="0 0.03 0.13" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="0.025" ixy="0" ixz="0" iyy="0.0238" iyz="0" izz="0.0076"/>
    </inertial>
    <visual>
      <origin xyz="0 0.015 0.10" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.20"/></geometry>
      <material name="Grey"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.2155" rpy="1.570796326794897 0 0"/>
      <geometry><cylinder radius="0.09" length="0.18"/></geometry>
      <material name="Silver"/>
    </visual>
    <collision name="iiwa_link_3_c0">
      <origin xyz="0 0.02 0.07" rpy="0 0 0"/>
      <geometry><sphere radius="0.09"/></geometry>
    </collision>
    <collision name="iiwa_link_3_c1">
      <origin xyz="0 0.01 0.19" rpy="0 0 0"/>
      <geometry><sphere radius="0.09"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_4" type="revolute">
    <parent link="iiwa_link_3"/>
    <child link="iiwa_link_4"/>
    <origin xyz="0 0 0.2155" rpy="1.570796326794897 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.09439510239" upper="2.09439510239" effort="176" velocity="1.3089969389957472"/>
    <dynamics damping="0.5"/>
  </joint>

  <!-- ==================== link 4 ==================== -->
  <link name="iiwa_link_4">
    <inertial>
      <origin xyz="0 0.067 0.034" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="0.017" ixy="0" ixz="0" iyy="0.0164" iyz="0" izz="0.006"/>
    </inertial>
    <visual>
      <origin xyz="0 0.09 0.02" rpy="1.570796326794897 0 0"/>
      <geometry><cylinder radius="0.085" length="0.18"/></geometry>
      <material name="Orange"/>
    </visual>
    <collision name="iiwa_link_4_c0">
      <origin xyz="0 0.03 0.025" rpy="0 0 0"/>
      <geometry><sphere radius="0.09"/></geometry>
    </collision>
    <collision name="iiwa_link_4_c1">
      <origin xyz="0 0.12 0.02" rpy="0 0 0"/>
      <geometry><sphere radius="0.085"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_5" type="revolute">
    <parent link="iiwa_link_4"/>
    <child link="iiwa_link_5"/>
    <origin xyz="0 0.1845 0" rpy="-1.570796326794897 3.141592653589793 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" effort="110" velocity="2.2689280275926285"/>
    <dynamics damping="0.5"/>
  </joint>

  <!-- ==================== link 5 ==================== -->
  <link name="iiwa_link_5">
    <inertial>
      <origin xyz="0.0001 0.021 0.076" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.0087" iyz="0" izz="0.00449"/>
    </inertial>
    <visual>
      <origin xyz="0 0.02 0.10" rpy="-0.2 0 0"/>
      <geometry><cylinder radius="0.07" length="0.20"/></geometry>
      <material name="Grey"/>
    </visual>
    <collision name="iiwa_link_5_c0">
      <origin xyz="0 0.035 0.06" rpy="0 0 0"/>
      <geometry><sphere radius="0.075"/></geometry>
    </collision>
    <collision name="iiwa_link_5_c1">
      <origin xyz="0 0.015 0.16" rpy="0 0 0"/>
      <geometry><sphere radius="0.07"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_6" type="revolute">
    <parent link="iiwa_link_5"/>
    <child link="iiwa_link_6"/>
    <origin xyz="0 0 0.2155" rpy="1.570796326794897 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.09439510239" upper="2.09439510239" effort="40" velocity="2.356194490192345"/>
    <dynamics damping="0.5"/>
  </joint>

  <!-- ==================== link 6 (wrist) ==================== -->
  <link name="iiwa_link_6">
    <inertial>
      <origin xyz="0 0.0006 0.0004" rpy="0 0 0"/>
      <mass value="1.8"/>
      <inertia ixx="0.0049" ixy="0" ixz="0" iyy="0.0047" iyz="0" izz="0.0036"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.07"/></geometry>
      <material name="Orange"/>
    </visual>
    <visual>
      <origin xyz="0 0.035 0" rpy="1.570796326794897 0 0"/>
      <geometry><cylinder radius="0.065" length="0.07"/></geometry>
      <material name="Orange"/>
    </visual>
    <collision name="iiwa_link_6_c0">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.07"/></geometry>
    </collision>
    <collision name="iiwa_link_6_c1">
      <origin xyz="0 0.045 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.065"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_7" type="revolute">
    <parent link="iiwa_link_6"/>
    <child link="iiwa_link_7"/>
    <origin xyz="0 0.081 0" rpy="-1.570796326794897 3.141592653589793 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.05432619099" upper="3.05432619099" effort="40" velocity="2.356194490192345"/>
    <dynamics damping="0.5"/>
  </joint>

  <!-- ==================== link 7 (flange) ==================== -->
  <link name="iiwa_link_7">
    <inertial>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.045"/></geometry>
      <material name="Silver"/>
    </visual>
    <collision name="iiwa_link_7_c0">
      <origin xyz="0 0 0.0" rpy="0 0 0"/>
      <geometry><sphere radius="0.045"/></geometry>
    </collision>
  </link>

  <!-- End-effector frame at the flange face, approach axis = +z. -->
  <joint name="iiwa_joint_ee" type="fixed">
    <parent link="iiwa_link_7"/>
    <child link="iiwa_link_ee"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
  </joint>
  <link name="iiwa_link_ee"/>
</robot>
