"""Setpoint trajectories for the link angle x1 (no rclpy).

Each trajectory's :meth:`sample` returns a :class:`ReferenceSample`: x_sp (rad)
and its derivatives up to the fourth (rad/s, rad/s^2, rad/s^3, rad/s^4). The
law needs up to the third derivative with the printed manifold, and the fourth
with the tracking-error manifold (see fjm_controller.synergetic).

Every trajectory has ``sample(t)`` (t in s) and ``duration`` (s, the time after
which it holds still; ``inf`` for the ones that never do).
:func:`trajectory_from_spec` builds any of them from a YAML-friendly dict, and
:func:`segments_of` lists the steps the metrics evaluate.
"""

from __future__ import annotations

import ast
import bisect
import math
import operator
from typing import Any, Mapping, NamedTuple, Sequence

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


# m = 1, 2, 3 are the linear, cubic and quintic Hermite segments of PointTrajectory
_M_INV = {m: _fit_matrix_inverse(m) for m in (1, 2, 3, 4, 5)}


class Polynomial:
    """``p(tau) = sum_i c[i] tau^i`` on ``tau in [0, duration]``, held at its end values outside.

    Outside the interval the value is held with zero derivatives: a septic's
    snap is not zero at its ends, and a hold that reported it would look like
    a moving reference to the shaper's jump detection.
    """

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
        """Value and four derivatives at ``tau`` (s); before 0 / after ``duration`` the end value, at rest."""
        if tau < 0.0 or tau > self.duration:
            return ReferenceSample(self._value(0.0 if tau < 0.0 else self.duration))
        out = []
        for rev in self._d:
            acc = 0.0
            for ci in rev:
                acc = acc * tau + ci
            out.append(acc)
        return ReferenceSample(*out)

    def derivative_on(self, tau, order: int = 0):
        """The ``order``-th derivative (0-4) on an array ``tau`` of times inside ``[0, duration]`` (s)."""
        return np.polyval(self._d[order], tau)

    def _value(self, tau: float) -> float:
        acc = 0.0
        for ci in self._d[0]:
            acc = acc * tau + ci
        return acc


def boundary_polynomial(start: Sequence[float], end: Sequence[float], duration: float,
                        derivatives: int = 4) -> Polynomial:
    """Polynomial of degree ``2*derivatives - 1`` matching ``derivatives`` values at both ends.

    ``start``/``end`` are ``(position, velocity, acceleration, jerk[, snap])``
    (rad and derivatives; missing trailing entries are 0). ``derivatives=4``
    gives the septic, 5 the nonic (9th order); 1, 2, 3 give the linear, cubic
    and quintic Hermite segments of :class:`PointTrajectory`.
    """
    if not duration > 0.0:
        raise ValueError(f'duration = {duration} s must be > 0')
    if derivatives not in _M_INV:
        raise ValueError(f'derivatives = {derivatives} must be one of {sorted(_M_INV)}')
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
        self.start, self.goal = float(start), float(goal)
        self.poly = septic((start,), (goal,), duration)
        self.duration = self.t0 + float(duration)

    def sample(self, t: float) -> ReferenceSample:
        tau = t - self.t0
        if tau <= 0.0:
            return ReferenceSample(self.start)      # at rest, exactly at the ends
        if tau >= self.poly.duration:
            return ReferenceSample(self.goal)
        return self.poly.sample(tau)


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


def _float_list(field: str, values: Any) -> list[float]:
    """``values`` as a list of finite floats, or ValueError naming ``field``."""
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ValueError(f'{field}: expected a sequence of numbers, got {values!r}') from None
    for i, v in enumerate(out):
        if not math.isfinite(v):
            raise ValueError(f'{field}[{i}] = {v} is not finite')
    return out


