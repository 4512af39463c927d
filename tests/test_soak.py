"""The soak script's pure helpers (scripts/soak.py): schedule, RSS from /proc, and what it reads from a bag.

No soak run here (it takes the machine for minutes); ``--duration 60`` runs it end to end by hand.
"""

from __future__ import annotations

import importlib.util
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from test_report import M, TS, _labelled, _time

from fjm_controller.experiment import scenario_from_dict
from fjm_controller.trajectories import segments_of

_SPEC = importlib.util.spec_from_file_location('soak', Path(__file__).resolve().parent.parent / 'scripts' / 'soak.py')
soak = sys.modules['soak'] = importlib.util.module_from_spec(_SPEC)  # dataclasses look the module up
_SPEC.loader.exec_module(soak)

HALF_PI = math.pi / 2


def test_case1_repeated_is_the_papers_steps_every_five_seconds():
    sc = scenario_from_dict(soak.case1_repeated(60.0))
    assert sc.duration == 60.0 and sc.disturbance_spec == 50.0
    traj = sc.trajectory
    for t, want in [(0.0, HALF_PI), (4.99, HALF_PI), (5.0, -HALF_PI), (9.99, -HALF_PI), (10.0, HALF_PI),
                    (57.0, -HALF_PI)]:
        assert traj.sample(t).position == pytest.approx(want), t
    segs = segments_of(traj, sc.duration)
    assert len(segs) == 12  # one step every 5 s
    assert segs[0][2:] == (0.0, pytest.approx(HALF_PI))  # from rest at 0, as case 1
    assert all(b - a == pytest.approx(5.0) for a, b, _, _ in segs)


def _intervals(events, start, stop):
    out, t_on = [], None
    for t, action in events:
        if action == start:
            assert t_on is None, 'started twice'
            t_on = t
        elif action == stop:
            out.append((t_on, t))
            t_on = None
    assert t_on is None
    return out


def test_churn_schedule_subscriber_every_5_s_hog_2_s_of_every_10_one_freeze():
    events = soak.churn_schedule(600.0, freeze_at=302.5)
    assert [t for t, a in events if a == 'sub_start'] == pytest.approx([5.0 * k for k in range(120)])
    hogs = _intervals(events, 'hog_start', 'hog_stop')
    assert len(hogs) == 60
    for k, (a, b) in enumerate(hogs):  # on 2 s, inside cycle k
        assert b - a == pytest.approx(2.0)
        assert 10.0 * k <= a and b <= 10.0 * (k + 1)
    phases = {round(a % 10.0, 6) for a, _ in hogs}
    assert len(phases) == 8  # it meets every part of the step cycle, moves and rests
    assert [t for t, a in events if a == 'freeze'] == [302.5]
    assert all(0.0 <= t < 600.0 for t, _ in events)
    assert [t for t, _ in events] == sorted(t for t, _ in events)


def test_a_subscriber_is_stopped_only_after_it_received_or_gave_up():
    due = soak.subscriber_due
    assert not due(3.9, 0.0, 0.5) and due(4.0, 0.0, 0.5)   # 4 s life, receiving since 0.5 s
    assert not due(10.0, 0.0, None)                         # still starting up on a loaded machine
    assert not due(6.5, 0.0, 6.0) and due(7.0, 0.0, 6.0)    # late: it takes samples for 1 s first
    assert due(30.0, 0.0, None)                             # never received: given up


def test_default_freeze_falls_in_a_rest_in_the_middle_of_the_run():
    for duration in (60.0, 600.0, 95.0):
        t = soak.default_freeze_at(duration)
        assert 0.3 * duration < t < 0.7 * duration
        assert 1.5 <= t % 5.0 < 5.0 - 0.3  # at rest (1.5 s after a step) and thawed before the next


