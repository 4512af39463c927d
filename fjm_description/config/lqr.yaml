# Baseline discrete LQR with integral action on the linearised eq. (7), for side-by-side runs
# (fjm_controller.lqr, controller:=lqr): u = u_ff(x_sp) - K [x1 - x_sp, x2 - x_sp', x3 - x3_ref, x4 - x3_ref', int(x1 - x_sp) dt]
# K from control.dlqr (python-control) with Q = diag(q_*) and R = r, ZOH at control_period.
/**:
  ros__parameters:
    lqr:
      q_link: 40000.0          # 1/rad^2, link angle error
      q_link_velocity: 1.0     # s^2/rad^2, link velocity error
      q_motor: 100.0           # 1/rad^2, motor angle error
      q_motor_velocity: 1.0    # s^2/rad^2, motor velocity error
      q_integral: 400000.0     # 1/(rad*s)^2, integral of the link error (takes the input disturbance)
      r: 0.01                  # 1/V^2, voltage
      integral_limit: 2.0      # rad*s, anti-windup bound of the error integral
