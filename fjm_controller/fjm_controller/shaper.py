"""Reference shaper: turns any setpoint into a feasible smooth reference (no rclpy).

Why: with |u| <= 12 V the paper's gains diverge on a raw step (the first
sample of the pi step asks for about 880 V; docs/paper-departures.md). The
same gains are well behaved when the reference is a smooth rest-to-rest
move of about 0.5 s with its derivatives fed forward.

How: the shaper outputs ``raw(t) + c(t)``. Whenever the raw reference jumps
(in position or in any derivative up to the jerk), the correction ``c`` is
re-planned so that the output continues exactly where it was, and ``c``
then decays to zero along a 9th-order polynomial that matches position,
velocity, acceleration, jerk and snap at both ends. For a step this is a
rest-to-rest move to the new setpoint; for a moving reference (cos t started
from rest at 0, a stream that starts late) it is a smooth merge onto it. The
duration of the merge is the longest of ``min_duration`` and what the
velocity and acceleration limits need for the size of the jump, lengthened
when a merge that starts in the middle of a move would exceed them.

Two modes (``shaper.mode``):

* ``fixed`` (default): the duration above, from the kinematic limits alone;
* ``min-time``: the shortest merge whose feed-forward voltage, from the
  flatness of eq. (7) (:func:`feedforward_voltage`, d_hat included), stays
  within ``+-(u_max - voltage_margin)`` and which keeps ``max_velocity``
  (``min_duration`` and ``max_acceleration`` are not used: the voltage
  bounds the acceleration). The position part of
  the merge follows a shape optimised for the voltage
  (:func:`voltage_optimal_shape`); the derivative part of a merge that
  starts moving stays a nonic. docs/planner.md.

What it does not do: it does not slow down a raw reference that is itself
smooth but infeasible (e.g. cos(10 t) with 1 rad amplitude); such a
reference goes through as it is. In ``min-time`` mode a JointTrajectory's
timing is stretched before it is sampled (:meth:`ReferenceShaper.fit_trajectory`).
"""

from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple, Optional

import numpy as np

from fjm_description.config import PlantConfig, ShaperConfig

from .shape_table import SHAPES
from .trajectories import (NONIC_PEAK_ACCELERATION, NONIC_PEAK_VELOCITY, PointTrajectory, Polynomial,
                           ReferenceSample, nonic)

# Jumps smaller than these pass straight through (rad, rad/s, rad/s^2, rad/s^3):
# a smooth reference sampled at any rate stays below them.
_TOLERANCE = (1e-6, 1e-4, 1e-2, 10.0)


class PlanInfo(NamedTuple):
    """The last planned merge: duration (s), peak feed-forward voltage (V), and whether it fits."""

    duration: float
    peak_voltage: float     # max |u_ff| over the merge, V (nan in fixed mode)
    feasible: bool          # within +-(u_max - voltage_margin) and the kinematic limits


class StopBounds(NamedTuple):
    """Where a planned merge must leave the link able to stop if the host stalls (rad, s).

    A host that stalls mid-move leaves the motor on its last command for ``hold`` s (the
    actuator's timeout: the sim's ``command_timeout``, the MCU's watchdog), then the drive is off
    and the joints coast ``coast`` s per rad/s of speed
    (:attr:`fjm_sim.coasting.DriveOffEnvelope.travel_per_speed`). From a reference sample
    ``(p, v, a)`` the link then stops near :meth:`stop_point`; a merge keeps that within
    ``[lower, upper]``. Not in the paper: its loop never stalls.
    """

    lower: float
    upper: float
    hold: float
    coast: float

    def stop_point(self, p, v, a):
        """rad: ``p`` carried by the held command (acceleration ``a``) for ``hold``, then coasting.

        ``p + v (hold + coast) + a (hold^2 / 2 + hold coast)``: the speed at the end of the hold
        is ``v + a hold``, and the coast goes on from there.
        """
        h, c = self.hold, self.coast
        return p + v * (h + c) + a * (0.5 * h * h + h * c)


