"""The fault policy, the measured motion it restarts from, joint limits and the rig's drive-off plant.

Plain pytest, no ROS: fjm_controller.supervisor, fjm_description.limits, fjm_sim.plant.
"""

import math

import numpy as np
import pytest

from fjm_controller.loop import ControlLoop
from fjm_controller.supervisor import FaultPolicy, MotionFit, implausible_jump
from fjm_controller.trajectories import ReferenceSample
from fjm_description.config import ConfigError, PlantConfig, SynergeticConfig
from fjm_description.limits import load_limits, parse_limits, urdf_path
from fjm_sim.encoder import Encoder
from fjm_sim.plant import EndStops, Plant, energy

DT = 0.0025
P = PlantConfig()


# -- the policy ------------------------------------------------------------------------------

def test_a_transient_recovers_and_is_counted():
    pol = FaultPolicy()
    assert not pol.report('stale_joint_states', 1.0)
    assert pol.recovering and pol.fault == 'stale_joint_states' and pol.code == 1.0
    # the same outage reported again on the next ticks is one transient
    assert not pol.report('stale_joint_states', 1.01)
    pol.recovered()
    assert not pol.fault and pol.transients == 1 and pol.recoveries == 1


@pytest.mark.parametrize('reason', ['nan_measurement', 'limit', 'implausible_measurement', 'error: TypeError'])
def test_real_faults_latch_until_cleared(reason):
    pol = FaultPolicy()
    assert pol.report(reason, 1.0)
    assert pol.latched and not pol.recovering
    pol.recovered()                     # no automatic way out
    assert pol.fault == reason
    assert pol.report('stale_joint_states', 2.0)   # a later transient does not soften it
    assert pol.fault == reason
    pol.clear()
    assert not pol.fault and not pol.latched


def test_a_latching_fault_replaces_a_transient_one():
    pol = FaultPolicy()
    pol.report('stale_joint_states', 1.0)
    assert pol.report('nan_measurement', 1.05)
    assert pol.fault == 'nan_measurement' and pol.latched


def test_more_transients_than_allowed_within_the_window_latch():
    pol = FaultPolicy(max_transients=5, transient_window=10.0)
    for i in range(5):                  # five in 10 s: each recovers
        assert not pol.report('bad_dt', 1.0 + i)
        pol.recovered()
    assert pol.report('stale_joint_states', 9.0)   # the sixth within 10 s
    assert pol.fault == 'repeated_transients' and pol.code == 8.0


def test_transients_spread_wider_than_the_window_keep_recovering():
    pol = FaultPolicy(max_transients=2, transient_window=10.0)
    for i in range(10):                 # one every 6 s: never more than 2 in 10 s
        assert not pol.report('stale_joint_states', 6.0 * i)
        pol.recovered()
    assert pol.recoveries == 10


def test_the_latch_policy_latches_transients_too():
    pol = FaultPolicy('latch')
    assert pol.report('stale_joint_states', 1.0)
    assert pol.latched and pol.fault == 'stale_joint_states'


def test_an_unknown_policy_is_refused_with_the_choices():
    with pytest.raises(ValueError, match="fault_policy = 'reboot'.*recover, latch"):
        FaultPolicy('reboot')


# -- measured motion -------------------------------------------------------------------------

@pytest.mark.parametrize('v0, a', [(0.0, 0.0), (2.0, 0.0), (-3.0, 9.81), (1.0, -40.0)])
def test_the_fit_of_quantised_samples_gives_the_velocity_of_the_motion(v0, a):
    """A joint moving at v0 + a t, read by the 4000-count encoder at 400 Hz for 0.1 s: the fit's
    velocity at the newest sample is the true one within a few mrad/s; a two-sample difference
    would be off by up to one count per period, 0.63 rad/s."""
    enc = Encoder.from_config(P.link_encoder)
    fit = MotionFit(0.1)
    for k in range(41):
        t = k * DT
        q = 0.3 + v0 * t + 0.5 * a * t * t
        fit.add(t, enc.measure(q), enc.measure(-q))
    y1, v1, y3, v3 = fit.estimate()
    v_true = v0 + a * 40 * DT
    assert v1 == pytest.approx(v_true, abs=0.05)
    assert v3 == pytest.approx(-v_true, abs=0.05)
    assert y1 == enc.measure(0.3 + v0 * 0.1 + 0.5 * a * 0.01)


