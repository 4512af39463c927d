"""When a motor command acts on the simulated plant: its send time, bounded, and its timeout (no rclpy)."""

from __future__ import annotations

import pytest

from fjm_sim.command_clock import MAX_BACKDATE, CommandTimeline, effective_time

MS = 1_000_000          # ns
RX = 500_000 * MS       # the receipt, on the monotonic clock
WALL = 1_797_000_000_000 * MS   # the wall clock read with it


@pytest.mark.parametrize('sent_before, acts_before', [
    (0, 0),                          # sent as received
    (12 * MS, 12 * MS),              # queued 12 ms while the sim did not run: acts from its send time
    (int(MAX_BACKDATE * 1e9), int(MAX_BACKDATE * 1e9)),
])
def test_a_command_acts_from_when_it_was_sent(sent_before, acts_before):
    assert effective_time(RX, WALL, WALL - sent_before) == RX - acts_before


@pytest.mark.parametrize('source', [
    None, 0,                                       # no source timestamp
    WALL + 5 * MS,                                 # "sent" after its receipt: another host's clock
    WALL - int(MAX_BACKDATE * 1e9) - 1 * MS,       # older than the sim catches up
])
def test_a_send_time_that_cannot_be_true_gives_the_receipt(source):
    assert effective_time(RX, WALL, source) == RX


def test_commands_keep_their_order():
    # the one before acts from 3 ms ago: one sent 5 ms ago (a clock's jitter) acts with it, not before
    assert effective_time(RX, WALL, WALL - 5 * MS, previous_ns=RX - 3 * MS) == RX - 3 * MS
    # ... and never after its own receipt
    assert effective_time(RX, WALL, WALL - 5 * MS, previous_ns=RX + 3 * MS) == RX


TIMEOUT = 50 * MS       # the MCU's command timeout (ControlLoop.ACTUATOR_TIMEOUT)


def _voltage_at(segments, t0, t):
    """The voltage the segments put on the motor at time ``t`` (ns)."""
    for u, dt in segments:
        if t < t0 + dt:
            return u
        t0 += dt
    raise AssertionError('t beyond the segments')


def test_each_command_acts_from_its_own_time_until_the_next():
    act = CommandTimeline(TIMEOUT)
    # three commands received in one burst after a 20 ms gap, sent 2.5 ms apart
    for k, u in enumerate((1.0, -2.0, 3.0)):
        act.add(u, RX, WALL, WALL - (20 - 2.5 * k) * MS)
    seg = act.segments(RX - 30 * MS, RX)
    assert sum(dt for _, dt in seg) == 30 * MS
    t0 = RX - 30 * MS
    assert _voltage_at(seg, t0, RX - 25 * MS) == 0.0      # nothing acted yet
    assert _voltage_at(seg, t0, RX - 19 * MS) == 1.0
    assert _voltage_at(seg, t0, RX - 16 * MS) == -2.0
    assert _voltage_at(seg, t0, RX - 1 * MS) == 3.0


def test_without_a_send_time_a_command_acts_from_its_receipt():
    act = CommandTimeline(TIMEOUT)
    act.add(4.0, RX)
    seg = act.segments(RX - 10 * MS, RX + 10 * MS)
    assert seg == [(0.0, 10 * MS), (4.0, 10 * MS)]


@pytest.mark.parametrize('span', [TIMEOUT // 2, TIMEOUT, 3 * TIMEOUT])
def test_a_command_without_a_newer_one_ends_in_zero_volts_after_the_timeout(span):
    act = CommandTimeline(TIMEOUT)
    act.add(5.0, RX)
    seg = act.segments(RX, RX + span)
    on = sum(dt for u, dt in seg if u == 5.0)
    assert on == min(span, TIMEOUT)
    assert sum(dt for u, dt in seg if u == 0.0) == span - on
    assert act.timed_out == (span > TIMEOUT) and act.timeouts == (1 if span > TIMEOUT else 0)


def test_the_timeout_runs_across_calls_and_a_new_command_restarts_it():
    act = CommandTimeline(TIMEOUT)
    act.add(5.0, RX)
    act.segments(RX, RX + 40 * MS)
    # 10 ms of 5 V left, then 0 V; the next command at +70 ms drives again
    act.add(-1.0, RX + 70 * MS)
    seg = act.segments(RX + 40 * MS, RX + 80 * MS)
    assert seg == [(5.0, 10 * MS), (0.0, 20 * MS), (-1.0, 10 * MS)]
    assert not act.timed_out and act.timeouts == 1


def test_a_command_due_after_the_span_waits_and_one_before_it_acts_from_its_start():
    act = CommandTimeline(TIMEOUT)
    act.add(2.0, RX - 5 * MS)       # before the span: the integrated past is not rewritten
    act.add(3.0, RX + 20 * MS)      # after it: not yet
    assert act.segments(RX, RX + 10 * MS) == [(2.0, 10 * MS)]
    assert act.pending == [(RX + 20 * MS, 3.0)]
