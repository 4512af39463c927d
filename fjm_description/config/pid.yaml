# Baseline PID with gravity compensation, for side-by-side runs (fjm_controller.pid):
# u = (mgl sin x_sp)/N + kp (q_d - x3) + kd (x_sp' - x4) + kl (x_sp' - x2) + ki int(x_sp - x1) dt
# Tuned by Nelder-Mead on case 1 with encoder measurement (scripts/tune_pid.py).
/**:
  ros__parameters:
    pid:
      kp: 106.0           # V/rad, motor angle to its gravity-compensated target q_d
      kd: 8.7             # V*s/rad, motor velocity
      kl: 77.0            # V*s/rad, link velocity (damps the elastic mode)
      ki: 88.0            # V/(rad*s), integral of the link error (takes the input disturbance)
      integral_limit: 2.0 # rad*s, anti-windup bound of the error integral