def test_a_burst_after_a_gap_does_not_make_an_over_speed():
    """A link at 1 rad/s whose publisher stalled for 150 ms (less than the swap tests' stale_timeout,
    so the stream counts as unbroken), then caught up with three samples stamped 51 us apart across
    a count boundary. A fit through them alone takes one count in 51-102 us for the velocity (15-31
    rad/s; 15.4 before the fix, half the URDF's 30 rad/s, and a latched fault on recovery at
    the top of that range); the burst is one sample, and the velocity is nowhere near that."""
    enc = Encoder.from_config(P.link_encoder)
    fit = MotionFit(0.1)
    for k in range(81):                                  # 0.2 s at 400 Hz
        t = k * DT
        fit.add(t, enc.measure(0.3 + t), enc.measure(0.3 + t))
    t_b = 0.35                                           # the burst straddles a count boundary
    while enc.measure(0.3 + t_b) == enc.measure(0.3 + t_b + 51e-6):
        t_b += 1e-6
    for k in range(3):
        t = t_b + k * 51e-6
        fit.add(t, enc.measure(0.3 + t), enc.measure(0.3 + t))
    y1, v1, y3, v3 = fit.estimate()
    assert abs(v1) <= 2.0 and abs(v3) <= 2.0, (v1, v3)
    assert y1 == enc.measure(0.3 + t)                   # the newest angle is kept


def test_the_fit_keeps_its_window_and_forgets_on_clear():
    fit = MotionFit(0.05)
    for k in range(100):
        fit.add(k * DT, 0.0, 0.0)
    assert fit.span <= 0.05 + 1e-12
    fit.clear()
    assert fit.estimate() is None


def test_a_jump_no_joint_can_make_is_implausible():
    res = P.link_encoder.resolution
    assert not implausible_jump(30.0 * DT, DT, 30.0, res)          # at the speed limit
    assert not implausible_jump(45.0 * DT, DT, 30.0, res)          # over it: the limit fault's job
    assert not implausible_jump(-0.004, DT, 30.0, res)
    assert implausible_jump(0.3, DT, 30.0, res)                   # 120 rad/s
    assert not implausible_jump(0.3, 3 * DT, 60.0, res)           # two samples lost in between
    assert implausible_jump(math.nan, DT, 30.0, res)


# -- limits from the URDF ----------------------------------------------------------------------

def test_the_urdf_is_the_source_of_the_limits():
    lim = load_limits()
    text = urdf_path().read_text()
    assert 'upper="6.2832"' in text and 'velocity="30"' in text and 'soft_upper_limit="5.9"' in text
    for j in (lim.link, lim.motor):
        assert (j.lower, j.upper, j.velocity) == (-6.2832, 6.2832, 30.0)
        assert (j.soft_lower, j.soft_upper) == (-5.9, 5.9)
    assert lim.link.clamp(7.0) == 5.9 and lim.link.clamp(-7.0) == -5.9 and lim.link.clamp(1.0) == 1.0


def test_a_broken_urdf_is_refused_with_the_reason():
    with pytest.raises(ConfigError, match="no joint 'link_joint'"):
        parse_limits('<robot name="x"/>')
    bad = urdf_path().read_text().replace('soft_upper_limit="5.9"', 'soft_upper_limit="7.0"', 1)
    with pytest.raises(ConfigError, match='soft_upper <= upper'):
        parse_limits(bad)


def _loop(limits=True):
    loop = ControlLoop(P, SynergeticConfig(), limits=load_limits() if limits else None)
    loop.reset(0.0, 0.0)
    return loop


