"""The flexible-joint manipulator plant, eq. (6)/(7) of the paper (no rclpy).

State ``x = (x1, x2, x3, x4) = (q1, q1', q2, q2')``: link angle (rad), link
velocity (rad/s), motor-side angle at the gear output (rad), its velocity
(rad/s). Input: motor voltage ``u`` (V), torque ``tau = N u`` (N*m), plus the
input disturbance ``d`` (N*m) and an optional motor friction torque.

Each equation is written once against an array namespace ``xp``
(:mod:`fjm_description.xp`): :func:`dynamics` and :class:`Plant` pass plain
floats, :mod:`fjm_controller.batch` passes NumPy arrays over trials (and
per-trial parameters, e.g. a :class:`PlantArrays`) to the same
:func:`derivatives`, :func:`friction_torque` and :func:`rk4_step`.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple, Optional, Sequence

from fjm_description.config import PlantConfig
from fjm_description.xp import SCALAR

State = tuple  # (x1, x2, x3, x4)


def clamp(u: float, limit: float) -> float:
    """Saturate ``u`` to ``[-limit, limit]`` (V); NaN becomes 0 V."""
    if u != u:  # NaN never reaches the motor
        return 0.0
    return -limit if u < -limit else limit if u > limit else u


def dynamics(x: Sequence[float], u: float, d: float, p: PlantConfig, tau_friction: float = 0.0) -> State:
    """Right-hand side of eq. (7), with the motor line as derived from eq. (6).

    ``x1' = x2``, ``x2' = (-k x1 - mgl sin x1 + k x3)/I``, ``x3' = x4``,
    ``x4' = (k (x1 - x3) + N u + d - tau_friction)/J``.

    Departs from the print: eq. (7) divides the motor line by ``I``; the
    second line of eq. (6) (``J q2'' - k (q1 - q2) = tau + d``) and the
    control laws (12)/(21), which multiply by ``J``, give ``J``.

    Parameters
    ----------
    x : state (rad, rad/s, rad, rad/s)
    u : motor voltage, V (already saturated by the caller)
    d : input disturbance torque, N*m
    p : plant parameters
    tau_friction : friction torque opposing the motor, N*m

    Returns
    -------
    tuple of the four state derivatives (rad/s, rad/s^2, rad/s, rad/s^2)
    """
    return derivatives(SCALAR, x, u, d, p, tau_friction)


def derivatives(xp, x: Sequence, u, d, p, tau_friction=0.0, play=None) -> State:
    """Eq. (7) (motor line with J, see :func:`dynamics`) for floats or arrays over trials.

    Parameters
    ----------
    xp : array namespace (:data:`fjm_description.xp.SCALAR` or ``NUMPY``)
    x : (x1, x2, x3, x4), rad, rad/s, rad, rad/s: floats or arrays of one shape
    u : V; d : N*m; tau_friction : N*m (floats or arrays)
    p : anything with ``k, mgl, I, J, N`` (a :class:`PlantConfig`, or a :class:`PlantArrays`
        of per-trial values)
    play : None, or half the gear backlash, rad (float or array): the spring transmits
        ``k * (x1 - x3)`` minus a dead band of ``+-play`` (not in the paper, for robustness
        trials; None is the paper's backlash-free gear)

    Returns
    -------
    tuple of the four state derivatives (rad/s, rad/s^2, rad/s, rad/s^2)
    """
    x1, x2, x3, x4 = x
    deflection = x1 - x3
    if play is not None:
        deflection = deflection - xp.clip(deflection, -play, play)
    spring = p.k * deflection
    return (x2,
            (-spring - p.mgl * xp.sin(x1)) / p.I,
            x4,
            (spring + p.N * u + d - tau_friction) / p.J)


class PlantArrays(NamedTuple):
    """Per-trial plant parameters for :func:`derivatives` (arrays over trials, SI units as PlantConfig)."""

    k: Any      # N*m/rad
    mgl: Any    # N*m
    I: Any      # kg*m^2
    J: Any      # kg*m^2
    N: Any      # N*m/V


def friction_torque(xp, x4, coulomb, viscous, v_eps):
    """Motor friction ``coulomb tanh(x4/v_eps) + viscous x4`` (N*m) for floats or arrays (see :class:`Friction`)."""
    return coulomb * xp.tanh(x4 / v_eps) + viscous * x4


def energy(x: Sequence[float], p: PlantConfig) -> float:
    """Mechanical energy of eq. (6), J: kinetic + spring + gravity (zero at the bottom, at rest)."""
    x1, x2, x3, x4 = x
    return (0.5 * p.I * x2 * x2 + 0.5 * p.J * x4 * x4
            + 0.5 * p.k * (x1 - x3) ** 2 + p.mgl * (1.0 - math.cos(x1)))


def rk4_step(f: Callable[[float, Sequence[float]], Sequence[float]], t: float,
             x: Sequence[float], h: float) -> State:
    """One classical Runge-Kutta step of ``x' = f(t, x)`` over ``h`` seconds.

    Works component by component, so ``x`` may hold floats or arrays over trials (and ``h``
    an array of per-trial steps); the batch runs use it as it is.
    """
    k1 = f(t, x)
    k2 = f(t + 0.5 * h, [xi + 0.5 * h * ki for xi, ki in zip(x, k1)])
    k3 = f(t + 0.5 * h, [xi + 0.5 * h * ki for xi, ki in zip(x, k2)])
    k4 = f(t + h, [xi + h * ki for xi, ki in zip(x, k3)])
    return tuple(xi + h / 6.0 * (a + 2.0 * b + 2.0 * c + e)
                 for xi, a, b, c, e in zip(x, k1, k2, k3, k4))


def integrate(f: Callable, t, x: Sequence, dt, substeps: int) -> State:
    """``substeps`` RK4 steps of ``x' = f(t, x)`` over ``dt`` s (floats, or arrays over trials)."""
    h = dt / substeps
    for _ in range(substeps):
        x = rk4_step(f, t, x, h)
        t = t + h
    return x


class Friction:
    """Motor friction: Coulomb ``fc sign(x4)`` plus viscous ``fv x4`` (N*m), smoothed over ``v_eps`` rad/s.

    Not in the paper's model, eq. (7): an option of the sim (off by default) to test the law
    against an unmodelled torque on the motor line.
    """

    def __init__(self, coulomb: float = 0.0, viscous: float = 0.0, v_eps: float = 1e-3):
        if coulomb < 0 or viscous < 0 or v_eps <= 0:
            raise ValueError(f'friction: coulomb={coulomb}, viscous={viscous} must be >= 0, v_eps={v_eps} > 0')
        self.coulomb = coulomb
        self.viscous = viscous
        self.v_eps = v_eps

    def torque(self, x4: float) -> float:
        """Friction torque opposing the motor velocity ``x4`` (rad/s), N*m."""
        return friction_torque(SCALAR, x4, self.coulomb, self.viscous, self.v_eps)


class Plant:
    """The FJM integrated with fixed-step RK4, voltage held over each step.

    Parameters
    ----------
    p : plant parameters (``u_max`` is the saturation applied in :meth:`step`)
    x0 : initial state
    disturbance : callable ``d(t)`` in N*m (see :mod:`fjm_sim.disturbance`); None means 0
    friction : optional :class:`Friction` on the motor
    substeps : RK4 sub-steps per call of :meth:`step`
    """

    def __init__(self, p: PlantConfig, x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
                 disturbance: Optional[Callable[[float], float]] = None,
                 friction: Optional[Friction] = None, substeps: int = 10):
        if substeps < 1:
            raise ValueError(f'substeps = {substeps} must be >= 1')
        self.p = p
        self.disturbance = disturbance
        self.friction = friction
        self.substeps = substeps
        self.reset(x0)

    def reset(self, x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0), t: float = 0.0) -> None:
        """Put the plant in state ``x0`` at time ``t`` (s)."""
        self.x: State = tuple(float(v) for v in x0)
        self.t = float(t)
        self.applied_voltage = 0.0

    def disturbance_at(self, t: float) -> float:
        """Input disturbance d(t), N*m."""
        return self.disturbance(t) if self.disturbance is not None else 0.0

    def _rhs(self, t: float, x: Sequence[float]) -> State:
        fr = self.friction.torque(x[3]) if self.friction is not None else 0.0
        return dynamics(x, self._u, self.disturbance_at(t), self.p, fr)

    def step(self, u: float, dt: float) -> State:
        """Apply ``u`` (V, clamped to +-u_max, NaN -> 0) for ``dt`` seconds; return the new state.

        The clamp is the 12 V supply of the rig, not part of eq. (7); the paper's simulation
        has no limit. Integration: ``substeps`` RK4 steps of ``dt / substeps``.
        """
        self._u = self.applied_voltage = clamp(float(u), self.p.u_max)
        x = integrate(self._rhs, self.t, self.x, dt, self.substeps)
        self.x, self.t = x, self.t + dt
        return x
