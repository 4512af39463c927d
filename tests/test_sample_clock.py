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


def test_a_late_sample_the_observer_predicted_to_is_a_short_step_and_time_does_not_run_ahead():
    """Two samples held up together: the tick holds, the next predicts over both periods, then the
    late ones arrive. The observer is already at the newest one's time; the stamps add up to the
    time the samples spanned, not to it plus the wall time of the step that took the late one."""
    clock = SampleClock(T)
    clock.anchor(3.0)
    total = clock.step(2 * T, math.nan, fresh=False)        # predicted to 3.0 + 2T
    total += (dt := clock.step(0.0004, 3.0 + 2 * T, fresh=True))
    assert dt == pytest.approx(SampleClock.MIN_STEP * T)     # a correction, not 0.4 ms more
    for k in range(3, 8):
        total += clock.step(T, 3.0 + k * T, fresh=True)
    assert total == pytest.approx(7 * T)
    # an older one still (the observer predicted past it): a short step, and the lead is taken up
    clock.anchor(4.0)
    total = clock.step(2 * T, math.nan, fresh=False) + clock.step(0.0003, 4.0 + T, fresh=True)
    total += clock.step(0.0022, 4.0 + 2 * T, fresh=True) + clock.step(T, 4.0 + 3 * T, fresh=True)
    assert total == pytest.approx(3 * T) and clock.fallbacks == 0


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


class _Actuated:
    """A plant driven by commands that act from their own times (s), each held until the next."""

    def __init__(self, plant: Plant):
        self.plant, self.commands, self.u, self.t = plant, [], 0.0, 0.0

    def send(self, t_effect: float, u: float) -> None:
        self.commands.append((t_effect, u))

    def run_to(self, t: float):
        """Integrates to ``t``, s, applying each command that came into effect; returns the state."""
        while self.commands and self.commands[0][0] <= t:
            t_effect, u_next = self.commands.pop(0)
            self.plant.step(self.u, t_effect - self.t)
            self.t, self.u = t_effect, u_next
        self.plant.step(self.u, t - self.t)
        self.t = t
        return self.plant.x


def _case1_rig(source: str = 'stamps'):
    """Case 1 at rest (d = 50 N*m, encoders) with the Kalman loop and a clock anchored at 0 s:
    (plant, link encoder, motor encoder, loop, clock, reference)."""
    plant_cfg, gains, _, _ = _configs({}, 'test')
    plant = Plant(plant_cfg, [0.0, 0.0, 0.0, 0.0], disturbance=lambda t: 50.0)
    link, motor = Encoder.from_config(plant_cfg.link_encoder), Encoder.from_config(plant_cfg.motor_encoder)
    loop = ControlLoop(plant_cfg, gains, estimator='kalman')
    loop.reset(0.0, 0.0)
    clock = SampleClock(T, source)
    clock.anchor(0.0)
    return plant, link, motor, loop, clock, paper_case1()


def _first_move(source: str, jitter: float, seed: int = 1):
    """Case 1's first move (d = 50 N*m, encoders) with samples on a steady 400 Hz clock and the
    controller's tick ``|N(0, jitter)|`` late after each (plus 0.5 ms): each command acts 0.3 ms
    after its tick, as through DDS. Returns (P.O. %, total variation of u over 0.6 s, V)."""
    rng = np.random.default_rng(seed)
    plant, link, motor, loop, clock, traj = _case1_rig(source)
    rig, last_tick = _Actuated(plant), None
    peak, us = -math.inf, []
    for k in range(1, int(0.6 / T)):
        s = k * T                               # the sample instant
        x = rig.run_to(s)
        peak = max(peak, x[0])
        tick = s + 0.0005 + abs(rng.normal(0.0, jitter))
        wall = tick - last_tick if last_tick is not None else T
        last_tick = tick
        dt = clock.step(wall, s, True, tick)        # as the node: the reference on the clock's time
        out = loop.step(link.measure(x[0]), motor.measure(x[2]), traj.sample(clock.ref_time), dt,
                        ref_dt=clock.ref_dt)
        assert not out.fault
        us.append(out.u)
        rig.send(tick + 0.0003, out.u)
    return 100.0 * (peak - math.pi / 2) / (math.pi / 2), float(np.abs(np.diff(us)).sum())