class ReferenceShaper:
    """Make a raw link-angle reference continuous up to the snap, within velocity/acceleration limits.

    Parameters
    ----------
    cfg : limits: ``min_duration`` (s), ``max_velocity`` (rad/s),
        ``max_acceleration`` (rad/s^2) of a planned merge; ``enabled=False``
        passes the raw reference through; ``mode`` ('fixed' | 'min-time') and
        ``voltage_margin`` (V) of the min-time planner.
    plant : the model of the min-time planner (default: the paper's)
    disturbance : callable giving the disturbance estimate d_hat (N*m) that the min-time
        planner's feed-forward voltage includes (default: 0)
    """

    #: False for a law without the reference's acceleration and jerk in its feed-forward (PID):
    #: a min-time plan spends the voltage such a law needs to catch up, and it diverges
    #: (0 -> pi/2 overshot to 2.2 rad, then limit faults), so it gets ``fixed`` merges instead
    min_time_capable = True

    def __init__(self, cfg: ShaperConfig, plant: Optional[PlantConfig] = None,
                 disturbance: Optional[Callable[[], float]] = None):
        self.cfg = cfg
        self.plant = plant or PlantConfig()
        self.disturbance = disturbance or (lambda: 0.0)
        #: the last planned merge (None before the first)
        self.last_plan: Optional[PlanInfo] = None
        #: JointTrajectories stretched by :meth:`fit_trajectory`, and the factor of the last one
        self.stretched_trajectories = 0
        self.last_stretch = 1.0
        #: where a merge must leave the link able to stop (:class:`StopBounds`); None: anywhere
        self.stop_bounds: Optional[StopBounds] = None
        #: merges lengthened so that a stall could not take the link past :attr:`stop_bounds`
        self.slowed_for_stops = 0
        self.reset(0.0)

    def reset(self, position: float) -> None:
        """Start at rest at ``position`` (rad): the first reference merges from here."""
        self.restart(ReferenceSample(float(position)))
        self._t = 0.0

    def restart(self, start: ReferenceSample) -> None:
        """Merge from ``start`` (rad, rad/s, ...) at the next update, e.g. the link's estimated state."""
        self._start = ReferenceSample(*start)
        self._last_raw: ReferenceSample | None = None
        self._plan: Polynomial | None = None
        self._plan_t0 = 0.0
        #: the last shaped sample (None before the first update after a (re)start)
        self.last: ReferenceSample | None = None

    def duration_for(self, jump: float) -> float:
        """Merge duration (s) for a position jump of ``jump`` rad, eq.-free: the limits of the config."""
        c = self.cfg
        j = abs(jump)
        return max(c.min_duration,
                   NONIC_PEAK_VELOCITY * j / c.max_velocity,
                   math.sqrt(NONIC_PEAK_ACCELERATION * j / c.max_acceleration), 1e-3)

    @property
    def active(self) -> bool:
        """True while a merge is in progress."""
        return self._plan is not None

    def update(self, raw: ReferenceSample, t: float) -> ReferenceSample:
        """Shaped reference at time ``t`` (s) for the raw reference sample ``raw`` at that time."""
        if not self.cfg.enabled:
            self.last = raw
            return raw
        c = self._correction(t)
        if self._last_raw is None:
            c0 = [s0 - r for s0, r in zip(self._start, raw)]
        else:
            # a jump is a raw sample that its own previous sample does not predict;
            # the planned correction is smooth by construction and is not checked
            pred = _taylor(self._last_raw, t - self._t)
            if any(abs(r - q) > tol for r, q, tol in zip(raw, pred, _TOLERANCE)):
                c0 = [q + ci - r for q, ci, r in zip(pred, c, raw)]
            else:
                c0 = None
        if c0 is not None:
            if self.mode == 'min-time':
                plan = self._plan_min_time(c0, raw)
                omega = elastic_mode(self.plant)
                self._plan = self._within_stop_bounds(plan, raw, lambda d: merge_polynomial(c0, d, omega))
                if self._plan is not plan:     # (the peak voltage stays the shorter plan's: a bound)
                    self.last_plan = self.last_plan._replace(duration=self._plan.duration)
            else:
                plan = self._plan_within_limits(c0)
                self._plan = self._within_stop_bounds(plan, raw, lambda d: nonic(c0, (0.0,), d))
                self.last_plan = PlanInfo(self._plan.duration, math.nan, True)
            self._plan_t0 = t
            c = c0
        self._last_raw, self._t = raw, t
        self.last = ReferenceSample(raw[0] + c[0], raw[1] + c[1], raw[2] + c[2], raw[3] + c[3], raw[4] + c[4])
        return self.last

    def _plan_within_limits(self, c0) -> Polynomial:
        """The merge from ``c0`` to 0, long enough that its velocity and acceleration stay in the limits.

        :meth:`duration_for` is exact for a merge that starts at rest. A re-plan in the middle of
        a move starts with the velocity, acceleration and jerk of the move, and the same duration
        can then ask for more (measured: 181 rad/s^2 against 120 for a new setpoint 0.2 s into a
        2 rad move), so the duration grows until a check on 65 points of the merge passes, or
        until growing it no longer helps: the part of a peak that the move's own jerk causes
        right after the re-plan cannot be undone by a slower merge (a limit below what the
        merge starts with is raised to that, for the same reason).
        """
        cfg = self.cfg
        duration = self.duration_for(c0[0])
        if not any(c0[1:]):
            return nonic(c0, (0.0,), duration)     # from rest: the duration is exact
        v_lim = max(cfg.max_velocity, abs(c0[1]))
        a_lim = max(cfg.max_acceleration, abs(c0[2]))
        best, best_excess = None, math.inf
        for _ in range(8):
            plan = nonic(c0, (0.0,), duration)
            v_peak = a_peak = 0.0
            for i in range(65):
                _, v, a, _, _ = plan.sample(duration * i / 64)
                v_peak, a_peak = max(v_peak, abs(v)), max(a_peak, abs(a))
            excess = max(v_peak / v_lim, a_peak / a_lim)
            if excess > 0.98 * best_excess:
                break                       # longer no longer helps: keep the shorter one
            best, best_excess = plan, excess
            if excess <= 1.0:
                break
            duration *= min(2.0, max(1.1, v_peak / v_lim, math.sqrt(a_peak / a_lim)))
        return best

    def _within_stop_bounds(self, plan: Polynomial, raw: ReferenceSample,
                            make: Callable[[float], Polynomial]) -> Polynomial:
        """``plan``, or the same merge made longer (``make(duration)``) until it keeps :attr:`stop_bounds`.

        Why: the fastest merge to the soft limit (0.5 -> 5.9 rad in 0.66 s) runs at up to
        20 rad/s, and a host that stalls for 50 ms anywhere from 25 % to 55 % of it leaves the
        link against the end stop, with a latched ``limit`` fault (measured,
        tests/test_stop_bounds.py). A slower merge is one the link can stop from whenever the
        host stalls.

        How: a merge from rest to a step keeps its shape when it is made longer (a nonic; the
        min-time shapes nearly), its speeds go as 1/T and its accelerations as 1/T^2, so the
        least factor (in 2 % steps) comes from the stop points of ``plan`` itself
        (:func:`_stop_factor`) and is checked on the merge made that long. Otherwise (a merge
        from motion, a moving raw reference, a shape that changed) the duration grows (x1.25)
        from there until the stop points of 129 points of the merge are in the bounds, then
        bisects to within 2 %; one that starts where no duration helps (moving towards the
        limit, or beyond it) keeps the duration with the least excess.
        """
        bounds = self.stop_bounds
        if bounds is None:
            return plan
        p, v, a = _merge_samples(plan, raw)
        excess = _stop_excess(p, v, a, bounds)
        if excess <= 0.0:
            return plan
        best, best_excess = plan, excess
        lo = hi = plan.duration
        for _ in range(3):                   # a min-time shape changes a little with T: again from there
            factor = _stop_factor(p, v, a, bounds)
            if factor is None:
                break
            trial = make(best.duration * factor)
            p, v, a = _merge_samples(trial, raw)
            e = _stop_excess(p, v, a, bounds)
            if e <= 0.0:
                self.slowed_for_stops += 1
                return trial
            if not e < best_excess:
                break
            best, best_excess = trial, e
            lo = hi = trial.duration
        fit = None
        for _ in range(20):
            hi *= 1.25
            trial = make(hi)
            e = _stop_excess(*_merge_samples(trial, raw), bounds)
            if e <= 0.0:
                fit = trial
                break
            if e > 0.98 * best_excess:
                break                        # longer no longer helps
            best, best_excess, lo = trial, e, hi
        if fit is None:
            if best is not plan:
                self.slowed_for_stops += 1
            return best
        self.slowed_for_stops += 1
        while hi - lo > 0.02 * hi:
            mid = 0.5 * (lo + hi)
            trial = make(mid)
            if _stop_excess(*_merge_samples(trial, raw), bounds) <= 0.0:
                fit, hi = trial, mid
            else:
                lo = mid
        return fit

    # -- min-time planner -----------------------------------------------------------------
    @property
    def mode(self) -> str:
        """The mode in force: ``cfg.mode``, but ``fixed`` for a law that is not :attr:`min_time_capable`."""
        return self.cfg.mode if self.min_time_capable else 'fixed'

    def voltage_limit(self) -> float:
        """V: the feed-forward voltage a min-time plan may use, ``u_max - voltage_margin`` (>= 0)."""
        return max(self.plant.u_max - self.cfg.voltage_margin, 0.0)

    def _plan_min_time(self, c0, raw: ReferenceSample) -> Polynomial:
        """The shortest merge from ``c0`` to 0 with a feasible reference (:func:`plan_min_time`)."""
        plan, info = plan_min_time(c0, raw, self.plant, self.disturbance(), self.voltage_limit(),
                                   self.cfg.max_velocity, start=self.duration_for(c0[0]))
        self.last_plan = info
        return plan

    def fit_trajectory(self, traj: PointTrajectory) -> PointTrajectory:
        """``traj`` with its timing stretched until its feed-forward voltage fits (min-time mode only).

        A JointTrajectory's times are the sender's. In ``min-time`` mode a timing that asks,
        inside its segments, for more than ``u_max - voltage_margin`` (V) of feed-forward or
        more than ``max_velocity`` is slowed down uniformly by the smallest
        factor f >= 1 that fits (:func:`stretch_factor`; times x f, velocities / f,
        accelerations / f^2). :attr:`stretched_trajectories` counts them and
        :attr:`last_stretch` keeps f; the controller's /diagnostics report both.
        """
        if self.mode != 'min-time' or not self.cfg.enabled:
            return traj
        factor = stretch_factor(traj, self.plant, self.disturbance(), self.voltage_limit(),
                                self.cfg.max_velocity)
        if factor > 1.0:
            self.stretched_trajectories += 1
            self.last_stretch = factor
            return traj.scaled(factor)
        return traj

    def _correction(self, t: float) -> tuple:
        plan = self._plan
        if plan is None:
            return (0.0, 0.0, 0.0, 0.0, 0.0)
        tau = t - self._plan_t0
        if tau >= plan.duration:
            self._plan = None
            return (0.0, 0.0, 0.0, 0.0, 0.0)
        return plan.sample(tau)


