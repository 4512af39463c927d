"""When a motor command acts on the simulated plant: its send time, bounded (no rclpy)."""

from __future__ import annotations

import pytest

from fjm_sim.command_clock import MAX_BACKDATE, effective_time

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
