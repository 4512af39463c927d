"""Setpoint trajectories for the link angle x1 (no rclpy).

Each trajectory's :meth:`sample` returns a :class:`ReferenceSample`: x_sp (rad)
and its derivatives up to the fourth (rad/s, rad/s^2, rad/s^3, rad/s^4). The
law needs up to the third derivative with the printed manifold, and the fourth
with the tracking-error manifold (see fjm_controller.synergetic).
"""

from __future__ import annotations

import bisect
import math
from typing import NamedTuple, Sequence

import numpy as np


class ReferenceSample(NamedTuple):
    """x_sp (rad) and its time derivatives (rad/s, rad/s^2, rad/s^3, rad/s^4)."""

    position: float
    velocity: float = 0.0
    acceleration: float = 0.0
    jerk: float = 0.0
    snap: float = 0.0

    def is_finite(self) -> bool:
        """True when every field is a finite number."""
        return all(math.isfinite(v) for v in self)


def _fit_matrix_inverse(m: int) -> list:
    """Inverse of the end-condition matrix of a degree 2m-1 polynomial (unit duration)."""
    rows = []
    for order in range(m):
        row = []
        for i in range(m, 2 * m):
            f = 1.0
            for k in range(order):
                f *= i - k
            row.append(f)
        rows.append(row)
    return np.linalg.inv(np.array(rows)).tolist()


_M_INV = {4: _fit_matrix_inverse(4), 5: _fit_matrix_inverse(5)}


class Polynomial:
    """``p(tau) = sum_i c[i] tau^i`` on ``tau in [0, duration]``, held at its end value after."""

    __slots__ = ('c', 'duration', '_d')

    def __init__(self, coefficients: Sequence[float], duration: float):
        self.c = [float(v) for v in coefficients]
        self.duration = float(duration)
        # coefficient lists of the value and its first four derivatives, for Horner
        self._d = []
        c = self.c
        for _ in range(5):
            self._d.append(c[::-1])
            c = [i * ci for i, ci in enumerate(c)][1:] or [0.0]

    def sample(self, tau: float) -> ReferenceSample:
        """Value and four derivatives at ``tau`` (s), clamped to ``[0, duration]``."""
        tau = 0.0 if tau < 0.0 else self.duration if tau > self.duration else tau
        out = []
        for rev in self._d:
            acc = 0.0
            for ci in rev:
                acc = acc * tau + ci
            out.append(acc)
        return ReferenceSample(*out)


def boundary_polynomial(start: Sequence[float], end: Sequence[float], duration: float,
                        derivatives: int = 4) -> Polynomial:
    """Polynomial of degree ``2*derivatives - 1`` matching ``derivatives`` values at both ends.

    ``start``/``end`` are ``(position, velocity, acceleration, jerk[, snap])``
    (rad and derivatives; missing trailing entries are 0). ``derivatives=4``
    gives the septic, 5 the nonic (9th order).
    """
    if not duration > 0.0:
        raise ValueError(f'duration = {duration} s must be > 0')
    m = derivatives
    inv = _M_INV[m]
    s0 = (list(start) + [0.0] * m)[:m]
    s1 = (list(end) + [0.0] * m)[:m]
    h = duration
    fact = [1.0, 1.0, 2.0, 6.0, 24.0]
    c = [s0[i] / fact[i] for i in range(m)]          # Taylor part from the start conditions
    r = []
    for order in range(m):
        # order-th derivative of the Taylor part at tau = h, scaled by h^order
        acc = 0.0
        for i in range(order, m):
            f = 1.0
            for k in range(order):
                f *= i - k
            acc += f * c[i] * h ** i
        r.append(h ** order * s1[order] - acc)
    b = [sum(mij * rj for mij, rj in zip(row, r)) for row in inv]
    return Polynomial(c + [bi / h ** (i + m) for i, bi in enumerate(b)], h)


def septic(start: Sequence[float], end: Sequence[float], duration: float) -> Polynomial:
    """Septic polynomial from ``start`` to ``end`` (p, v, a, j) in ``duration`` seconds."""
    return boundary_polynomial(start, end, duration, 4)


def nonic(start: Sequence[float], end: Sequence[float], duration: float) -> Polynomial:
    """9th-order polynomial from ``start`` to ``end`` (p, v, a, j, snap) in ``duration`` seconds.

    Matching the snap too keeps the voltage of the law continuous with the
    tracking-error manifold, whose u needs the fourth derivative of x_sp.
    """
    return boundary_polynomial(start, end, duration, 5)