#: factors tried by :func:`_stop_factor`: 1.15 ** n up to about 25, then 1.01 ** n within the step found
_STOP_COARSE = 1.15 ** np.arange(1, 24)
_STOP_FINE = 1.01 ** np.arange(-14, 1)


def _merge_samples(plan: Polynomial, raw: ReferenceSample) -> tuple:
    """Position (rad), velocity (rad/s), acceleration (rad/s^2) of ``raw`` (carried forward) + ``plan``.

    On 129 points of the merge, its end included.
    """
    tau = np.linspace(0.0, plan.duration, 129)
    p0, v0, a0, j0, _ = raw
    p = plan.derivative_on(tau, 0) + p0 + tau * (v0 + tau * (a0 / 2 + tau * j0 / 6))
    v = plan.derivative_on(tau, 1) + v0 + tau * (a0 + tau * j0 / 2)
    a = plan.derivative_on(tau, 2) + a0 + tau * j0
    return p, v, a


def _stop_excess(p, v, a, bounds: StopBounds) -> float:
    """rad: how far the stop points (:meth:`StopBounds.stop_point`) of samples pass ``bounds`` (0: not at all)."""
    stop = bounds.stop_point(p, v, a)
    return float(max(stop.max() - bounds.upper, bounds.lower - stop.min(), 0.0))


