"""The min-time planner (shaper.mode: min-time): flat feed-forward, voltage-optimal shape, case 1, robustness.

The physical limit of case 1 (shared/paper-notes.md, direct minimum-time optimal control of
eq. (7) outside the project): 0.270 s / 0.324 s into the 2 % band with |u| <= 12 V and d known.
"""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fjm_description.config import ConfigError, PlantConfig, ShaperConfig, SynergeticConfig, check
from fjm_sim.encoder import Encoder
from fjm_sim.plant import Plant, dynamics, rk4_step
from fjm_controller.experiment import run_experiment
from fjm_controller.loop import ControlLoop
from fjm_controller.shape_table import OMEGA_T, SHAPES
from fjm_controller.shaper import (ReferenceShaper, elastic_mode, feedforward_voltage, merge_polynomial,
                                   plan_min_time, stretch_factor, voltage_optimal_shape)
from fjm_controller.trajectories import PointTrajectory, ReferenceSample, StepSequence, nonic

COUNT = 2 * math.pi / 4000          # one link-encoder count, rad
PLANT = PlantConfig()
DT = 0.0025
MIN_TIME = SynergeticConfig(shaper=ShaperConfig(mode='min-time'))
LIMIT = PLANT.u_max - MIN_TIME.shaper.voltage_margin


def dense_voltage(poly, offset=0.0, d_hat=0.0, n=4001, plant=PLANT):
    """u_ff of ``offset + poly`` on n points (V), with the polynomial's own derivatives."""
    s = np.array([poly.sample(t) for t in np.linspace(0.0, poly.duration, n)])
    return feedforward_voltage(plant, s[:, 0] + offset, s[:, 1], s[:, 2], s[:, 4], d_hat)


# --- the flat feed-forward -----------------------------------------------------------------

def test_feedforward_voltage_moves_the_plant_along_the_reference_open_loop():
    """Applied open loop from the flat initial state, u_ff makes eq. (7) (fjm_sim's RK4) follow the reference."""
    move = nonic((0.2,), (1.4,), 0.6)
    d = 30.0
    p = PLANT
    x = (0.2, 0.0, 0.2 + p.mgl * math.sin(0.2) / p.k, 0.0)       # at rest, the spring holds gravity
    worst = 0.0
    h = DT / 20
    for i in range(int(0.6 / h)):
        t = i * h
        r = move.sample(t + h / 2)
        u = feedforward_voltage(p, r[0], r[1], r[2], r[4], d_hat=d)
        x = rk4_step(lambda _, y: dynamics(y, u, d, p), t, x, h)
        worst = max(worst, abs(x[0] - move.sample(t + h)[0]))
    assert worst < 2e-4       # rad, over a 1.2 rad move: the only error is the held voltage


def test_feedforward_voltage_at_rest_holds_gravity_and_the_disturbance():
    """At rest at x1 the motor must give N u = mgl sin x1 - d (link and motor equilibria of eq. (7))."""
    for x1 in (-2.0, 0.0, 0.7, math.pi / 2):
        u = feedforward_voltage(PLANT, x1, 0.0, 0.0, 0.0, d_hat=50.0)
        assert u == pytest.approx((PLANT.mgl * math.sin(x1) - 50.0) / PLANT.N, abs=1e-12)


# --- the voltage-optimal shape -------------------------------------------------------------

