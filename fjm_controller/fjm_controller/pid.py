"""Baseline: PID with gravity compensation (no rclpy).

Same interface and output as :class:`fjm_controller.synergetic.SynergeticLaw`
so that runs can be compared side by side. The classic law for flexible
joints (PD on the motor angle with gravity compensation, Tomei 1991) plus
damping of the link velocity (kl, the elastic mode is barely damped by a
stiff motor) and an integral of the link error for the input disturbance:

``u = (mgl sin x_sp)/N + kp (q_d - x3) + kd (x_sp' - x4) + kl (x_sp' - x2) + ki int(x_sp - x1) dt``

with ``q_d = x_sp + (mgl/k) sin x_sp``, the motor angle that holds the link
at x_sp (link equilibrium ``k (x3 - x1) = mgl sin x1``), and the gravity
voltage of the motor equilibrium ``N u = k (x3 - x1)`` (V). A PD on the
link angle itself, through the elastic joint, is unstable at useful gains.
The integral is frozen while u saturates in its own direction and bounded
by ``integral_limit`` (rad*s).
"""

from __future__ import annotations

import math
from typing import Sequence

from fjm_description.config import PidConfig, PlantConfig

from .synergetic import LawOutput


class PidController:
    """PID with gravity compensation on the link angle; see the module docstring."""

    def __init__(self, plant: PlantConfig, gains: PidConfig):
        self.plant = plant
        self.gains = gains
        self.reset()

    def set_gains(self, gains: PidConfig) -> None:
        """New gains between ticks; the integral is kept."""
        self.gains = gains

    def reset(self) -> None:
        """Zero the error integral."""
        self.integral = 0.0

    def update(self, x: Sequence[float], ref: Sequence[float], dt: float) -> LawOutput:
        """Voltage for state ``x`` (rad, rad/s, rad, rad/s) and reference ``ref`` (rad, rad/s, ...)."""
        vals = (*x, ref[0], ref[1], dt)
        if not all(math.isfinite(v) for v in vals):
            return LawOutput(0.0, 0.0, False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 'nan_measurement')
        p, g = self.plant, self.gains
        r = ref[0]
        gravity = p.mgl * math.sin(r)
        e = r - x[0]
        q_d = r + gravity / p.k
        u_unsat = (gravity / p.N + g.kp * (q_d - x[2]) + g.kd * (ref[1] - x[3])
                   + g.kl * (ref[1] - x[1]) + g.ki * self.integral)
        umax = p.u_max
        saturated = abs(u_unsat) > umax
        u = umax if u_unsat > umax else -umax if u_unsat < -umax else u_unsat
        if not ((u_unsat > umax and e > 0) or (u_unsat < -umax and e < 0)):
            lim = g.integral_limit
            i = self.integral + e * dt
            self.integral = lim if i > lim else -lim if i < -lim else i
        return LawOutput(u, u_unsat, saturated, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
