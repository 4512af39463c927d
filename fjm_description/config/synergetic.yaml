# Gains of the adaptive finite-time synergetic law (paper, section 3.1), and how it is run.
/**:
  ros__parameters:
    control_period: 0.0025   # s, 400 Hz as on the STM32F411 rig
    synergetic:
      K: -90.0       # 1/s, last manifold psi3 = x2 - K (x1 - x_sp); must be < 0
      T2: 0.12       # s, T2 psi2' + psi2 = 0, eq. (14)
      T3: 0.12       # s, T3 psi3' + psi3 = 0, eq. (15)
      c1: 100.0      # finite-time gain of eq. (10)
      beta: 0.9      # exponent of eq. (10), 0.5 < beta < 1
      k1: 100.0      # 1/s, linear gain of eq. (10)
      gamma: 0.01    # adaptation gain of eq. (23)
      # Options (see docs/paper-departures.md):
      manifold: printed        # printed: psi3 = x2 - K e; tracking: psi3 = (x2 - x_sp') - K e
      adaptation: derived      # derived: d_hat' = psi1/(gamma J) (Lyapunov); printed: gamma psi1; off: law (12)
      d_max: 100.0             # N*m, |d_hat| <= d_max (Assumption 1)
    shaper:
      enabled: true            # turn any setpoint into a feasible smooth reference (saturation safety)
      min_duration: 0.5        # s, shortest rest-to-rest move
      max_velocity: 20.0       # rad/s, peak link velocity of a planned move
      max_acceleration: 120.0  # rad/s^2, peak link acceleration of a planned move
      mode: fixed              # fixed: duration from the limits above; min-time: shortest move within the voltage
      voltage_margin: 2.0      # V, min-time: feed-forward stays within +-(u_max - voltage_margin) (docs/planner.md)
    estimator:
      kind: kalman             # kalman | levant | difference (docs/estimator.md)
      accel_noise_link: 0.01   # rad/s^2/sqrt(s), unmodelled link acceleration (Kalman process noise)
      accel_noise_motor: 0.01  # rad/s^2/sqrt(s), unmodelled motor acceleration
      disturbance_noise: 0.3   # N*m/sqrt(s), random walk of the observer's disturbance state
      deadzone_link: 0.3       # counts: innovations within this are quantisation, not information
      deadzone_motor: 0.5      # counts
