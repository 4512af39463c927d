<?xml version="1.0"?>
<!-- Flexible-joint manipulator of the paper. Both joints are children of the base, so the
     JointState positions are the paper's absolute angles: motor_joint = q2 = x3 (gear output,
     motor side of the elastic joint), link_joint = q1 = x1 (link, measured from the downward
     vertical: gravity torque m g l sin(q1)). The elastic coupling k (q1 - q2) is not a URDF
     element; it lives in config/plant.yaml.
     Limits (the one source: fjm_description.limits reads them for the controller and the sim):
     <limit> lower/upper are the mechanical end stops (the sim models them), velocity the
     over-speed limit; <safety_controller> soft limits bound every reference the controller
     follows. The controller latches a `limit` fault beyond the soft limits plus its
     `limits.position_margin` (0.2 rad), still short of the stops, or over the velocity. -->
<robot name="fjm">
  <link name="base_link"/>

  <link name="motor_rotor">
    <inertial>
      <origin xyz="0 0 0"/>
      <mass value="1.0"/>
      <!-- J = 1 kg m^2 reflected to the gear output (plant.yaml) -->
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="1.0"/>
    </inertial>
    <visual>
      <geometry><cylinder radius="0.03" length="0.02"/></geometry>
    </visual>
  </link>

  <link name="link">
    <inertial>
      <!-- centre of mass at l = 0.35 m, m = 0.25 kg, I = 0.2 kg m^2 about the joint -->
      <origin xyz="0 -0.35 0"/>
      <mass value="0.25"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.169375"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.2 0"/>
      <geometry><box size="0.02 0.4 0.01"/></geometry>
    </visual>
  </link>

  <joint name="motor_joint" type="revolute">
    <parent link="base_link"/>
    <child link="motor_rotor"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.2832" upper="6.2832" effort="360" velocity="30"/>
    <safety_controller soft_lower_limit="-5.9" soft_upper_limit="5.9" k_position="0" k_velocity="0"/>
  </joint>

  <joint name="link_joint" type="revolute">
    <parent link="base_link"/>
    <child link="link"/>
    <origin xyz="0 0 0.03" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.2832" upper="6.2832" effort="360" velocity="30"/>
    <safety_controller soft_lower_limit="-5.9" soft_upper_limit="5.9" k_position="0" k_velocity="0"/>
  </joint>
</robot>
