# Disturbance rejection and adaptation: hold x_sp = pi/2 (reached by a step at
# 0 s with no disturbance), then the input disturbance steps from 0 to 50 N*m at
# 3 s. d_hat should follow d and x1 return to pi/2.
name: disturbance-step
description: "Step 0 -> pi/2 at 0 s, d steps 0 -> 50 N*m at 3 s"
duration: 6.0
trajectory:
  kind: steps
  steps: [[0, "pi/2"]]
  initial: 0.0
disturbance: {kind: step, time: 3.0, before: 0.0, after: 50.0}   # N*m
initial_state: [0.0, 0.0, 0.0, 0.0]
