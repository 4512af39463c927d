# Baseline PID with gravity compensation, for side-by-side runs (fjm_controller.pid).
/**:
  ros__parameters:
    pid:
      kp: 60.0            # V/rad
      ki: 40.0            # V/(rad*s)
      kd: 6.0             # V/(rad/s)
      integral_limit: 2.0 # rad*s, anti-windup bound of the error integral