@pytest.mark.parametrize('omega_t', [3.0, 4.5, 6.0])
def test_voltage_optimal_shape_is_rest_to_rest_without_overshoot_and_beats_the_nonic(omega_t):
    duration = omega_t / elastic_mode(PLANT)
    shape = merge_polynomial((-1.0, 0, 0, 0, 0), duration, elastic_mode(PLANT))   # correction 1 -> 0 ...
    start, end = shape.sample(0.0), shape.sample(duration)
    np.testing.assert_allclose(start, (-1.0, 0, 0, 0, 0), atol=1e-6)
    # at rest at the end, to the round-off of the power basis (relative to the move's own scale D/T^k)
    np.testing.assert_allclose(np.array(end[:4]) * duration ** np.arange(4), 0.0, atol=1e-5)
    # ... a rest-to-rest move 0 -> 1 of the reference, never beyond the target
    pos = np.array([shape.sample(t)[0] for t in np.linspace(0, duration, 801)]) + 1.0
    assert pos.min() >= -1e-9 and pos.max() <= 1.0 + 1e-9
    # the voltage of the linearised move (no gravity): at least 15 % below the nonic of the same duration
    flat = dataclasses.replace(PLANT, m=0.0)
    ours = np.abs(dense_voltage(shape, plant=flat)).max()
    nonic_peak = np.abs(dense_voltage(nonic((0.0,), (1.0,), duration), plant=flat)).max()
    assert ours < 0.85 * nonic_peak


def test_shape_table_is_the_linear_programme():
    """fjm_controller/shape_table.py (scripts/shape_table.py) still holds the LP's solutions."""
    assert tuple(OMEGA_T) == tuple(dict.fromkeys(OMEGA_T))
    for i in (2, 7):
        np.testing.assert_allclose(SHAPES[i], voltage_optimal_shape(OMEGA_T[i]), rtol=1e-6, atol=1e-3)


# --- the planner ---------------------------------------------------------------------------

@pytest.mark.parametrize('start, goal, d_hat', [(0.0, math.pi / 2, 0.0), (math.pi / 2, -math.pi / 2, 43.0),
                                                (-math.pi, math.pi, 50.0), (0.3, 0.31, 0.0)])
def test_min_time_plan_keeps_the_voltage_and_is_the_shortest_that_does(start, goal, d_hat):
    c0 = (start - goal, 0.0, 0.0, 0.0, 0.0)
    raw = ReferenceSample(goal)
    plan, info = plan_min_time(c0, raw, PLANT, d_hat, LIMIT, 20.0)
    assert info.feasible
    u = dense_voltage(plan, goal, d_hat)
    v = np.array([plan.sample(t)[1] for t in np.linspace(0, plan.duration, 2001)])
    assert np.abs(u).max() <= LIMIT * 1.01 and np.abs(v).max() <= 20.0 * 1.01
    shorter = merge_polynomial(c0, 0.97 * plan.duration, elastic_mode(PLANT))
    u_short = np.abs(dense_voltage(shorter, goal, d_hat)).max()
    v_short = max(abs(shorter.sample(t)[1]) for t in np.linspace(0, shorter.duration, 2001))
    assert u_short > LIMIT or v_short > 20.0          # 3 % faster breaks a limit


def test_min_time_merge_from_a_moving_state_meets_its_ends():
    """A merge that starts moving (a new setpoint mid-move) continues exactly and ends on the raw reference."""
    c0 = (0.3, -2.0, 5.0, 10.0, -40.0)
    raw = ReferenceSample(1.0, 0.0, -1.0, 0.0, 1.0)
    plan, info = plan_min_time(c0, raw, PLANT, 0.0, LIMIT, 20.0)
    assert info.feasible
    np.testing.assert_allclose(plan.sample(0.0), c0, atol=1e-6)
    np.testing.assert_allclose(np.array(plan.sample(plan.duration)[:3]) * plan.duration ** np.arange(3), 0.0,
                               atol=1e-5)


def test_an_offset_above_the_limit_gives_the_least_bad_plan_not_a_crash():
    """|d_hat|/N above u_max - margin: no timing fits; the plan says so and still moves to the goal."""
    plan, info = plan_min_time((-1.0, 0, 0, 0, 0), ReferenceSample(1.0), PLANT, 400.0, LIMIT, 20.0)
    assert not info.feasible and math.isfinite(info.duration) and info.duration > 0
    assert abs(plan.sample(plan.duration)[0]) < 1e-6


def test_shaper_modes_are_validated_and_fixed_is_the_default():
    assert ShaperConfig().mode == 'fixed'
    check('shaper.mode', 'min-time')
    with pytest.raises(ConfigError, match=r"shaper.mode = 'fast' is outside the allowed range one of 'fixed', "):
        check('shaper.mode', 'fast')
    with pytest.raises(ConfigError, match='shaper.voltage_margin'):
        check('shaper.voltage_margin', -1.0)