class PointTrajectory:
    """Waypoints sampled by time since start, as ros2_controllers' joint_trajectory_controller does.

    Between two points the segment is a Hermite polynomial of the data given:
    quintic when positions, velocities and accelerations are given, cubic with
    positions and velocities, linear with positions only. Before ``times[0]``
    the first position is held with zero derivatives (the JTC would
    interpolate from the measured state; here the controller's reference
    shaper does that), after ``times[-1]`` the last position is held with zero
    derivatives.

    Parameters
    ----------
    times : s since start, strictly increasing, >= 0 (``time_from_start``)
    positions : rad, one per point
    velocities : rad/s, one per point, optional
    accelerations : rad/s^2, one per point, optional (needs ``velocities``)

    Raises
    ------
    ValueError
        naming the field, when lengths differ, times do not increase strictly,
        or a value is not finite.
    """

    def __init__(self, times: Sequence[float], positions: Sequence[float],
                 velocities: Sequence[float] | None = None,
                 accelerations: Sequence[float] | None = None):
        self.times = _float_list('times', times)
        n = len(self.times)
        if n == 0:
            raise ValueError('times: at least one point is needed')
        if self.times[0] < 0.0:
            raise ValueError(f'times[0] = {self.times[0]} s must be >= 0 (time since start)')
        for i in range(1, n):
            if not self.times[i] > self.times[i - 1]:
                raise ValueError(f'times must be strictly increasing: times[{i}] = {self.times[i]} '
                                 f'<= times[{i - 1}] = {self.times[i - 1]}')
        fields = {'positions': positions, 'velocities': velocities, 'accelerations': accelerations}
        data = {}
        for name, values in fields.items():
            if values is None:
                continue
            data[name] = _float_list(name, values)
            if len(data[name]) != n:
                raise ValueError(f'{name}: {len(data[name])} values for {n} times')
        if 'accelerations' in data and 'velocities' not in data:
            raise ValueError('accelerations: given without velocities (a quintic needs both)')
        self.positions = data['positions']
        self.velocities = data.get('velocities')
        self.accelerations = data.get('accelerations')
        #: 1 linear, 2 cubic, 3 quintic: the number of end conditions matched per point
        self.order = len(data)
        columns = [data[k] for k in ('positions', 'velocities', 'accelerations') if k in data]
        self._segments = [
            boundary_polynomial([c[i] for c in columns], [c[i + 1] for c in columns],
                                self.times[i + 1] - self.times[i], self.order)
            for i in range(n - 1)]
        self.duration = self.times[-1]

    def scaled(self, factor: float) -> 'PointTrajectory':
        """The same path ``factor`` times slower: times x f, velocities / f, accelerations / f^2."""
        f = float(factor)
        return PointTrajectory([t * f for t in self.times], self.positions,
                               None if self.velocities is None else [v / f for v in self.velocities],
                               None if self.accelerations is None else [a / f / f for a in self.accelerations])

    def segments_polynomials(self) -> list:
        """The segments between the points, each a :class:`Polynomial` in the time since its start."""
        return list(self._segments)

    def sample(self, t: float) -> ReferenceSample:
        """x_sp and four derivatives at ``t`` s since start (zero where the spline has none)."""
        times = self.times
        if t < times[0] or not self._segments:
            return ReferenceSample(self.positions[0] if t < times[0] else self.positions[-1])
        if t > times[-1]:
            return ReferenceSample(self.positions[-1])
        i = min(bisect.bisect_right(times, t) - 1, len(self._segments) - 1)
        return self._segments[i].sample(t - times[i])


# --- YAML-friendly construction ------------------------------------------------------------

_BINOPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
           ast.Div: operator.truediv, ast.Pow: operator.pow}
_UNOPS = {ast.USub: operator.neg, ast.UAdd: operator.pos}


def _eval_expr(node: ast.AST) -> float:
    if isinstance(node, ast.Expression):
        return _eval_expr(node.body)
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) \
            and not isinstance(node.value, bool):
        return float(node.value)
    if isinstance(node, ast.Name) and node.id == 'pi':
        return math.pi
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        return _BINOPS[type(node.op)](_eval_expr(node.left), _eval_expr(node.right))
    if isinstance(node, ast.UnaryOp) and type(node.op) in _UNOPS:
        return _UNOPS[type(node.op)](_eval_expr(node.operand))
    raise ValueError('not an arithmetic expression of numbers and pi')