def _stop_factor(p, v, a, bounds: StopBounds) -> Optional[float]:
    """Least factor (within 1 %) by which the merge sampled as ``p, v, a`` keeps ``bounds``.

    If it kept its shape when made longer (speeds / factor, accelerations / factor^2); None if
    none up to about 25 does, or the positions themselves are out of the bounds.
    """
    def least(factors):
        k = factors[:, None]
        stop = bounds.stop_point(p, v / k, a / (k * k))
        fits = (stop.max(axis=1) <= bounds.upper) & (stop.min(axis=1) >= bounds.lower)
        return float(factors[np.argmax(fits)]) if fits.any() else None

    coarse = least(_STOP_COARSE)
    if coarse is None:
        return None
    return least(np.maximum(coarse * _STOP_FINE, 1.0)) or coarse


def _taylor(s: ReferenceSample, h: float) -> ReferenceSample:
    """Sample ``s`` carried forward by ``h`` seconds with its own derivatives."""
    p, v, a, j, n = s
    return ReferenceSample(p + h * (v + h * (a / 2 + h * (j / 6 + h * n / 24))),
                           v + h * (a + h * (j / 2 + h * n / 6)),
                           a + h * (j + h * n / 2),
                           j + h * n,
                           n)


# --- min-time planner (shaper.mode: min-time) ---------------------------------------------

