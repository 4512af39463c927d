"""The judges' freeze monitor: it sees a stop of its loop, and a line it was cut off writing is no freeze.

Several tests run again only a run the machine spoiled (``FreezeMonitor.disturbed``). A monitor
that raised on its own output turned each of those into a failure: the CI run of bc03584 errored in
17 tests on a line cut short as the loop was stopped.
"""

from __future__ import annotations

import signal
import time

from fjm_bridge.testing import FreezeMonitor, parse_freezes


def test_a_stopped_loop_is_one_freeze_as_long_as_the_stop():
    with FreezeMonitor(0.05, realtime=False) as fm:
        time.sleep(0.3)                       # the loop is running
        t0 = time.time()
        fm.proc.send_signal(signal.SIGSTOP)   # our own child, by PID
        time.sleep(0.4)
        fm.proc.send_signal(signal.SIGCONT)
        t1 = time.time()
        time.sleep(0.3)
    long = [(a, b) for a, b in fm.freezes if b - a >= 0.2]
    assert len(long) == 1, fm.freezes
    a, b = long[0]
    assert t0 - 0.05 <= a and b <= t1 + 0.1 + 0.05 and b - a >= 0.35, (t0, t1, long)
    assert fm.longest() >= 0.35 and 'freeze of the whole machine' in fm.disturbed()


def test_a_line_cut_short_is_left_out():
    out = '1766370000000000000 1766370000050000000\n1766370001000000000 17663700'
    assert parse_freezes(out) == [(1766370000.0, 1766370000.05)]
    assert parse_freezes('1766370001000000000') == []
    # cut after the first number and its space, or with the end before the start: no freeze
    assert parse_freezes('1766370001000000000 \n2 1\n') == []