# --- JointTrajectory timing ----------------------------------------------------------------

def test_an_infeasible_trajectory_timing_is_stretched_by_the_least_factor():
    traj = PointTrajectory([0.0, 0.15], [0.0, math.pi / 2], [0.0, 0.0], [0.0, 0.0])   # quintic, 0.15 s
    sh = ReferenceShaper(MIN_TIME.shaper, PLANT)
    out = sh.fit_trajectory(traj)
    f = sh.last_stretch
    assert sh.stretched_trajectories == 1 and f > 1.5
    assert out.times == pytest.approx([0.0, 0.15 * f])

    def peak(tr):
        s = np.array([tr.sample(t) for t in np.linspace(0, tr.duration, 3001)])
        return np.abs(feedforward_voltage(PLANT, s[:, 0], s[:, 1], s[:, 2], s[:, 4])).max()

    assert peak(out) <= LIMIT * 1.01
    assert peak(traj.scaled(0.97 * f)) > LIMIT          # the least factor: 3 % less does not fit
    # a feasible timing is left alone, and the fixed mode never stretches
    slow = PointTrajectory([0.0, 2.0], [0.0, 0.5], [0.0, 0.0], [0.0, 0.0])
    assert sh.fit_trajectory(slow) is slow and sh.stretched_trajectories == 1
    fixed = ReferenceShaper(ShaperConfig(), PLANT)
    assert fixed.fit_trajectory(traj) is traj and fixed.stretched_trajectories == 0


def test_stretch_factor_of_a_hopeless_offset_is_bounded():
    traj = PointTrajectory([0.0, 1.0], [0.0, 0.1])
    assert stretch_factor(traj, PLANT, 1000.0, LIMIT, 20.0) == 64.0


# --- case 1 --------------------------------------------------------------------------------

_RUNS = {}


def case1(controller='synergetic', mode='min-time', k1=None):
    key = (controller, mode, k1)
    if key not in _RUNS:
        _RUNS[key] = run_experiment('paper-step', controller=controller, measurement='encoder',
                                    shaper_mode=mode, plots=False,
                                    parameters=None if k1 is None else {'synergetic.k1': k1})
    return _RUNS[key]


#: 1/s: the reaching law's linear gain (eq. (10)) for min-time moves; the paper's 100 lets d_hat reach
#: only 11 of the 50 N*m by the end of a 0.31 s move, and the link overshoots by 0.53 %
MIN_TIME_K1 = 200.0


@pytest.mark.parametrize('controller, k1', [('synergetic', MIN_TIME_K1), ('lqr', None)])
def test_min_time_case1_settles_within_the_targets(controller, k1):
    """Encoders + Kalman observer, d = 50 N*m, 12 V: Ts <= 0.34 / 0.39 s (about 1.2 x the limit 0.270 / 0.324 s)."""
    res = case1(controller, k1=k1)
    m = res.metrics
    seg = m['segments']
    assert seg[0]['settling_time_s'] <= 0.34 and seg[1]['settling_time_s'] <= 0.39
    for s in seg:
        assert abs(s['steady_state_error_rad']) <= COUNT
        assert s['overshoot_pct'] <= 0.5
    assert m['max_abs_u_V'] <= 12.0 and m['u_total_variation_V'] <= 200.0
    assert res.options['saturated_ticks'] == 0 and res.faults == 0


def test_a_faster_reaching_law_takes_the_min_time_overshoot_back_at_the_same_speed():
    """The paper's k1 = 100 against 200: d_hat follows d faster, so the link rests less far past the target."""
    paper, fast = case1().metrics['segments'], case1(k1=MIN_TIME_K1).metrics['segments']
    assert fast[0]['overshoot_pct'] < paper[0]['overshoot_pct'] - 0.03
    for a, b in zip(paper, fast):
        assert b['settling_time_s'] == pytest.approx(a['settling_time_s'], abs=0.005)