def feedforward_voltage(plant: PlantConfig, p, v, a, s, d_hat=0.0):
    """Voltage that makes eq. (7) follow the link reference exactly (flatness), V.

    x1 is a flat output of eq. (7) with the motor line of eq. (6) (J, departure 1):
    ``x3 = x1 + (I x1'' + mgl sin x1)/k``, so
    ``x3'' = x1'' + (I x1'''' + mgl (cos(x1) x1'' - sin(x1) x1'^2))/k``, and the motor line
    ``J x3'' = k (x1 - x3) + N u + d`` gives ``u = (J x3'' + I x1'' + mgl sin x1 - d_hat)/N``.
    The jerk does not enter.

    Parameters
    ----------
    plant : model (m, k, J, I, g, l, N)
    p, v, a, s : reference x1, its velocity, acceleration and snap (rad, rad/s, rad/s^2,
        rad/s^4), floats or numpy arrays
    d_hat : input disturbance estimate, N*m
    """
    sin_p, cos_p = np.sin(p), np.cos(p)
    mgl = plant.mgl
    x3dd = a + (plant.I * s + mgl * (cos_p * a - sin_p * v * v)) / plant.k
    return (plant.J * x3dd + plant.I * a + mgl * sin_p - d_hat) / plant.N


def elastic_mode(plant: PlantConfig) -> float:
    """rad/s: the elastic mode of eq. (7) linearised, ``sqrt(k (J + I) / (J I))`` (10.95 for the paper)."""
    return math.sqrt(plant.k * (plant.J + plant.I) / (plant.J * plant.I))


#: degree of the Bernstein polynomial of the voltage-optimal shape (5 end conditions each side, 8 free)
SHAPE_DEGREE = 17
#: the table of shapes is computed at these values of omega*T (omega: the elastic mode, rad/s)
SHAPE_OMEGA_T = (1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0, 5.5, 6.0, 7.0, 8.0, 10.0, 13.0, 20.0)


def _bernstein_to_power(n: int) -> np.ndarray:
    """``M[i, j]``: coefficient of tau^j in the Bernstein basis polynomial b_{i,n}(tau)."""
    m = np.zeros((n + 1, n + 1))
    for i in range(n + 1):
        for j in range(i, n + 1):
            m[i, j] = math.comb(n, i) * math.comb(n - i, j - i) * (-1) ** (j - i)
    return m


