# The flexible-joint manipulator of the paper (section 3.1), SI units (REP-103).
# ROS 2 parameter file: loads with `--ros-args --params-file plant.yaml` into any fjm node,
# and with fjm_description.config.load_plant_config() everywhere else.
/**:
  ros__parameters:
    plant:
      m: 0.25          # link mass, kg
      k: 20.0          # joint stiffness, N*m/rad
      J: 1.0           # motor-side inertia, kg*m^2
      I: 0.2           # link inertia, kg*m^2
      g: 9.81          # gravity, m/s^2
      l: 0.35          # distance joint -> link centre of mass, m
      N: 30.0          # torque per volt, N*m/V (tau = N*u)
      u_max: 12.0      # supply voltage limit of the BTS7960 H-bridge, V
    link_encoder:
      # OMRON E6B2-CWZ6C, 1000 P/R read in quadrature -> 4000 counts/rev (paper, section 2.3)
      counts_per_rev: 4000
      direction: 1     # +1 or -1: sign of counts against the positive joint angle
      offset: 0.0      # rad, joint angle when the counter reads 0
    motor_encoder:
      # 385-P16 Hall encoder on the 775 motor shaft: 16 P/R in quadrature = 64 counts per motor turn.
      # Not in the paper: the gear ratio is our documented default, 1:264 (a stock 775 planetary
      # ratio). It is the one consistent with J = 1 kg*m^2 at the output: a 775 rotor of about
      # 1.4e-5 kg*m^2 times 264^2. counts_per_rev is counted at the gear output (q2 = x3): 64*264.
      counts_per_rev: 16896
      gear_ratio: 264.0
      direction: 1
      offset: 0.0