def test_tick_jitter_does_not_reach_the_voltage_when_the_step_takes_the_samples_spacing():
    """The independent reference is the same loop with a perfectly steady tick."""
    po_0, tv_0 = _first_move('stamps', 0.0)
    po_s, tv_s = _first_move('stamps', 0.0003)
    po_c, tv_c = _first_move('clock', 0.0003)
    assert tv_c > 1.5 * tv_0, (tv_0, tv_c)            # what the wall time does: u kicks
    assert abs(tv_s - tv_0) < 0.05 * tv_0, (tv_0, tv_s)
    assert abs(po_s - po_0) < 0.05 and po_s <= 0.5, (po_0, po_s)


def _held_up_move(share: float, seed: int) -> float:
    """Case 1's move (as :func:`_first_move`) through a delivery path that holds ``share`` of the
    samples up by 3-6 ms, the ones behind waiting too (FIFO, as DDS and a serial port), with the
    controller node's tick: a tick without its sample waits up to 0.75 T for it and runs at its
    arrival, else the next tick predicts (``fresh=False``) over the wall time. Returns P.O. %."""
    rng = np.random.default_rng(seed)
    plant, link, motor, loop, clock, traj = _case1_rig()
    n = int(0.8 / T)
    stamps = np.arange(n + 4) * T
    arrival = stamps + 0.0003
    held = rng.random(len(stamps)) < share
    arrival[held] = stamps[held] + rng.uniform(0.003, 0.006, held.sum())
    arrival[:5] = stamps[:5] + 0.0003
    arrival = np.maximum.accumulate(arrival + np.arange(len(stamps)) * 1e-6)    # in order
    rig, peak, measured = _Actuated(plant), -math.inf, {}

    def sample(k):
        nonlocal peak
        if k not in measured:
            assert stamps[k] >= rig.t
            x = rig.run_to(stamps[k])
            peak = max(peak, x[0])
            measured[k] = (link.measure(x[0]), motor.measure(x[2]))
        return measured[k]

    used, last_step, y = 0, 0.0, (0.0, 0.0)

    def step(t, k, fresh):
        nonlocal used, last_step, y
        for j in range(used + 1, int(np.searchsorted(stamps, t, side='right'))):
            sample(j)                   # every sample instant the plant passes, arrived or not
        if fresh:
            y, used = sample(k), k
        dt = clock.step(t - last_step, stamps[k], fresh, t)
        last_step = t
        out = loop.step(y[0], y[1], traj.sample(clock.ref_time), dt, fresh=fresh, ref_dt=clock.ref_dt)
        assert not out.fault
        rig.run_to(t)
        rig.send(t + 0.0003, out.u)

    def newest(t):
        return int(np.searchsorted(arrival, t, side='right')) - 1

    j = 1
    while j < n:
        tick = j * T + 0.0005
        if newest(tick) > used:
            step(tick, newest(tick), True)
        elif arrival[used + 1] <= tick + 0.75 * T:
            step(arrival[used + 1], newest(arrival[used + 1]), True)    # the held tick, on arrival
        else:
            j += 1
            tick = j * T + 0.0005
            step(tick, max(newest(tick), used), newest(tick) > used)     # predicted if still none
        j += 1
    return 100.0 * (peak - math.pi / 2) / (math.pi / 2)


@pytest.mark.parametrize('share', [0.05, 0.1])
def test_samples_held_up_in_bunches_do_not_raise_the_overshoot(share):
    """Seen through QEMU beside a busy process: a run whose clock took 24 late samples as
    untrusted stamps overshot 8 counts (fjm_controller/sample_clock.py). The independent reference
    is the same move with every sample on time (0.37 %). Before the clock kept its time on the late
    samples, these six seeds gave 0.37-2.67 % (5 % held up) and 0.38-5.03 % (10 %); since,
    0.33-0.38 %."""
    steady = _held_up_move(0.0, 0)
    po = [_held_up_move(share, seed) for seed in range(6)]
    assert max(po) <= 0.5 and max(abs(p - steady) for p in po) < 0.06, (steady, po)
