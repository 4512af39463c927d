"""End to end: ``fjm-run`` on a shortened case 1 — sim, controller, setpoint and recorder as processes.

0 -> pi/2 within 3 s, d = 50 N*m, over DDS on loopback (conftest sets the
domain). The bounds are 1.5 x the core's offline floors (issue 2: Ts <= 0.50 s,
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

import pytest

pytest.importorskip('rclpy')
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from fjm_controller.recorder import CONTRACT_TOPICS  # noqa: E402

RUN = Path(sys.executable).parent / 'fjm-run'
DURATION = 3.0                  # s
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


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp('e2e') / 'run'
    cmd = [str(RUN), '--scenario', 'paper-step', '--duration', str(DURATION), '--disturbance', str(D),
           '--out', str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        stdout, _ = proc.communicate(timeout=170)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)  # the runner stops its nodes and closes the bag
        try:
            stdout, _ = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            stdout, _ = proc.communicate()
        pytest.fail(f'fjm-run did not finish in time:\n{stdout}')
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        _kill_left_over(out)
    return {'rc': proc.returncode, 'stdout': stdout, 'out': out}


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
    return {'types': types, 'msgs': msgs}


def _log_tails(run) -> str:
    out = []
    for log in sorted((run['out'] / 'logs').glob('*.log')):
        lines = log.read_text(errors='replace').splitlines()[-12:]
        out.append(f'--- {log.name}\n' + '\n'.join(lines))
    return '\n'.join(out)


def test_runner_exits_cleanly_and_says_where_things_are(run):
    assert run['rc'] == 0, run['stdout'] + '\n' + _log_tails(run)
    out = run['out']
    assert str(out / 'bag') in run['stdout']
    assert str(out / 'report') in run['stdout']
    # the Table 1 line: the paper's row and this run's
    assert '| paper (simulation) |' in run['stdout']
    assert '| paper-step |' in run['stdout']
    assert not (out / 'pids.json').exists(), 'the runner must reap every node'


def test_link_settles_within_the_floors(run):
    metrics = json.loads((run['out'] / 'report' / 'metrics.json').read_text())
    seg = metrics['segments'][0]
    assert seg['from'] == pytest.approx(0.0, abs=1e-9) and seg['to'] == pytest.approx(math.pi / 2)
    assert seg['settling_time_s'] is not None and seg['settling_time_s'] <= TS_MAX, seg
    assert seg['overshoot_pct'] <= PO_MAX, seg
    assert abs(seg['steady_state_error_rad']) <= ESS_MAX, seg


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


@pytest.mark.parametrize('topic', ['/joint_states', '/fjm/motor_voltage'])
def test_rates_hold_400_hz_over_the_run(bag, topic):
    t0, t1 = _window(bag)
    n = sum(1 for t, _ in bag['msgs'][topic] if t0 <= t < t1)
    expected = RATE * DURATION
    assert abs(n - expected) <= 0.03 * expected, f'{topic}: {n} messages in {DURATION} s, expected {expected:.0f}'
