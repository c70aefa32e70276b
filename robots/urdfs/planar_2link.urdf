<?xml version="1.0"?>
<!--
  planar_2link: the 2-link arm of the paper (Li et al., Processes 2024, Section 4, eqs. 35-39),
  written for robofmu as a URDF.  It is the same arm as robofmu.robots.arm.paper_arm():

    m  = (2.00, 0.85) kg            paper, Section 4
    l  = (0.35, 0.31) m             paper, Section 4
    lc = l / 2 = (0.175, 0.155) m   the paper gives no l_c; robofmu's default is the mid-point (docs/model.md)
    I  = 0.25 m l^2 about the centre of mass, normal to the plane:
         0.25 * 2.00 * 0.35^2 = 0.06125 kg m^2,   0.25 * 0.85 * 0.31^2 = 0.02042125 kg m^2
    g  = 9.81 m/s^2 (load_urdf's default gravity (0, 0, -9.81))

  Frames.  The planar chain of robots/arm.py moves in its x-y plane with gravity along -y and q1
  measured from the horizontal x axis.  Here that plane is the URDF x-z plane: planar x -> URDF x,
  planar y -> URDF z (up, against gravity), so the planar normal z = x cross y maps to
  x cross z = -y, and every joint turns about (0, -1, 0).  At q = 0 both links lie along +x.
  The planar tip position (x, y) is the URDF tip position (x, z); a planar force (fx, fy) is the
  3-D force (fx, 0, fy).

  Inertia.  Only the moment about the joint axis (URDF iyy) enters planar motion; it is the paper's
  I.  The paper gives nothing else.  izz is set equal to iyy and ixx (about the link's own axis) to
  0.1 * iyy, only so that the tensor is a physical one (positive definite, triangle inequality);
  they change no planar number.

  Joints are "continuous" (revolute without position limits): the paper gives no joint, torque or
  speed limits, and none are invented here.
-->
<robot name="planar_2link">
  <link name="base_link"/>

  <joint name="joint1" type="continuous">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.175 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.006125" ixy="0" ixz="0" iyy="0.06125" iyz="0" izz="0.06125"/>
    </inertial>
  </link>

  <joint name="joint2" type="continuous">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.35 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.155 0 0" rpy="0 0 0"/>
      <mass value="0.85"/>
      <inertia ixx="0.002042125" ixy="0" ixz="0" iyy="0.02042125" iyz="0" izz="0.02042125"/>
    </inertial>
  </link>

  <!-- the end effector: the far end of link 2 (l2 = 0.31 m), a massless frame -->
  <joint name="tip_joint" type="fixed">
    <parent link="link2"/>
    <child link="tip"/>
    <origin xyz="0.31 0 0" rpy="0 0 0"/>
  </joint>

  <link name="tip"/>
</robot>
