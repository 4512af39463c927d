"""``serial_bridge``: the STM32 rig on ROS 2 — the same topics as the ``sim`` node (rclpy).

The node is a thin shell: pyserial moves bytes, :class:`fjm_bridge.link.Link`
(plain Python, tested without ROS) decides what is published and what reaches
the motor, :mod:`fjm_bridge.protocol` is the codec, :class:`fjm_sim.encoder.Encoder`
converts counts to radians.

Topics
------
publishes ``/joint_states`` (sensor_msgs/JointState)
    ``link_joint``, ``motor_joint``: position = ``Encoder.angle(counts)`` (rad, as the
    encoders measure them, with ``*_encoder.counts_per_rev``, ``direction``, ``offset``),
    velocity = :class:`fjm_sim.encoder.DifferenceVelocity` over ``velocity_window``
    samples on the MCU clock (rad/s, for tools). Header stamp = host time at which the
    MCU took the sample: its clock mapped onto the host's (``Sample.sampled``), so the stamps keep
    the MCU timer's spacing and not the read's jitter.
    One message per valid, fresh STATE frame (400 Hz by default).
subscribes ``/fjm/motor_voltage`` (std_msgs/Float64, V; depth 1, newest wins)
    Sent to the MCU at once, clamped to +-``plant.u_max``; NaN/inf, or no fresh STATE
    for ``state_timeout`` s, send 0 V and disable instead.
publishes ``/diagnostics`` at 1 Hz: OK / WARN / ERROR and the link counters (see
    :meth:`fjm_bridge.link.Link.report`), plus ``rx_to_publish_p99_us``.

Safety
------
* host watchdog: no ``/fjm/motor_voltage`` for ``command_timeout`` s -> 0 V, disabled,
  repeated every ``keepalive_period`` s; the MCU's own watchdog (50 ms) backs it up;
* no valid STATE for ``state_timeout`` s -> ERROR, commands blocked; a port that fails, or
  gives no valid frame for ``silence_reopen`` s, is closed and reopened every
  ``reopen_period`` s (unplug/replug, a USB adapter that hangs);
* flow control: a command is held back while ``max_in_flight`` COMMANDs are written and not
  yet acknowledged by a STATE (a newer one replaces it); it goes out at the next
  acknowledgement, or ``in_flight_timeout`` s after the last write (PROTOCOL.md, "Flow control");
* on shutdown (SIGINT/SIGTERM) it sends disable before closing the port.

Parameters
----------
``port`` (read-only), ``baud`` (read-only), ``plant.u_max`` (V),
``link_encoder.{counts_per_rev,direction,offset}``,
``motor_encoder.{counts_per_rev,gear_ratio,direction,offset}`` (plant.yaml),
``command_timeout``, ``state_timeout``, ``reopen_period``, ``silence_reopen``, ``keepalive_period``,
``max_lag`` (s), ``max_joint_speed`` (rad/s), ``velocity_window``, ``on_reset``
(continue | raw), ``max_in_flight`` (0: off), ``in_flight_timeout`` (s), ``exclusive``, ``executor``,
``realtime_priority``.
"""

from __future__ import annotations

import math
import os
import select
import sys
import threading
import time
from collections import deque

from fjm_description.config import Range
from fjm_description.ros_common import (LATEST_QOS, PUBLISHER_QOS, Diagnostics, ParamSpec,
                                        attach_parameter_validation, declare_parameters, joint_state_msg, run_node,
                                        unknown_overrides)
from fjm_sim.encoder import Encoder

from rclpy.node import Node
from rclpy.time import Time
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

import serial

from fjm_bridge import protocol
from fjm_bridge.link import Link, LinkConfig

_POS = Range(0.0, 10.0, low_open=True)
#: The reader thread wakes at least this often (s) to run the host watchdog and keepalive.
POLL_PERIOD = 0.005
#: On shutdown, the disable frames get this long (s) to leave the port (three, 30 bytes: 0.33 ms at 921 600 baud).
SHUTDOWN_DRAIN = 0.2


def _port_check(value) -> str:
    return '' if isinstance(value, str) and value else 'port must be a device path, e.g. /dev/ttyACM0'


