# A raw setpoint step of pi rad from rest (0 -> pi, the link upright), under the
# 12 V limit, d = 50 N*m. With the printed gains and no shaper the loop diverges
# (paper-notes.md); the reference shaper keeps it bounded. Compare:
#   fjm-experiment raw-pi-step            (shaper on: converges)
#   fjm-experiment raw-pi-step --no-shaper
name: raw-pi-step
description: "Raw step 0 -> pi at 0 s under |u| <= 12 V, d = 50 N*m"
duration: 5.0
trajectory:
  kind: steps
  steps: [[0, "pi"]]
  initial: 0.0
disturbance: 50.0
initial_state: [0.0, 0.0, 0.0, 0.0]
