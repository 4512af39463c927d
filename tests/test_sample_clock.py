"""What a control step integrates over: the samples' spacing by their stamps, not the tick's jitter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fjm_controller.experiment import _configs
from fjm_controller.loop import ControlLoop
from fjm_controller.sample_clock import SampleClock
from fjm_controller.trajectories import paper_case1
from fjm_sim.encoder import Encoder
from fjm_sim.plant import Plant

T = 0.0025      # s, control period


def test_steady_stamps_give_their_spacing_whatever_the_tick_did():
    clock = SampleClock(T)
    assert clock.step(0.0031, 10.0, fresh=True) == 0.0031        # nothing to subtract yet: the wall time
    for k, wall in enumerate((0.0019, 0.0034, 0.0025, 0.0041), start=1):
        assert clock.step(wall, 10.0 + k * T, fresh=True) == pytest.approx(T)
    assert clock.fallbacks == 0


def test_a_missing_sample_is_predicted_over_the_wall_time_and_the_next_one_takes_the_rest():
    clock = SampleClock(T)
    clock.anchor(5.0)
    assert clock.step(0.0026, 5.0, fresh=False) == 0.0026        # predicted over the missing sample
    # the next sample is two periods after the last one used: the rest of that time
    assert clock.step(0.0024, 5.0 + 2 * T, fresh=True) == pytest.approx(2 * T - 0.0026)


@pytest.mark.parametrize('spacing', [0.0, -0.01, 0.2 * T, 0.3, math.nan])
def test_stamps_that_cannot_be_sample_times_fall_back_to_the_wall_time_and_are_counted(spacing):
    clock = SampleClock(T)
    clock.anchor(1.0)
    assert clock.step(0.0027, 1.0 + spacing, fresh=True) == 0.0027
    assert clock.fallbacks == 1


def test_a_sample_late_with_its_publisher_is_stepped_over_its_spacing():
    """The sim stopped with the controller (one process held up 11 ms): the sample the next tick
    finds is 2.5 ms after the last, whatever the wall says, and the observer must not run ahead."""
    clock = SampleClock(T)
    clock.anchor(20.0)
    assert clock.step(0.0136, 20.0 + T, fresh=True) == pytest.approx(T)
    assert clock.step(0.0025, 20.0 + 5 * T, fresh=True) == pytest.approx(4 * T)    # the backlog's newest
    assert clock.fallbacks == 0


def test_after_a_freeze_an_old_sample_does_not_make_the_step_short():
    """Frozen for 5 s, the controller first takes a sample queued 5 s ago (2.5 ms after its last):
    the step is the 5 s that passed, which the loop refuses as a stall (bad_dt), not 2.5 ms."""
    clock = SampleClock(T)
    clock.anchor(20.0)
    assert clock.step(5.0, 20.0 + T, fresh=True) == 5.0
    assert clock.fallbacks == 1


def test_clock_source_is_the_wall_time_and_a_bad_source_is_refused():
    clock = SampleClock(T, source='clock')
    clock.anchor(0.0)
    assert clock.step(0.0033, T, fresh=True) == 0.0033
    with pytest.raises(ValueError, match='dt_source'):
        SampleClock(T, source='ticks')


def test_the_reference_is_read_on_the_samples_clock_and_follows_the_wall_clock():
    clock = SampleClock(T)
    rng = np.random.default_rng(7)
    times = []
    for k in range(400):
        now = 100.0 + k * T * (1 + 50e-6) + 0.0005 + abs(rng.normal(0.0, 0.0004))   # a drifting, jittery tick
        clock.step(T, k * T, True, now)
        times.append((now, clock.ref_time))
    steps = np.diff([r for _, r in times])[50:]
    np.testing.assert_allclose(steps, T, atol=0.005 * 0.0015)      # the tick's jitter is not in it ...
    lag = np.array([n - r for n, r in times])[50:]
    assert np.all(np.abs(lag) < 0.0015)                           # ... and it stays with the wall clock
    # a publisher whose clock runs 0.3 % fast for 20 s: the reference stays within 2 ms of the wall
    clock = SampleClock(T)
    lags = []
    for k in range(8000):
        now = 200.0 + k * T
        clock.step(T, k * T * 1.003, True, now)
        lags.append(now - clock.ref_time)
    assert max(abs(x) for x in lags) < 0.002 and clock.fallbacks == 0


def _first_move(source: str, jitter: float, seed: int = 1):
    """Case 1's first move (d = 50 N*m, encoders) with samples on a steady 400 Hz clock and the
    controller's tick ``|N(0, jitter)|`` late after each (plus 0.5 ms): each command acts 0.3 ms
    after its tick, as through DDS. Returns (P.O. %, total variation of u over 0.6 s, V)."""
    rng = np.random.default_rng(seed)
    plant_cfg, gains, _, _ = _configs({}, 'test')
    plant = Plant(plant_cfg, [0.0, 0.0, 0.0, 0.0], disturbance=lambda t: 50.0)
    link, motor = Encoder.from_config(plant_cfg.link_encoder), Encoder.from_config(plant_cfg.motor_encoder)
    loop = ControlLoop(plant_cfg, gains, estimator='kalman')
    loop.reset(0.0, 0.0)
    clock = SampleClock(T, source)
    clock.anchor(0.0)
    traj = paper_case1()
    commands, u_motor, t_plant, last_tick = [], 0.0, 0.0, None
    peak, us = -math.inf, []
    for k in range(1, int(0.6 / T)):
        s = k * T                               # the sample instant
        while commands and commands[0][0] <= s:
            t_eff, u_next = commands.pop(0)
            plant.step(u_motor, t_eff - t_plant)
            t_plant, u_motor = t_eff, u_next
        plant.step(u_motor, s - t_plant)
        t_plant = s
        x = plant.x
        peak = max(peak, x[0])
        tick = s + 0.0005 + abs(rng.normal(0.0, jitter))
        wall = tick - last_tick if last_tick is not None else T
        last_tick = tick
        dt = clock.step(wall, s, True, tick)        # as the node: the reference on the clock's time
        out = loop.step(link.measure(x[0]), motor.measure(x[2]), traj.sample(clock.ref_time), dt,
                        ref_dt=clock.ref_dt)
        assert not out.fault
        us.append(out.u)
        commands.append((tick + 0.0003, out.u))
    return 100.0 * (peak - math.pi / 2) / (math.pi / 2), float(np.abs(np.diff(us)).sum())


def test_tick_jitter_does_not_reach_the_voltage_when_the_step_takes_the_samples_spacing():
    """The independent reference is the same loop with a perfectly steady tick."""
    po_0, tv_0 = _first_move('stamps', 0.0)
    po_s, tv_s = _first_move('stamps', 0.0003)
    po_c, tv_c = _first_move('clock', 0.0003)
    assert tv_c > 1.5 * tv_0, (tv_0, tv_c)            # what the wall time does: u kicks
    assert abs(tv_s - tv_0) < 0.05 * tv_0, (tv_0, tv_s)
    assert abs(po_s - po_0) < 0.05 and po_s <= 0.5, (po_0, po_s)
