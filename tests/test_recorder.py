"""fjm-record: a bag stopped by SIGINT/SIGTERM mid-run still reads, and holds what was published.

The recorder runs as its own process (the console script), the publishers in
this test process; DDS on loopback with the session's ROS_DOMAIN_ID (conftest).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

rclpy = pytest.importorskip('rclpy')
from rclpy.qos import QoSProfile, qos_profile_sensor_data  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import Reader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

RECORD = Path(sys.executable).parent / 'fjm-record'


def _start_recorder(bag: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([str(RECORD), '-o', str(bag), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)


def _reap(proc: subprocess.Popen) -> None:
    """Kill the recorder's process group if a failed test left it running."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(5)


@pytest.fixture
def node():
    context = rclpy.context.Context()
    rclpy.init(context=context)
    n = rclpy.create_node('recorder_test_pub', context=context)
    yield n
    n.destroy_node()
    rclpy.shutdown(context=context)


def _spin(node, seconds: float) -> None:
    end = time.monotonic() + seconds
    ex = rclpy.executors.SingleThreadedExecutor(context=node.context)
    ex.add_node(node)
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.01)
    ex.remove_node(node)


def _wait_subscribed(node, proc, topics, timeout=30.0) -> None:
    end = time.monotonic() + timeout
    while not all(node.count_subscribers(t) >= 1 for t in topics):
        assert proc.poll() is None, proc.stdout.read().decode(errors='replace')
        assert time.monotonic() < end, f'recorder did not subscribe to {topics}'
        _spin(node, 0.05)
    _spin(node, 0.3)  # let the reverse discovery (recorder sees us) settle too


