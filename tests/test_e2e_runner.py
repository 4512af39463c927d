"""End to end: ``fjm-run`` on a shortened case 1 — sim, controller, setpoint and recorder as processes.

Case 1 shortened to 8 s (0 -> pi/2, then -> -pi/2 at 5 s), d = 50 N*m, over DDS on
loopback (conftest sets the domain). 8 s because with the paper's gains d_hat converges with a
time constant of about 2.5 s: offline it is 35.7 N*m at 3 s and 47.0 N*m at 8 s.
The bounds are 1.5 x the core's offline floors (issue 2: Ts <= 0.50 s,
overshoot <= 1 %, |e_ss| <= 1 count of 4000/rev): what the nodes add — wall-clock
timers, DDS latency, separate processes — may cost a little, not more.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Callable

import pytest

pytest.importorskip('rclpy')
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from fjm_bridge.testing import STEAL_DISTURBS, FreezeMonitor  # noqa: E402
from nodeproc import run_to_end  # noqa: E402
from fjm_controller.recorder import CONTRACT_TOPICS  # noqa: E402

RUN = Path(sys.executable).parent / 'fjm-run'
DURATION = 8.0                  # s (see the module docstring)
D = 50.0                        # N*m
RATE = 400.0                    # Hz, /joint_states (sim) and /fjm/motor_voltage (controller)
COUNT = 2 * math.pi / 4000      # rad, one count of the link encoder
TS_MAX = 1.5 * 0.50             # s
PO_MAX = 1.5 * 1.0              # %
ESS_MAX = 1.5 * COUNT           # rad (2.36 mrad)


def _kill_left_over(out: Path) -> None:
    """If the runner itself died, stop the node groups it listed (by PID) so nothing outlives the test."""
    try:
        pids = json.loads((out / 'pids.json').read_text())
    except (OSError, ValueError):
        return
    for pid in pids.values():
        try:
            os.killpg(int(pid), signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def _run_once(out: Path, extra=()) -> dict:
    cmd = [str(RUN), '--scenario', 'paper-step', '--duration', str(DURATION), '--disturbance', str(D),
           '--out', str(out), *extra]
    with FreezeMonitor(0.003) as monitor:
        try:
            # after 170 s: SIGINT, the runner stops its nodes and closes the bag
            proc, stdout, timed_out = run_to_end(cmd, 170)
        finally:
            _kill_left_over(out)
        if timed_out:
            pytest.fail(f'fjm-run did not finish in time:\n{stdout}')
    return {'rc': proc.returncode, 'stdout': stdout, 'out': out, 'freezes': monitor.freezes, 'steal': monitor.steal}


def _longest_freeze(res) -> float:
    """The longest freeze of the whole machine during a run (s; FreezeMonitor, a SCHED_FIFO loop)."""
    return max((b - a for a, b in res['freezes']), default=0.0)


def floors_missed(out: Path, segments: int = 2) -> str:
    """Why the run in ``out`` missed case 1's floors ('' if it met them): every segment of metrics.json."""
    try:
        segs = json.loads((out / 'report' / 'metrics.json').read_text())['segments']
    except (OSError, ValueError, KeyError) as exc:
        return f'no metrics: {exc}'
    if len(segs) != segments:
        return f'{len(segs)} segments, not {segments}'
    for seg in segs:
        if seg['settling_time_s'] is None or seg['settling_time_s'] > TS_MAX:
            return f'Ts {seg["settling_time_s"]} s > {TS_MAX} s in {seg["from"]:.3f} -> {seg["to"]:.3f}'
        if seg['overshoot_pct'] > PO_MAX:
            return f'P.O. {seg["overshoot_pct"]} % > {PO_MAX} % in {seg["from"]:.3f} -> {seg["to"]:.3f}'
        if abs(seg['steady_state_error_rad']) > ESS_MAX:
            return f'e_ss {seg["steady_state_error_rad"]} rad in {seg["from"]:.3f} -> {seg["to"]:.3f}'
    return ''


def _transients(out: Path) -> list:
    """The transient faults the controller had during the run (``fjm-run``'s warnings in run.json)."""
    try:
        warnings = json.loads((out / 'run.json').read_text())['warnings']
    except (OSError, ValueError, KeyError):
        return []
    return [w for w in warnings if w.startswith('transient fault')]


