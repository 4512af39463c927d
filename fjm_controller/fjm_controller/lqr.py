"""Baseline: discrete LQR with integral action on the linearised model (no rclpy).

Same interface and output as :class:`fjm_controller.synergetic.SynergeticLaw`, so it runs
through :class:`fjm_controller.loop.ControlLoop` (``controller='lqr'``) with the same
observer and reference shaper. Quanser's rotary flexible joint lab, the product a user would
buy instead, ships this kind of controller.

Design (:func:`design_gain`): eq. (7) with the motor line of eq. (6) (J, departure 1)
linearised at the link angle 0 (the gravity stiffness mgl is added to the link's spring),
augmented with the integral of the link error, discretised with a zero-order hold over the
control period, and ``control.dlqr`` (python-control) with ``Q = diag(q_link, q_link_velocity,
q_motor, q_motor_velocity, q_integral)`` and ``R = r``.

Law: the reference state follows from the flatness of eq. (7),
``x3_ref = x_sp + (I x_sp'' + mgl sin x_sp)/k`` and its derivative, and

``u = u_ff(x_sp) - K [x1 - x_sp, x2 - x_sp', x3 - x3_ref, x4 - x3_ref', int(x1 - x_sp) dt]``

with ``u_ff`` the flat feed-forward voltage without disturbance
(:func:`fjm_controller.shaper.feedforward_voltage`, d = 0): the integral takes the input
disturbance. The integral is frozen while u saturates in the direction it would push
(no wind-up) and bounded by ``integral_limit`` (rad*s). The disturbance the integral
holds, ``N K_z z`` (N*m), is reported as ``d_hat``.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from fjm_description.config import LqrConfig, PlantConfig
from fjm_description.xp import SCALAR

from .shaper import feedforward_voltage
from .synergetic import LawOutput


def linearised_model(plant: PlantConfig) -> tuple:
    """(A, B) of eq. (7) at x1 = 0 with the integral of x1 as a fifth state (SI units)."""
    p = plant
    a = np.array([[0.0, 1.0, 0.0, 0.0, 0.0],
                  [-(p.k + p.mgl) / p.I, 0.0, p.k / p.I, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 1.0, 0.0],
                  [p.k / p.J, 0.0, -p.k / p.J, 0.0, 0.0],
                  [1.0, 0.0, 0.0, 0.0, 0.0]])
    b = np.array([[0.0], [0.0], [0.0], [p.N / p.J], [0.0]])
    return a, b


def design_gain(plant: PlantConfig, cfg: LqrConfig, period: float) -> np.ndarray:
    """State-feedback gain K (1 x 5, V per unit of each state) of the discrete LQR, ``control.dlqr``."""
    import control   # python-control: the ZOH discretisation and the discrete Riccati equation
    a, b = linearised_model(plant)
    sys_d = control.c2d(control.ss(a, b, np.eye(5), np.zeros((5, 1))), period, method='zoh')
    q = np.diag([cfg.q_link, cfg.q_link_velocity, cfg.q_motor, cfg.q_motor_velocity, cfg.q_integral])
    gain, _, _ = control.dlqr(sys_d.A, sys_d.B, q, np.array([[cfg.r]]))
    return np.asarray(gain, float).reshape(5)


class LqrController:
    """Discrete LQR with integral action and flat feed-forward; see the module docstring."""

    def __init__(self, plant: PlantConfig, cfg: LqrConfig, period: float = 0.0025):
        self.plant = plant
        self.set_gains(cfg, period)
        self.reset()

    def set_gains(self, cfg: LqrConfig, period: float | None = None, plant: PlantConfig | None = None) -> None:
        """New weights (and model or period): the gain is designed again; the integral is kept."""
        if plant is not None:
            self.plant = plant
        if period is not None:
            self.period = period
        self.cfg = cfg
        self._gain = None

    @property
    def gain(self) -> np.ndarray:
        """K of ``u = u_ff - K [dx1, dx2, dx3, dx4, z]``, designed at first use.

        Lazily: importing python-control costs about a second of CPU, which a loop that never
        runs the LQR (every other controller) should not pay.
        """
        if self._gain is None:
            self._gain = design_gain(self.plant, self.cfg, self.period)
        return self._gain

    def reset(self) -> None:
        """Zero the error integral."""
        self.integral = 0.0

    def voltage(self, x, ref, dt, integral, xp=SCALAR) -> tuple:
        """Evaluate the law of the module docstring for floats or arrays over trials, without side effects.

        The one implementation: :meth:`update` calls it with floats, :mod:`fjm_controller.batch`
        with arrays. ``x`` is (x1, x2, x3, x4) in rad, rad/s, rad, rad/s, ``ref`` is x_sp and
        its four derivatives, ``integral`` the link-error integral before the tick (rad*s).

        Returns
        -------
        u (V, clamped), u_unsat (V), the integral after the tick (rad*s)
        """
        p = self.plant
        r, r1, r2, r3, r4 = ref
        # reference state from the flatness of eq. (7)
        x3r = r + (p.I * r2 + p.mgl * xp.sin(r)) / p.k
        x4r = r1 + (p.I * r3 + p.mgl * xp.cos(r) * r1) / p.k
        e1 = x[0] - r
        k1, k2, k3, k4, kz = self.gain
        u_unsat = (feedforward_voltage(p, r, r1, r2, r4)
                   - (k1 * e1 + k2 * (x[1] - r1) + k3 * (x[2] - x3r) + k4 * (x[3] - x4r) + kz * integral))
        umax = p.u_max
        u = xp.clip(u_unsat, -umax, umax)
        # conditional integration: frozen while saturated in the direction the integral pushes
        push = -kz * e1
        hold = ((u_unsat > umax) & (push > 0)) | ((u_unsat < -umax) & (push < 0))
        lim = self.cfg.integral_limit
        integral = xp.where(hold, integral, xp.clip(integral + e1 * dt, -lim, lim))
        return u, u_unsat, integral

    def update(self, x: Sequence[float], ref: Sequence[float], dt: float) -> LawOutput:
        """Voltage for state ``x`` (rad, rad/s, rad, rad/s) and reference ``ref`` (x_sp ... x_sp'''')."""
        vals = (*x, *ref, dt)
        if len(vals) != 10 or not all(math.isfinite(v) for v in vals):
            return LawOutput(0.0, 0.0, False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 'nan_measurement')
        p = self.plant
        u, u_unsat, self.integral = self.voltage(x, ref, dt, self.integral)
        d_hold = p.N * self.gain[4] * self.integral      # the input disturbance the integral cancels, N*m
        return LawOutput(u, u_unsat, abs(u_unsat) > p.u_max, 0.0, 0.0, 0.0, 0.0, 0.0, d_hold)
