<?xml version="1.0"?>
<!--
  planar_3link: three identical slender rods, the same arm as robofmu.robots.arm.uniform_chain(3):

    l = 0.3 m, m = 1.0 kg, centre of mass at l/2 = 0.15 m,
    I = m l^2 / 12 = 0.0075 kg m^2 about the centre of mass, normal to the plane,
    g = 9.81 m/s^2 (load_urdf's default gravity (0, 0, -9.81)).

  Frames as in planar_2link.urdf: the planar x-y plane (gravity -y) is the URDF x-z plane
  (gravity -z), every joint turns about (0, -1, 0), at q = 0 the rods lie along +x.

  Inertia.  Only iyy (about the joint axis) enters planar motion and it is the table's m l^2 / 12.
  A slender rod also has izz = m l^2 / 12 and, about its own axis, ixx ~ 0; ixx is set to
  m r^2 / 2 with r = 0.01 m (5e-5 kg m^2) only so that the tensor is positive definite.  It changes
  no planar number.

  Joints are "continuous": the table has no limits, and none are invented here.
-->
<robot name="planar_3link">
  <link name="base_link"/>

  <joint name="joint1" type="continuous">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="5e-05" ixy="0" ixz="0" iyy="0.0075" iyz="0" izz="0.0075"/>
    </inertial>
  </link>

  <joint name="joint2" type="continuous">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="5e-05" ixy="0" ixz="0" iyy="0.0075" iyz="0" izz="0.0075"/>
    </inertial>
  </link>

  <joint name="joint3" type="continuous">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
  </joint>

  <link name="link3">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="5e-05" ixy="0" ixz="0" iyy="0.0075" iyz="0" izz="0.0075"/>
    </inertial>
  </link>

  <!-- the end effector: the far end of link 3, a massless frame -->
  <joint name="tip_joint" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
  </joint>

  <link name="tip"/>
</robot>