def judged_run(out_dir: Callable[[int], Path], extra=(), attempts: int = 3) -> dict:
    """Run case 1; run again (up to ``attempts``) only while a failed run was disturbed by the machine.

    Failed: a non-zero exit or a missed floor (:func:`floors_missed`). Disturbed: a freeze of the
    whole machine over 20 ms, a transient fault of the controller during the run, or a hypervisor
    that took ``STEAL_DISTURBS`` (5 %) of the CPU time or more. This VM freezes on both cores for
    2-100 ms about twice a second (FreezeMonitor, a SCHED_FIFO loop); in spells the hypervisor takes
    up to 40 % (steal), and a quiet run at 30-40 % steal had P.O. 5.3 % with no freeze over 20 ms.
    A busy process beside the stack can hold up one of its processes alone, too. A stall longer than the
    controller's limits makes it output 0 V until samples flow again, by design (README, fault
    section), and the controller says so: a transient fault. No step meets the floors through that
    (a quiet .ci/run saw a 388-ms stall of the composed run's tick), and such a run says nothing
    about the stack. A run with none of these must pass, and so must the last.
    ``res['attempts']`` lists (exit status, longest freeze s, transient faults, steal, missed floor) of each run.
    """
    tries = []
    for i in range(attempts):
        res = _run_once(out_dir(i), extra)
        res['missed'] = floors_missed(res['out']) if res['rc'] == 0 else f'exit {res["rc"]}'
        res['transients'] = _transients(res['out'])
        tries.append(res)
        if not res['missed'] or (_longest_freeze(res) < 0.02 and not res['transients']
                                 and res['steal'] < STEAL_DISTURBS):
            break
    res['attempts'] = [(r['rc'], round(_longest_freeze(r), 3), len(r['transients']), f"steal {r['steal']:.1%}",
                        r['missed']) for r in tries]
    return res


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    """One runner run, judged as :func:`judged_run` says."""
    return judged_run(lambda i: tmp_path_factory.mktemp('e2e') / 'run')


@pytest.fixture(scope='module')
def bag(run):
    """Messages of the bag by topic, as (receive time s, message), read with rosbags."""
    path = run['out'] / 'bag'
    assert (path / 'metadata.yaml').is_file(), run['stdout']
    msgs: dict = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, t, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append((t * 1e-9, reader.deserialize(raw, conn.msgtype)))
    return {'types': types, 'msgs': msgs, 'freezes': run['freezes']}


def _log_tails(run) -> str:
    out = []
    for log in sorted((run['out'] / 'logs').glob('*.log')):
        lines = log.read_text(errors='replace').splitlines()[-12:]
        out.append(f'--- {log.name}\n' + '\n'.join(lines))
    return '\n'.join(out)


def test_runner_exits_cleanly_and_says_where_things_are(run):
    assert run['rc'] == 0, (f"attempts (rc, longest freeze s, transient faults, steal, missed floor): "
                            f"{run['attempts']}\n{run['stdout']}\n{_log_tails(run)}")
    out = run['out']
    assert str(out / 'bag') in run['stdout']
    assert str(out / 'report') in run['stdout']
    # the Table 1 line of this run, as written to metrics.md
    table = (out / 'report' / 'metrics.md').read_text().strip()
    assert '| paper-step |' in table
    assert table in run['stdout']
    assert not (out / 'pids.json').exists(), 'the runner must reap every node'


def test_link_settles_within_the_floors(run):
    metrics = json.loads((run['out'] / 'report' / 'metrics.json').read_text())
    segs = metrics['segments']
    assert len(segs) == 2, segs
    assert segs[0]['from'] == pytest.approx(0.0, abs=1e-6) and segs[0]['to'] == pytest.approx(math.pi / 2)
    assert segs[1]['to'] == pytest.approx(-math.pi / 2)
    for seg in segs:
        assert seg['settling_time_s'] is not None and seg['settling_time_s'] <= TS_MAX, (seg, run['attempts'])
        assert seg['overshoot_pct'] <= PO_MAX, (seg, run['attempts'])
        assert abs(seg['steady_state_error_rad']) <= ESS_MAX, (seg, run['attempts'])


def _window(bag):
    """[t0, t0 + DURATION): t0 is the first /fjm/reference message, the start of the scenario."""
    t0 = bag['msgs']['/fjm/reference'][0][0]
    return t0, t0 + DURATION


def test_disturbance_estimate_converges_to_d(bag):
    t0, t1 = _window(bag)
    d_hat = [m.data for t, m in bag['msgs']['/fjm/disturbance_estimate'] if t0 <= t < t1]
    assert d_hat, 'no /fjm/disturbance_estimate during the run'
    assert abs(d_hat[-1] - D) <= 0.1 * D, f'd_hat at the end = {d_hat[-1]:.2f} N*m, d = {D} N*m'


def test_bag_holds_every_contract_topic(bag):
    for topic, msgtype in CONTRACT_TOPICS.items():
        assert bag['types'].get(topic) == msgtype, topic
        assert bag['msgs'].get(topic), f'no {topic} messages in the bag'
    js = bag['msgs']['/joint_states'][-1][1]
    assert sorted(js.name) == ['link_joint', 'motor_joint']