def test_a_reference_beyond_the_soft_limits_is_clamped_and_counted():
    loop = _loop()
    ticks = 0
    while ticks < 1 or loop.shaper.active:     # the whole merge (slowed near the limit: tests/test_stop_bounds.py)
        out = loop.step(0.0, 0.0, ReferenceSample(100.0), DT)
        ticks += 1
        assert ticks < 4000
    assert out.fault == ''
    assert loop.shaper.last.position == pytest.approx(5.9, abs=1e-6)   # merging to the limit, not to 100
    assert loop.reference_clamps == ticks


def test_a_merge_from_a_link_moving_towards_the_soft_limit_does_not_take_the_reference_past_it():
    """After a stall the shaper merges from the link's state: at 2 rad/s, 0.1 rad short of the
    limit, the merge onto the clamped reference overshoots it (by 2 nrad once, in a node test);
    the reference the law follows stays within the soft limits all the same."""
    loop = _loop()
    soft = load_limits().link.soft_upper
    loop.reset(soft - 0.1, soft - 0.1)
    loop.shaper.restart(ReferenceSample(soft - 0.1, 2.0))
    refs = []
    for _ in range(400):
        out = loop.step(soft - 0.1, soft - 0.1, ReferenceSample(100.0), DT)
        assert out.fault == ''
        refs.append(out.reference.position)
    assert max(refs) <= soft, max(refs) - soft
    assert max(refs) == soft         # the merge did reach the limit, and was held there


@pytest.mark.parametrize('y1, y3', [(6.15, 6.15), (-6.2, -6.2), (0.0, 6.2)])
def test_a_measured_angle_beyond_the_limits_plus_the_margin_is_a_limit_fault(y1, y3):
    loop = _loop()
    out = loop.step(y1, y3, ReferenceSample(0.0), DT)
    assert out.fault == 'limit' and out.u == 0.0
    assert 'outside' in loop.limit_violation


def test_over_speed_is_a_limit_fault():
    loop = _loop()
    loop.recover(0.0, 0.0, 35.0, 35.0)     # restarted from a measured motion at 35 rad/s
    out = loop.step(35.0 * DT, 35.0 * DT, ReferenceSample(0.0), DT)
    assert out.fault == 'limit' and 'speed' in loop.limit_violation


def test_within_the_margin_there_is_no_fault():
    loop = _loop()
    loop.reset(6.05, 6.05)
    assert loop.step(6.05, 6.05, ReferenceSample(5.9), DT).fault == ''


# -- recovery of the loop --------------------------------------------------------------------

def test_recover_keeps_d_hat_and_starts_from_the_measured_motion():
    p, d = P, 50.0
    plant = Plant(p, disturbance=lambda t: d)
    loop = ControlLoop(p, SynergeticConfig())
    loop.reset(0.0, 0.0)
    ref = ReferenceSample(0.5)
    for _ in range(2000):                 # 5 s holding 0.5 rad against d
        out = loop.step(plant.x[0], plant.x[2], ref, DT)
        plant.step(out.u, DT)
    d_hat = loop.d_hat
    assert 0.7 * d < d_hat < 1.1 * d      # adapting towards d
    loop.recover(0.7, 0.75, 1.5, 2.0)
    assert loop.d_hat == d_hat
    assert loop.estimator.disturbance == pytest.approx(out.d_hat, rel=0.2)
    x = loop.step(0.7 + 1.5 * DT, 0.75 + 2.0 * DT, ref, DT).x_hat
    assert x[1] == pytest.approx(1.5, abs=0.3) and x[3] == pytest.approx(2.0, abs=0.3)
    # the shaper merges from the link's state: the first reference is where the link is
    assert loop.shaper.last.position == pytest.approx(0.7 + 1.5 * DT, abs=0.01)


# -- the plant with the drive off, and its end stops ----------------------------------------------

