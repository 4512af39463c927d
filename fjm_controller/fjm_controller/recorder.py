"""``fjm-record``: record topics of the fjm stack into a rosbag2 with MCAP storage, without ``ros2 bag``.

The recorder subscribes with ``raw=True``, so rclpy hands over the CDR bytes
exactly as they came off the wire (encapsulation header included), and writes
them with :class:`rosbags.rosbag2.Writer` (``StoragePlugin.MCAP``). Nothing is
deserialised on the hot path. Message definitions and type hashes come from the
rosbags typestore for Jazzy, so ``ros2 bag info/play`` and any rosbags reader
open the result.

Time stamps are the middleware's receive times (system clock, ns since the
epoch), as ``ros2 bag record`` stores them — taken when the sample arrives, not
when this process gets round to it.

On SIGINT or SIGTERM (or after ``--duration``) the samples already queued are
still written (until the queues stay empty for 0.1 s, at most 1 s), then the bag
is closed — MCAP summary and ``metadata.yaml`` written — and the process exits 0.

It publishes its own status on ``/diagnostics`` (1 Hz, and at the first sample
of each topic): ``fjm_recorder``, with the message count of every topic.

QoS: the contract topics are subscribed at once with a reliable, volatile
reader and a deep queue; that matches default-QoS publishers (``ros2 topic pub``,
every node of this stack) and reliable latched ones. If a best-effort publisher
appears, the subscription is remade best-effort so it still matches. If every
publisher of a topic is reliable and transient local (the setpoint's
``/fjm/reference``), it is remade transient local: the publisher's history then
brings what this reader's side of the match came too late for, and what the
volatile reader had written already is not written twice. Topics of unknown type
are subscribed once a publisher shows their type, with QoS adapted to the offered
one, as ``ros2 bag record`` does.

Usage::

    fjm-record -o out/bag                        # every contract topic, until Ctrl-C
    fjm-record -o out/bag --duration 10 --topics /joint_states /fjm/motor_voltage
    fjm-record -o out/bag --topics /my/topic:std_msgs/msg/Float64
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import math
import os
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from fjm_description.dds_env import use_loopback_profile

#: The topic contract of the stack (README), with the ROS 2 message type of each topic.
CONTRACT_TOPICS: dict[str, str] = {
    '/joint_states': 'sensor_msgs/msg/JointState',
    '/fjm/motor_voltage': 'std_msgs/msg/Float64',
    '/fjm/reference': 'trajectory_msgs/msg/JointTrajectory',
    '/fjm/disturbance_estimate': 'std_msgs/msg/Float64',
    '/fjm/controller_state': 'std_msgs/msg/Float64MultiArray',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    '/fjm/sim/true_state': 'std_msgs/msg/Float64MultiArray',
}

#: Name of the recorder's entry in /diagnostics (the runner reads it to know the recorder is live).
DIAGNOSTIC_NAME = 'fjm_recorder'

#: On stop, keep taking queued samples until none came for DRAIN_QUIET s, at most DRAIN_MAX s.
DRAIN_QUIET = 0.1
DRAIN_MAX = 1.0

#: Reader queue depth: 2.5 s at 400 Hz, so a slow write (chunk flush) never drops messages.
QUEUE_DEPTH = 1000


def message_class(msgtype: str) -> Any:
    """The rclpy message class of a ROS 2 type name such as ``sensor_msgs/msg/JointState``.

    Raises
    ------
    ValueError
        If the name is not of the form ``pkg/msg/Name`` or the package is not importable.
    """
    parts = msgtype.split('/')
    if len(parts) == 2:  # tolerate the ROS 1 style pkg/Name
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or parts[1] != 'msg':
        raise ValueError(f'{msgtype!r} is not a message type name like sensor_msgs/msg/JointState')
    try:
        module = importlib.import_module(f'{parts[0]}.msg')
        return getattr(module, parts[2])
    except (ImportError, AttributeError) as exc:
        raise ValueError(f'message type {msgtype!r} is not available: {exc}') from None


def parse_topics(specs: Sequence[str] | None) -> dict[str, str | None]:
    """``['/a', '/b:std_msgs/msg/Float64']`` -> ``{'/a': <contract type or None>, '/b': 'std_msgs/msg/Float64'}``.

    A topic without a type takes its contract type, or None (learnt from the graph).
    """
    if not specs:
        return dict(CONTRACT_TOPICS)
    out: dict[str, str | None] = {}
    for spec in specs:
        name, _, msgtype = spec.partition(':')
        name = name if name.startswith('/') else '/' + name
        out[name] = msgtype or CONTRACT_TOPICS.get(name)
    return out


def default_output() -> str:
    """``fjm_bag_YYYYmmdd_HHMMSS`` in the working directory, as ``ros2 bag record`` names its bags."""
    return datetime.datetime.now().strftime('fjm_bag_%Y%m%d_%H%M%S')


@dataclass
class _Topic:
    name: str
    msgtype: str | None
    connection: Any = None
    subscription: Any = None
    callback: Any = None
    best_effort: bool = False
    latched: bool = False     # the reader is transient local
    replayed_once: bool = False   # it was: a second replay would repeat what the first wrote
    count: int = 0
    warned: set = field(default_factory=set)
    # raw messages written from the volatile reader (its first QUEUE_DEPTH), and after the switch
    # to a transient-local reader those its replay of the writer's history has still to bring
    seen: Counter | None = field(default_factory=Counter)
    replayed: Counter | None = None
    replay_matched: bool = False

    def note(self, data: bytes) -> None:
        """Remember a message of the volatile reader, in case a transient-local one replays it."""
        if self.seen is not None:
            self.seen[data] += 1
            if self.count >= QUEUE_DEPTH:
                self.seen = None

    def start_replay(self) -> None:
        """The reader becomes transient local: its replay will repeat what was already written."""
        self.replayed, self.seen, self.replay_matched = self.seen or None, None, False

    def replayed_already(self, data: bytes) -> bool:
        """True for a message of the replay that the volatile reader had written already.

        The replay comes in the writer's order: messages the volatile reader lost, then the ones
        it wrote, then new ones. A message equal byte for byte (stamp included) to one written
        counts once against it; the first unknown one after a match ends the replay.
        """
        pending = self.replayed
        if not pending:
            return False
        if pending[data] > 0:
            pending[data] -= 1
            self.replay_matched = True
            if pending[data] == 0:
                del pending[data]
            return True
        if self.replay_matched:
            self.replayed = None
        return False


class BagRecorder:
    """An rclpy node writing raw messages of ``topics`` into an MCAP rosbag2 at ``output``.

    Parameters
    ----------
    output : path
        Bag directory to create; it must not exist.
    topics : dict
        Topic name -> ROS 2 type name, or None to learn the type from the graph.
    metadata : dict, optional
        String key/values stored in the bag's ``custom_data`` (the runner stores the scenario there).
    node_name : str
        Name of the rclpy node.
    """

    def __init__(self, output: str | Path, topics: dict[str, str | None],
                 metadata: dict[str, str] | None = None, node_name: str = 'fjm_recorder'):
        from rclpy.node import Node
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.output = Path(output)
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.writer = Writer(self.output, version=9, storage_plugin=StoragePlugin.MCAP)
        for key, value in (metadata or {}).items():
            self.writer.set_custom_data(str(key), str(value))
        self.writer.open()
        self.closed = False
        self.generation = 0   # bumped when a subscription is made or remade (the wait set follows)
        self.node = None
        try:
            from diagnostic_msgs.msg import DiagnosticArray
            self.node = Node(node_name)
            self.topics = {name: _Topic(name, msgtype) for name, msgtype in topics.items()}
            for topic in self.topics.values():
                if topic.msgtype:
                    self._subscribe(topic, best_effort=False)
            self._diag_pub = self.node.create_publisher(DiagnosticArray, '/diagnostics', 10)
            self._check_graph()
        except BaseException:
            self.close()  # an empty but readable bag rather than a broken one
            raise

    # -- subscriptions -------------------------------------------------------------------------

    def _qos(self, best_effort: bool, transient_local: bool = False):
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=QUEUE_DEPTH,
            reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if transient_local else DurabilityPolicy.VOLATILE)

    def _subscribe(self, topic: _Topic, best_effort: bool, transient_local: bool = False) -> None:
        try:
            cls = message_class(topic.msgtype)
        except ValueError as exc:
            if 'type' not in topic.warned:
                self.node.get_logger().error(f'{topic.name}: {exc}; not recorded')
                topic.warned.add('type')
            return
        if topic.connection is None:
            try:
                topic.connection = self.writer.add_connection(
                    topic.name, topic.msgtype, typestore=self.typestore)
            except Exception as exc:  # type unknown to the Jazzy typestore: no definition for the bag
                if 'def' not in topic.warned:
                    self.node.get_logger().error(f'{topic.name}: cannot describe {topic.msgtype}: {exc}')
                    topic.warned.add('def')
                return
        if topic.subscription is not None:
            self.node.destroy_subscription(topic.subscription)
        conn = topic.connection
        write = self.writer.write
        if transient_local and not topic.latched:
            topic.start_replay()
        elif not transient_local:
            topic.replayed = None

        def callback(data: bytes, info: dict, _topic=topic, _conn=conn, _write=write) -> None:
            if self.closed:
                return
            if _topic.replayed is not None and _topic.replayed_already(data):
                return
            # the middleware's receive time: set as the sample arrives, however late this
            # process gets to it on a loaded machine
            _write(_conn, info.get('received_timestamp') or time.time_ns(), data)
            _topic.count += 1
            _topic.note(data)
            if _topic.count == 1:  # tell the runner promptly that this topic flows
                self.publish_diagnostics()

        topic.subscription = self.node.create_subscription(
            cls, topic.name, callback, self._qos(best_effort, transient_local), raw=True)
        topic.callback = callback
        topic.best_effort = best_effort
        topic.latched = transient_local
        topic.replayed_once |= transient_local
        if transient_local or best_effort:
            topic.seen = None   # nothing will replay what this reader writes
        self.generation += 1

    def _check_graph(self) -> None:
        """Learn types of untyped topics; adapt each reader to the publishers on the graph.

        A best-effort publisher makes the reader best effort. When every publisher is reliable
        and transient local (the setpoint's ``/fjm/reference``), the volatile reader is remade
        transient local, so that the bag gets what the publisher sent before this reader's side
        of the match, each message once; a volatile publisher joining them makes it volatile
        again (a transient-local reader does not match it), and it stays so: a second replay of
        the history would write again what the first one did.
        """
        from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
        for topic in self.topics.values():
            if self.closed:
                return
            try:
                infos = self.node.get_publishers_info_by_topic(topic.name)
            except Exception:  # graph not ready during shutdown
                return
            infos = [i for i in infos if i.node_name != self.node.get_name()]
            if not infos:
                continue
            best_effort = any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos)
            latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
            if topic.subscription is None:
                if topic.msgtype is None:
                    types = sorted({i.topic_type for i in infos})
                    if len(types) != 1:
                        if 'types' not in topic.warned:
                            self.node.get_logger().warn(f'{topic.name}: several types {types}; not recorded')
                            topic.warned.add('types')
                        continue
                    topic.msgtype = types[0]
                self._subscribe(topic, best_effort, latched)
            elif best_effort and not topic.best_effort:
                self.node.get_logger().info(f'{topic.name}: best-effort publisher seen, reader made best effort')
                self._subscribe(topic, True)
            elif latched and not best_effort and not topic.replayed_once and topic.count < QUEUE_DEPTH:
                self.node.get_logger().info(f'{topic.name}: transient-local publishers only, reader made transient '
                                            f'local ({topic.count} messages written before)')
                self._subscribe(topic, False, True)
            elif topic.latched and not latched:
                self.node.get_logger().info(f'{topic.name}: volatile publisher seen, reader made volatile')
                self._subscribe(topic, best_effort)

    # -- the loop ------------------------------------------------------------------------------

    def spin(self, keep_going, graph_period: float = 0.25, diag_period: float = 1.0) -> None:
        """Record until ``keep_going()`` is false.

        No executor: one wait set over the subscriptions, and every ready sample taken at once
        with its MessageInfo. That costs a fraction of the CPU of rclpy's executors per message
        (the stack sends ~3000 messages/s on a 2-core machine shared with 400 Hz nodes), and
        keeps the middleware's receive time, which the EventsExecutor does not pass on. Falls
        back to the SingleThreadedExecutor where rclpy's wait set is not available.
        """
        try:
            from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
            _rclpy.WaitSet
        except (ImportError, AttributeError):
            return self._spin_executor(keep_going, graph_period, diag_period)
        context = self.node.context
        next_graph = next_diag = time.monotonic()
        generation, wait_set, subs = -1, None, []
        while keep_going():
            now = time.monotonic()
            if now >= next_graph:
                self._check_graph()
                next_graph = now + graph_period
            if now >= next_diag:
                self.publish_diagnostics()
                next_diag = now + diag_period
            if generation != self.generation:
                generation = self.generation
                subs = [t for t in self.topics.values() if t.subscription is not None]
                wait_set = _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0, context.handle)
            if not subs:  # nothing to wait on yet (types still to learn from the graph)
                time.sleep(0.05)
                continue
            wait_set.clear_entities()
            for t in subs:
                wait_set.add_subscription(t.subscription.handle)
            # short waits: the Python signal handler runs between them
            wait_set.wait(50_000_000)
            ready = wait_set.get_ready_entities('subscription')
            if not ready:
                continue
            for t in subs:
                handle = t.subscription.handle
                if handle.pointer not in ready:
                    continue
                while True:
                    taken = handle.take_message(t.subscription.msg_type, True)
                    if taken is None:
                        break
                    t.callback(*taken)

    def _spin_executor(self, keep_going, graph_period: float, diag_period: float) -> None:
        from rclpy.executors import SingleThreadedExecutor
        executor = SingleThreadedExecutor(context=self.node.context)
        executor.add_node(self.node)
        timers = [self.node.create_timer(graph_period, self._check_graph),
                  self.node.create_timer(diag_period, self.publish_diagnostics)]
        try:
            while keep_going():
                executor.spin_once(timeout_sec=0.05)
        finally:
            for timer in timers:
                self.node.destroy_timer(timer)
            executor.remove_node(self.node)

    # -- status and shutdown -------------------------------------------------------------------

    def counts(self) -> dict[str, int]:
        """Messages written so far, by topic."""
        return {t.name: t.count for t in self.topics.values()}

    def publish_diagnostics(self) -> None:
        """One DiagnosticStatus named ``fjm_recorder`` with the message count of every topic."""
        if self.closed:
            return
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        missing = [t.name for t in self.topics.values() if t.subscription is None]
        status = DiagnosticStatus(
            level=DiagnosticStatus.OK if not missing else DiagnosticStatus.WARN,
            name=DIAGNOSTIC_NAME, hardware_id=str(self.output),
            message=f'recording {len(self.topics) - len(missing)} topics'
            + (f'; waiting for a publisher on {", ".join(missing)}' if missing else ''),
            values=[KeyValue(key=name, value=str(count)) for name, count in self.counts().items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self._diag_pub.publish(msg)

    def close(self) -> None:
        """Stop writing, close the bag (MCAP summary and metadata.yaml) and destroy the node."""
        if self.closed:
            return
        self.closed = True
        self.writer.close()
        if self.node is not None:
            self.node.destroy_node()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='fjm-record',
        description='Record topics of the fjm stack into a rosbag2 (MCAP storage) without ros2 bag. '
                    'Stops and closes a readable bag on SIGINT/SIGTERM or after --duration.')
    p.add_argument('-o', '--output', default=None,
                   help='bag directory to create (must not exist); default fjm_bag_<date>_<time>')
    p.add_argument('--topics', nargs='+', metavar='TOPIC[:TYPE]',
                   help='topics to record (default: every contract topic); TYPE like std_msgs/msg/Float64 '
                        'for topics outside the contract, else it is learnt from the publishers')
    p.add_argument('--duration', type=float, default=None, metavar='S',
                   help='stop after S seconds of wall time (default: until SIGINT/SIGTERM)')
    p.add_argument('--meta', action='append', default=[], metavar='KEY=VALUE',
                   help="stored in the bag's custom_data (repeatable)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``fjm-record``; returns the exit status (0 after a clean close)."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from rclpy.utilities import remove_ros_args

    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(remove_ros_args(['fjm-record'] + argv)[1:])
    output = Path(args.output or default_output())
    if output.exists():
        print(f'fjm-record: {output} exists already; choose another --output', file=sys.stderr)
        return 2
    metadata = {}
    for item in args.meta:
        key, sep, value = item.partition('=')
        if not sep:
            print(f'fjm-record: --meta {item!r} is not KEY=VALUE', file=sys.stderr)
            return 2
        metadata[key] = value
    try:
        topics = parse_topics(args.topics)
    except ValueError as exc:
        print(f'fjm-record: {exc}', file=sys.stderr)
        return 2

    stop = {'signal': None}

    def on_signal(signum, _frame):  # close the bag from the main loop, never inside a callback
        stop['signal'] = signum

    # Our own handlers: rclpy's would shut the context down before the bag is closed.
    use_loopback_profile(os.environ)   # before the participant exists (fjm_description.dds_env)
    rclpy.init(args=['fjm-record'] + argv, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    recorder = None
    try:
        recorder = BagRecorder(output, topics, metadata)
        log = recorder.node.get_logger()
        log.info(f'recording {", ".join(topics)} into {output} (mcap)')
        deadline = time.monotonic() + args.duration if args.duration is not None else math.inf
        recorder.spin(lambda: stop['signal'] is None and time.monotonic() < deadline)
        # what already arrived is kept: drain the queues until they stay empty for a moment
        last, quiet_until, drain_end = -1, 0.0, time.monotonic() + DRAIN_MAX
        while time.monotonic() < drain_end:
            total = sum(recorder.counts().values())
            if total != last:
                last, quiet_until = total, time.monotonic() + DRAIN_QUIET
            elif time.monotonic() >= quiet_until:
                break
            recorder.spin(lambda end=time.monotonic() + 0.02: time.monotonic() < end)
        counts = recorder.counts()
        recorder.close()
        total = sum(counts.values())
        print(f'fjm-record: wrote {total} messages to {output}: '
              + ', '.join(f'{k} {v}' for k, v in counts.items()), file=sys.stderr, flush=True)
        return 0
    finally:
        if recorder is not None and not recorder.closed:
            try:
                recorder.close()
            except Exception as exc:  # keep the original error visible
                print(f'fjm-record: closing the bag failed: {exc}', file=sys.stderr)
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == '__main__':
    sys.exit(main())