def _controller_counters(bag, t0, t1):
    """The controller's /diagnostics counters just before ``t0`` and at or after ``t1`` (or its last ones)."""
    rows = [(t, {kv.key: kv.value for kv in st.values}) for t, m in bag['msgs'].get('/diagnostics', [])
            for st in m.status if st.name == 'synergetic' and 'commands' in {kv.key for kv in st.values}]
    assert rows, 'no /diagnostics from the controller in the bag'
    before = [c for t, c in rows if t < t0]
    after = [c for t, c in rows if t >= t1]
    return (before[-1] if before else None), (after[0] if after else rows[-1][1])


@pytest.mark.parametrize('topic', ['/joint_states', '/fjm/motor_voltage'])
def test_rates_hold_400_hz_over_the_run(bag, topic):
    t0, t1 = _window(bag)
    n = sum(1 for t, _ in bag['msgs'][topic] if t0 <= t < t1)
    expected = RATE * DURATION
    # The sim publishes every sample, late if need be; a wall-clock timer cannot tick while the
    # whole machine is frozen (FreezeMonitor), so the controller's 400 Hz is counted over the
    # time the machine ran.
    frozen = sum(max(0.0, min(b, t1) - max(a, t0)) for a, b in bag['freezes']) if topic != '/joint_states' else 0.0
    running = RATE * (DURATION - frozen)
    skipped, why = 0.0, ''
    if topic == '/fjm/motor_voltage':
        # A tick held for a late sample sends its voltage when the sample comes; if the sample is a
        # period late (the sim descheduled beside a busy process), that period sends none and the
        # actuator keeps the last one. The share of such ticks (diagnostics: ticks - commands over
        # the window and a little more) is allowed for, and bounded: a hold that made every step
        # wait would skip every other tick or more.
        first, last = _controller_counters(bag, t0, t1)
        ticks = int(last['ticks']) - (int(first['ticks']) if first else 0)
        sent = int(last['commands']) - (int(first['commands']) if first else 0)
        skipped = (ticks - sent) / max(ticks, 1)
        why = f'; the controller ran {ticks} ticks and sent {sent} voltages around the window'
        assert skipped < 0.15, f'{ticks - sent} of {ticks} ticks sent no voltage{why}'
    assert n <= 1.03 * expected, f'{topic}: {n} messages in {DURATION} s, expected {expected:.0f}'
    assert n >= 0.97 * running * (1.0 - skipped), (
        f'{topic}: {n} messages in {DURATION} s ({frozen * 1e3:.0f} ms of it frozen), '
        f'expected {running * (1.0 - skipped):.0f} ({skipped:.1%} of the ticks held for a late sample){why}')


def test_a_node_that_crashes_makes_the_runner_fail_and_nothing_is_left_running(tmp_path):
    """A controller refusing its parameters (beta outside (0.5, 1)) exits at start: fjm-run says so, exits 1."""
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    synergetic:\n      beta: 1.5\n')
    out = tmp_path / 'run'
    cmd = [str(RUN), '--duration', '1', '--out', str(out), '--params-file', str(bad), '--startup-timeout', '60']
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        stdout, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
        _kill_left_over(out)
    assert proc.returncode == 1, stdout
    assert 'controller' in stdout and 'exited' in stdout
    assert 'beta' in (out / 'logs' / 'controller.log').read_text()  # the node's own reason, kept
    run = json.loads((out / 'run.json').read_text())
    assert 'controller' in run['crashed']
    for name, info in run['processes'].items():  # every node it started is gone (reaped)
        with pytest.raises(ProcessLookupError):
            os.kill(info['pid'], 0)
    assert (out / 'bag' / 'metadata.yaml').is_file(), 'the recorder still closes a readable bag'


def test_children_stay_on_loopback_unless_told_otherwise(monkeypatch, tmp_path):
    from fjm_controller.runner import child_environment

    base = {'ROS_STATIC_PEERS': '192.168.1.7', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'ROS_DOMAIN_ID': '7'}
    env, lock = child_environment(base, 'LOCALHOST', tmp_path)
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert 'ROS_STATIC_PEERS' not in env  # static peers would reach another host
    assert env['ROS_DOMAIN_ID'] == '7' and lock is None  # the caller's domain is kept
    env, _ = child_environment(base, 'SUBNET', tmp_path)  # a deployment across hosts
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET' and env['ROS_STATIC_PEERS'] == '192.168.1.7'


def test_a_domain_id_is_claimed_when_none_is_set(tmp_path):
    from fjm_controller.runner import child_environment

    env, lock = child_environment({}, 'LOCALHOST', tmp_path)
    try:
        domain = int(env['ROS_DOMAIN_ID'])
        assert 1 <= domain <= 100
        assert domain != int(os.environ['ROS_DOMAIN_ID'])  # not this test session's own domain
        env2, lock2 = child_environment({}, 'LOCALHOST', tmp_path)
        lock2.unlink()
        assert env2['ROS_DOMAIN_ID'] != env['ROS_DOMAIN_ID']  # a second run gets another one
    finally:
        lock.unlink()