def test_an_unpowered_motor_gets_no_disturbance():
    """0 V applied: the paper's d (the actuator's model error) does not act. Without the brake
    the plant is then conservative (RK4 to 1e-6 over 10 s); the shorted motor's brake only takes
    energy away; with the drive on, d acts."""
    free = Plant(P, x0=(0.5, 0.0, 0.5, 0.0), disturbance=lambda t: 50.0, drive_off_damping=0.0)
    braked = Plant(P, x0=(0.5, 0.0, 0.5, 0.0), disturbance=lambda t: 50.0)
    e0 = energy(free.x, P)
    e_prev = e0
    for _ in range(4000):
        free.step(0.0, DT)
        braked.step(0.0, DT)
        assert energy(braked.x, P) <= e_prev * (1 + 1e-9)
        e_prev = energy(braked.x, P)
    assert abs(energy(free.x, P) - e0) < 1e-6 * max(1.0, e0)
    assert energy(braked.x, P) < 0.5 * e0
    assert free.disturbance_applied(free.t) == 0.0
    free.step(1e-3, DT)
    assert free.disturbance_applied(free.t) == 50.0
    always = Plant(P, x0=(0.5, 0.0, 0.5, 0.0), disturbance=lambda t: 50.0, drive_gates_disturbance=False,
                   drive_off_damping=0.0)
    for _ in range(400):
        always.step(0.0, DT)
    assert abs(always.x[2]) > 10.0        # the paper's simulation: d alone spins the motor


def test_an_outage_at_full_speed_does_not_throw_the_link_past_its_velocity_limit():
    """The motor at -30 rad/s (a saturated pi step) when the drive goes off: its energy, 450 J,
    would swing the link at up to 39 rad/s (sqrt(2 E / I) bounds it at 67 rad/s) if it coasted;
    the brake of the shorted motor keeps the link under the URDF's 30 rad/s, within the stops."""
    lim = load_limits()
    worst = {}
    for b in (0.0, None):
        kw = {} if b is None else {'drive_off_damping': b}
        plant = Plant(P, x0=(-1.5, -5.0, -1.5, -30.0), disturbance=lambda t: 50.0,
                      end_stops=EndStops.from_limits(lim), **kw)
        top = 0.0
        for _ in range(2000):
            plant.step(0.0, DT)
            top = max(top, abs(plant.x[1]))
            assert abs(plant.x[0]) <= lim.link.upper
        worst[b] = top
    assert worst[0.0] > lim.link.velocity          # coasting: over the limit
    assert worst[None] < 0.7 * lim.link.velocity   # braked


@pytest.mark.parametrize('restitution', [0.0, 0.5])
def test_an_impact_on_an_end_stop_never_adds_energy(restitution):
    """Both joints thrown at their upper stops at 20 rad/s with the drive off: the energy never
    grows (RK4 error aside), an impact takes away (1 - e^2) of the velocity's share, and both
    joints stay within the URDF limits."""
    lim = load_limits()
    stops = EndStops.from_limits(lim, restitution)
    plant = Plant(P, x0=(6.0, 20.0, 6.0, 20.0), end_stops=stops)
    e0 = energy(plant.x, P)
    worst = 0.0
    for _ in range(800):
        plant.step(0.0, DT)
        assert energy(plant.x, P) <= e0 * (1 + 1e-6)
        worst = max(worst, abs(plant.x[0]), abs(plant.x[2]))
    assert stops.impacts > 0
    assert worst <= lim.link.upper + 1e-12
    assert energy(plant.x, P) < 0.9 * e0


def test_end_stops_hold_the_joints_against_full_voltage():
    lim = load_limits()
    plant = Plant(P, end_stops=EndStops.from_limits(lim))
    for _ in range(800):
        plant.step(12.0, DT)
        assert abs(plant.x[0]) <= lim.link.upper + 1e-12 and abs(plant.x[2]) <= lim.motor.upper + 1e-12
    assert np.isclose(plant.x[2], lim.motor.upper)
