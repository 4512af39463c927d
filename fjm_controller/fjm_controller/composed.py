"""``fjm-composed``: the plant (``sim`` or ``serial_bridge``) and the controller in ONE process.

ROS 2 users compose nodes into one process when latency matters. This runs the same two
node classes as the separate executables (:class:`fjm_sim.sim_node.SimNode` or
:class:`fjm_bridge.bridge_node.BridgeNode`, and
:class:`fjm_controller.controller_node.SynergeticNode`) as two separate nodes, with their
own names (``/sim`` or ``/serial_bridge``, and ``/synergetic``), parameters, services and
topics, under one executor in one process: the sample -> command hop (``/joint_states`` to
the controller, ``/fjm/motor_voltage`` back to the plant) never leaves the process. Every
topic and parameter stays on the graph as with separate processes; other nodes (setpoint,
recorder, ``ros2 topic echo``) see no difference.

Usage::

    fjm-composed [--hardware PORT] [--plant-args="--ros-args -p rate:=400.0"]
                 [--controller-args="--ros-args -p controller:=pid"] [--no-intra-process]
                 [--latency-log FILE]
                 [--ros-args --params-file plant.yaml --params-file synergetic.yaml ...]

The global ``--ros-args`` (typically the shared YAML files) apply to both nodes;
``--plant-args`` / ``--controller-args`` (one string, split as a shell would; write them with
``=``) are ROS arguments of one node only. ``--hardware PORT`` runs ``serial_bridge`` on PORT
instead of the sim. The executor is the controller's ``executor`` parameter (EventsExecutor by
default); the process runs at the higher ``realtime_priority`` of the two nodes.

Intra-process delivery: rclpy, unlike rclcpp, has no intra-process communication; between
two nodes of one process a message still goes through Fast DDS and the executor's queue
(0.3 ms p50 a hop here). So the sim's ``/joint_states`` publisher hands each sample straight to
the controller's callback, and the controller's ``/fjm/motor_voltage`` publisher each voltage
straight to the plant's, then both publish on DDS as before (:func:`intra_process`); the DDS
copies of those messages are not delivered a second time. With the bridge only the voltage
is handed over (its samples come from its serial thread). ``--no-intra-process`` turns this
off (plain DDS between the two nodes, for comparison).

``--latency-log FILE`` records, where the plant receives each voltage, and writes on exit a JSON
object with one entry per voltage: ``t`` (s, system clock of the receipt), ``latency`` (s, from the header stamp of the
``/joint_states`` sample the tick used to the voltage's receipt by the plant, both on the system
clock), ``period`` (s, the tick's measured dt), ``enabled`` (0/1), ``age`` (s, the sample's age at
the tick: its receipt by the controller to the tick) and ``since_tick`` (s, from the start of the
controller's last timer tick to the voltage's receipt: the tick itself and the delivery).
``scripts/bench_stack.py`` reads it.

Exit status: 0 when stopped by SIGINT/SIGTERM (the controller sends 0 V, the bridge disables
the motor), 2 on a bad parameter or bad arguments.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections import deque
from typing import Callable, Optional, Sequence

from fjm_description.ros_common import run_nodes

#: Indices of /fjm/controller_state read by the latency log (see controller_node.STATE_FIELDS).
_PERIOD, _ENABLED, _SAMPLE_STAMP, _SAMPLE_AGE = 10, 16, 18, 19


def _subscription(node, topic: str):
    # the sim takes its commands itself (fjm_sim.sim_node.SimNode.command_subscription)
    subs = [*node.subscriptions, getattr(node, 'command_subscription', None)]
    return next(s for s in subs if s is not None and s.topic_name == topic)


def _publisher(node, topic: str):
    return next(p for p in node.publishers if p.topic_name == topic)


def intra_process(publisher, subscription, key: Callable[[object], object], depth: int = 64) -> None:
    """Hand ``publisher``'s messages to ``subscription``'s callback directly, as rclcpp's intra-process comms do.

    rclpy has no intra-process communication: a message between two nodes of one process
    still goes through Fast DDS and the executor's queue (0.3 ms p50 per hop, measured with
    the EventsExecutor here, more than a hop between processes). ``publish(msg)`` now calls
    the subscription's callback first, synchronously, then publishes on DDS as before, so every
    other subscriber (recorder, ``ros2 topic echo``, another process) still gets it. The DDS
    copy that reaches ``subscription`` itself is dropped: ``key(msg)`` identifies a message
    (the header stamp of a sample, the bits of a voltage); a message with a key not handed over
    directly (another publisher's) is delivered as usual. The subscription keeps only the
    newest message (depth 1), so a copy may never come: the keys before a matched one are
    forgotten with it. Safe for callbacks that only store what they get (the sim's command
    input, the controller's sample input); both run in the one executor thread.
    """
    deliver = subscription.callback
    pending: deque = deque(maxlen=depth)
    publish = publisher.publish

    def publish_here_then_on_dds(msg) -> None:
        pending.append(key(msg))
        deliver(msg)
        publish(msg)

    def from_dds(msg) -> None:
        k = key(msg)
        try:
            i = pending.index(k)
        except ValueError:
            deliver(msg)            # not one of ours
            return
        for _ in range(i + 1):
            pending.popleft()

    publisher.publish = publish_here_then_on_dds
    subscription.callback = from_dds


def _stamp_key(msg) -> tuple:
    return msg.header.stamp.sec, msg.header.stamp.nanosec


def _float_key(msg) -> str:
    return float(msg.data).hex()


class LatencyLog:
    """Records, where the plant receives each voltage: stamp of the sample the tick used -> now.

    The fields of a tick (``/fjm/controller_state``) are complete only when its state message is
    published, after its voltage: a voltage received before that (intra-process) waits for it.
    """

    def __init__(self, controller, plant, path: str):
        self._ctl = controller
        self._path = path
        self.t: list[float] = []
        self.latency: list[float] = []
        self.period: list[float] = []
        self.enabled: list[float] = []
        self.age: list[float] = []
        self.since_tick: list[float] = []
        self._ready = True          # the last tick's state message is out
        self._pending: list[tuple[float, float]] = []
        sub = _subscription(plant, '/fjm/motor_voltage')
        self._deliver = sub.callback
        sub.callback = self._on_voltage

    def attach(self) -> None:
        """Follow the controller's publishers (after :func:`intra_process` wrapped them)."""
        for topic, after in (('/fjm/motor_voltage', False), ('/fjm/controller_state', True)):
            pub = _publisher(self._ctl, topic)
            pub.publish = self._wrap(pub.publish, after)

    def _wrap(self, publish, state: bool):
        def wrapped(msg) -> None:
            if not state:
                self._ready = False
            publish(msg)
            if state:
                self._ready = True
                for item in self._pending:
                    self._record(*item)
                self._pending.clear()
        return wrapped

    def _on_voltage(self, msg) -> None:
        item = (time.time(), (time.monotonic_ns() - self._ctl._last_tick_ns) * 1e-9)
        if self._ready:
            self._record(*item)
        else:
            self._pending.append(item)
        self._deliver(msg)

    def _record(self, now: float, since_tick: float) -> None:
        d = self._ctl._state.data
        self.t.append(now)
        self.since_tick.append(since_tick)
        self.latency.append(now - d[_SAMPLE_STAMP])
        self.period.append(d[_PERIOD])
        self.enabled.append(d[_ENABLED])
        self.age.append(d[_SAMPLE_AGE])

    def write(self) -> None:
        """Write what was received (called when the process stops)."""
        with open(self._path, 'w') as f:
            json.dump({'t': self.t, 'latency': self.latency, 'period': self.period, 'enabled': self.enabled,
                       'age': self.age, 'since_tick': self.since_tick}, f)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='fjm-composed', description=__doc__.split('\n')[0],
                                epilog='Global --ros-args after the options apply to both nodes.')
    p.add_argument('--hardware', default=None, metavar='PORT',
                   help='run serial_bridge on PORT instead of the sim (sets its port parameter)')
    p.add_argument('--plant-args', default='', metavar='ARGS',
                   help='ROS arguments of the plant node only, one string: --plant-args="--ros-args -p rate:=400.0"')
    p.add_argument('--controller-args', default='', metavar='ARGS',
                   help='ROS arguments of the controller node only, one string')
    p.add_argument('--no-intra-process', action='store_true',
                   help='deliver /joint_states and /fjm/motor_voltage between the two nodes through DDS only')
    p.add_argument('--latency-log', default=None, metavar='FILE',
                   help='write sample stamp -> voltage receipt latencies in this process to FILE (JSON) on exit')
    return p


def _node_args(text: str, extra: Sequence[str] = ()) -> list[str]:
    args = shlex.split(text)
    if extra:
        if '--ros-args' not in args:
            args.append('--ros-args')
        args += list(extra)
    return args


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run plant + controller (+ the optional latency log) in this process until SIGINT/SIGTERM."""
    from rclpy.utilities import remove_ros_args
    argv = list(sys.argv if argv is None else ['fjm-composed', *argv])
    try:
        a = build_parser().parse_args(remove_ros_args(argv)[1:])
        plant_args = _node_args(a.plant_args, ['-p', f'port:={a.hardware}'] if a.hardware else [])
        controller_args = _node_args(a.controller_args)
    except ValueError as exc:  # shlex: unbalanced quotes
        print(f'fjm-composed: {exc}', file=sys.stderr)
        return 2
    except SystemExit as exc:  # argparse printed why
        return int(exc.code or 0) and 2

    from fjm_controller.controller_node import SynergeticNode
    if a.hardware:
        from fjm_bridge.bridge_node import BridgeNode
        sys.setswitchinterval(0.0005)   # the serial reader thread gets the GIL within 0.5 ms
        plant = (lambda: BridgeNode(cli_args=plant_args), BridgeNode.shutdown)
    else:
        from fjm_sim.sim_node import SimNode
        plant = (lambda: SimNode(cli_args=plant_args), None)
    made = {}

    def make_controller():
        made['controller'] = SynergeticNode(cli_args=controller_args)
        return made['controller']

    def make_plant():
        node = made['plant'] = plant[0]()
        ctl = made['controller']
        if a.latency_log:
            made['log'] = LatencyLog(ctl, node, a.latency_log)
        if not a.no_intra_process:
            if not a.hardware:   # the bridge publishes from its serial thread: that hop stays on DDS
                intra_process(_publisher(node, '/joint_states'), _subscription(ctl, '/joint_states'), _stamp_key)
            intra_process(_publisher(ctl, '/fjm/motor_voltage'), _subscription(node, '/fjm/motor_voltage'),
                          _float_key)
            if not a.hardware:
                # the voltages reach the sim in this thread: a late sim tick has none on the way, so
                # it catches up at once. Deferred, the controller ticked on the 15-ms-old sample
                # before the sim published the newer ones (measured with the process held up)
                node.defer_catchup = False
        if 'log' in made:
            made['log'].attach()
        return node

    # the controller first: its executor parameter picks the executor; stopped in reverse
    # order: the plant (the bridge disables the motor), then the controller's last 0 V
    try:
        return run_nodes('fjm-composed', [(make_controller, SynergeticNode.publish_zero), (make_plant, plant[1])],
                         argv)
    finally:
        if 'log' in made:
            made['log'].write()


if __name__ == '__main__':
    sys.exit(main())
