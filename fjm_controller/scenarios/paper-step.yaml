# The paper's case 1 (section 3.1, Fig. 3, Table 1): from rest at the origin,
# x_sp = pi/2 for 0-5 s, then -pi/2 for 5-10 s, raw steps; input disturbance d = 50 N*m.
# `fjm-experiment paper-step` runs this file.
name: paper-step
description: "Case 1: raw steps 0 -> pi/2 at 0 s, -> -pi/2 at 5 s, d = 50 N*m"
duration: 10.0
trajectory:
  kind: steps
  steps: [[0, "pi/2"], [5, "-pi/2"]]   # [t (s), x_sp (rad)]
  initial: 0.0
disturbance: 50.0                      # N*m, constant
initial_state: [0.0, 0.0, 0.0, 0.0]    # x1, x2, x3, x4 (rad, rad/s, rad, rad/s)