def _power_derivative_rows(n: int, order: int, tau: np.ndarray) -> np.ndarray:
    """Rows: the order-th derivative of tau^0 .. tau^n at each tau."""
    out = np.zeros((len(tau), n + 1))
    for j in range(order, n + 1):
        out[:, j] = math.prod(range(j - order + 1, j + 1)) * tau ** (j - order)
    return out


@functools.lru_cache(maxsize=None)
def voltage_optimal_shape(omega_t: float) -> tuple:
    """Power coefficients of the rest-to-rest shape s(tau), tau in [0, 1], s: 0 -> 1, of least peak voltage.

    Linearised about the move (gravity and d are offsets), the feed-forward of
    :func:`feedforward_voltage` for ``x1 = x0 + D s(t/T)`` is
    ``D (J + I)/(N T^2) (rho s'''' + s'')`` with ``rho = J I/(k (J + I) T^2) = 1/(omega T)^2``,
    omega the elastic mode of eq. (7): the best shape depends on omega*T only. Among
    polynomials of degree 17 at rest up to the snap at both ends (Bernstein form, 8 free
    control points) with 0 <= s <= 1 (the reference does not overshoot), this one minimises
    ``max |rho s'''' + s''|`` on 161 points: a linear programme (scipy's HiGHS), about 25 ms.
    """
    from scipy.optimize import linprog   # only the min-time mode needs it
    n = SHAPE_DEGREE
    tau = np.linspace(0.0, 1.0, 161)
    to_power = _bernstein_to_power(n)
    d0 = _power_derivative_rows(n, 0, tau) @ to_power.T
    volt = (_power_derivative_rows(n, 4, tau) / omega_t ** 2 + _power_derivative_rows(n, 2, tau)) @ to_power.T
    fixed = np.zeros(n + 1)
    fixed[n - 4:] = 1.0
    free = np.arange(5, n - 4)
    k = len(free)
    ones = np.ones((len(tau), 1))
    zeros = np.zeros((len(tau), 1))
    a_ub = np.vstack([np.hstack([volt[:, free], -ones]), np.hstack([-volt[:, free], -ones]),
                      np.hstack([d0[:, free], zeros]), np.hstack([-d0[:, free], zeros])])
    b_ub = np.concatenate([-volt @ fixed, volt @ fixed, 1.0 - d0 @ fixed, d0 @ fixed])
    res = linprog(np.r_[np.zeros(k), 1.0], A_ub=a_ub, b_ub=b_ub,
                  bounds=[(None, None)] * k + [(0.0, None)], method='highs')
    if not res.success:   # the set is feasible (the nonic is in it); kept as a guard
        return tuple(nonic((0.0,), (1.0,), 1.0).c)
    b = fixed.copy()
    b[free] = res.x[:k]
    return tuple((b @ to_power).tolist())


def _table_weights(omega_t: float) -> tuple:
    """(i, w): ``omega_t`` lies between table entries i and i+1 with weight w on i+1 (clamped to the table)."""
    grid = SHAPE_OMEGA_T
    x = min(max(omega_t, grid[0]), grid[-1])
    i = int(min(max(np.searchsorted(grid, x) - 1, 0), len(grid) - 2))
    return i, (x - grid[i]) / (grid[i + 1] - grid[i])


def _shape_for(omega_t: float) -> np.ndarray:
    """Shape coefficients at ``omega_t``: linear interpolation in the table (keeps the end conditions)."""
    i, w = _table_weights(omega_t)
    return (1.0 - w) * np.array(SHAPES[i]) + w * np.array(SHAPES[i + 1])


def merge_polynomial(c0, duration: float, omega: float) -> Polynomial:
    """Correction from ``c0`` (rad, rad/s, ... rad/s^4) to 0 in ``duration`` s, for the min-time mode.

    ``c = c0[0] (1 - s(tau/T)) + h(tau)``: the position part along the voltage-optimal shape
    at ``omega * T`` (:func:`voltage_optimal_shape`), the derivative part ``h`` a nonic from
    ``(0, c0[1], ..., c0[4])`` to rest. Both meet their end conditions, so the sum meets
    those of ``c0`` exactly.
    """
    shape = _shape_for(omega * duration)
    coeffs = -c0[0] * shape / duration ** np.arange(len(shape))
    coeffs[0] += c0[0]
    if any(c0[1:]):
        h = nonic((0.0, *c0[1:]), (0.0,), duration).c
        coeffs[:len(h)] += h
    return Polynomial(coeffs.tolist(), duration)


