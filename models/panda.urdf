<?xml version="1.0"?>
<!--
  Franka Emika Panda, written for gamp_drake from published figures (no meshes):
  - kinematics: the modified Denavit–Hartenberg parameters of the Franka datasheet
    (a, d, alpha per joint; flange d = 0.107), as joint origins (xyz, rpy);
  - inertials: the franka_ros / franka_description values identified by Gaz et al. (RA-L 2019),
    link0–link7, and the hand (0.73 kg);
  - limits: datasheet joint position, velocity (2.175 rad/s joints 1–4, 2.61 rad/s 5–7) and torque
    (87 N·m joints 1–4, 12 N·m 5–7) limits;
  - geometry: capsules and cylinders approximating each link; a pen tool on the hand with a
    sphere tip (frame pen_tip at the sphere's centre, 0.16 m from the flange along its z).
-->
<robot name="panda" xmlns:drake="http://drake.mit.edu">
  <link name="panda_link0">
    <inertial>
      <origin xyz="-0.041018 -0.00014 0.049974" rpy="0 0 0"/>
      <mass value="0.629769"/>
      <inertia ixx="0.00315" ixy="8.2904e-07" ixz="0.00015" iyy="0.00388" iyz="8.2299e-06" izz="0.004285"/>
    </inertial>
    <visual><origin xyz="0 0 0.07"/><geometry><cylinder radius="0.09" length="0.14"/></geometry>
      <material name="white"><color rgba="0.92 0.92 0.92 1"/></material></visual>
    <collision><origin xyz="0 0 0.07"/><geometry><cylinder radius="0.09" length="0.14"/></geometry></collision>
  </link>
  <joint name="panda_joint1" type="revolute">
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <parent link="panda_link0"/><child link="panda_link1"/><axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.175" effort="87"/>
  </joint>
  <link name="panda_link1">
    <inertial>
      <origin xyz="0.003875 0.002081 -0.04762" rpy="0 0 0"/>
      <mass value="4.970684"/>
      <inertia ixx="0.70337" ixy="-0.000139" ixz="0.006772" iyy="0.70661" iyz="0.019169" izz="0.009117"/>
    </inertial>
    <visual><origin xyz="0 0 -0.1"/><geometry><capsule radius="0.06" length="0.12"/></geometry>
      <material name="white"/></visual>
    <collision><origin xyz="0 0 -0.1"/><geometry><capsule radius="0.06" length="0.12"/></geometry></collision>
  </link>
  <joint name="panda_joint2" type="revolute">
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <parent link="panda_link1"/><child link="panda_link2"/><axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" velocity="2.175" effort="87"/>
  </joint>
  <link name="panda_link2">
    <inertial>
      <origin xyz="-0.003141 -0.02872 0.003495" rpy="0 0 0"/>
      <mass value="0.646926"/>
      <inertia ixx="0.007962" ixy="-0.003925" ixz="0.010254" iyy="0.02811" iyz="0.000704" izz="0.025995"/>
    </inertial>
    <visual><origin xyz="0 -0.1 0" rpy="1.5707963267948966 0 0"/><geometry><capsule radius="0.06" length="0.12"/></geometry>
      <material name="white"/></visual>
    <collision><origin xyz="0 -0.1 0" rpy="1.5707963267948966 0 0"/><geometry><capsule radius="0.06" length="0.12"/></geometry></collision>
  </link>
  <joint name="panda_joint3" type="revolute">
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link2"/><child link="panda_link3"/><axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.175" effort="87"/>
  </joint>
  <link name="panda_link3">
    <inertial>
      <origin xyz="0.027518 0.039252 -0.066502" rpy="0 0 0"/>
      <mass value="3.228604"/>
      <inertia ixx="0.037242" ixy="-0.004761" ixz="-0.011396" iyy="0.036155" iyz="-0.012805" izz="0.01083"/>
    </inertial>
    <visual><origin xyz="0 0 -0.08"/><geometry><capsule radius="0.055" length="0.1"/></geometry>
      <material name="white"/></visual>
    <collision><origin xyz="0 0 -0.08"/><geometry><capsule radius="0.055" length="0.1"/></geometry></collision>
  </link>
  <joint name="panda_joint4" type="revolute">
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link3"/><child link="panda_link4"/><axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" velocity="2.175" effort="87"/>
  </joint>
  <link name="panda_link4">
    <inertial>
      <origin xyz="-0.05317 0.104419 0.027454" rpy="0 0 0"/>
      <mass value="3.587895"/>
      <inertia ixx="0.025853" ixy="0.007796" ixz="-0.001332" iyy="0.019552" iyz="0.008641" izz="0.028323"/>
    </inertial>
    <visual><origin xyz="-0.0825 0.12 0" rpy="1.5707963267948966 0 0"/><geometry><capsule radius="0.055" length="0.14"/></geometry>
      <material name="white"/></visual>
    <collision><origin xyz="-0.0825 0.12 0" rpy="1.5707963267948966 0 0"/><geometry><capsule radius="0.055" length="0.14"/></geometry></collision>
  </link>
  <joint name="panda_joint5" type="revolute">
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <parent link="panda_link4"/><child link="panda_link5"/><axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.61" effort="12"/>
  </joint>
  <link name="panda_link5">
    <inertial>
      <origin xyz="-0.011953 0.041065 -0.038437" rpy="0 0 0"/>
      <mass value="1.225946"/>
      <inertia ixx="0.035549" ixy="-0.002117" ixz="-0.004037" iyy="0.029474" iyz="0.000229" izz="0.008627"/>
    </inertial>
    <visual><origin xyz="0 0.04 -0.12"/><geometry><capsule radius="0.05" length="0.12"/></geometry>
      <material name="white"/></visual>
    <collision><origin xyz="0 0.04 -0.12"/><geometry><capsule radius="0.05" length="0.12"/></geometry></collision>
  </link>
  <joint name="panda_joint6" type="revolute">
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link5"/><child link="panda_link6"/><axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" velocity="2.61" effort="12"/>
  </joint>
  <link name="panda_link6">
    <inertial>
      <origin xyz="0.060149 -0.014117 -0.010517" rpy="0 0 0"/>
      <mass value="1.666555"/>
      <inertia ixx="0.001964" ixy="0.000109" ixz="-0.001158" iyy="0.004354" iyz="0.000341" izz="0.005433"/>
    </inertial>
    <visual><origin xyz="0.044 0 0" rpy="0 1.5707963267948966 0"/><geometry><cylinder radius="0.045" length="0.1"/></geometry>
      <material name="white"/></visual>
    <collision><origin xyz="0.044 0 0" rpy="0 1.5707963267948966 0"/><geometry><cylinder radius="0.045" length="0.1"/></geometry></collision>
  </link>
  <joint name="panda_joint7" type="revolute">
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link6"/><child link="panda_link7"/><axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.61" effort="12"/>
  </joint>
  <link name="panda_link7">
    <inertial>
      <origin xyz="0.010517 -0.004252 0.061597" rpy="0 0 0"/>
      <mass value="0.735522"/>
      <inertia ixx="0.012516" ixy="-0.000428" ixz="-0.001196" iyy="0.010027" iyz="-0.000741" izz="0.004815"/>
    </inertial>
    <visual><origin xyz="0 0 0.05"/><geometry><cylinder radius="0.045" length="0.1"/></geometry>
      <material name="dark"><color rgba="0.25 0.25 0.28 1"/></material></visual>
    <collision><origin xyz="0 0 0.05"/><geometry><cylinder radius="0.045" length="0.1"/></geometry></collision>
  </link>
  <joint name="panda_joint8" type="fixed">
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
    <parent link="panda_link7"/><child link="panda_link8"/>
  </joint>
  <link name="panda_link8"/>
  <joint name="panda_hand_joint" type="fixed">
    <origin xyz="0 0 0" rpy="0 0 -0.7853981633974483"/>
    <parent link="panda_link8"/><child link="panda_hand"/>
  </joint>
  <link name="panda_hand">
    <inertial>
      <origin xyz="-0.01 0 0.03" rpy="0 0 0"/>
      <mass value="0.73"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.0025" iyz="0" izz="0.0017"/>
    </inertial>
    <visual><origin xyz="0 0 0.03"/><geometry><box size="0.06 0.2 0.06"/></geometry>
      <material name="white"/></visual>
    <collision><origin xyz="0 0 0.03"/><geometry><box size="0.06 0.2 0.06"/></geometry></collision>
  </link>
  <joint name="pen_joint" type="fixed">
    <origin xyz="0 0 0.06" rpy="0 0 0"/>
    <parent link="panda_hand"/><child link="pen"/>
  </joint>
  <link name="pen">
    <!-- A 20 g pen: cylinder of radius 6 mm and length 0.1 m, tip sphere of radius 5 mm. -->
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="0.02"/>
      <inertia ixx="1.685e-05" ixy="0" ixz="0" iyy="1.685e-05" iyz="0" izz="3.6e-07"/>
    </inertial>
    <visual><origin xyz="0 0 0.05"/><geometry><cylinder radius="0.006" length="0.1"/></geometry>
      <material name="blue"><color rgba="0.1 0.2 0.8 1"/></material></visual>
    <visual><origin xyz="0 0 0.1"/><geometry><sphere radius="0.005"/></geometry>
      <material name="black"><color rgba="0.05 0.05 0.05 1"/></material></visual>
    <collision name="pen_tip_collision"><origin xyz="0 0 0.1"/><geometry><sphere radius="0.005"/></geometry>
      <drake:proximity_properties>
        <drake:compliant_hydroelastic/>
        <drake:hydroelastic_modulus value="5e6"/>
        <drake:mesh_resolution_hint value="0.002"/>
        <drake:mu_dynamic value="0.3"/>
        <drake:mu_static value="0.4"/>
      </drake:proximity_properties>
    </collision>
  </link>
</robot>