def _read(bag: Path) -> dict:
    """topic -> list of deserialised messages, through rosbags (as a user would)."""
    out: dict = {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn in reader.connections:
            out.setdefault(conn.topic, [])
        for conn, _t, raw in reader.messages():
            out[conn.topic].append(reader.deserialize(raw, conn.msgtype))
    return out


def _publish_run(node, proc, seconds_before: float, seconds_after: float, sig: int) -> int:
    """Publish voltage (default QoS), joint states (best effort) and references; signal mid-run."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    volt = node.create_publisher(Float64, '/fjm/motor_voltage', 10)
    joints = node.create_publisher(JointState, '/joint_states', qos_profile_sensor_data)
    ref = node.create_publisher(JointTrajectory, '/fjm/reference', QoSProfile(depth=10))
    _wait_subscribed(node, proc, ['/fjm/motor_voltage', '/joint_states', '/fjm/reference'])
    _spin(node, 0.6)  # the recorder may remake its best-effort reader once it sees our publisher
    k = 0
    t_sig = time.monotonic() + seconds_before
    t_end = t_sig + seconds_after
    sent = False
    while time.monotonic() < t_end:
        volt.publish(Float64(data=float(k)))
        js = JointState(name=['link_joint', 'motor_joint'], position=[1e-3 * k, 2e-3 * k])
        js.header.stamp = node.get_clock().now().to_msg()
        joints.publish(js)
        if k % 10 == 0:
            ref.publish(JointTrajectory(joint_names=['link_joint'],
                                        points=[JointTrajectoryPoint(positions=[0.5 * k])]))
        k += 1
        if not sent and time.monotonic() >= t_sig:
            os.kill(proc.pid, sig)  # mid-run: publishers keep going
            sent = True
        _spin(node, 0.005)
    return k


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_signal_mid_run_leaves_a_readable_bag(tmp_path, node, sig):
    bag = tmp_path / 'bag'
    proc = _start_recorder(bag, '--topics', '/joint_states', '/fjm/motor_voltage', '/fjm/reference')
    try:
        _publish_run(node, proc, 1.0, 0.3, sig)
        rc = proc.wait(15)
        log = proc.stdout.read().decode(errors='replace')
    finally:
        _reap(proc)
    assert rc == 0, log
    assert (bag / 'metadata.yaml').is_file()
    assert list(bag.glob('*.mcap')), 'storage is not MCAP'

    with Reader(bag) as reader:  # the plain rosbag2 reader opens it, with types in ROS 2 form
        types = {c.topic: c.msgtype for c in reader.connections}
        assert reader.message_count > 0
    assert types == {'/joint_states': 'sensor_msgs/msg/JointState',
                     '/fjm/motor_voltage': 'std_msgs/msg/Float64',
                     '/fjm/reference': 'trajectory_msgs/msg/JointTrajectory'}

    msgs = _read(bag)
    volts = [m.data for m in msgs['/fjm/motor_voltage']]
    assert len(volts) > 50
    # reliable topic: what was recorded is the published sequence, in order, without gaps
    assert volts == [volts[0] + i for i in range(len(volts))]
    assert len(msgs['/joint_states']) > 50
    assert msgs['/joint_states'][-1].name == ['link_joint', 'motor_joint']
    assert len(msgs['/fjm/reference']) > 3
    assert msgs['/fjm/reference'][0].joint_names == ['link_joint']


def test_duration_and_a_topic_outside_the_contract(tmp_path, node):
    """--duration stops it by itself; a topic given without type is typed from its publisher."""
    from std_msgs.msg import String

    bag = tmp_path / 'bag'
    pub = node.create_publisher(String, '/fjm_test/chatter', 10)
    proc = _start_recorder(bag, '--duration', '4', '--topics', '/fjm_test/chatter',
                           '--meta', 'fjm.scenario=test')
    try:
        end = time.monotonic() + 25
        i = 0
        while proc.poll() is None and time.monotonic() < end:
            pub.publish(String(data=f'hello {i}'))
            i += 1
            _spin(node, 0.02)
        rc = proc.wait(10)
        log = proc.stdout.read().decode(errors='replace')
    finally:
        _reap(proc)
    assert rc == 0, log
    msgs = _read(bag)
    texts = [m.data for m in msgs['/fjm_test/chatter']]
    assert texts and all(t.startswith('hello ') for t in texts)
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['custom_data'] == {'fjm.scenario': 'test'}


def _interrupt(proc: subprocess.Popen) -> tuple[int, str]:
    """SIGINT the recorder; its exit status and output."""
    os.kill(proc.pid, signal.SIGINT)
    rc = proc.wait(15)
    return rc, proc.stdout.read().decode(errors='replace')


def _reference_positions(bag: Path) -> list[float]:
    return [m.points[0].positions[0] for m in _read(bag)['/fjm/reference']]


def _written_through_upgrade(before: list[bytes], replay: list[bytes]) -> list[bytes]:
    """What the recorder writes of a topic: ``before`` from its volatile reader, then ``replay``
    from the transient-local reader that replaces it (the writer's history, then new messages)."""
    from fjm_controller.recorder import _Topic
    topic = _Topic('/fjm/reference', 'trajectory_msgs/msg/JointTrajectory')
    out = []
    for data in before:
        out.append(data)
        topic.count += 1
        topic.note(data)
    topic.start_replay()
    for data in replay:
        if not topic.replayed_already(data):
            out.append(data)
    return out


@pytest.mark.parametrize('before, replay, expected', [
    # lost before the volatile reader matched, then written by it, then new
    ([b'3', b'4'], [b'1', b'2', b'3', b'4', b'5'], [b'3', b'4', b'1', b'2', b'5']),
    # two equal messages written are two in the replay; a later equal one is new
    ([b'a', b'a'], [b'a', b'a', b'b', b'a'], [b'a', b'a', b'b', b'a']),
    # nothing written before: the whole history
    ([], [b'1', b'2'], [b'1', b'2']),
    # the history no longer holds the first written ones
    ([b'1', b'2', b'3'], [b'2', b'3', b'4', b'1'], [b'1', b'2', b'3', b'4', b'1']),
], ids=['lost-written-new', 'equal-messages', 'nothing-before', 'history-shorter'])
def test_a_replayed_history_is_written_without_what_was_written_already(before, replay, expected):
    assert _written_through_upgrade(before, replay) == expected


def test_a_latched_publisher_is_recorded_from_its_first_message_and_each_message_once(tmp_path, node):
    """The setpoint publishes /fjm/reference transient local, as a latched topic: a recorder that
    comes after the publisher's first messages (here: started after 50 of them; on a loaded
    machine its side of the match can come late) still gets them from the publisher's history,
    and what its first (volatile) reader wrote meanwhile is not written twice."""
    from diagnostic_msgs.msg import DiagnosticArray
    from fjm_description.ros_common import REFERENCE_QOS
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    ref = node.create_publisher(JointTrajectory, '/fjm/reference', REFERENCE_QOS)
    counts = {}

    def on_diag(msg):
        for st in msg.status:
            if st.name == 'fjm_recorder':
                counts.update({kv.key: int(kv.value) for kv in st.values})

    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)

    def send(k):
        ref.publish(JointTrajectory(joint_names=['link_joint'], points=[JointTrajectoryPoint(positions=[float(k)])]))

    n_before, n = 50, 250
    for k in range(n_before):
        send(k)
    bag = tmp_path / 'bag'
    proc = _start_recorder(bag, '--topics', '/fjm/reference', '/fjm/motor_voltage')
    try:
        _wait_subscribed(node, proc, ['/fjm/reference'])
        for k in range(n_before, n):   # 100 Hz, while the recorder adapts its reader
            send(k)
            _spin(node, 0.01)
        end = time.monotonic() + 30    # until it has written as many as were sent
        while counts.get('/fjm/reference', 0) < n and time.monotonic() < end:
            assert proc.poll() is None, proc.stdout.read().decode(errors='replace')
            _spin(node, 0.1)
        _spin(node, 0.5)   # a duplicate written late would come now
        rc, log = _interrupt(proc)
    finally:
        _reap(proc)
    assert rc == 0, log
    values = _reference_positions(bag)
    assert sorted(values) == [float(k) for k in range(n)], log


def test_a_volatile_publisher_that_came_and_went_leaves_each_latched_message_once(tmp_path, node):
    """A volatile publisher joining a latched topic makes the recorder's reader volatile; once it
    is gone the reader must not ask for the latched history again, which it has written already."""
    from fjm_description.ros_common import REFERENCE_QOS
    from rclpy.qos import QoSProfile
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    def msg(value):
        return JointTrajectory(joint_names=['link_joint'], points=[JointTrajectoryPoint(positions=[float(value)])])

    latched = node.create_publisher(JointTrajectory, '/fjm/reference', REFERENCE_QOS)
    for k in range(50):
        latched.publish(msg(k))
    bag = tmp_path / 'bag'
    proc = _start_recorder(bag, '--topics', '/fjm/reference')
    try:
        _wait_subscribed(node, proc, ['/fjm/reference'])
        _spin(node, 1.5)     # the reader made transient local, the history written
        volatile = node.create_publisher(JointTrajectory, '/fjm/reference', QoSProfile(depth=10))
        end = time.monotonic() + 30   # until the recorder's reader matches it (made volatile)
        while volatile.get_subscription_count() == 0 and time.monotonic() < end:
            _spin(node, 0.1)
        node.destroy_publisher(volatile)
        _spin(node, 1.5)     # graph checks with only the latched publisher again
        for k in range(50, 60):
            latched.publish(msg(k))
            _spin(node, 0.01)
        _spin(node, 1.0)
        rc, log = _interrupt(proc)
    finally:
        _reap(proc)
    assert rc == 0, log
    values = _reference_positions(bag)
    assert 'reader made volatile' in log, log
    assert sorted(values) == [float(k) for k in range(60)], log


def test_existing_output_is_not_overwritten(tmp_path):
    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'keep.txt').write_text('mine')
    res = subprocess.run([str(RECORD), '-o', str(bag)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert 'exists' in res.stderr
    assert (bag / 'keep.txt').read_text() == 'mine'