def parse_number(value: Any, field: str) -> float:
    """A finite float from a number or a short expression such as ``'pi/2'`` or ``'-pi/2'``, ``'4*pi'``.

    Raises ValueError naming ``field`` otherwise. Lets scenario files write
    angles as the paper does.
    """
    if isinstance(value, bool):
        raise ValueError(f'{field} = {value!r} is not a number')
    if isinstance(value, (int, float)):
        out = float(value)
    elif isinstance(value, str):
        try:
            out = _eval_expr(ast.parse(value.strip(), mode='eval'))
        except (SyntaxError, ValueError, ZeroDivisionError, OverflowError, TypeError):
            raise ValueError(f'{field} = {value!r} is not a number (a number or an expression '
                             f'like "pi/2" is expected)') from None
    else:
        raise ValueError(f'{field} = {value!r} is not a number')
    if not math.isfinite(out):
        raise ValueError(f'{field} = {value!r} is not finite')
    return out


def _steps(value: Any, field: str) -> list[tuple[float, float]]:
    if not isinstance(value, (list, tuple)) or not value:
        raise ValueError(f'{field}: expected a non-empty list of [t, value] pairs, got {value!r}')
    out = []
    for i, pair in enumerate(value):
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            raise ValueError(f'{field}[{i}]: expected [t, value] (s, rad), got {pair!r}')
        t = parse_number(pair[0], f'{field}[{i}][0] (t)')
        if t < 0.0:
            raise ValueError(f'{field}[{i}][0] (t) = {t} s must be >= 0')
        out.append((t, parse_number(pair[1], f'{field}[{i}][1] (value)')))
    times = sorted(t for t, _ in out)
    for a, b in zip(times, times[1:]):
        if a == b:
            raise ValueError(f'{field}: two steps at t = {a} s')
    return out


def _points(value: Any, field: str) -> PointTrajectory:
    if not isinstance(value, (list, tuple)) or not value:
        raise ValueError(f'{field}: expected a non-empty list of {{t, position[, velocity, acceleration]}}')
    cols: dict[str, list] = {'t': [], 'position': [], 'velocity': [], 'acceleration': []}
    for i, p in enumerate(value):
        if not isinstance(p, Mapping):
            raise ValueError(f'{field}[{i}]: expected a mapping with t and position, got {p!r}')
        for key in p:
            if key not in cols:
                raise ValueError(f'{field}[{i}].{key}: unknown key (allowed: {", ".join(cols)})')
        for key in ('t', 'position'):
            if key not in p:
                raise ValueError(f'{field}[{i}].{key}: missing')
        for key in cols:
            if key in p:
                cols[key].append(parse_number(p[key], f'{field}[{i}].{key}'))
    n = len(value)
    for key in ('velocity', 'acceleration'):
        if 0 < len(cols[key]) < n:
            missing = next(i for i, p in enumerate(value) if key not in p)
            raise ValueError(f'{field}[{missing}].{key}: missing (give {key} on every point or on none)')
    try:
        return PointTrajectory(cols['t'], cols['position'], cols['velocity'] or None,
                               cols['acceleration'] or None)
    except ValueError as exc:
        raise ValueError(f'{field}: {exc}') from None


# kind -> (required keys, optional keys with defaults, builder)
def _build_steps(a):
    return StepSequence(a['steps'], a['initial'], a['duration'])


def _build_smooth(a):
    if not a['move_duration'] > 0.0:
        raise ValueError(f'trajectory.move_duration = {a["move_duration"]} s must be > 0')
    return SmoothStepSequence(a['steps'], a['move_duration'], a['initial'], a['duration'])


def _build_rest(a):
    if not a['duration'] > 0.0:
        raise ValueError(f'trajectory.duration = {a["duration"]} s must be > 0')
    return RestToRest(a['start'], a['goal'], a['duration'], a['t0'])