def test_min_time_is_faster_than_the_fixed_merge_on_both_steps():
    fixed, fast = case1(mode='fixed').metrics['segments'], case1().metrics['segments']
    for a, b in zip(fixed, fast):
        assert b['settling_time_s'] < a['settling_time_s'] - 0.02


def test_a_law_without_feed_forward_gets_fixed_merges_in_min_time_mode():
    """PID follows no reference acceleration: a min-time plan left it behind (0 -> pi/2 overshot to 2.2 rad).

    In min-time mode it must move as in fixed mode: both steps of case 1 settle, with the
    overshoot of its fixed-mode Table 1 row (3.4 / 1.7 %) and the link never past 1.1 x pi/2.
    """
    fast, fixed = case1('pid'), case1('pid', mode='fixed')
    for a, b in zip(fast.metrics['segments'], fixed.metrics['segments']):
        assert a['settling_time_s'] is not None and a['overshoot_pct'] < 5.0
        assert a['settling_time_s'] == pytest.approx(b['settling_time_s'], abs=0.0025)
    assert np.abs(fast.data['x1']).max() < 1.1 * math.pi / 2 and fast.faults == 0


# --- no divergence -------------------------------------------------------------------------

def closed_loop(true_plant, model, steps, duration, initial, controller='synergetic', d=50.0, gains=MIN_TIME):
    """Encoders + Kalman + ControlLoop(model) on fjm_sim's Plant(true_plant); returns t, x_sp, x1, u arrays."""
    plant = Plant(true_plant, (initial, 0.0, initial + true_plant.mgl * math.sin(initial) / true_plant.k, 0.0),
                  disturbance=lambda t: d, substeps=10)
    link = Encoder.from_config(true_plant.link_encoder)
    motor = Encoder.from_config(true_plant.motor_encoder)
    loop = ControlLoop(model, gains, controller=controller)
    loop.reset(link.measure(plant.x[0]), motor.measure(plant.x[2]))
    traj = StepSequence(steps, initial=initial)
    n = int(round(duration / DT))
    rows = np.empty((n, 4))
    for k in range(n):
        t = k * DT
        out = loop.step(link.measure(plant.x[0]), motor.measure(plant.x[2]), traj.sample(t), DT)
        assert not out.fault
        rows[k] = (t, traj.value_at(t), plant.x[0], out.u)
        plant.step(out.u, DT)
    return rows.T


@settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(start=st.floats(-math.pi, math.pi), goal=st.floats(-math.pi, math.pi), d=st.sampled_from([0.0, 50.0]))
def test_no_step_between_minus_pi_and_pi_diverges(start, goal, d):
    """From rest anywhere in [-pi, pi] to anywhere in [-pi, pi] (steps up to 2 pi), d = 0 or 50 N*m."""
    t, _, x1, u = closed_loop(PLANT, PLANT, [(0.3, goal)], 2.3, start, d=d)
    lo, hi = min(start, goal), max(start, goal)
    assert x1.min() > lo - 0.05 and x1.max() < hi + 0.05                  # no run-away
    assert np.abs(x1[t > 2.0] - goal).max() < 0.01                          # arrived and stays
    assert np.abs(u).max() <= PLANT.u_max


# Fixed draws of +-20 % errors of what the controller believes (m, k, J, I, l, N), as factors
# true / believed, with the voltage margin each needs. The first two hold with the default 2 V.
# The last two (N and k 20 % low, J 20 % high: the plant needs up to 1.5 x the planned voltage)
# diverge with 2 V for both controllers, and hold with 7 V (6 V is enough for the synergetic law;
# measured, docs/planner.md).
MODEL_ERRORS = [
    pytest.param(dict(m=0.8, k=1.2, J=0.8, I=1.2, l=0.8, N=1.2), 2.0, id='N+20,k+20,J-20-margin2'),
    pytest.param(dict(m=1.2, k=1.2, J=0.8, I=0.8, l=1.2, N=1.2), 2.0, id='N+20,k+20,J-20,I-20-margin2'),
    pytest.param(dict(m=1.2, k=0.8, J=1.2, I=0.8, l=1.2, N=0.8), 7.0, id='N-20,k-20,J+20,I-20-margin7'),
    pytest.param(dict(m=0.8, k=0.8, J=1.2, I=1.2, l=0.8, N=0.8), 7.0, id='N-20,k-20,J+20,I+20-margin7'),
]


