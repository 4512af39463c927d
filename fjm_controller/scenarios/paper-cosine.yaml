# The paper's case 2 (section 3.1, Fig. 4): from rest at the origin the link
# tracks x_sp = cos(t) (omega = 1 rad/s); input disturbance d = 50 N*m.
# Two periods (4 pi s). Judged by the tracking error: the time after which
# |x_sp - x1| stays below 0.02 rad (paper: 0.52 s).
name: paper-cosine
description: "Case 2: x_sp = cos t from rest at 0, d = 50 N*m"
duration: "4*pi"
trajectory: {kind: cosine, amplitude: 1.0, omega: 1.0}
disturbance: 50.0
initial_state: [0.0, 0.0, 0.0, 0.0]
tracking: true