def test_vmrss_is_read_from_proc_and_follows_an_allocation():
    text = 'Name:\tpython\nVmPeak:\t  20000 kB\nVmRSS:\t   12345 kB\nRssAnon:\t 1000 kB\n'
    assert soak.vmrss_kib(text) == 12345
    assert soak.vmrss_kib('Name:\tzombie\nState:\tZ (zombie)\n') is None
    before = soak.read_rss_kib(os.getpid())
    block = bytearray(b'\x01') * (64 * 1024 * 1024)  # 64 MiB, every page written
    after = soak.read_rss_kib(os.getpid())
    assert 60 * 1024 < after - before < 70 * 1024
    del block
    track = soak.RssTrack(os.getpid())
    for t, kib in [(0.0, 10240), (5.0, 12288), (10.0, 11264)]:
        track.add(t, kib)
    track.add(15.0, None)  # the process gone: no sample
    s = track.summary()
    assert (s['first_MiB'], s['max_MiB'], s['last_MiB'], s['growth_MiB'], s['samples']) == (10.0, 12.0, 11.0, 1.0, 3)


def test_a_process_that_is_gone_has_no_rss_and_no_start_time(tmp_path):
    p = subprocess.Popen([sys.executable, '-c', 'pass'])
    p.wait()
    assert soak.read_rss_kib(p.pid) is None or soak.process_start_time(p.pid) != soak.process_start_time(os.getpid())
    assert soak.read_rss_kib(2 ** 22 + 12345) is None  # above pid_max's default
    assert soak.process_start_time(2 ** 22 + 12345) is None
    assert soak.process_start_time(os.getpid()) >= soak.process_start_time(1)


def test_missing_samples_counts_the_holes_of_a_jittered_400_hz_stream():
    rng = np.random.default_rng(1)
    k = np.arange(4000)
    keep = np.ones(k.size, bool)
    keep[[10, 11, 12, 500, 3999 - 1]] = False
    stamps = (1_700_000_000 * 10**9 + k * 2_500_000 + rng.integers(-400_000, 400_000, k.size))[keep]
    assert soak.missing_samples(stamps) == 5
    assert soak.missing_samples(np.concatenate([stamps, stamps[:50]])) == 5  # duplicates lose nothing
    assert soak.missing_samples(stamps[::-1]) == 5


