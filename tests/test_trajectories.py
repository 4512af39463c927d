"""Trajectories: derivatives consistent, boundary conditions, JTC-like point sampling, specs."""

import math

import numpy as np
import pytest
from scipy.interpolate import BPoly, CubicHermiteSpline

from fjm_controller.trajectories import (
    Constant, Cosine, PointTrajectory, RestToRest, SmoothStepSequence, StepSequence, boundary_polynomial,
    nonic, paper_case1, paper_case2, segments_of, septic, trajectory_from_spec)

PI = math.pi


def _derivative_table(traj, times):
    return np.array([traj.sample(t) for t in times])


# (trajectory, interior times away from knots where a lower-order spline has a kink)
FD_CASES = {
    'septic': (septic((0.1, 0.5, -2.0, 3.0), (1.2, 0.0, 1.0, 0.0), 0.7), np.linspace(0.01, 0.69, 23)),
    'nonic': (nonic((0.0,), (-PI,), 0.5), np.linspace(0.01, 0.49, 23)),
    'rest-to-rest': (RestToRest(-0.3, 1.1, 0.5, t0=1.0), np.linspace(1.01, 1.49, 17)),
    'smooth-steps': (SmoothStepSequence([(0.0, PI / 2), (2.0, -PI / 2)], 0.5), np.r_[
        np.linspace(0.01, 0.49, 9), np.linspace(2.01, 2.49, 9)]),
    'cosine': (Cosine(0.8, 2.5, phase=0.3, offset=0.1), np.linspace(0.0, 5.0, 31)),
    'points-quintic': (PointTrajectory([0, 0.4, 1.0], [0, 0.5, -0.2], [0, 1.0, 0], [0, -2.0, 0]),
                       np.r_[np.linspace(0.01, 0.39, 7), np.linspace(0.41, 0.99, 7)]),
    'points-cubic': (PointTrajectory([0.2, 0.7, 1.5], [1, 0, 2], [0, -1, 0]),
                     np.r_[np.linspace(0.21, 0.69, 7), np.linspace(0.71, 1.49, 7)]),
    'points-linear': (PointTrajectory([0, 1, 3], [0, 2, -1]), np.r_[0.3, 0.6, 1.5, 2.5]),
}


@pytest.mark.parametrize('name', FD_CASES)
def test_derivatives_match_finite_differences(name):
    traj, times = FD_CASES[name]
    h = 1e-5
    mid = _derivative_table(traj, times)
    hi = _derivative_table(traj, times + h)
    lo = _derivative_table(traj, times - h)
    fd = (hi - lo) / (2 * h)          # central difference of each column
    for order in range(4):            # position -> velocity, ..., jerk -> snap
        scale = max(1.0, float(np.max(np.abs(mid[:, order + 1]))))
        np.testing.assert_allclose(fd[:, order], mid[:, order + 1], rtol=1e-6, atol=1e-6 * scale,
                                   err_msg=f'{name}: d/dt of derivative {order}')


# Closed forms of the rest-to-rest polynomials in s = t/T (textbook smoothstep polynomials)
def _septic_closed(s):
    return 35 * s ** 4 - 84 * s ** 5 + 70 * s ** 6 - 20 * s ** 7


def _nonic_closed(s):
    return 126 * s ** 5 - 420 * s ** 6 + 540 * s ** 7 - 315 * s ** 8 + 70 * s ** 9


@pytest.mark.parametrize('make, closed, peak, n_zero', [
    (septic, _septic_closed, 35 / 16, 3),
    (nonic, _nonic_closed, 315 / 128, 4),
])
@pytest.mark.parametrize('start, goal, T', [(0.0, PI / 2, 0.5), (PI / 2, -PI / 2, 0.4), (1.0, 1.5, 2.0)])
def test_rest_to_rest_polynomials(make, closed, peak, n_zero, start, goal, T):
    poly = make((start,), (goal,), T)
    delta = goal - start
    s = np.linspace(0.0, 1.0, 2001)
    samples = np.array([poly.sample(si * T) for si in s])
    np.testing.assert_allclose(samples[:, 0], start + delta * closed(s), atol=1e-12)
    # rest at both ends: velocity, acceleration, jerk (and snap for the nonic) are zero
    for end in (poly.sample(0.0), poly.sample(T)):
        np.testing.assert_allclose(end[1:1 + n_zero], 0.0, atol=1e-9 * max(1.0, abs(delta) / T ** 4))
    np.testing.assert_allclose(poly.sample(T).position, goal, atol=1e-12)
    # peak velocity at mid-move
    np.testing.assert_allclose(np.max(np.abs(samples[:, 1])), peak * abs(delta) / T, rtol=1e-9)
    np.testing.assert_allclose(abs(poly.sample(T / 2).velocity), peak * abs(delta) / T, rtol=1e-12)