_GRID = np.linspace(0.0, 1.0, 97)


@functools.lru_cache(maxsize=1)
def _grid_tables() -> tuple:
    """Values on :data:`_GRID` of the table's shapes and of the unit nonics, for the planner's checks.

    The shapes are :data:`fjm_controller.shape_table.SHAPES`, the programme of
    :func:`voltage_optimal_shape` solved once at each of :data:`SHAPE_OMEGA_T` by
    scripts/shape_table.py (15 x 25 ms is too long for a tick or a node's start-up).

    ``shapes[e][k]``: k-th derivative (in tau/T) of table entry e; ``nonics[m][k]``: of the
    nonic from unit m-th derivative (m = 1..4) at tau = 0 to rest at tau = 1.
    """
    rows = [_power_derivative_rows(SHAPE_DEGREE, k, _GRID) for k in range(5)]
    shapes = np.array([[r @ np.array(shape) for r in rows] for shape in SHAPES])
    nonics = np.zeros((5, 5, len(_GRID)))
    for m in range(1, 5):
        start = [0.0] * 5
        start[m] = 1.0
        c = np.array(nonic(start, (0.0,), 1.0).c)
        nonics[m] = [_power_derivative_rows(9, k, _GRID) @ c for k in range(5)]
    return shapes, nonics


def _peaks(c0, duration: float, omega: float, raw, plant: PlantConfig, d_hat: float) -> tuple:
    """(max |u_ff| V, max |v| rad/s) of raw (carried forward) + the merge of ``c0`` over ``duration`` s."""
    shapes, nonics = _grid_tables()
    i, w = _table_weights(omega * duration)
    rows = (0, 1, 2, 4)                      # the jerk does not enter the voltage
    sh = shapes[i][rows, :] * (1.0 - w) + shapes[i + 1][rows, :] * w
    scale = np.array([1.0, 1.0 / duration, duration ** -2, duration ** -4])[:, None]
    c = sh * (-c0[0] * scale)
    c[0] += c0[0]
    for m in range(1, 5):
        if c0[m]:
            # nonic from a unit m-th derivative at 0: the k-th derivative in t is c0[m] T^(m-k) H_m^(k)(tau)
            c += nonics[m][rows, :] * (c0[m] * duration ** m * scale)
    p, v, a, j, s = raw
    if v or a or j or s:
        tau = _GRID * duration
        c[0] += p + tau * (v + tau * (a / 2 + tau * (j / 6 + tau * s / 24)))
        c[1] += v + tau * (a + tau * (j / 2 + tau * s / 6))
        c[2] += a + tau * (j + tau * s / 2)
        c[3] += s
    else:
        c[0] += p
    u = feedforward_voltage(plant, c[0], c[1], c[2], c[3], d_hat)
    return float(np.abs(u).max()), float(np.abs(c[1]).max())