#: The bridge's own parameters (the encoder and u_max ones come from fjm_description.config).
BRIDGE_PARAMETERS = {
    'port': ParamSpec('/dev/ttyACM0', None, 'serial device of the STM32 (a pty for the emulator)',
                      _port_check, read_only=True),
    'baud': ParamSpec(protocol.DEFAULT_BAUD, Range(9600, 12_000_000), 'UART speed, baud (8N1, no flow control)',
                      read_only=True),
    'command_timeout': ParamSpec(0.03, _POS, 'host watchdog: 0 V and disable after no /fjm/motor_voltage '
                                             'for this long, s (shorter than the MCU watchdog, 50 ms)'),
    'state_timeout': ParamSpec(0.1, _POS, 'ERROR and commands blocked after no valid STATE for this long, s'),
    'reopen_period': ParamSpec(0.5, _POS, 'retry period of opening the port, s'),
    'silence_reopen': ParamSpec(1.0, _POS, 'close and reopen an open port that gave no valid frame for this '
                                           'long, s'),
    'keepalive_period': ParamSpec(0.02, _POS, 'period of the disable frames while no command comes, s'),
    'max_lag': ParamSpec(0.05, _POS, 'a STATE later than this behind the best delivery seen is stale, s'),
    'max_joint_speed': ParamSpec(100.0, Range(0.0, 1e5, low_open=True),
                                 'plausibility bound of encoder steps between frames, rad/s'),
    'velocity_window': ParamSpec(8, Range(1, 1000), 'samples of the /joint_states velocity difference'),
    'on_reset': ParamSpec('continue', Range(choices=('continue', 'raw')),
                          'after an MCU reset: continue = angles carried over, raw = counters from 0'),
    'max_in_flight': ParamSpec(3, Range(0, 64), 'flow control: COMMANDs written and not yet acknowledged by a '
                                                'STATE before a new one is held back (0: off)'),
    'in_flight_timeout': ParamSpec(0.02, _POS, 'flow control: a held command goes out this long after the '
                                               'last write even without an acknowledgement, s'),
    'exclusive': ParamSpec(True, None, 'lock the port (no second process can open it)', read_only=True),
    'executor': ParamSpec('events', Range(choices=('events', 'single')), 'rclpy executor', read_only=True),
    'latency_log': ParamSpec('', None, 'benchmarks: write "link_counts read_ns published_ns" (CLOCK_REALTIME) '
                             'of every published STATE to this file; empty = off', read_only=True),
    'realtime_priority': ParamSpec(55, Range(0, 99), 'SCHED_FIFO priority of the node, serial thread included '
                                   '(0: normal scheduling; refused quietly without the privilege)',
                                   read_only=True),
}

ENCODER_NAMES = ('plant.u_max', 'link_encoder.counts_per_rev', 'link_encoder.direction', 'link_encoder.offset',
                 'motor_encoder.counts_per_rev', 'motor_encoder.gear_ratio', 'motor_encoder.direction',
                 'motor_encoder.offset')


def link_config(params: dict) -> LinkConfig:
    """The :class:`LinkConfig` of the node's parameters."""
    return LinkConfig(
        link_encoder=Encoder(params['link_encoder.counts_per_rev'], params['link_encoder.direction'],
                             params['link_encoder.offset']),
        motor_encoder=Encoder(params['motor_encoder.counts_per_rev'], params['motor_encoder.direction'],
                              params['motor_encoder.offset']),
        u_max=params['plant.u_max'], command_timeout=params['command_timeout'],
        state_timeout=params['state_timeout'], keepalive_period=params['keepalive_period'],
        max_lag=params['max_lag'], max_joint_speed=params['max_joint_speed'],
        velocity_window=params['velocity_window'], on_reset=params['on_reset'],
        silence_reopen=params['silence_reopen'], max_in_flight=params['max_in_flight'],
        in_flight_timeout=params['in_flight_timeout'])


