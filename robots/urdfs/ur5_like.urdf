<?xml version="1.0"?>
<!--
  ur5_like: a 6-joint spatial arm with a spherical-offset wrist, modelled on the published numbers
  of the Universal Robots UR5 (CB3).  Written for robofmu from those numbers (no meshes, no
  visuals); it is not the vendor's file and is not guaranteed to match a real robot.

  Sources (public ROS descriptions):
    [K] ros-industrial/universal_robot, ur_description/config/ur5/default_kinematics.yaml and the
        DH table in ur_description/urdf/ur5.urdf.xacro:
        d1 = 0.089159, a2 = -0.42500, a3 = -0.39225, d4 = 0.10915, d5 = 0.09465, d6 = 0.0823 m,
        alpha = (pi/2, 0, 0, pi/2, -pi/2, 0).
    [M] ros-industrial/universal_robot, ur_description/config/ur5/physical_parameters.yaml:
        masses shoulder 3.7000, upper arm 8.3930, forearm 2.2750, wrist 1 1.2190, wrist 2 1.2190,
        wrist 3 0.1879 kg; base 4.0 kg ("might be incorrect"), base cylinder r = 0.06, l = 0.05 m.
    [I] UniversalRobots/Universal_Robots_ROS2_Description, config/ur5/physical_parameters.yaml:
        centre-of-mass offsets (the UR "DH parameters for calculations of kinematics and dynamics"
        values, re-expressed in the link frames below) and the inertia tensors about the centre of
        mass, which that file says are "generated using cylinder approximation", with the inertia
        frame rotated by pitch = pi/2 for the upper arm and the forearm.  Its forearm tensor equals
        a cylinder of mass 2.275 kg (izz = 0.5 * 2.275 * 0.06^2 = 0.004095), consistent with [M].
    [L] ros-industrial/universal_robot, ur_description/config/ur5/joint_limits.yaml (from the UR5
        user manual): position +-2 pi (elbow +-pi, limited in ROS for planning), effort 150 N m
        (base, shoulder, elbow) and 28 N m (wrists), velocity pi rad/s.

  Frames follow the ROS descriptions: base_link is REP-103 (x forward, z up); base_link_inertia is
  it turned by pi about z (the UR controller's base frame); every joint turns about its own z axis;
  link frames are the DH frames of [K] (the joint origins below are [K]'s default_kinematics.yaml,
  its wrist-3 rotation (roll, pitch, yaw) = (pi/2, pi, pi) written with exact pi).  tool0 is the
  ROS-Industrial all-zeros tool frame on the flange; it is the default tip.
-->
<robot name="ur5_like">
  <link name="base_link"/>

  <joint name="base_link-base_link_inertia" type="fixed">
    <parent link="base_link"/>
    <child link="base_link_inertia"/>
    <origin xyz="0 0 0" rpy="0 0 3.141592653589793"/>
  </joint>

  <!-- base: [M] 4.0 kg, solid cylinder r = 0.06 m, l = 0.05 m (fixed to the ground: it does not
       enter the joint-space dynamics) -->
  <link name="base_link_inertia">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.004433333333333333" ixy="0" ixz="0" iyy="0.004433333333333333" iyz="0" izz="0.0072"/>
    </inertial>
  </link>

  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link_inertia"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0.089159" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="150.0" velocity="3.141592653589793"/>
  </joint>

  <link name="shoulder_link">
    <inertial>
      <origin xyz="0 -0.00193 -0.02561" rpy="0 0 0"/>
      <mass value="3.7"/>
      <inertia ixx="0.014972358333333331" ixy="0" ixz="0" iyy="0.014972358333333331" iyz="0" izz="0.01040625"/>
    </inertial>
  </link>

  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="150.0" velocity="3.141592653589793"/>
  </joint>

  <link name="upper_arm_link">
    <inertial>
      <origin xyz="-0.2125 0 0.11336" rpy="0 1.5707963267948966 0"/>
      <mass value="8.393"/>
      <inertia ixx="0.13388583541666665" ixy="0" ixz="0" iyy="0.13388583541666665" iyz="0" izz="0.0151074"/>
    </inertial>
  </link>

  <!-- a2 = -0.425 m -->
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="-0.425 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="150.0" velocity="3.141592653589793"/>
  </joint>

  <link name="forearm_link">
    <inertial>
      <origin xyz="-0.24225 0 0.0265" rpy="0 1.5707963267948966 0"/>
      <mass value="2.275"/>
      <inertia ixx="0.031216803515624995" ixy="0" ixz="0" iyy="0.031216803515624995" iyz="0" izz="0.004095"/>
    </inertial>
  </link>

  <!-- a3 = -0.39225 m, d4 = 0.10915 m -->
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_1_link"/>
    <origin xyz="-0.39225 0 0.10915" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28.0" velocity="3.141592653589793"/>
  </joint>

  <link name="wrist_1_link">
    <inertial>
      <origin xyz="0 -0.01634 -0.0018" rpy="0 0 0"/>
      <mass value="1.219"/>
      <inertia ixx="0.002013889583333333" ixy="0" ixz="0" iyy="0.002013889583333333" iyz="0" izz="0.0021942"/>
    </inertial>
  </link>

  <!-- d5 = 0.09465 m -->
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/>
    <child link="wrist_2_link"/>
    <origin xyz="0 -0.09465 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28.0" velocity="3.141592653589793"/>
  </joint>

  <link name="wrist_2_link">
    <inertial>
      <origin xyz="0 0.01634 -0.0018" rpy="0 0 0"/>
      <mass value="1.219"/>
      <inertia ixx="0.0018310395833333333" ixy="0" ixz="0" iyy="0.0018310395833333333" iyz="0" izz="0.0021942"/>
    </inertial>
  </link>

  <!-- d6 = 0.0823 m -->
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/>
    <child link="wrist_3_link"/>
    <origin xyz="0 0.0823 0" rpy="1.5707963267948966 3.141592653589793 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28.0" velocity="3.141592653589793"/>
  </joint>

  <link name="wrist_3_link">
    <inertial>
      <origin xyz="0 0 -0.001159" rpy="0 0 0"/>
      <mass value="0.1879"/>
      <inertia ixx="8.062475833333332e-05" ixy="0" ixz="0" iyy="8.062475833333332e-05" iyz="0" izz="0.0001321171875"/>
    </inertial>
  </link>

  <!-- ROS-Industrial 'flange' and 'tool0' frames (massless) -->
  <joint name="wrist_3-flange" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="flange"/>
    <origin xyz="0 0 0" rpy="0 -1.5707963267948966 -1.5707963267948966"/>
  </joint>

  <link name="flange"/>

  <joint name="flange-tool0" type="fixed">
    <parent link="flange"/>
    <child link="tool0"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 1.5707963267948966"/>
  </joint>

  <link name="tool0"/>
</robot>