@pytest.mark.parametrize('traj, before, after, t_lo, t_hi', [
    (septic((0.2,), (1.0,), 0.5), 0.2, 1.0, 0.0, 0.5),
    (nonic((0.2,), (-1.0,), 0.5), 0.2, -1.0, 0.0, 0.5),
    (RestToRest(0.2, 1.0, 0.5, t0=1.0), 0.2, 1.0, 1.0, 1.5),
    (SmoothStepSequence([(1.0, PI / 4)], 0.6), 0.0, PI / 4, 1.0, 1.6),
])
def test_holds_are_at_rest(traj, before, after, t_lo, t_hi):
    """Outside a move every derivative is zero, also the snap a septic does not match at its ends.

    A hold that reported the end snap would look like a moving reference to the shaper.
    """
    for t in (t_lo - 1.0, t_lo - 1e-9):
        s = traj.sample(t)
        np.testing.assert_allclose(s.position, before, atol=1e-12)
        assert tuple(s[1:]) == (0.0, 0.0, 0.0, 0.0)
    for t in (t_hi + 1e-9, t_hi + 5.0):
        s = traj.sample(t)
        np.testing.assert_allclose(s.position, after, atol=1e-12)
        assert tuple(s[1:]) == (0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize('m', [1, 2, 3, 4, 5])
def test_boundary_polynomial_meets_general_end_conditions(m):
    rng = np.random.default_rng(m)
    start, end = rng.normal(size=m), rng.normal(size=m)
    T = 0.8
    poly = boundary_polynomial(start, end, T, m)
    np.testing.assert_allclose(poly.sample(0.0)[:m], start, atol=1e-10)
    np.testing.assert_allclose(poly.sample(T)[:m], end, atol=1e-9)


@pytest.mark.parametrize('phase, offset', [(0.0, 0.0), (0.7, -0.2)])
def test_cosine_derivatives_are_analytic(phase, offset):
    a, w = 1.3, 2.0
    c = Cosine(a, w, phase, offset)
    t = np.linspace(0, 7, 50)
    got = np.array([c.sample(ti) for ti in t])
    arg = w * t + phase
    want = np.stack([offset + a * np.cos(arg), -a * w * np.sin(arg), -a * w ** 2 * np.cos(arg),
                     a * w ** 3 * np.sin(arg), a * w ** 4 * np.cos(arg)], axis=1)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_paper_cases():
    c1 = paper_case1()
    assert [c1.sample(t).position for t in (0.0, 4.999, 5.0, 9.9)] == [PI / 2, PI / 2, -PI / 2, -PI / 2]
    assert c1.sample(-0.1).position == 0.0
    np.testing.assert_allclose(paper_case2().sample(1.0), [math.cos(1), -math.sin(1), -math.cos(1),
                                                           math.sin(1), math.cos(1)])


# --- PointTrajectory ---------------------------------------------------------------------

TIMES = [0.5, 1.0, 1.8, 2.2, 3.0]
POS = [0.0, 0.7, -0.4, -0.4, 1.0]
VEL = [0.0, 1.5, -0.5, 0.2, 0.0]
ACC = [0.0, -3.0, 2.0, 0.0, 0.0]


def _dense(traj, t):
    return np.array([traj.sample(ti) for ti in t])


@pytest.mark.parametrize('kind', ['linear', 'cubic', 'quintic'])
def test_point_trajectory_matches_independent_splines(kind):
    """Between points: np.interp / scipy's Hermite splines, as the JTC interpolates."""
    if kind == 'linear':
        traj = PointTrajectory(TIMES, POS)
        ref = lambda t, nu=0: np.interp(t, TIMES, POS) if nu == 0 else None  # noqa: E731
    elif kind == 'cubic':
        traj = PointTrajectory(TIMES, POS, VEL)
        spline = CubicHermiteSpline(TIMES, POS, VEL)
        ref = lambda t, nu=0: spline(t, nu)  # noqa: E731
    else:
        traj = PointTrajectory(TIMES, POS, VEL, ACC)
        spline = BPoly.from_derivatives(TIMES, [[p, v, a] for p, v, a in zip(POS, VEL, ACC)])
        ref = lambda t, nu=0: spline(t, nu)  # noqa: E731
    t = np.linspace(TIMES[0], TIMES[-1], 401)
    got = _dense(traj, t)
    np.testing.assert_allclose(got[:, 0], ref(t), atol=1e-10)
    if kind != 'linear':
        for nu in (1, 2, 3):
            # scipy takes one-sided values at knots; compare off the knots
            inner = ~np.isin(t, TIMES)
            np.testing.assert_allclose(got[inner, nu], ref(t[inner], nu), atol=1e-7, err_msg=f'nu={nu}')
    else:
        slopes = np.diff(POS) / np.diff(TIMES)
        idx = np.clip(np.searchsorted(TIMES, t, side='right') - 1, 0, len(TIMES) - 2)
        np.testing.assert_allclose(got[:, 1], slopes[idx], atol=1e-12)
        np.testing.assert_allclose(got[:, 2:], 0.0)


@pytest.mark.parametrize('with_vel, with_acc', [(False, False), (True, False), (True, True)])
def test_point_trajectory_passes_through_points(with_vel, with_acc):
    traj = PointTrajectory(TIMES, POS, VEL if with_vel else None, ACC if with_acc else None)
    assert traj.duration == TIMES[-1]
    for i, t in enumerate(TIMES):
        s = traj.sample(t)
        np.testing.assert_allclose(s.position, POS[i], atol=1e-12)
        if with_vel:
            np.testing.assert_allclose(s.velocity, VEL[i], atol=1e-9)
        if with_acc:
            np.testing.assert_allclose(s.acceleration, ACC[i], atol=1e-8)


def test_point_trajectory_holds_before_and_after():
    traj = PointTrajectory(TIMES, POS, VEL, ACC)
    assert tuple(traj.sample(0.0)) == (POS[0], 0.0, 0.0, 0.0, 0.0)
    assert tuple(traj.sample(0.49)) == (POS[0], 0.0, 0.0, 0.0, 0.0)
    assert tuple(traj.sample(3.01)) == (POS[-1], 0.0, 0.0, 0.0, 0.0)
    assert tuple(traj.sample(100.0)) == (POS[-1], 0.0, 0.0, 0.0, 0.0)
    single = PointTrajectory([1.0], [0.3])
    assert [single.sample(t).position for t in (0.0, 1.0, 5.0)] == [0.3, 0.3, 0.3]


@pytest.mark.parametrize('kwargs, field', [
    (dict(times=[0, 1, 1], positions=[0, 1, 2]), 'times'),
    (dict(times=[0, 2, 1], positions=[0, 1, 2]), 'times'),
    (dict(times=[], positions=[]), 'times'),
    (dict(times=[-1, 1], positions=[0, 1]), 'times'),
    (dict(times=[0, float('nan')], positions=[0, 1]), 'times'),
    (dict(times=[0, 1], positions=[0, 1, 2]), 'positions'),
    (dict(times=[0, 1], positions=[0, float('inf')]), 'positions'),
    (dict(times=[0, 1], positions=[0, 1], velocities=[0]), 'velocities'),
    (dict(times=[0, 1], positions=[0, 1], velocities=[0, float('nan')]), 'velocities'),
    (dict(times=[0, 1], positions=[0, 1], velocities=[0, 0], accelerations=[0, 1, 2]), 'accelerations'),
    (dict(times=[0, 1], positions=[0, 1], accelerations=[0, 0]), 'accelerations'),
    (dict(times=[0, 1], positions='ab'), 'positions'),
])
def test_point_trajectory_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PointTrajectory(**kwargs)


# --- specs ---------------------------------------------------------------------------------

SPEC_CASES = [
    ({'kind': 'steps', 'steps': [[0, 1.5708], [5, -1.5708]], 'initial': 0},
     StepSequence([(0, 1.5708), (5, -1.5708)], 0.0)),
    ({'kind': 'steps', 'steps': [[0, 'pi/2'], [5, '-pi/2']]}, paper_case1()),
    ({'kind': 'smooth-steps', 'steps': [[0, 'pi/2'], [5, '-pi/2']], 'move_duration': 0.5},
     SmoothStepSequence([(0, PI / 2), (5, -PI / 2)], 0.5)),
    ({'kind': 'cosine', 'amplitude': 1, 'omega': 1}, paper_case2()),
    ({'kind': 'cosine', 'amplitude': 0.5, 'omega': 2, 'phase': 0.1, 'offset': 0.2}, Cosine(0.5, 2, 0.1, 0.2)),
    ({'kind': 'constant', 'value': 0.3}, Constant(0.3)),
    ({'kind': 'rest-to-rest', 'start': 0.1, 'goal': 1.0, 'duration': 0.5, 't0': 1.0},
     RestToRest(0.1, 1.0, 0.5, 1.0)),
    ({'kind': 'points', 'points': [{'t': 0, 'position': 0, 'velocity': 0},
                                   {'t': 1, 'position': 1, 'velocity': 0.5}, {'t': 2, 'position': 0, 'velocity': 0}]},
     PointTrajectory([0, 1, 2], [0, 1, 0], [0, 0.5, 0])),
    ({'kind': 'paper-case1'}, paper_case1()),
]


@pytest.mark.parametrize('spec, direct', SPEC_CASES)
def test_spec_builds_the_same_trajectory(spec, direct):
    traj = trajectory_from_spec(spec)
    for t in np.linspace(-0.5, 7.0, 61):
        np.testing.assert_allclose(traj.sample(t), direct.sample(t), atol=1e-12, err_msg=f't={t}')


@pytest.mark.parametrize('spec, key', [
    ({'steps': [[0, 1]]}, 'trajectory.kind'),
    ({'kind': 'sawtooth'}, 'trajectory.kind'),
    ({'kind': 'cosine', 'amplitud': 1}, 'trajectory.amplitud'),
    ({'kind': 'steps'}, 'trajectory.steps'),
    ({'kind': 'steps', 'steps': [[0]]}, r'trajectory.steps\[0\]'),
    ({'kind': 'steps', 'steps': [[0, 'pie']]}, r'trajectory.steps\[0\]\[1\]'),
    ({'kind': 'steps', 'steps': [[1, 0], [1, 2]]}, 'trajectory.steps'),
    ({'kind': 'constant', 'value': 'x'}, 'trajectory.value'),
    ({'kind': 'rest-to-rest', 'goal': 1}, 'trajectory.duration'),
    ({'kind': 'rest-to-rest', 'goal': 1, 'duration': 0}, 'trajectory.duration'),
    ({'kind': 'smooth-steps', 'steps': [[0, 1]], 'move_duration': -1}, 'trajectory.move_duration'),
    ({'kind': 'points', 'points': [{'t': 0}]}, r'trajectory.points\[0\].position'),
    ({'kind': 'points', 'points': [{'t': 0, 'position': 0, 'speed': 1}]}, r'trajectory.points\[0\].speed'),
    ({'kind': 'points', 'points': [{'t': 0, 'position': 0, 'velocity': 0}, {'t': 1, 'position': 1}]},
     r'trajectory.points\[1\].velocity'),
    ({'kind': 'points', 'points': [{'t': 1, 'position': 0}, {'t': 0, 'position': 1}]}, 'times'),
    ('cosine', 'trajectory'),
])
def test_bad_spec_names_the_key(spec, key):
    with pytest.raises(ValueError, match=key):
        trajectory_from_spec(spec)


@pytest.mark.parametrize('traj, duration, want', [
    (paper_case1(), 10.0, [(0, 5, 0, PI / 2), (5, 10, PI / 2, -PI / 2)]),
    (paper_case1(), 4.0, [(0, 4, 0, PI / 2)]),
    (SmoothStepSequence([(0, PI / 2), (5, -PI / 2)]), 10.0, [(0, 5, 0, PI / 2), (5, 10, PI / 2, -PI / 2)]),
    # a "step" to the value already held extends the previous segment
    (StepSequence([(0, 1.0), (2, 1.0), (4, 0.0)]), 6.0, [(0, 4, 0, 1.0), (4, 6, 1.0, 0.0)]),
    (StepSequence([(0, 0.0), (1, 0.5)]), 3.0, [(1, 3, 0.0, 0.5)]),
    (RestToRest(0.2, 1.0, 0.5, t0=1.0), 4.0, [(1, 4, 0.2, 1.0)]),
    (Cosine(), 10.0, []),
    (Constant(0.3), 10.0, []),
    (PointTrajectory([0, 1], [0, 1]), 10.0, []),
])
def test_segments_of(traj, duration, want):
    got = segments_of(traj, duration)
    assert len(got) == len(want)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, atol=1e-12)