@pytest.mark.parametrize('controller', ['synergetic', 'lqr'])
@pytest.mark.parametrize('error, margin', MODEL_ERRORS)
def test_min_time_case1_does_not_diverge_with_20_percent_model_errors(error, margin, controller):
    """The true plant is off by 20 % in each parameter; the controller and the planner use the nominal model.

    Not diverging (a divergent run spins the link by tens of radians): the link stays within
    0.5 rad beyond the targets and, over the last 0.5 s of each 2.5 s segment, rests within
    0.15 rad of its target, moving by less than 0.05 rad. Converging is all this asks: with
    these errors the overshoot reaches 0.42 rad and the adaptive law is left up to 0.10 rad off
    after 2.5 s (d_hat still converging; docs/planner.md).
    """
    true = dataclasses.replace(PLANT, **{k: getattr(PLANT, k) * v for k, v in error.items()})
    gains = SynergeticConfig(shaper=ShaperConfig(mode='min-time', voltage_margin=margin))
    t, _, x1, u = closed_loop(true, PLANT, [(0.0, math.pi / 2), (2.5, -math.pi / 2)], 5.0, 0.0,
                              controller=controller, gains=gains)
    assert np.abs(x1).max() < math.pi / 2 + 0.5
    for t_end, target in ((2.5, math.pi / 2), (5.0, -math.pi / 2)):
        rest = x1[(t > t_end - 0.5) & (t < t_end)]
        assert np.abs(rest - target).max() < 0.15 and np.ptp(rest) < 0.05


# --- live: the controller says on /diagnostics that it stretched a JointTrajectory ----------

pytest_plugins = ('nodeproc',)   # the `procs` fixture: node processes, always reaped


def test_the_controller_node_reports_a_stretched_trajectory_on_diagnostics(procs):
    """A 2-point /fjm/reference 0 -> pi/2 in 0.15 s to a min-time controller: counted and its factor > 1.5."""
    pytest.importorskip('rclpy')
    from builtin_interfaces.msg import Duration
    from diagnostic_msgs.msg import DiagnosticArray
    from nodeproc import CONFIG, Probe
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    files = [CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml', CONFIG / 'pid.yaml']
    procs.start('synergetic', params_files=files, params={'shaper.mode': 'min-time'})
    with Probe('stretch_probe') as probe:
        diag = probe.subscribe('/diagnostics', DiagnosticArray)
        procs.wait_for(lambda: probe.count_subscribers('/fjm/reference') > 0, 30, 'the controller to come up')

        def values():
            for m in reversed(diag.messages()):
                for s in m.status:
                    if s.name == 'synergetic':
                        return {kv.key: kv.value for kv in s.values}
            return {}

        assert probe.wait_for(lambda: values().get('trajectories_stretched') == '0', timeout=30)
        pts = [JointTrajectoryPoint(positions=[0.0], velocities=[0.0], accelerations=[0.0],
                                    time_from_start=Duration(sec=0, nanosec=0)),
               JointTrajectoryPoint(positions=[math.pi / 2], velocities=[0.0], accelerations=[0.0],
                                    time_from_start=Duration(sec=0, nanosec=150_000_000))]
        probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'], points=pts))
        assert probe.wait_for(lambda: values().get('trajectories_stretched') == '1', timeout=30)
        factor = float(values()['last_stretch_factor'])
        expected = stretch_factor(PointTrajectory([0.0, 0.15], [0.0, math.pi / 2], [0.0, 0.0], [0.0, 0.0]),
                                  PLANT, 0.0, LIMIT, 20.0)
        assert factor == pytest.approx(expected, rel=1e-5) and factor > 1.5
