"""A host that stalls in a move to the soft limit leaves the link short of the limit fault and the end stop.

The stall is the whole machine's, as a VM's: the actuator holds the last command for its 50 ms
timeout, then the drive is off and the plant coasts (the sim's and the MCU's behaviour,
:class:`fjm_sim.plant.Plant` with the paper's d = 50 N*m gated by the drive); then the loop
gets the next sample with the stall's period. Judged against the URDF: the controller's
``limit`` fault lies at the soft limit + 0.2 rad, the end stop at 6.2832 rad.
"""

from __future__ import annotations

import math

import pytest

from fjm_controller.loop import ControlLoop
from fjm_controller.trajectories import ReferenceSample
from fjm_description.config import PlantConfig, SynergeticConfig
from fjm_description.limits import load_limits
from fjm_sim.coasting import OverspeedCutout
from fjm_sim.disturbance import from_spec
from fjm_sim.encoder import Encoder
from fjm_sim.plant import DRIVE_OFF_DAMPING, EndStops, Plant

P = PlantConfig()
GAINS = SynergeticConfig()
DT = GAINS.control_period
LIMITS = load_limits()
SOFT = LIMITS.link.soft_upper
START = 0.5       # rad: the move of tests/test_node_robustness.py, 0.5 -> 10 rad clamped to 5.9
MARGIN = 0.2      # rad: the loop's default limit_margin


def _move(stall_at=None, stall=0.0, stop_bounds=True, duration=None):
    """The move from rest at START to a setpoint of 10 rad, with one stall of ``stall`` s at ``stall_at`` s.

    Returns (highest joint angle, the loop's first fault or '', final link angle, move duration).
    """
    plant = Plant(P, [START, 0.0, START, 0.0], disturbance=from_spec(50.0), substeps=10,
                  end_stops=EndStops.from_limits(LIMITS),
                  overspeed=OverspeedCutout.from_limits(P, LIMITS, DRIVE_OFF_DAMPING))
    link, motor = Encoder.from_config(P.link_encoder), Encoder.from_config(P.motor_encoder)
    loop = ControlLoop(P, GAINS, limits=LIMITS, limit_margin=MARGIN)
    if not stop_bounds:
        loop.shaper.stop_bounds = None
    loop.reset(link.measure(START), motor.measure(START))
    t, u, period, highest, fault, plan = 0.0, 0.0, DT, START, '', None
    end = duration
    while end is None or t < end:
        x = plant.x
        out = loop.step(link.measure(x[0]), motor.measure(x[2]), ReferenceSample(10.0), period)
        fault = fault or out.fault
        if plan is None:
            plan = loop.shaper.last_plan.duration
            end = end or plan + 3.0
        u, period = out.u, DT
        if stall_at is not None and t >= stall_at:
            hold = min(stall, ControlLoop.ACTUATOR_TIMEOUT)
            plant.step(u, hold)                 # the last command until the actuator's timeout
            plant.step(0.0, stall - hold)       # then the drive is off
            t += stall
            period = stall + DT
            stall_at = None
            highest = max(highest, plant.x[0], plant.x[2])
        plant.step(u, DT)
        t += DT
        highest = max(highest, plant.x[0], plant.x[2])
    return highest, fault, plant.x[0], plan


@pytest.fixture(scope='module')
def move_duration():
    return _move(duration=0.01)[3]


def test_the_move_to_the_soft_limit_is_slowed_only_as_much_as_a_stall_needs(move_duration):
    highest, fault, final, _ = _move()
    assert fault == '' and final == pytest.approx(SOFT, abs=2e-3) and highest < SOFT + 0.02
    # the fastest merge (20 rad/s, 120 rad/s^2) takes 0.66 s; 0.5 -> 5.9 with a stall's stop
    # point (50 ms held, 0.17 s of coasting per rad/s) within 0.1 rad of the limit takes 1.95 s
    assert 1.5 < move_duration < 3.0


@pytest.mark.parametrize('stall', [0.05, 0.1, 0.2])
@pytest.mark.parametrize('share', [0.3, 0.5, 0.7, 0.8, 0.9])
def test_a_stall_in_the_move_neither_faults_nor_reaches_the_end_stop(move_duration, share, stall):
    highest, fault, final, _ = _move(share * move_duration, stall)
    assert fault == '', f'{fault} after a {stall * 1e3:.0f} ms stall at {share:.0%} of the move'
    assert highest < SOFT + MARGIN < LIMITS.link.upper, highest
    assert final == pytest.approx(SOFT, abs=2e-3)


def test_without_the_stop_bounds_a_50_ms_stall_in_the_fast_move_ends_against_the_end_stop():
    # what the bounds prevent (seen in CI: motor at 6.105 rad, a latched limit fault): the
    # fastest merge crosses 5.4 rad in 0.66 s at up to 20 rad/s, and a joint that coasts from
    # there travels 0.17 s per rad/s; a stall anywhere from 25 % to 55 % of it was a fault
    duration = _move(duration=0.01, stop_bounds=False)[3]
    results = [_move(share * duration, 0.05, stop_bounds=False, duration=duration + 1.0)
               for share in (0.3, 0.4, 0.5)]
    assert all(r[1] == 'limit' for r in results), results
    assert all(r[0] >= LIMITS.link.upper - 1e-3 for r in results), results


def test_moves_away_from_the_limits_keep_their_kinematic_duration():
    # the paper's case 1 (0 -> pi/2) and a 1 rad move that ends 1 rad short of the limit
    for start, target in ((0.0, math.pi / 2), (3.9, 4.9), (-2.0, 2.0)):
        loop = ControlLoop(P, GAINS, limits=LIMITS)
        loop.reset(start, start)
        loop.step(start, start, ReferenceSample(target), DT)
        assert loop.shaper.last_plan.duration == pytest.approx(loop.shaper.duration_for(target - start))
        assert loop.shaper.slowed_for_stops == 0


def test_after_a_stall_the_estimate_follows_the_braking_motor():
    # mid-move, 5 rad/s: 50 ms on the last command, 150 ms with the drive off and the motor braking
    plant = Plant(P, [START, 0.0, START, 0.0], disturbance=from_spec(50.0), substeps=10)
    link, motor = Encoder.from_config(P.link_encoder), Encoder.from_config(P.motor_encoder)
    loop = ControlLoop(P, GAINS, limits=LIMITS)
    loop.reset(START, START)
    u = 0.0
    while plant.x[1] < 5.0:
        x = plant.x
        u = loop.step(link.measure(x[0]), motor.measure(x[2]), ReferenceSample(10.0), DT).u
        plant.step(u, DT)
    plant.step(u, 0.05)
    plant.step(0.0, 0.15)
    x = plant.x
    out = loop.step(link.measure(x[0]), motor.measure(x[2]), ReferenceSample(10.0), 0.2 + DT)
    assert out.x_hat[0] == pytest.approx(x[0], abs=0.02)
    assert out.x_hat[2] == pytest.approx(x[2], abs=0.02)
    assert out.x_hat[3] == pytest.approx(x[3], abs=1.0)
