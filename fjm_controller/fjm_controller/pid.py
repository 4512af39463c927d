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

Written once against an array namespace (:mod:`fjm_description.xp`):
:meth:`PidController.voltage` runs on floats for the live tick and on arrays
over trials in :mod:`fjm_controller.batch`.
"""

from __future__ import annotations

import math
from typing import Sequence

from fjm_description.config import PidConfig, PlantConfig
from fjm_description.xp import SCALAR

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
        u, u_unsat, self.integral = self.voltage(x, ref, dt, self.integral)
        return LawOutput(u, u_unsat, abs(u_unsat) > self.plant.u_max, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def voltage(self, x, ref, dt, integral, xp=SCALAR) -> tuple:
        """Evaluate the law of the module docstring for floats or arrays over trials, without side effects.

        The one implementation: :meth:`update` calls it with floats, :mod:`fjm_controller.batch`
        with arrays. ``integral`` is the error integral before the tick (rad*s).

        Returns
        -------
        u (V, clamped), u_unsat (V), the integral after the tick (rad*s)
        """
        p, g = self.plant, self.gains
        r = ref[0]
        gravity = p.mgl * xp.sin(r)
        e = r - x[0]
        q_d = r + gravity / p.k
        u_unsat = (gravity / p.N + g.kp * (q_d - x[2]) + g.kd * (ref[1] - x[3])
                   + g.kl * (ref[1] - x[1]) + g.ki * integral)
        umax = p.u_max
        u = xp.clip(u_unsat, -umax, umax)
        # conditional integration: frozen while u saturates in the direction the error pushes it
        hold = ((u_unsat > umax) & (e > 0.0)) | ((u_unsat < -umax) & (e < 0.0))
        lim = g.integral_limit
        integral = xp.where(hold, integral, xp.clip(integral + e * dt, -lim, lim))
        return u, u_unsat, integral