def plan_min_time(c0, raw, plant: PlantConfig, d_hat: float, u_limit: float,
                  v_max: float, start: float = 0.5) -> tuple:
    """Shortest merge ``c0 -> 0`` whose reference ``raw + c`` keeps ``|u_ff| <= u_limit`` and ``|v| <= v_max``.

    The raw reference is carried forward with its own derivatives over the merge (a step:
    constant). Feasibility is checked on 97 points of the merge with the full nonlinear
    :func:`feedforward_voltage` (gravity and ``d_hat`` included; between the points the
    voltage exceeds the limit by at most about 0.5 %, measured); the acceleration is bounded
    by the voltage itself. From ``start`` s the duration halves while it fits, or grows
    (x1.25) until it fits; false position on log(excess) against log(T) (the voltage goes
    as T^-2 to T^-4), safeguarded by bisection, then finds the shortest within 0.5 %. When
    nothing up to 16 x ``start`` fits (e.g. |d_hat|/N alone above the limit) the plan with
    the least excess is returned, ``feasible=False``.

    Returns
    -------
    (Polynomial, PlanInfo)
    """
    omega = elastic_mode(plant)
    v_lim = max(v_max, abs(c0[1] + raw[1]))

    def excess(duration):
        u, v = _peaks(c0, duration, omega, raw, plant, d_hat)
        return max(u / u_limit if u_limit > 0 else math.inf, v / v_lim), duration, u

    start = max(start, 0.02)
    fit = excess(start)
    if fit[0] <= 1.0:
        bad = None
        while fit[1] > 0.01:
            trial = excess(fit[1] * 0.5)
            if trial[0] > 1.0:
                bad = trial
                break
            fit = trial
        if bad is None:
            return merge_polynomial(c0, fit[1], omega), PlanInfo(fit[1], fit[2], True)
    else:
        best = bad = fit
        while True:
            trial = excess(bad[1] * 1.25)
            if trial[0] <= 1.0:
                fit = trial
                break
            best = min(best, trial, key=lambda r: r[0])
            bad = trial
            if bad[1] > 16.0 * start:
                return merge_polynomial(c0, best[1], omega), PlanInfo(best[1], best[2], False)
    for i in range(30):
        lo, hi = bad[1], fit[1]
        if hi - lo <= 0.005 * hi:
            break
        ef, eb = math.log(max(fit[0], 1e-9)), math.log(bad[0])
        if i % 3 == 2 or not eb > ef:        # every third step bisects: false position can stall
            mid = 0.5 * (lo + hi)
        else:                                # log excess = 0 (excess 1), a hair below to land inside
            x = math.log(lo) + (math.log(hi) - math.log(lo)) * (eb + 0.002) / (eb - ef)
            mid = min(max(math.exp(x), lo + 0.02 * (hi - lo)), hi - 0.02 * (hi - lo))
        trial = excess(mid)
        if trial[0] <= 1.0:
            fit = trial
        else:
            bad = trial
    return merge_polynomial(c0, fit[1], omega), PlanInfo(fit[1], fit[2], True)


def stretch_factor(traj: PointTrajectory, plant: PlantConfig, d_hat: float, u_limit: float,
                   v_max: float) -> float:
    """Smallest uniform time factor f >= 1 with which ``traj`` keeps |u_ff| <= u_limit and |v| <= v_max.

    Checked on 17 points inside each segment with :func:`feedforward_voltage`; the
    knots (a jump of acceleration or velocity between segments) are the shaper's merges.
    Bisection on f to 0.5 % in a bracket that doubles. 1.0 when the timing fits; at most 64
    (an offset above the limit, gravity or |d_hat|/N, is not fitted by any timing).
    """
    segments = traj.segments_polynomials()
    if not segments:
        return 1.0
    # every segment's samples side by side (Horner over a padded coefficient matrix): one
    # evaluation per trial factor, about 1 ms for 100 segments
    t = np.linspace(0.0, 1.0, 17)[None, :] * np.array([seg.duration for seg in segments])[:, None]

    def values(k):
        rows = [seg._d[k] for seg in segments]
        width = max(len(r) for r in rows)
        coeffs = np.array([[0.0] * (width - len(r)) + list(r) for r in rows])   # highest degree first
        acc = np.zeros_like(t)
        for j in range(width):
            acc = acc * t + coeffs[:, j:j + 1]
        return acc.ravel()

    p, v, a, snap = (values(k) for k in (0, 1, 2, 4))

    def fits(f):
        vf, af = v / f, a / f ** 2
        u = feedforward_voltage(plant, p, vf, af, snap / f ** 4, d_hat)
        return u_limit > 0 and np.abs(u).max() <= u_limit and np.abs(vf).max() <= v_max

    if fits(1.0):
        return 1.0
    lo, hi = 1.0, 2.0
    while not fits(hi):
        lo, hi = hi, hi * 2.0
        if hi > 64.0:
            return 64.0
    while hi - lo > 0.005 * hi:
        mid = 0.5 * (lo + hi)
        if fits(mid):
            hi = mid
        else:
            lo = mid
    return hi
