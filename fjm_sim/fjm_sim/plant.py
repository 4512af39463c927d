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


def integrate(f: Callable, t, x: Sequence, dt, substeps: int, after: Optional[Callable] = None) -> State:
    """``substeps`` RK4 steps of ``x' = f(t, x)`` over ``dt`` s (floats, or arrays over trials).

    ``after(x)``, if given, maps the state after each sub-step (the end stops of :class:`Plant`).
    """
    h = dt / substeps
    for _ in range(substeps):
        x = rk4_step(f, t, x, h)
        if after is not None:
            x = after(x)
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


class EndStops:
    """Mechanical end stops of both joints (not in the paper's model): inelastic impacts.

    A joint that reaches ``lower``/``upper`` (rad) stays there and its velocity into the stop
    becomes ``-restitution`` times itself, so an impact never adds energy (restitution in
    [0, 1]; 0: the stop absorbs the impact). The elastic coupling still acts on both sides.

    Parameters
    ----------
    link, motor : (lower, upper) of q1 = x1 and q2 = x3, rad
    restitution : coefficient of restitution of an impact
    """

    def __init__(self, link: tuple, motor: tuple, restitution: float = 0.0):
        if not (0.0 <= restitution <= 1.0) or link[0] >= link[1] or motor[0] >= motor[1]:
            raise ValueError(f'end stops: link {link}, motor {motor}, restitution {restitution}')
        self.link = (float(link[0]), float(link[1]))
        self.motor = (float(motor[0]), float(motor[1]))
        self.restitution = float(restitution)
        self.impacts = 0

    @classmethod
    def from_limits(cls, limits, restitution: float = 0.0) -> 'EndStops':
        """Stops at the URDF's ``lower``/``upper`` (:class:`fjm_description.limits.JointLimits`)."""
        return cls((limits.link.lower, limits.link.upper), (limits.motor.lower, limits.motor.upper), restitution)

    def _joint(self, q: float, v: float, stops: tuple) -> tuple:
        lo, hi = stops
        if q > hi:
            if v > 0:
                self.impacts += 1
                v = -self.restitution * v
            return hi, v
        if q < lo:
            if v < 0:
                self.impacts += 1
                v = -self.restitution * v
            return lo, v
        return q, v

    def apply(self, x: Sequence[float]) -> State:
        """The state with both joints held inside their stops."""
        x1, x2 = self._joint(x[0], x[1], self.link)
        x3, x4 = self._joint(x[2], x[3], self.motor)
        return (x1, x2, x3, x4)


#: N*m*s/rad at the gear output: the brake of an unpowered geared motor. At 0 V the BTS7960's
#: low-side switches short the motor, whose back-EMF, through the 1:264 gear, brakes the output;
#: J / DRIVE_OFF_DAMPING = 0.1 s (not in the paper's model, whose motor is a pure gain).
DRIVE_OFF_DAMPING = 10.0


class Plant:
    """The FJM integrated with fixed-step RK4, voltage held over each step.

    The input disturbance ``d`` enters with the drive's torque (the paper's d stands for the
    actuator's model errors, section 3.2): while the drive outputs 0 V (an idle or faulted
    controller, a command timeout, a disabled H-bridge) neither ``N u`` nor ``d`` acts, as on
    the rig, where an unpowered motor produces no torque. ``drive_gates_disturbance=False``
    applies d at all times, as the paper's simulation does. At 0 V the shorted motor brakes the
    motor side with ``drive_off_damping`` (N*m*s/rad), so an outage dissipates the drive's energy
    instead of handing it to the link.

    Parameters
    ----------
    p : plant parameters (``u_max`` is the saturation applied in :meth:`step`)
    x0 : initial state
    disturbance : callable ``d(t)`` in N*m (see :mod:`fjm_sim.disturbance`); None means 0
    friction : optional :class:`Friction` on the motor
    substeps : RK4 sub-steps per call of :meth:`step`
    end_stops : optional :class:`EndStops`
    drive_gates_disturbance : d acts only while the applied voltage is not 0 V
    drive_off_damping : N*m*s/rad on the motor side while the applied voltage is 0 V
    overspeed : optional :class:`fjm_sim.coasting.OverspeedCutout`, the drive's over-speed
        protection, asked before every sub-step whether the drive must be off (0 V)
    """

    def __init__(self, p: PlantConfig, x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
                 disturbance: Optional[Callable[[float], float]] = None,
                 friction: Optional[Friction] = None, substeps: int = 10,
                 end_stops: Optional[EndStops] = None, drive_gates_disturbance: bool = True,
                 drive_off_damping: float = DRIVE_OFF_DAMPING, overspeed: Optional[Any] = None):
        if drive_off_damping < 0:
            raise ValueError(f'drive_off_damping = {drive_off_damping} must be >= 0')
        if substeps < 1:
            raise ValueError(f'substeps = {substeps} must be >= 1')
        self.p = p
        self.disturbance = disturbance
        self.friction = friction
        self.substeps = substeps
        self.end_stops = end_stops
        self.drive_gates_disturbance = drive_gates_disturbance
        self.drive_off_damping = drive_off_damping
        self.overspeed = overspeed
        self.reset(x0)

    def reset(self, x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0), t: float = 0.0) -> None:
        """Put the plant in state ``x0`` at time ``t`` (s)."""
        self.x: State = tuple(float(v) for v in x0)
        self.t = float(t)
        self.applied_voltage = 0.0

    def disturbance_at(self, t: float) -> float:
        """Input disturbance d(t) of the model, N*m (whether the drive passes it on or not)."""
        return self.disturbance(t) if self.disturbance is not None else 0.0

    @property
    def drive_on(self) -> bool:
        """True while the drive delivers torque (applied voltage not 0 V)."""
        return self.applied_voltage != 0.0

    def disturbance_applied(self, t: float, u: Optional[float] = None) -> float:
        """The disturbance acting on the motor at ``t`` with ``u`` V applied, N*m.

        ``u`` defaults to the applied voltage; the result is 0 while the drive outputs 0 V (if gated).
        """
        if self.drive_gates_disturbance and (self.applied_voltage if u is None else clamp(u, self.p.u_max)) == 0.0:
            return 0.0
        return self.disturbance_at(t)

    def _rhs(self, t: float, x: Sequence[float]) -> State:
        fr = self.friction.torque(x[3]) if self.friction is not None else 0.0
        if self._u == 0.0:
            fr += self.drive_off_damping * x[3]      # the shorted motor's brake
        return dynamics(x, self._u, self.disturbance_applied(t), self.p, fr)

    def step(self, u: float, dt: float) -> State:
        """Apply ``u`` (V, clamped to +-u_max, NaN -> 0) for ``dt`` seconds; return the new state.

        The clamp is the 12 V supply of the rig, not part of eq. (7); the paper's simulation
        has no limit. Integration: ``substeps`` RK4 steps of ``dt / substeps``.
        """
        u = clamp(float(u), self.p.u_max)
        stops = self.end_stops
        after = stops.apply if stops is not None else None
        cutout = self.overspeed
        if cutout is None:
            self._u = self.applied_voltage = u
            x = integrate(self._rhs, self.t, self.x, dt, self.substeps, after)
        else:   # the drive's protection looks at the state before every sub-step
            x, t, h = self.x, self.t, dt / self.substeps
            for _ in range(self.substeps):
                self._u = self.applied_voltage = 0.0 if cutout.blocks(x) else u
                x = integrate(self._rhs, t, x, h, 1, after)
                t += h
        self.x, self.t = x, self.t + dt
        return x