def test_max_error_at_rest_ignores_the_moves_and_names_the_worst_rest():
    t = np.arange(0.0, 20.0, 0.0025)
    sp = np.where((t // 5) % 2 == 0, HALF_PI, -HALF_PI)
    x = sp + 1e-4
    x[(t % 5) < 1.0] = 0.0  # large errors while moving: not at rest
    x[np.argmin(np.abs(t - 12.0))] = HALF_PI + 3e-3  # one spike in the third rest
    x[np.argmin(np.abs(t - 17.0))] = -HALF_PI + 2e-3  # and one in the fourth
    runs = soak.step_runs(t[::4], sp[::4])  # the setpoint at 100 Hz
    assert [r[0] for r in runs] == pytest.approx([0.0, 5.0, 10.0, 15.0])
    assert [r[1] for r in runs] == pytest.approx([4.99, 9.99, 14.99, 19.99])
    windows = soak.rest_windows(runs, settle=1.5)
    assert [v for a, b, _ in windows for v in (a, b)] == pytest.approx([1.5, 4.99, 6.5, 9.99, 11.5, 14.99, 16.5, 19.99])
    lossy = soak.step_runs(np.delete(t[::4], np.s_[490:530]), np.delete(sp[::4], np.s_[490:530]))
    assert soak.rest_windows(lossy)[0][1] < 4.95 and soak.rest_windows(lossy)[1][0] > 6.5  # inwards only
    r = soak.max_error_at_rest(t, x, windows)
    assert r['max'] == pytest.approx(3e-3) and r['t_max'] == pytest.approx(12.0)
    assert r['per_window'] == pytest.approx([1e-4, 1e-4, 3e-3, 2e-3])
    r = soak.max_error_at_rest(t, x, windows, exclude=[11.9])  # a freeze there: left out of max_excluding
    assert r['max'] == pytest.approx(3e-3) and r['max_excluding'] == pytest.approx(2e-3)
    r = soak.max_error_at_rest(t, x, windows, exclude=[10.2])  # a freeze in the move before that rest too
    assert r['max_excluding'] == pytest.approx(2e-3)


def test_rate_table_compares_counts_with_the_rates():
    rows = soak.rate_table({'/a': 3990, '/b': 50}, 10.0, {'/a': 400.0, '/b': 10.0, '/c': 1.0})
    assert [(r['topic'], r['count'], r['expected']) for r in rows] == [('/a', 3990, 4000.0), ('/b', 50, 100.0),
                                                                       ('/c', 0, 10.0)]
    assert rows[0]['ratio'] == pytest.approx(0.9975) and rows[1]['ratio'] == 0.5


T0 = 1_700_000_000 * 10**9   # ns
RATE = 400
SECONDS = 12.0


def _diag(stamp_ns, name, values, level=0, message='running'):
    kv = [M['diagnostic_msgs/msg/KeyValue'](key=k, value=str(v)) for k, v in values.items()]
    st = M['diagnostic_msgs/msg/DiagnosticStatus'](level=level, name=name, message=message, hardware_id='x',
                                                   values=kv)
    return M['diagnostic_msgs/msg/DiagnosticArray'](
        header=M['std_msgs/msg/Header'](stamp=_time(stamp_ns), frame_id=''), status=[st])


def _reference(stamp_ns, x):
    P = M['trajectory_msgs/msg/JointTrajectoryPoint']
    pt = P(positions=np.array([x]), velocities=np.array([0.0]), accelerations=np.array([0.0]),
           effort=np.array([], dtype=float), time_from_start=M['builtin_interfaces/msg/Duration'](sec=0, nanosec=0))
    return M['trajectory_msgs/msg/JointTrajectory'](
        header=M['std_msgs/msg/Header'](stamp=_time(stamp_ns), frame_id=''), joint_names=['link_joint'], points=[pt])


def _soak_bag(path: Path) -> None:
    """12 s of a run: steps every 5 s, 7 samples not recorded, 20 skipped by the sim, one 30-ms fault."""
    dropped = set(range(2000, 2007))   # lost on the way: published, not in the bag
    skipped = set(range(3000, 3020))   # never published (the sim's missed_samples)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = {name: w.add_connection(name, typ, typestore=TS) for name, typ in (
            ('/joint_states', 'sensor_msgs/msg/JointState'), ('/fjm/motor_voltage', 'std_msgs/msg/Float64'),
            ('/fjm/reference', 'trajectory_msgs/msg/JointTrajectory'),
            ('/fjm/controller_state', 'std_msgs/msg/Float64MultiArray'),
            ('/fjm/sim/true_state', 'std_msgs/msg/Float64MultiArray'),
            ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray'))}

        def put(topic, t_ns, msg):
            w.write(c[topic], t_ns, TS.serialize_cdr(msg, c[topic].msgtype))

        published = missed = 0
        for k in range(int(SECONDS * RATE)):
            t = k / RATE
            ns = T0 + k * 2_500_000
            sp = HALF_PI if (t // 5) % 2 == 0 else -HALF_PI
            x1 = sp - 4e-4 if (t % 5) > 1.0 else 0.0
            if k == 2 * RATE + 200:
                x1 = sp + 2e-3                        # the worst moment at rest: t = 2.5 s
            if k in skipped:
                missed += 1
            else:
                published += 1
                if k not in dropped:
                    js = M['sensor_msgs/msg/JointState'](
                        header=M['std_msgs/msg/Header'](stamp=_time(ns), frame_id=''),
                        name=['motor_joint', 'link_joint'], position=np.array([0.0, x1]),
                        velocity=np.array([0.0, 0.0]), effort=np.array([], dtype=float))
                    put('/joint_states', ns + 100_000, js)
                    put('/fjm/sim/true_state', ns + 100_000, _labelled({'t': t, 'x1': x1, 'x2': 0.0, 'x3': 0.0,
                                                                        'x4': 0.0, 'u_applied': 0.0, 'd': 50.0}))
            fault = 1.0 if 8.0 <= t < 8.03 else 0.0
            put('/fjm/controller_state', ns + 200_000, _labelled({'error': 0.0, 'enabled': 1.0, 'fault': fault}))
            put('/fjm/motor_voltage', ns + 200_000, M['std_msgs/msg/Float64'](data=1.0))
            if k % 4 == 0:
                put('/fjm/reference', ns + 50_000, _reference(ns, sp))
            if k % RATE == 0:
                late = (k // 400) % 3 * 500_000  # the sim's status is stamped up to 1 ms late
                put('/diagnostics', ns + 300_000, _diag(ns + late, 'sim', {
                    'samples': published, 'missed_samples': missed, 'sim_time': t}))
                put('/diagnostics', ns + 300_000, _diag(ns, 'synergetic', {
                    'faults': 1 if t > 8 else 0, 'held_ticks': k // 100, 'predicted_ticks': 3,
                    'state': 'running', 'samples': published - (k // 1000)}))


def test_the_bag_gives_faults_lost_samples_rest_error_and_counts(tmp_path):
    bag = tmp_path / 'bag'
    _soak_bag(bag)
    res = soak.analyse(soak.scan_bag(bag), settle=1.5)
    ctl = res['controller']
    # the last /diagnostics of the controller; keys it does not publish are n/a, not an error
    assert (ctl['faults'], ctl['held_ticks'], ctl['predicted_ticks'], ctl['state']) == (1, 44, 3, 'running')
    assert ctl['recoveries'] == 'n/a' and ctl['transients'] == 'n/a'
    assert len(res['fault_episodes']) == 1
    t_fault, length, name = res['fault_episodes'][0]
    assert name == 'stale_joint_states' and t_fault == pytest.approx(8.0, abs=0.003)
    assert length == pytest.approx(0.03, abs=0.003)
    assert not res['ended_in_fault']
    js = res['joint_states']
    assert js['absent_between'] == 27 and js['sim_skipped'] == 20 and js['lost'] == 7
    assert abs(js['counter_difference'] - 7) <= 1
    assert res['rest']['max'] == pytest.approx(2e-3) and res['rest']['t_max'] == pytest.approx(2.5, abs=0.003)
    assert res['rest']['windows'] == 3
    assert res['rest']['after_first_cycle']['max'] == pytest.approx(4e-4)
    rows = {r['topic']: r for r in res['rates']}
    window = res['window_s']
    assert window == pytest.approx(SECONDS - 0.01, abs=0.003)
    assert rows['/fjm/motor_voltage']['ratio'] == pytest.approx(1.0, abs=0.002)
    assert rows['/fjm/reference']['ratio'] == pytest.approx(1.0, abs=0.002)
    assert rows['/joint_states']['count'] == int(SECONDS * RATE) - 27 - 4  # the last ones after the last reference
    diag = {r['topic']: r for r in res['diagnostics_counts']}
    assert diag['sim']['count'] == 12 and diag['controller']['count'] == 12 and diag['recorder']['count'] == 0


@pytest.mark.parametrize('labels', ['x1', 'x1,x2', 't,x1,x2,x3,x4,u_applied,d', 'a' * 13 + ',b,c'])
def test_the_fast_readers_agree_with_rosbags_deserialisation(labels):
    names = labels.split(',')
    msg = _labelled({n: 0.5 + i for i, n in enumerate(names)})
    raw = TS.serialize_cdr(msg, 'std_msgs/msg/Float64MultiArray')
    assert soak.cdr_float64_tail(raw, len(names)) == tuple(TS.deserialize_cdr(raw, 'std_msgs/msg/Float64MultiArray')
                                                           .data)
    assert soak.cdr_float64_tail(raw, len(names) + 1) is None  # another layout: left to rosbags
    js = M['sensor_msgs/msg/JointState'](
        header=M['std_msgs/msg/Header'](stamp=_time(T0 + 123_456_789), frame_id=labels),
        name=['link_joint'], position=np.array([1.0]), velocity=np.array([0.0]), effort=np.array([], dtype=float))
    assert soak.cdr_header_stamp(TS.serialize_cdr(js, 'sensor_msgs/msg/JointState')) == T0 + 123_456_789