class BridgeNode(Node):
    """See the module docstring."""

    def __init__(self, **node_options):
        # node_options (e.g. cli_args) for fjm-composed, which runs this node beside another in one process
        super().__init__('serial_bridge', **node_options)
        names = ENCODER_NAMES + tuple(BRIDGE_PARAMETERS)
        self.params = declare_parameters(self, names, specs=BRIDGE_PARAMETERS)
        for name in unknown_overrides(self, known=('disturbance',)):
            self.get_logger().warn(f'ignoring parameter {name!r}: the bridge has no such parameter')
        self.link = Link(link_config(self.params))
        attach_parameter_validation(self, BRIDGE_PARAMETERS, on_change=self._on_change)

        self._lock = threading.Lock()        # the Link and the port
        self._ser = None
        self._broken = False
        self._stopping = threading.Event()
        self.write_errors = 0
        self.open_failures = 0
        self.silent_reopens = 0
        self.internal_errors = 0
        self._last_open_error = ''
        self._latency_ns: deque = deque(maxlen=2000)
        self._last_stamp_ns = 0
        self._latency_log = open(self.params['latency_log'], 'w') if self.params['latency_log'] else None

        self._js = joint_state_msg(self.get_clock().now().to_msg(), 0.0, 0.0, 0.0, 0.0)
        self._js_pub = self.create_publisher(JointState, '/joint_states', PUBLISHER_QOS)
        self.create_subscription(Float64, '/fjm/motor_voltage', self._on_command, LATEST_QOS)
        self.diagnostics = Diagnostics(self, name='serial_bridge', hardware_id=self.params['port'],
                                       update=self._fill_diagnostics)
        self._reader = threading.Thread(target=self._read_loop, name='serial-reader', daemon=True)
        self._reader.start()

    # -- parameters ------------------------------------------------------------------------
    def _on_change(self, params) -> None:
        for prm in params:
            self.params[prm.name] = prm.value
        cfg = link_config(self.params)
        with self._lock:
            self.link.cfg = cfg

    # -- the port --------------------------------------------------------------------------
    def _open(self) -> bool:
        try:
            ser = serial.Serial(self.params['port'], self.params['baud'], timeout=0, write_timeout=0.05,
                                exclusive=self.params['exclusive'])
            ser.reset_input_buffer()    # bytes that waited in the driver are old
        except (serial.SerialException, OSError, ValueError) as exc:
            self.open_failures += 1
            if str(exc) != self._last_open_error:
                self.get_logger().warn(f'cannot open {self.params["port"]}: {exc}; retrying every '
                                       f'{self.params["reopen_period"]:g} s')
                self._last_open_error = str(exc)
            return False
        with self._lock:
            self._ser = ser
            self._broken = False
            frames = self.link.on_connect(time.monotonic())
            self._write_locked(frames)
        self._last_open_error = ''
        self.get_logger().info(f'opened {self.params["port"]} at {self.params["baud"]} baud')
        return True

    def _close(self, why: str) -> None:
        with self._lock:
            ser, self._ser = self._ser, None
            self.link.on_disconnect(time.monotonic())
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass
            self.get_logger().warn(f'{self.params["port"]}: {why}; reopening')

    def _write_locked(self, frames) -> None:
        """Write frames (caller holds the lock); a failing port is marked for the reader to reopen."""
        if not frames or self._ser is None:
            return
        try:
            self._ser.write(b''.join(frames) if isinstance(frames, list) else frames)
        except serial.SerialTimeoutException:
            self.write_errors += 1     # the other end does not read: the frame is dropped
        except (serial.SerialException, OSError):
            self.write_errors += 1
            self._broken = True

    def _read_loop(self) -> None:
        """The port's thread: open/reopen, read, and every <= 5 ms the host watchdog (Link.poll)."""
        while not self._stopping.is_set():
            if self._ser is None:
                if not self._open():
                    self._stopping.wait(self.params['reopen_period'])
                continue
            ser = self._ser
            try:
                fd = ser.fileno()
                ready, _, _ = select.select([fd], [], [], POLL_PERIOD)
                if self._broken:
                    raise serial.SerialException('write failed')
                if not ready:
                    self._on_poll()
                    if self.link.should_reopen(time.monotonic()):
                        self.silent_reopens += 1
                        raise serial.SerialException(
                            f'no valid frame for {self.params["silence_reopen"]:g} s')
                    continue
                # pyserial opened and configured the port (raw, non-blocking); one read() takes
                # whatever arrived, without pyserial's per-call overhead
                data = os.read(fd, 4096)
                if not data:
                    raise serial.SerialException('port readable but no data (unplugged?)')
            except BlockingIOError:
                continue
            except (serial.SerialException, OSError, ValueError, TypeError) as exc:
                if not self._stopping.is_set():
                    self._close(str(exc))
                continue
            try:
                self._on_data(data)
                self._on_poll()
            except Exception as exc:  # a bug must not stop the port's thread: 0 V follows from the timeouts
                self.internal_errors += 1
                self.get_logger().error(f'serial thread: {type(exc).__name__}: {exc}')
            if self.link.should_reopen(time.monotonic()):   # bytes arrive, but never a valid frame
                self.silent_reopens += 1
                self._close(f'no valid frame for {self.params["silence_reopen"]:g} s')

    def _on_data(self, data: bytes) -> None:
        t_rx = time.perf_counter_ns()
        now = time.monotonic()
        stamp_ns = self.get_clock().now().nanoseconds
        with self._lock:
            samples, out = self.link.on_bytes(data, now)
            self._write_locked(out)
        if not samples:
            return
        for s in samples:
            # stamped when the MCU took it (its clock mapped onto ours, Sample.sampled), so the
            # stamps keep the MCU timer's spacing, not the read's jitter; never backwards
            ns = max(stamp_ns - int(round((now - s.sampled) * 1e9)), self._last_stamp_ns + 1000)
            self._last_stamp_ns = ns
            self._js_pub.publish(joint_state_msg(Time(nanoseconds=ns).to_msg(), s.link_angle, s.motor_angle,
                                                 s.link_velocity, s.motor_velocity, self._js))
            if self._latency_log is not None:
                self._latency_log.write(f'{s.state.link_counts} {stamp_ns} {time.time_ns()}\n')
        self._latency_ns.append(time.perf_counter_ns() - t_rx)

    # -- commands, watchdog ----------------------------------------------------------------
    def _on_command(self, msg: Float64) -> None:
        with self._lock:
            frame = self.link.command(msg.data, time.monotonic())
            self._write_locked(frame)

    def _on_poll(self) -> None:
        with self._lock:
            self._write_locked(self.link.poll(time.monotonic()))

    def shutdown(self) -> None:
        """Disable the motor, stop the reader, close the port."""
        self._stopping.set()
        with self._lock:
            if self._ser is not None:
                self._write_locked(self.link.shutdown_frames())
                self._drain_locked(SHUTDOWN_DRAIN)
        self._reader.join(timeout=1.0)
        if self._latency_log is not None:
            self._latency_log.close()
        with self._lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

    def _drain_locked(self, timeout: float) -> None:
        """Wait until the port has sent what was written, ``timeout`` s at most (caller holds the lock).

        Not ``flush()``: its tcdrain waits without a bound for a device that stopped reading.
        """
        deadline = time.monotonic() + timeout
        try:
            while self._ser.out_waiting and time.monotonic() < deadline:
                time.sleep(0.001)
        except (serial.SerialException, OSError):
            pass

    # -- diagnostics -----------------------------------------------------------------------
    def _fill_diagnostics(self, diag: Diagnostics) -> None:
        with self._lock:
            level, message, values = self.link.report(time.monotonic())
        diag.level = (Diagnostics.OK, Diagnostics.WARN, Diagnostics.ERROR)[level]
        diag.message = message
        lat = sorted(self._latency_ns)
        values['rx_to_publish_p99_us'] = round(lat[int(0.99 * (len(lat) - 1))] / 1e3, 1) if lat else -1.0
        values['port'] = self.params['port']
        values['baud'] = self.params['baud']
        values['write_errors'] = self.write_errors
        values['open_failures'] = self.open_failures
        values['silent_reopens'] = self.silent_reopens
        values['internal_errors'] = self.internal_errors
        s = self.link.last_state
        if s is not None:   # motor shaft speed, for a look at the gear
            values['motor_shaft_rpm'] = round(abs(self._js.velocity[1]) * self.params['motor_encoder.gear_ratio']
                                              * 60.0 / (2.0 * math.pi), 1)
        diag.values.clear()
        diag.values.update(values)


def main(args=None) -> int:
    """Run the bridge until SIGINT/SIGTERM (exit 0: motor disabled), 2 on a bad parameter."""
    sys.setswitchinterval(0.0005)   # the serial reader thread gets the GIL within 0.5 ms
    return run_node('serial_bridge', BridgeNode, args, on_stop=BridgeNode.shutdown)


if __name__ == '__main__':
    sys.exit(main())
