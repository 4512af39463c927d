"""The setpoint node: what it publishes on /fjm/reference is the profile it was asked for."""

from __future__ import annotations

import math
import time

import pytest

pytest.importorskip('rclpy')
pytest_plugins = ('nodeproc',)   # the `procs` fixture: node processes, always reaped

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nodeproc import Probe  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402


def _stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def test_paper_cosine_is_streamed_with_its_derivatives(procs):
    with Probe('sp_probe') as probe:
        ref = probe.subscribe('/fjm/reference', JointTrajectory)
        procs.start('setpoint', params={'profile': 'paper-cosine', 'rate': 100.0})
        procs.wait_for(lambda: len(ref) > 0, 60, 'the first /fjm/reference message')
        time.sleep(1.5)
        items = ref.snapshot()
    msgs = [m for _, _, m in items]
    assert all(list(m.joint_names) == ['link_joint'] and len(m.points) == 1 for m in msgs)
    span = items[-1][1] - items[0][1]
    assert len(msgs) / span == pytest.approx(100.0, rel=0.3)
    t0 = _stamp(msgs[0])
    first = msgs[0].points[0]
    assert first.positions[0] == pytest.approx(1.0, abs=1e-4)     # cos 0: t = 0 at the first message
    for m in msgs:
        t = _stamp(m) - t0
        p = m.points[0]
        # x_sp = cos t, its velocity -sin t and acceleration -cos t; the stamp dates the sample
        assert p.positions[0] == pytest.approx(math.cos(t), abs=1e-6)
        assert p.velocities[0] == pytest.approx(-math.sin(t), abs=1e-6)
        assert p.accelerations[0] == pytest.approx(-math.cos(t), abs=1e-6)


def _setpoint_values(diag) -> list[dict]:
    return [{kv.key: kv.value for kv in st.values} for m in diag.messages() for st in m.status
            if st.hardware_id == 'setpoint']


def _history_qos():
    """A reader that asks for the publisher's history, as the recorder and ros2 bag record do."""
    from rclpy.qos import DurabilityPolicy, QoSProfile
    return QoSProfile(depth=1000, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def test_the_profile_starts_once_min_subscribers_have_matched_and_each_sees_its_beginning(procs):
    """fjm-run asks for its controller, recorder and probe: a recorder that matched after the
    first message lost the start of the move. Nothing goes out while one of two has matched, and
    both then receive the profile from t = 0 (cos 0 = 1). The publisher's side of a match comes
    before the reader's (a reader new to the graph missed the first 110 ms after 0.25 s of
    match_settle in a CI run); a reader that asks for the history gets those messages all the
    same, and so does one that comes 0.5 s after the start."""
    with Probe('sp_first') as first:
        ref_first = first.subscribe('/fjm/reference', JointTrajectory, _history_qos())
        diag = first.subscribe('/diagnostics', DiagnosticArray)
        procs.start('setpoint', params={'profile': 'paper-cosine', 'rate': 100.0, 'min_subscribers': 2})
        procs.wait_for(lambda: any(v.get('matched_subscribers') == '1' and v.get('min_subscribers') == '2'
                                   for v in _setpoint_values(diag)), 60, 'the setpoint waiting, 1 of 2 matched')
        assert len(ref_first) == 0, 'the profile started before its second subscriber matched'
        with Probe('sp_second') as second:
            ref_second = second.subscribe('/fjm/reference', JointTrajectory, _history_qos())
            procs.wait_for(lambda: len(ref_first) > 0 and len(ref_second) > 0, 60, 'the first /fjm/reference')
            procs.wait_for(lambda: _stamp(ref_first.messages()[-1]) - _stamp(ref_first.messages()[0]) > 0.5, 60,
                           '0.5 s of the profile')
            with Probe('sp_late') as late:
                ref_late = late.subscribe('/fjm/reference', JointTrajectory, _history_qos())
                procs.wait_for(lambda: len(ref_late) > 0, 60, 'the history on a late reader')
                a, b, c = ref_first.messages()[0], ref_second.messages()[0], ref_late.messages()[0]
    assert a.points[0].positions[0] == pytest.approx(1.0, abs=1e-4)
    assert (_stamp(b), b.points[0].positions[0]) == (_stamp(a), a.points[0].positions[0])
    assert (_stamp(c), c.points[0].positions[0]) == (_stamp(a), a.points[0].positions[0])


def test_a_yaml_list_of_points_is_sent_as_one_trajectory(procs, tmp_path):
    f = tmp_path / 'points.yaml'
    f.write_text('points:\n'
                 '  - {t: 0.0, position: 0.0}\n'
                 '  - {t: 0.75, position: pi/4}\n'
                 '  - {t: 2.0, position: -0.25}\n')
    with Probe('sp_probe') as probe:
        ref = probe.subscribe('/fjm/reference', JointTrajectory)
        procs.start('setpoint', params={'profile': 'yaml', 'profile_file': str(f)})
        procs.wait_for(lambda: len(ref) > 0, 60, 'the trajectory')
        time.sleep(0.3)
        msgs = ref.messages()
    assert len(msgs) == 1, 'a trajectory is sent once'
    pts = msgs[0].points
    assert [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in pts] == pytest.approx([0, 0.75, 2.0])
    assert [p.positions[0] for p in pts] == pytest.approx([0.0, math.pi / 4, -0.25])
    assert all(len(p.velocities) == 0 for p in pts)


def test_a_bad_profile_file_stops_the_node_with_the_reason(procs, tmp_path):
    f = tmp_path / 'bad.yaml'
    f.write_text('profile: steps\nsteps: [[0, 0.1], [-1, 0.2]]\n')
    node = procs.start('setpoint', params={'profile': 'yaml', 'profile_file': str(f)})
    assert node.proc.wait(timeout=30) == 2
    assert 'steps[1][0]' in node.log() and 'must be >= 0' in node.log()
