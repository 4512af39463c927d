"""Adaptive finite-time synergetic control law of the paper (no rclpy).

Macro-variables (manifolds), innermost first, for the state
``x = (x1, x2, x3, x4)`` (rad, rad/s, rad, rad/s) and the reference
``x_sp`` with its derivatives:

* ``psi3 = x2 - K (x1 - x_sp)``, eq. (16) (printed manifold; the option
  ``manifold='tracking'`` uses ``(x2 - x_sp') - K (x1 - x_sp)``),
  driven by ``T3 psi3' + psi3 = 0``, eq. (15);
* ``psi2 = x3 - phi2``, ``T2 psi2' + psi2 = 0``, eq. (14), with the virtual
  motor angle ``phi2`` of eq. (18);
* ``psi1 = x4 - phi1``, eq. (9), with the virtual motor velocity ``phi1`` of
  eq. (17), driven in finite time by eq. (10):
  ``psi1' + c1 sgn(psi1)|psi1|^(2 beta - 1) + k1 psi1 = 0``.

The voltage is eq. (21) (eq. (12) without adaptation), and ``d_hat``
follows the adaptation law derived from eq. (23).

Departures from the print (measured in tests/, listed in
docs/paper-departures.md):

1. eq. (18): the gravity term is ``(mgl/k) sin x1``, not ``(mgl/I) sin x1``
   (solving ``T3 psi3' + psi3 = 0`` for x3 gives k in the denominator).
2. eq. (12)/(21) use the motor line ``x4' = (k(x1-x3) + N u + d)/J`` of
   eq. (6) (the print of eq. (7) has I).
3. eq. (25): the Lyapunov derivative cancels its cross term for
   ``d_hat' = psi1 / (gamma J)`` ('derived', default); the printed
   ``d_hat' = gamma psi1`` is kept as ``adaptation='printed'``.
4. The sums in (12), (17), (21) include the reference: phi2 depends on
   x_sp and x_sp', so phi1 needs x_sp'' and u needs x_sp''' (and x_sp''''
   with the tracking manifold).

The equations are written once, against an array namespace
(:mod:`fjm_description.xp`): :meth:`SynergeticLaw.update` (the live tick)
runs :meth:`SynergeticLaw.voltage` on floats, :mod:`fjm_controller.batch`
runs the same method on arrays over trials.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

from fjm_description.config import PlantConfig, SynergeticConfig
from fjm_description.xp import SCALAR


class LawOutput(NamedTuple):
    """One evaluation of the law. Voltages in V, d_hat in N*m, psi/phi in the units of their state."""

    u: float            # applied command, clamped to +-u_max (0 on fault), V
    u_unsat: float      # eq. (21) before saturation, V
    saturated: bool
    psi1: float         # rad/s
    psi2: float         # rad
    psi3: float         # rad/s
    phi1: float         # rad/s, virtual motor velocity, eq. (17)
    phi2: float         # rad, virtual motor angle, eq. (18)
    d_hat: float        # N*m, disturbance estimate after this tick's adaptation
    fault: str = ''     # '' when OK, else why u was forced to 0 V


class SynergeticLaw:
    """Adaptive finite-time synergetic law, eqs. (9)-(25).

    Parameters
    ----------
    plant : model parameters used by the law (m, k, J, I, g, l, N, u_max)
    gains : gains K, T2, T3, c1, beta, k1, gamma and the options ``manifold``
        ('printed' | 'tracking'), ``adaptation`` ('derived' | 'printed' |
        'off') and ``d_max`` (N*m, bound of ``|d_hat|``, Assumption 1)
    """

    def __init__(self, plant: PlantConfig, gains: SynergeticConfig):
        self.set_gains(gains, plant)
        self.reset()

    def set_gains(self, gains: SynergeticConfig, plant: PlantConfig | None = None) -> None:
        """Apply new gains (and optionally model parameters) between ticks; d_hat is kept.

        Sets the gravity gain of eq. (18), ``mgl/k`` (rad/rad; the print has ``mgl/I``,
        departure 1), and the rate of the adaptation law, eq. (25), in N*m per (rad/s) per s:
        ``1/(gamma J)`` as derived from the Lyapunov function (default), ``gamma`` as printed,
        or 0 (the non-adaptive law (12)).
        """
        if plant is not None:
            self.plant = plant
        p = self.plant
        self.gains = gains
        self._a = p.k / p.I            # 1/s^2
        self._b = p.mgl / p.I          # 1/s^2
        #: gravity gain of eq. (18), rad/rad: mgl/k as derived (the print has mgl/I)
        self.phi2_gravity_gain = p.mgl / p.k
        self._sigma = 1.0 if gains.manifold == 'tracking' else 0.0
        if gains.adaptation == 'derived':
            self._rate = 1.0 / (gains.gamma * p.J)
        elif gains.adaptation == 'printed':
            self._rate = gains.gamma
        else:
            self._rate = 0.0

    def reset(self) -> None:
        """Forget the disturbance estimate (d_hat = 0)."""
        self.d_hat = 0.0

    def virtual_controls(self, x: Sequence[float], ref: Sequence[float], xp=SCALAR) -> tuple:
        """Manifolds and virtual controls: ``(psi1, psi2, psi3, phi1, phi2, phi1_dot)``.

        Implements eqs. (16), (18), (17), (9) and the total derivative of
        phi1 used by eq. (12)/(21). The sums ``sum_i dphi/dx_i dx_i/dt`` of
        (12) and (17) are written in closed form by the chain rule along
        the model ``x1' = x2, x2' = f2(x1, x3), x3' = x4``, with the
        reference terms added (departure 4). Eq. (18) uses the gravity term
        ``(mgl/k) sin x1`` (departure 1); ``manifold='tracking'`` replaces
        eq. (16) by ``(x2 - x_sp') - K (x1 - x_sp)`` (not in the paper).

        Parameters
        ----------
        x : (x1, x2, x3, x4): rad, rad/s, rad, rad/s (floats, or arrays over trials)
        ref : (x_sp, x_sp', x_sp'', x_sp''', x_sp''''): rad, rad/s, ... rad/s^4
        xp : array namespace of ``x`` and ``ref`` (:mod:`fjm_description.xp`)

        Returns
        -------
        psi1 (rad/s), psi2 (rad), psi3 (rad/s), phi1 (rad/s), phi2 (rad), phi1_dot (rad/s^2)
        """
        x1, x2, x3, x4 = x
        r, r1, r2, r3, r4 = ref
        g = self.gains
        K, iT2, iT3, s = g.K, 1.0 / g.T2, 1.0 / g.T3, self._sigma
        a, b = self._a, self._b
        sin1, cos1 = xp.sin(x1), xp.cos(x1)
        # link acceleration and its derivative along the model, eq. (7)
        f2 = a * (x3 - x1) - b * sin1
        f2d = a * (x4 - x2) - b * cos1 * x2
        # eq. (16) and its derivatives
        psi3 = x2 - s * r1 - K * (x1 - r)
        psi3d = f2 - s * r2 - K * (x2 - r1)
        psi3dd = f2d - s * r3 - K * (f2 - r2)
        # desired link acceleration from eq. (15): x2' = v
        v = s * r2 + K * (x2 - r1) - iT3 * psi3
        vd = s * r3 + K * (f2 - r2) - iT3 * psi3d
        vdd = s * r4 + K * (f2d - r3) - iT3 * psi3dd
        # eq. (18) (corrected gravity term) and its derivatives
        ba = self.phi2_gravity_gain
        phi2 = x1 + ba * sin1 + v / a
        phi2d = x2 + ba * cos1 * x2 + vd / a
        phi2dd = f2 + ba * (cos1 * f2 - sin1 * x2 * x2) + vdd / a
        # eq. (14) -> eq. (17)
        psi2 = x3 - phi2
        phi1 = phi2d - iT2 * psi2
        phi1d = phi2dd - iT2 * (x4 - phi2d)
        psi1 = x4 - phi1
        return psi1, psi2, psi3, phi1, phi2, phi1d

    def update(self, x: Sequence[float], ref: Sequence[float], dt: float) -> LawOutput:
        """Voltage of eq. (21) for state ``x`` and reference ``ref``; adapts d_hat over ``dt`` s.

        Never raises and never returns NaN: a non-finite input gives 0 V and
        ``fault`` set; d_hat is then left as it was.

        ``psi1`` is driven by the reaching law eq. (10); d_hat follows eq. (25). Departures:
        the motor line uses J (eq. (6); the print of (7) has I), the adaptation rate is
        ``1/(gamma J)`` (see :meth:`set_gains`), and three things the paper has not: u is
        clamped to +-u_max, d_hat is not integrated while u saturates in the direction the
        update would push it (conditional integration, no wind-up), and |d_hat| <= d_max
        (Assumption 1).

        Parameters
        ----------
        x : (x1, x2, x3, x4): rad, rad/s, rad, rad/s (measured or estimated)
        ref : (x_sp, x_sp', x_sp'', x_sp''', x_sp''''), rad ... rad/s^4
        dt : s, time until the next update (used by the adaptation)
        """
        try:
            vals = (*x, *ref, dt)
            if len(vals) != 10 or not all(math.isfinite(v) for v in vals):
                return self._fault('nan_measurement' if not all(map(math.isfinite, x)) else
                                   'nan_reference' if not all(map(math.isfinite, ref)) else 'bad_dt')
            u, u_unsat, psi1, psi2, psi3, phi1, phi2, d_hat = self.voltage(
                x, ref, dt if dt > 0.0 else 0.0, self.d_hat)
        except (TypeError, ValueError, OverflowError):
            return self._fault('nan_measurement')
        if not math.isfinite(u_unsat):
            return self._fault('nan_output')
        self.d_hat = d_hat
        return LawOutput(u, u_unsat, abs(u_unsat) > self.plant.u_max, psi1, psi2, psi3, phi1, phi2, d_hat)

    def voltage(self, x, ref, dt, d_hat, xp=SCALAR) -> tuple:
        """Eqs. (10), (21) and the adaptation for floats or arrays over trials, without side effects.

        The one implementation of the law: :meth:`update` calls it with floats, the batch
        (:mod:`fjm_controller.batch`) with arrays (``d_hat`` and ``dt`` may be arrays over trials).

        Parameters
        ----------
        x : (x1, x2, x3, x4): rad, rad/s, rad, rad/s
        ref : (x_sp and its four derivatives), rad ... rad/s^4
        dt : s of adaptation (>= 0)
        d_hat : N*m, the estimate before this tick
        xp : array namespace (:mod:`fjm_description.xp`)

        Returns
        -------
        u (V, clamped), u_unsat (V), psi1, psi2, psi3, phi1, phi2, d_hat after the tick (N*m)
        """
        psi1, psi2, psi3, phi1, phi2, phi1d = self.virtual_controls(x, ref, xp)
        p, g = self.plant, self.gains
        x1, _, x3, _ = x
        # eq. (10): finite-time reaching law of psi1
        reach = g.c1 * xp.copysign(abs(psi1) ** (2.0 * g.beta - 1.0), psi1) + g.k1 * psi1
        # eq. (21) (eq. (12) when d_hat = 0)
        u_unsat = (p.J * (phi1d - reach) - p.k * (x1 - x3) - d_hat) / p.N
        umax = p.u_max
        u = xp.clip(u_unsat, -umax, umax)
        # adaptation (derived from eq. (23)); conditional integration: no wind-up
        # while the voltage saturates in the direction the update would push it
        if self._rate:
            dd = self._rate * psi1 * dt
            hold = ((u_unsat > umax) & (dd < 0.0)) | ((u_unsat < -umax) & (dd > 0.0))
            d_hat = xp.where(hold, d_hat, xp.clip(d_hat + dd, -g.d_max, g.d_max))
        return u, u_unsat, psi1, psi2, psi3, phi1, phi2, d_hat

    def _fault(self, why: str) -> LawOutput:
        return LawOutput(0.0, 0.0, False, 0.0, 0.0, 0.0, 0.0, 0.0, self.d_hat, why)