_SPEC_KINDS = {
    'steps': (('steps',), {'initial': 0.0, 'duration': math.inf}, _build_steps),
    'smooth-steps': (('steps',), {'move_duration': 0.5, 'initial': 0.0, 'duration': math.inf}, _build_smooth),
    'cosine': ((), {'amplitude': 1.0, 'omega': 1.0, 'phase': 0.0, 'offset': 0.0}, lambda a: Cosine(**a)),
    'constant': ((), {'value': 0.0}, lambda a: Constant(a['value'])),
    'rest-to-rest': (('goal', 'duration'), {'start': 0.0, 't0': 0.0}, _build_rest),
    'points': (('points',), {}, lambda a: a['points']),
    'paper-case1': ((), {'duration': 10.0}, lambda a: paper_case1(a['duration'])),
    'paper-case2': ((), {}, lambda a: paper_case2()),
}
TRAJECTORY_KINDS = tuple(_SPEC_KINDS)


def trajectory_from_spec(spec: Mapping[str, Any]):
    """Build a trajectory from a YAML-friendly dict.

    Examples (angles in rad, times in s; numbers may be written ``pi/2``)::

        {kind: steps, steps: [[0, 1.5708], [5, -1.5708]], initial: 0}
        {kind: smooth-steps, steps: [[0, pi/2]], move_duration: 0.5}
        {kind: cosine, amplitude: 1, omega: 1}          # also phase, offset
        {kind: constant, value: 0.3}
        {kind: rest-to-rest, start: 0, goal: pi/2, duration: 0.5, t0: 1}
        {kind: points, points: [{t: 0, position: 0}, {t: 1, position: 1, velocity: 0}]}
        {kind: paper-case1}, {kind: paper-case2}

    Raises
    ------
    ValueError
        whose message names the offending key (``trajectory.<key>``).
    """
    if not isinstance(spec, Mapping):
        raise ValueError(f'trajectory: expected a mapping with a kind, got {spec!r}')
    kind = spec.get('kind')
    if kind is None:
        raise ValueError(f'trajectory.kind: missing (one of {", ".join(TRAJECTORY_KINDS)})')
    if kind not in _SPEC_KINDS:
        raise ValueError(f'trajectory.kind = {kind!r} is not one of {", ".join(TRAJECTORY_KINDS)}')
    required, optional, build = _SPEC_KINDS[kind]
    allowed = ('kind',) + required + tuple(optional)
    for key in spec:
        if key not in allowed:
            raise ValueError(f'trajectory.{key}: unknown key for kind {kind!r} '
                             f'(allowed: {", ".join(allowed[1:]) or "none"})')
    for key in required:
        if key not in spec:
            raise ValueError(f'trajectory.{key}: missing (kind {kind!r} needs {", ".join(required)})')
    args: dict[str, Any] = {}
    for key in required + tuple(optional):
        field = f'trajectory.{key}'
        value = spec.get(key, optional.get(key))
        if key == 'steps':
            args[key] = _steps(value, field)
        elif key == 'points':
            args[key] = _points(value, field)
        elif key == 'duration' and value in (None, math.inf, 'inf'):
            args[key] = math.inf
        else:
            args[key] = parse_number(value, field)
    return build(args)


def segments_of(trajectory, duration: float) -> list[tuple[float, float, float, float]]:
    """Step segments ``(t_start, t_end, from, to)`` (s, s, rad, rad) within ``[0, duration]``.

    For :class:`StepSequence` (and :class:`SmoothStepSequence`) one segment per
    change of the setpoint, ending at the next change or at ``duration``; a
    "step" to the value already held extends the previous segment. For
    :class:`RestToRest` the one move from ``t0`` to ``duration``. Empty for the
    tracking kinds (constant, cosine, points), which the metrics judge by
    their tracking error instead.
    """
    duration = float(duration)
    out: list[list[float]] = []
    if isinstance(trajectory, StepSequence):
        for t0, _, a, b in trajectory.segments():
            if t0 >= duration:
                break
            if a == b:
                continue
            if out:
                out[-1][1] = t0
            out.append([t0, duration, a, b])
    elif isinstance(trajectory, RestToRest):
        if trajectory.t0 < duration and trajectory.start != trajectory.goal:
            out.append([trajectory.t0, duration, trajectory.start, trajectory.goal])
    return [tuple(s) for s in out]