#: Peak |velocity| and |acceleration| of a rest-to-rest septic move, in units of
#: distance/T and distance/T^2: 35/16 and 7.5132 (at tau/T = 1/2 and ~0.2240).
SEPTIC_PEAK_VELOCITY = 35.0 / 16.0
SEPTIC_PEAK_ACCELERATION = 7.513188404399293
#: The same for the rest-to-rest nonic: 315/128 and 9.3720.
NONIC_PEAK_VELOCITY = 315.0 / 128.0
NONIC_PEAK_ACCELERATION = 9.371976


class Constant:
    """``x_sp = value`` (rad) for all t."""

    def __init__(self, value: float = 0.0):
        self.value = float(value)
        self.duration = math.inf

    def sample(self, t: float) -> ReferenceSample:
        return ReferenceSample(self.value)


class Cosine:
    """``x_sp = offset + amplitude cos(omega t + phase)`` (rad, rad/s): the paper's case 2 is cos t."""

    def __init__(self, amplitude: float = 1.0, omega: float = 1.0, phase: float = 0.0, offset: float = 0.0):
        self.amplitude, self.omega, self.phase, self.offset = map(float, (amplitude, omega, phase, offset))
        self.duration = math.inf

    def sample(self, t: float) -> ReferenceSample:
        a, w = self.amplitude, self.omega
        c, s = math.cos(w * t + self.phase), math.sin(w * t + self.phase)
        return ReferenceSample(self.offset + a * c, -a * w * s, -a * w * w * c, a * w ** 3 * s, a * w ** 4 * c)


class RestToRest:
    """Smooth rest-to-rest move from ``start`` to ``goal`` (rad) over ``duration`` s from ``t0``.

    A septic polynomial: velocity, acceleration and jerk are zero at both ends.
    """

    def __init__(self, start: float, goal: float, duration: float, t0: float = 0.0):
        self.t0 = float(t0)
        self.poly = septic((start,), (goal,), duration)
        self.duration = self.t0 + float(duration)

    def sample(self, t: float) -> ReferenceSample:
        return self.poly.sample(t - self.t0)


class StepSequence:
    """Piecewise-constant setpoint: ``steps = [(t_i, value_i), ...]`` (s, rad), ``initial`` before t_0.

    Raw steps, as the paper commands them; the controller's reference shaper
    turns each jump into a feasible smooth move (fjm_controller.shaper).
    """

    def __init__(self, steps: Sequence[tuple[float, float]], initial: float = 0.0, duration: float = math.inf):
        self.steps = sorted((float(t), float(v)) for t, v in steps)
        self._times = [t for t, _ in self.steps]
        self.initial = float(initial)
        self.duration = duration

    def value_at(self, t: float) -> float:
        i = bisect.bisect_right(self._times, t)
        return self.steps[i - 1][1] if i else self.initial

    def sample(self, t: float) -> ReferenceSample:
        return ReferenceSample(self.value_at(t))

    def segments(self) -> list[tuple[float, float, float, float]]:
        """``(t_start, t_end, from, to)`` of each step, for the metrics."""
        out = []
        prev = self.initial
        for i, (t, v) in enumerate(self.steps):
            t_end = self.steps[i + 1][0] if i + 1 < len(self.steps) else self.duration
            out.append((t, t_end, prev, v))
            prev = v
        return out


class SmoothStepSequence(StepSequence):
    """Steps as :class:`StepSequence`, each made a rest-to-rest septic move of ``move_duration`` s."""

    def __init__(self, steps: Sequence[tuple[float, float]], move_duration: float = 0.5,
                 initial: float = 0.0, duration: float = math.inf):
        super().__init__(steps, initial, duration)
        self.move_duration = float(move_duration)
        self._moves = []
        prev = self.initial
        for t, v in self.steps:
            self._moves.append(RestToRest(prev, v, self.move_duration, t))
            prev = v

    def sample(self, t: float) -> ReferenceSample:
        i = bisect.bisect_right(self._times, t)
        if i == 0:
            return ReferenceSample(self.initial)
        return self._moves[i - 1].sample(t)


def paper_case1(duration: float = 10.0) -> StepSequence:
    """The paper's case 1: 0 -> pi/2 at 0 s, then -> -pi/2 at 5 s (raw steps), 10 s in all."""
    return StepSequence([(0.0, math.pi / 2), (5.0, -math.pi / 2)], initial=0.0, duration=duration)


def paper_case2() -> Cosine:
    """The paper's case 2: x_sp = cos(t), omega = 1 rad/s, starting from rest at 0."""
    return Cosine(1.0, 1.0)
