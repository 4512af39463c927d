"""Reference shaper, state estimators, the control loop's bad-input handling, and the config loader."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from fjm_description.config import (RANGES, ConfigError, PlantConfig, ShaperConfig, SynergeticConfig,
                                    check, default_parameters, load_plant_config, load_pid_config,
                                    load_synergetic_config)
from fjm_sim.encoder import Encoder
from fjm_sim.plant import Plant
from fjm_controller.estimator import FiniteDifference, KalmanObserver, LevantDifferentiator
from fjm_controller.loop import ControlLoop
from fjm_controller.shaper import ReferenceShaper
from fjm_controller.trajectories import (NONIC_PEAK_ACCELERATION, NONIC_PEAK_VELOCITY, Cosine, ReferenceSample,
                                         StepSequence)

DT = 0.0025


def shaped(raw, t_end, cfg=ShaperConfig(), start=0.0):
    sh = ReferenceShaper(cfg)
    sh.reset(start)
    ts = np.arange(1, int(t_end / DT) + 1) * DT
    return ts, np.array([sh.update(raw.sample(t), t) for t in ts])


# --- shaper ----------------------------------------------------------------------------------

@settings(max_examples=30, deadline=None, derandomize=True)
@given(goal=st.floats(-6.0, 6.0), start=st.floats(-1.0, 1.0))
def test_a_raw_step_becomes_a_smooth_move_within_the_limits(goal, start):
    assume(abs(goal - start) > 1e-3)
    cfg = ShaperConfig()
    ts, out = shaped(StepSequence([(0.0, goal)]), 3.0, cfg, start)
    # continuous: no sample-to-sample jump beyond what the peak velocity allows
    assert np.abs(np.diff(out[:, 0])).max() <= cfg.max_velocity * DT * 1.01
    assert np.abs(out[:, 1]).max() <= cfg.max_velocity * 1.001
    assert np.abs(out[:, 2]).max() <= cfg.max_acceleration * 1.001
    # arrives, at rest, in the planned time
    duration = max(cfg.min_duration, NONIC_PEAK_VELOCITY * abs(goal - start) / cfg.max_velocity,
                   math.sqrt(NONIC_PEAK_ACCELERATION * abs(goal - start) / cfg.max_acceleration))
    after = ts >= duration + DT
    np.testing.assert_allclose(out[after, 0], goal, atol=1e-9)
    np.testing.assert_allclose(out[after, 1:], 0.0, atol=1e-9)
    assert abs(out[ts < 0.8 * duration, 0][-1] - goal) > 1e-3 * abs(goal - start)  # and not before


def test_shaped_reference_derivatives_are_consistent():
    """Velocity, acceleration, jerk and snap of the output are the time derivatives of its position
    (the snap away from the ends of the merges, 0.3 s and 0.8 s, where the next derivative has a
    kink that central differences smear); the snap does not jump at the re-plan."""
    ts, out = shaped(StepSequence([(0.0, 1.0), (0.3, -0.5)]), 1.5)
    keep = slice(2, -2)
    away = (np.abs(ts - 0.3) > 2.5 * DT) & (np.abs(ts - 0.8) > 2.5 * DT)
    for k in range(4):
        numeric = np.gradient(out[:, k], DT)[keep]
        m = away[keep] if k == 3 else np.ones(numeric.size, bool)
        np.testing.assert_allclose(numeric[m], out[keep, k + 1][m], atol=2e-2 * np.abs(out[:, k + 1]).max())
    dsnap = np.abs(np.diff(out[:, 4]))
    at_replan = dsnap[np.abs(ts[1:] - 0.3) < 1.5 * DT].max()
    assert at_replan <= dsnap[np.abs(ts[1:] - 0.3) > 2.5 * DT].max()


def test_shaper_merges_onto_a_moving_reference_and_then_passes_it_through():
    raw = Cosine(1.0, 1.0)
    ts, out = shaped(raw, 3.0)
    np.testing.assert_allclose(out[0, 0], 0.0, atol=1e-3)  # starts where the link is
    late = ts > 0.6
    expected = np.array([raw.sample(t) for t in ts[late]])
    np.testing.assert_allclose(out[late], expected, atol=1e-12)


@pytest.mark.parametrize('steps', [[(0.0, 2.0), (0.2, -1.0)], [(0.0, 2.0), (0.1, 3.0)],
                                   [(0.0, math.pi / 2), (0.25, -math.pi / 2)]])
def test_a_change_of_setpoint_mid_move_stays_continuous_and_within_the_limits(steps):
    """A new setpoint in the middle of a move re-plans from the move's velocity and
    acceleration: no jump, and the merge stays within max_velocity / max_acceleration (the
    duration for a merge from rest alone asked for 181 rad/s^2 in the first case)."""
    cfg = ShaperConfig()
    ts, out = shaped(StepSequence(steps), 3.0, cfg)
    dt = ts[1] - ts[0]
    assert np.abs(np.diff(out[:, 1])).max() <= 1.01 * cfg.max_acceleration * dt   # velocity has no jump
    assert np.abs(out[:, 1]).max() <= 1.01 * cfg.max_velocity
    assert np.abs(out[:, 2]).max() <= 1.01 * cfg.max_acceleration
    np.testing.assert_allclose(out[-1, 0], steps[-1][1], atol=1e-9)


def test_disabled_shaper_passes_raw():
    sh = ReferenceShaper(ShaperConfig(enabled=False))
    sh.reset(0.0)
    assert sh.update(ReferenceSample(1.0), 0.0025) == ReferenceSample(1.0)


# --- estimators ------------------------------------------------------------------------------

def _encoder_run(estimator, t_end=2.0, u_fn=lambda t: 2.0 * math.sin(4 * t), d=50.0):
    p = PlantConfig()
    plant = Plant(p, disturbance=lambda t: d)
    e1, e3 = Encoder.from_config(p.link_encoder), Encoder.from_config(p.motor_encoder)
    estimator.reset(0.0, 0.0)
    rows = []
    u = 0.0
    for k in range(int(t_end / DT)):
        x = plant.x
        xh = estimator.update(e1.measure(x[0]), e3.measure(x[2]), u, DT)
        rows.append((*x, *xh))
        u = u_fn(k * DT)
        plant.step(u, DT)
    return np.array(rows)


def test_kalman_observer_estimates_velocities_from_quantised_angles():
    """Under d = 50 N*m and a moving motor, x2 and x4 within a few % of their range, no bias."""
    est = KalmanObserver(PlantConfig())
    rows = _encoder_run(est)
    late = slice(len(rows) // 2, None)
    for i in (1, 3):
        err = rows[late, 4 + i] - rows[late, i]
        scale = np.abs(rows[late, i]).max()
        assert np.sqrt(np.mean(err ** 2)) < 0.03 * scale
    np.testing.assert_allclose(est.disturbance, 50.0, rtol=0.05)


def test_kalman_beats_differencing_on_velocity_noise():
    rms = {}
    for name, est in [('kalman', KalmanObserver(PlantConfig())),
                      ('levant', LevantDifferentiator()), ('difference', FiniteDifference())]:
        rows = _encoder_run(est)
        late = slice(len(rows) // 2, None)
        rms[name] = np.sqrt(np.mean((rows[late, 5] - rows[late, 1]) ** 2))
    assert rms['kalman'] < rms['levant'] < rms['difference']


# --- the loop: bad input never reaches the motor ---------------------------------------------

nonfinite = st.sampled_from([float('nan'), float('inf'), -float('inf')])


@settings(max_examples=100, deadline=None, derandomize=True)
@given(bad_field=st.integers(0, 3), value=nonfinite, controller=st.sampled_from(['synergetic', 'pid']))
def test_loop_gives_zero_volts_on_nonfinite_input_and_recovers(bad_field, value, controller):
    loop = ControlLoop(PlantConfig(), SynergeticConfig(), controller=controller)
    loop.reset(0.0, 0.0)
    args = [0.0, 0.0, ReferenceSample(1.0), DT]
    for _ in range(10):
        out = loop.step(*args)
    assert out.u != 0.0 and out.fault == ''
    if bad_field == 2:
        args[2] = ReferenceSample(value)
    else:
        args[bad_field if bad_field < 2 else 3] = value
    out = loop.step(*args)
    assert out.u == 0.0 and out.fault
    assert all(math.isfinite(v) for v in out[:10])
    good = loop.step(0.0, 0.0, ReferenceSample(1.0), DT)
    assert good.fault == '' and math.isfinite(good.u)


def test_loop_survives_garbage():
    loop = ControlLoop(PlantConfig(), SynergeticConfig())
    out = loop.step('a', None, (1, 2), DT)
    assert out.u == 0.0 and out.fault


# --- configuration ---------------------------------------------------------------------------

def test_shipped_configs_load_with_the_paper_values():
    p, g = load_plant_config(), load_synergetic_config()
    assert (p.m, p.k, p.J, p.I, p.g, p.l, p.N, p.u_max) == (0.25, 20.0, 1.0, 0.2, 9.81, 0.35, 30.0, 12.0)
    assert (g.K, g.T2, g.T3, g.c1, g.beta, g.k1, g.gamma) == (-90.0, 0.12, 0.12, 100.0, 0.9, 100.0, 0.01)
    assert g.control_period == 0.0025 and p.link_encoder.counts_per_rev == 4000
    assert load_pid_config().kp > 0


@pytest.mark.parametrize('key, value, allowed', [
    ('synergetic.beta', 1.2, '(0.5, 1)'), ('synergetic.beta', 0.5, '(0.5, 1)'),
    ('synergetic.K', 0.0, '(-inf, 0)'), ('synergetic.T2', -0.1, '(0, inf)'),
    ('plant.m', 0.0, '(0, inf)'), ('plant.k', 'stiff', '(0, inf)'),
    ('synergetic.manifold', 'curved', "'printed', 'tracking'"),
])
def test_bad_configuration_is_refused_naming_key_value_and_range(tmp_path, key, value, allowed):
    section, name = key.split('.')
    f = tmp_path / 'bad.yaml'
    f.write_text(f'/**:\n  ros__parameters:\n    {section}:\n      {name}: {value!r}\n'.replace("'", '"')
                 if isinstance(value, str) else f'/**:\n  ros__parameters:\n    {section}:\n      {name}: {value}\n')
    loader = load_plant_config if section == 'plant' else load_synergetic_config
    with pytest.raises(ConfigError) as err:
        loader(f)
    msg = str(err.value)
    assert key in msg and str(value) in msg and allowed in msg and str(f) in msg


def test_every_parameter_has_a_range_and_its_default_is_allowed():
    for name, value in default_parameters().items():
        assert name in RANGES, name
        check(name, value)


def test_not_a_parameter_file(tmp_path):
    f = tmp_path / 'x.yaml'
    f.write_text('- 1\n- 2\n')
    with pytest.raises(ConfigError, match='not a ROS 2 parameter file'):
        load_plant_config(f)
    with pytest.raises(ConfigError, match='cannot read'):
        load_plant_config(tmp_path / 'missing.yaml')


def test_config_dataclasses_are_immutable():
    with pytest.raises(dataclasses.FrozenInstanceError):
        PlantConfig().k = 3.0


def _case1_first_step():
    """Plant (d = 50 N*m), encoders, loop and the 0 -> pi/2 step of case 1, from rest at 0."""
    p = PlantConfig()
    plant = Plant(p, disturbance=lambda t: 50.0)
    e1, e3 = Encoder.from_config(p.link_encoder), Encoder.from_config(p.motor_encoder)
    loop = ControlLoop(p, SynergeticConfig())
    loop.reset(0.0, 0.0)
    return plant, e1, e3, loop, StepSequence([(0.0, math.pi / 2)])


def _stall_run(stall, t_stall, t_end=5.0):
    """Case 1's first step with the loop missing its ticks for ``stall`` s from ``t_stall``
    (0 = no stall) while the sim applies the last command, then 0 V after its 50 ms timeout.
    Returns the tick indices, the true link angles (rad) after each tick, and the set of faults."""
    plant, e1, e3, loop, traj = _case1_first_step()
    dt, t, u = DT, 0.0, 0.0
    ts, x1, faults = [], [], set()
    while t < t_end - DT / 2:
        if stall and abs(t - t_stall) < DT / 2:  # the stall
            plant.step(u, min(stall, 0.05))
            if stall > 0.05:
                plant.step(0.0, stall - 0.05)
            dt, t = stall + DT, t + stall
        out = loop.step(e1.measure(plant.x[0]), e3.measure(plant.x[2]), traj.sample(t), dt)
        faults.add(out.fault)
        u = out.u
        plant.step(u, DT)
        t += DT
        dt = DT
        ts.append(round(t / DT))
        x1.append(plant.x[0])
    return np.array(ts), np.array(x1), faults


@pytest.mark.parametrize('stall', [0.03, 0.1, 0.2])
def test_loop_rides_through_a_stall_of_the_machine_at_rest(stall):
    """Holding pi/2 against d = 50 N*m, the loop misses its ticks for `stall` s, resumes without a
    fault, and the link returns to the setpoint. Its excursion from the run without the stall
    is bounded by the physics: for the first 50 ms the sim applies the last command; after that
    the drive is off (neither N u nor d acts: fjm_sim.plant.Plant), so the link sags under gravity
    alone, by less than the swing d would give, (d/J)(s - 0.05)^2 / 2 plus v^2 / (2 (N u_max - d)/J)
    to stop at 12 V (v = (d/J)(s - 0.05)), the bound checked here."""
    p, d, t_stall = PlantConfig(), 50.0, 2.0
    ts, x1, faults = _stall_run(stall, t_stall)
    base_ts, base_x1, _ = _stall_run(0.0, t_stall)
    assert faults == {''}
    assert abs(x1[-1] - math.pi / 2) < 2 * 2 * math.pi / 4000
    cut = max(stall - 0.05, 0.0)
    v = d / p.J * cut
    swing = 0.5 * d / p.J * cut ** 2 + v ** 2 / (2 * (p.N * p.u_max - d) / p.J)
    common, i, j = np.intersect1d(ts, base_ts, return_indices=True)
    after = common * DT >= t_stall
    excursion = np.abs(x1[i][after] - base_x1[j][after]).max()
    assert excursion <= 1.5 * swing + 0.005, (excursion, swing)


@pytest.mark.parametrize('stall', [0.03, 0.06, 0.09])
def test_loop_rides_through_a_stall_in_the_middle_of_the_move(stall):
    """A stall 0.3 s into the first step: no fault, no more overshoot than the run without it
    (0.36 %) allows within 1 %, and the link settles in the 2 % band at most one shaper merge
    (0.5 s) after the stall, plus 0.1 s (measured: 0.41-0.79 s)."""
    t_stall = 0.3
    ts, x1, faults = _stall_run(stall, t_stall)
    assert faults == {''}
    step = math.pi / 2
    assert x1.max() - step <= 0.01 * step
    outside = np.nonzero(np.abs(x1 - step) > 0.02 * step)[0]
    assert ts[outside[-1]] * DT <= t_stall + stall + ShaperConfig().min_duration + 0.1


def test_a_stall_beyond_max_dt_is_a_fault():
    loop = ControlLoop(PlantConfig(), SynergeticConfig())
    loop.reset(0.0, 0.0)
    assert loop.step(0.0, 0.0, ReferenceSample(0.0), ControlLoop.MAX_DT * 1.01).fault == 'bad_dt'


def _late_sample_run(fresh_flag: bool, late_at: float = 0.3):
    """Case 1's first step; at ``late_at`` s one sample is late, so the tick gets the previous
    angles again (as the controller node does when its publisher is a little late).
    Returns the largest tick-to-tick change of u around that tick and elsewhere in the move (V)."""
    plant, e1, e3, loop, traj = _case1_first_step()
    t, u, prev = 0.0, 0.0, (0.0, 0.0)
    jumps = []
    while t < 0.6:
        y = (e1.measure(plant.x[0]), e3.measure(plant.x[2]))
        late = abs(t - late_at) < DT / 2
        meas = prev if late else y
        out = loop.step(*meas, traj.sample(t), DT, fresh=fresh_flag if late else True)
        jumps.append((t, abs(out.u - u)))
        u, prev = out.u, y
        plant.step(u, DT)
        t += DT
    near = max(j for tt, j in jumps if abs(tt - late_at) < 2.5 * DT)
    elsewhere = max(j for tt, j in jumps if 0.05 < tt < 0.45 and abs(tt - late_at) > 5 * DT)
    return near, elsewhere


def test_a_late_sample_is_predicted_over_not_fed_as_current():
    """A step without a new sample (``fresh=False``: the node's fallback when a sample is more
    than a period late) predicts instead of correcting with the angles of a period ago, which
    mid-move are up to 8 link counts off. Over the move, its one-tick kick of u is smaller than
    feeding the old angles as current; once the observer has caught the disturbance (after
    about 0.15 s) it is within the ordinary tick-to-tick change of u."""
    instants = np.arange(0.05, 0.5, 0.025)
    predicted = [_late_sample_run(False, t) for t in instants]
    naive = [_late_sample_run(True, t)[0] for t in instants]
    kicks = np.array([near for near, _ in predicted])
    assert np.sum(kicks < np.array(naive)) >= 0.8 * len(instants), (kicks, naive)
    assert kicks.max() < max(naive)
    for t, (near, elsewhere) in zip(instants, predicted):
        if t >= 0.15:
            assert near < 2.0 * elsewhere, (t, near, elsewhere)
