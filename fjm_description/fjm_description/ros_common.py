"""Shared rclpy helpers of the fjm nodes (sim, controller, setpoint, bridge).

Nothing here computes anything about the manipulator; it only wires ROS 2
to the plain modules. The API is kept stable for every node:

* :data:`JOINT_NAMES`, :func:`joint_state_msg` -- the ``/joint_states`` contract.
* :func:`declare_parameters` -- every parameter declared with a descriptor
  (description, range, constraints text) from :data:`fjm_description.config.RANGES`
  and defaults from :func:`fjm_description.config.default_parameters`.
* :func:`attach_parameter_validation` -- the ``add_on_set_parameters_callback``
  validator: a bad value is refused with :func:`fjm_description.config.check_message`
  (the reason names the parameter, the value and the allowed range) and the old
  value stays.
* :class:`Diagnostics` -- one ``diagnostic_msgs/DiagnosticStatus`` on
  ``/diagnostics`` at 1 Hz: level, message and key/value counters.
* :data:`PUBLISHER_QOS`, :data:`LATEST_QOS`, :data:`RELIABLE_INPUT_QOS`, :data:`REFERENCE_QOS` -- QoS profiles.
* :func:`labelled_array`, :func:`array_fields` -- the labelled ``Float64MultiArray``
  layout of ``/fjm/controller_state`` and ``/fjm/sim/true_state``.
* :func:`make_executor`, :class:`StopSignal`, :func:`spin_until_stopped` --
  an executor and SIGINT/SIGTERM handling so a stopped node exits 0;
  :func:`run_node` -- the ``main`` of every node, built on them; :func:`run_nodes` -- several
  nodes in one process under one executor (``fjm-composed``).
* :func:`set_realtime_priority` -- SCHED_FIFO for every thread of the node, if allowed.
* :func:`unknown_overrides` -- ``-p`` names a node does not have (to warn about typos).
* :class:`ParamSpec`, :func:`validation_message` -- a node's own parameters.

Importing this module sets ``OPENBLAS_NUM_THREADS=1`` unless already set: a node imports
it before numpy, and OpenBLAS worker threads busy-wait after every small matrix product --
the controller's 4x4 observer took 55-95 % of a core at 400 Hz with them, 15 % without
(measured). Import it before anything that imports numpy. On one host
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) it also points Fast DDS at
``config/fastdds_loopback.xml`` unless a profile is set (:mod:`fjm_description.dds_env`:
without it, another process's start could stall a publishing node for 333 ms).

Units are SI (REP-103): rad, rad/s, V, N*m, s.
"""

from __future__ import annotations

import faulthandler
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, Optional, Sequence

# before numpy is loaded (the message packages import it); see the module docstring
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

from fjm_description.config import RANGES, ConfigError, Range, check_message, default_parameters  # noqa: E402
from fjm_description.dds_env import use_loopback_profile  # noqa: E402

# before any participant exists: on one host, user data over UDP, not shared memory (dds_env)
use_loopback_profile(os.environ)

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult  # noqa: E402
import rclpy  # noqa: E402
from rclpy.exceptions import InvalidHandle, InvalidParameterTypeException, InvalidParameterValueException  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

# --- the /joint_states contract -------------------------------------------------------------

#: Joint names of ``/joint_states``, in the order of the position/velocity arrays.
JOINT_NAMES = ('link_joint', 'motor_joint')
LINK_JOINT, MOTOR_JOINT = JOINT_NAMES


def joint_state_msg(stamp, link_angle: float, motor_angle: float, link_velocity: float,
                    motor_velocity: float, msg: Optional[JointState] = None) -> JointState:
    """A ``sensor_msgs/JointState`` of the two joints, in the order of :data:`JOINT_NAMES`.

    Parameters
    ----------
    stamp : builtin_interfaces/Time (e.g. ``node.get_clock().now().to_msg()``)
    link_angle, motor_angle : rad, as the encoders measure them (quantised)
    link_velocity, motor_velocity : rad/s, a simple estimate for tools
        (:class:`fjm_sim.encoder.DifferenceVelocity`); the controller does not use it
    msg : a message to fill in place (preallocated by a fast publisher), else a new one

    Returns
    -------
    the filled message; ``effort`` is left empty (not measured)
    """
    if msg is None or len(msg.position) != 2 or len(msg.velocity) != 2:
        msg = JointState()
        msg.name = list(JOINT_NAMES)
        msg.position = [0.0, 0.0]
        msg.velocity = [0.0, 0.0]
    msg.header.stamp = stamp
    # in place: the arrays are array('d'), so a 400 Hz publisher allocates no new ones
    pos, vel = msg.position, msg.velocity
    pos[0] = link_angle
    pos[1] = motor_angle
    vel[0] = link_velocity
    vel[1] = motor_velocity
    return msg


# --- QoS ------------------------------------------------------------------------------------

# QoS of the two loop topics, decided from the link faults measured across hosts
# (scripts/multihost.py, README "Across hosts"): /joint_states and /fjm/motor_voltage are
# PUBLISHED reliable keep-last 10 and SUBSCRIBED in the loop best effort keep-last 1.
# * A reliable keep-last writer never blocks: a partitioned or slow reliable reader (the log
#   host's recorder) loses the oldest samples, the loop does not wait for it (a 300 ms log
#   partition: no controller fault), and the recorder gets the repairs the history still holds.
# * In the loop a lost datagram is not repaired: a repaired sample would come a period or more
#   late, i.e. stale, and queue ahead of the fresh one. The controller's observer predicts over a
#   missing sample (predicted_ticks), the sim or the MCU keeps the last voltage for one more
#   period, and its command timeout (50 ms) ends a longer outage in 0 V.

#: Every publisher of the stack: what ``ros2 topic echo`` and ``ros2 bag record`` expect by default.
PUBLISHER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                           reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

#: Subscriptions that must act on the newest sample only (``/joint_states`` in the controller,
#: ``/fjm/motor_voltage`` in the bridge): depth 1, so old samples never pile up; best effort
#: matches reliable and best-effort publishers alike.
LATEST_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                        reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)

#: Subscriptions that apply every message at its own time (``/fjm/motor_voltage`` in the sim, by
#: the send time): 0.25 s of a 400 Hz stream, so the commands sent while the subscriber did not
#: run all reach it (with depth 1 only the newest did, and the motor ran the gap on an old one).
TIMED_INPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                             reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)

#: The setpoint's ``/fjm/reference`` publisher: reliable and transient local, keep-last 1000
#: (10 s of a 100 Hz stream). A reader matches a new writer a moment after the writer has matched
#: it; a volatile reader loses what came in between (a probe missed the first 110 ms of a profile
#: after the setpoint had seen it matched for 0.25 s), a transient-local one (the recorder,
#: ``ros2 bag record``) is sent the writer's history once matched. Volatile readers still match.
REFERENCE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                           reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: Subscriptions where no message may be lost (``/fjm/reference``: a trajectory is sent once).
#: Volatile, so that the controller matches any publisher (``ros2 topic pub`` too).
RELIABLE_INPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                                reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.VOLATILE)


# --- labelled Float64MultiArray -------------------------------------------------------------

def labelled_array(fields: Sequence[str]) -> Float64MultiArray:
    """A preallocated ``Float64MultiArray`` whose layout names its fields.

    The layout has one dimension of ``size = stride = len(fields)`` whose label
    is the comma-separated field list (``'t,x1,x2,...'``); :func:`array_fields`
    reads it back. ``data`` holds zeros; fill it in place (``msg.data[i] = v``)
    so the publisher allocates nothing per message.
    """
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=','.join(fields), size=len(fields), stride=len(fields))]
    msg.layout.data_offset = 0
    msg.data = [0.0] * len(fields)
    return msg


def array_fields(msg: Float64MultiArray) -> list[str]:
    """Field names of a message made by :func:`labelled_array` (one label per data element)."""
    dims = list(msg.layout.dim)
    if len(dims) == 1 and ',' in dims[0].label:
        return [s.strip() for s in dims[0].label.split(',')]
    return [d.label for d in dims]


# --- parameters -----------------------------------------------------------------------------

#: What each configuration parameter means, with its unit (the ``description`` of its descriptor).
DESCRIPTIONS: dict[str, str] = {
    'plant.m': 'link mass, kg',
    'plant.k': 'joint stiffness, N*m/rad',
    'plant.J': 'motor-side inertia, kg*m^2',
    'plant.I': 'link inertia, kg*m^2',
    'plant.g': 'gravity, m/s^2',
    'plant.l': 'distance joint -> link centre of mass, m',
    'plant.N': 'torque per volt, N*m/V (tau = N u)',
    'plant.u_max': 'motor voltage limit, V (|u| <= u_max)',
    'link_encoder.counts_per_rev': 'link encoder counts per revolution (quadrature edges)',
    'link_encoder.direction': 'sign of link counts against the positive joint angle (+1 or -1)',
    'link_encoder.offset': 'link angle when the counter reads 0, rad',
    'motor_encoder.counts_per_rev': 'motor encoder counts per revolution of the gear output',
    'motor_encoder.gear_ratio': 'motor turns per gear output turn',
    'motor_encoder.direction': 'sign of motor counts against the positive joint angle (+1 or -1)',
    'motor_encoder.offset': 'motor-side angle when the counter reads 0, rad',
    'control_period': 'control period, s (400 Hz on the STM32 rig)',
    'synergetic.K': 'last manifold psi3 = x2 - K (x1 - x_sp), 1/s; must be < 0',
    'synergetic.T2': 'time constant of T2 psi2\' + psi2 = 0, s',
    'synergetic.T3': 'time constant of T3 psi3\' + psi3 = 0, s',
    'synergetic.c1': 'finite-time gain of eq. (10)',
    'synergetic.beta': 'exponent of eq. (10), 0.5 < beta < 1',
    'synergetic.k1': 'linear gain of eq. (10), 1/s',
    'synergetic.gamma': 'adaptation gain of eq. (23)',
    'synergetic.manifold': 'printed: psi3 = x2 - K e; tracking: psi3 = (x2 - x_sp\') - K e',
    'synergetic.adaptation': "derived: d_hat' = psi1/(gamma J); printed: gamma psi1; off: law (12)",
    'synergetic.d_max': 'bound of |d_hat|, N*m (Assumption 1)',
    'shaper.enabled': 'turn any setpoint into a feasible smooth reference (saturation safety)',
    'shaper.min_duration': 'shortest rest-to-rest move, s',
    'shaper.max_velocity': 'peak link velocity of a planned move, rad/s',
    'shaper.max_acceleration': 'peak link acceleration of a planned move, rad/s^2',
    'estimator.kind': 'state estimator on the encoder angles',
    'estimator.accel_noise_link': 'Kalman process noise: unmodelled link acceleration, rad/s^2/sqrt(s)',
    'estimator.accel_noise_motor': 'Kalman process noise: unmodelled motor acceleration, rad/s^2/sqrt(s)',
    'estimator.disturbance_noise': "random walk of the observer's disturbance state, N*m/sqrt(s)",
    'estimator.deadzone_link': 'link innovations within this many counts are quantisation',
    'estimator.deadzone_motor': 'motor innovations within this many counts are quantisation',
    'pid.kp': 'PID baseline: gain on the motor-side angle error, V/rad',
    'pid.ki': 'PID baseline: gain on the link error integral, V/(rad*s)',
    'pid.kd': 'PID baseline: gain on the motor velocity error, V*s/rad',
    'pid.kl': 'PID baseline: gain on the link velocity error (damps the elastic mode), V*s/rad',
    'pid.integral_limit': 'anti-windup bound of the error integral, rad*s',
}


@dataclass(frozen=True)
class ParamSpec:
    """A node's own parameter (one that is not in :data:`fjm_description.config.RANGES`).

    Parameters
    ----------
    default : default value; its type is the parameter's type (float, int, bool, str, list)
    range : allowed values (:class:`fjm_description.config.Range`), or None for any value
    description : what it means, with its unit
    check : optional extra test ``check(value) -> str``: '' when allowed, else the reason
    read_only : True for parameters that only take effect at start-up
    """

    default: Any
    range: Optional[Range] = None
    description: str = ''
    check: Optional[Callable[[Any], str]] = None
    read_only: bool = False


def _spec_of(name: str, specs: Optional[Mapping[str, ParamSpec]],
             overrides: Optional[Mapping[str, Any]] = None) -> ParamSpec:
    if specs and name in specs:
        spec = specs[name]
    elif name in RANGES or name in _DEFAULTS:
        spec = ParamSpec(_DEFAULTS.get(name), RANGES.get(name), DESCRIPTIONS.get(name, ''))
    else:
        raise KeyError(f'{name}: not a configuration parameter; give its ParamSpec')
    if overrides and name in overrides:
        spec = ParamSpec(overrides[name], spec.range, spec.description, spec.check, spec.read_only)
    return spec


_DEFAULTS = default_parameters()


def validation_message(name: str, value: Any, specs: Optional[Mapping[str, ParamSpec]] = None) -> str:
    """Why ``name = value`` is refused ('' when allowed).

    Configuration parameters use :func:`fjm_description.config.check_message`;
    a node's own parameters (``specs``) the same wording with their own range,
    then their ``check``.
    """
    if specs and name in specs:
        spec = specs[name]
        rng = spec.range
        if rng is not None:
            if isinstance(value, bool) and not rng.choices:
                return f'{name} = {value!r} is not a number; allowed range {rng.describe()}'
            if not rng.contains(value):
                return f'{name} = {value!r} is outside the allowed range {rng.describe()}'
        if spec.check is not None:
            return spec.check(value) or ''
        return ''
    return check_message(name, value)


def _descriptor(name: str, spec: ParamSpec) -> ParameterDescriptor:
    rng = spec.range
    desc = ParameterDescriptor(name=name, description=spec.description, read_only=spec.read_only)
    if rng is not None:
        desc.additional_constraints = rng.describe()
        finite = math.isfinite(rng.low) and math.isfinite(rng.high)
        default = spec.default
        # descriptors hold closed intervals only; open ends and choices are refused in the callback
        if finite and not rng.choices and isinstance(default, float):
            desc.floating_point_range = [FloatingPointRange(from_value=float(rng.low),
                                                            to_value=float(rng.high), step=0.0)]
        elif finite and not rng.choices and isinstance(default, int) and not isinstance(default, bool):
            desc.integer_range = [IntegerRange(from_value=int(math.ceil(rng.low)),
                                               to_value=int(math.floor(rng.high)), step=1)]
    return desc


def _coerce_int_override(node, name: str, default: Any) -> None:
    """Let ``k1: 100`` in a params file (an integer) set a float parameter.

    rclpy refuses an override whose type differs from the declared one; a
    YAML integer for a float parameter is what a user means, so it is
    converted before the declaration reads it.
    """
    overrides = getattr(node, '_parameter_overrides', None)  # rclpy keeps them here
    if not overrides or name not in overrides:
        return
    p = overrides[name]
    if isinstance(default, float) and p.type_ == Parameter.Type.INTEGER:
        overrides[name] = Parameter(name, Parameter.Type.DOUBLE, float(p.value))


def declare_parameters(node, names: Iterable[str], overrides: Optional[Mapping[str, Any]] = None,
                       specs: Optional[Mapping[str, ParamSpec]] = None) -> dict[str, Any]:
    """Declare every dotted name on ``node`` with a descriptor; return ``{name: value}``.

    Parameters
    ----------
    node : rclpy.node.Node
    names : dotted names, e.g. ``['plant.m', 'control_period', 'rate']``. Configuration names
        take their range from :data:`~fjm_description.config.RANGES`, their default from
        :func:`~fjm_description.config.default_parameters`; other names need a ``specs`` entry.
    overrides : ``{name: default}`` replacing the default of some names (a node's own defaults)
    specs : :class:`ParamSpec` of the node's own parameters

    Returns
    -------
    dict of the values in effect: the default, or what ``--params-file`` / ``-p`` gave.

    Raises
    ------
    fjm_description.config.ConfigError
        when a value from the command line or a params file is refused; the message
        names the parameter, the value and the allowed range. Nodes exit with it.
    """
    values: dict[str, Any] = {}
    for name in names:
        spec = _spec_of(name, specs, overrides)
        _coerce_int_override(node, name, spec.default)
        try:
            p = node.declare_parameter(name, spec.default, _descriptor(name, spec))
        except InvalidParameterTypeException as exc:
            kind = type(spec.default).__name__
            raise ConfigError(f'{name}: expected a {kind} value ({exc})') from None
        except InvalidParameterValueException:
            given = getattr(node, '_parameter_overrides', {}).get(name)
            value = given.value if given is not None else spec.default
            msg = validation_message(name, value, specs) or \
                f'{name} = {value!r} is outside the allowed range {spec.range.describe()}'
            raise ConfigError(msg) from None
        msg = validation_message(name, p.value, specs)
        if msg:
            raise ConfigError(msg)
        values[name] = p.value
    return values


def unknown_overrides(node, known: Iterable[str] = ()) -> list[str]:
    """Parameters given to ``node`` (``-p`` / params file) that it neither declared nor knows.

    Configuration names of other nodes (a shared params file) are not reported.
    Use it to warn about a misspelt ``-p`` that would otherwise be ignored silently.
    """
    overrides = getattr(node, '_parameter_overrides', {}) or {}
    skip = set(known) | set(_DEFAULTS) | {'use_sim_time', 'start_type_description_service'}
    return sorted(n for n in overrides if n not in skip and not node.has_parameter(n))


def attach_parameter_validation(node, specs: Optional[Mapping[str, ParamSpec]] = None,
                                on_change: Optional[Callable[[list], None]] = None,
                                extra_check: Optional[Callable[[Parameter], str]] = None):
    """Register the runtime parameter checks on ``node``; return the on-set callback.

    * pre-set: an integer given for a float parameter (``ros2 param set ... k1 50``) is
      converted to float, as the user means;
    * on-set: each new value is checked with :func:`validation_message` (and
      ``extra_check(param) -> str``); a refused one returns
      ``SetParametersResult(successful=False, reason=...)``, so the old value stays. rclpy
      itself refuses values outside a descriptor's closed range first, with a reason naming
      the parameter, Min and Max; open ends and string choices, which a descriptor
      cannot express, are refused here;
    * post-set: ``on_change(params)`` after the new values are stored (nodes set a flag and
      apply the change between ticks).
    """
    def pre_set(params: list) -> list:
        out = []
        for p in params:
            if p.type_ == Parameter.Type.INTEGER and node.has_parameter(p.name) \
                    and node.get_parameter(p.name).type_ == Parameter.Type.DOUBLE:
                p = Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
            out.append(p)
        return out

    def on_set(params: list) -> SetParametersResult:
        for p in params:
            reason = validation_message(p.name, p.value, specs)
            if not reason and extra_check is not None:
                reason = extra_check(p) or ''
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    node.add_pre_set_parameters_callback(pre_set)
    node.add_on_set_parameters_callback(on_set)
    if on_change is not None:
        node.add_post_set_parameters_callback(on_change)
    return on_set


# --- /diagnostics ---------------------------------------------------------------------------

class Diagnostics:
    """One ``DiagnosticStatus`` of a node, published on ``/diagnostics`` every ``period`` s.

    Set :attr:`level` / :attr:`message` (or call :meth:`set`) and put counters in
    :attr:`values` from anywhere in the node; dict assignments are cheap enough for a
    400 Hz tick. Formatting happens only when the status is published. ``update``, if
    given, is called just before each publication to refresh level, message and values.

    Parameters
    ----------
    node : rclpy.node.Node
    name : status name (default: the node name)
    hardware_id : what the status is about (e.g. ``'sim'`` or a serial port)
    period : s between publications (1 Hz by default)
    update : ``update(diagnostics) -> None``, optional
    """

    OK = DiagnosticStatus.OK
    WARN = DiagnosticStatus.WARN
    ERROR = DiagnosticStatus.ERROR
    STALE = DiagnosticStatus.STALE

    def __init__(self, node, name: Optional[str] = None, hardware_id: str = 'fjm', period: float = 1.0,
                 update: Optional[Callable[['Diagnostics'], None]] = None):
        self.node = node
        self.name = name or node.get_name()
        self.hardware_id = hardware_id
        self.level = self.WARN
        self.message = 'starting'
        self.values: dict[str, Any] = {}
        self._update = update
        self._pub = node.create_publisher(DiagnosticArray, '/diagnostics', PUBLISHER_QOS)
        self._timer = node.create_timer(period, self.publish)

    def set(self, level, message: str, **values: Any) -> None:
        """Set the level (``Diagnostics.OK`` / ``WARN`` / ``ERROR``), the message and some values."""
        self.level = level
        self.message = message
        self.values.update(values)

    def publish(self) -> None:
        """Publish the status now (the timer calls this every ``period``)."""
        if self._update is not None:
            try:
                self._update(self)
            except Exception as exc:  # a diagnostics bug must not stop the node
                self.level, self.message = self.ERROR, f'diagnostics update failed: {exc!r}'
        status = DiagnosticStatus(level=self.level, name=self.name, message=str(self.message),
                                  hardware_id=self.hardware_id,
                                  values=[KeyValue(key=str(k), value=_text(v)) for k, v in self.values.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self._pub.publish(msg)


def _text(v: Any) -> str:
    if isinstance(v, float):
        return f'{v:.6g}'
    return str(v)


# --- executor and clean stop ----------------------------------------------------------------

def set_realtime_priority(priority: int) -> str:
    """Put every thread of this process (executor and DDS threads) in SCHED_FIFO at ``priority``.

    As ros2_control's controller manager does: a control loop at 400 Hz must not wait behind
    other processes on a loaded machine. 0 leaves the scheduling alone. Without the
    privilege (``CAP_SYS_NICE`` / rtprio limit) nothing changes. Returns what happened, for
    the log. Call it after the node and its executor exist, so their threads are included.
    """
    if priority <= 0:
        return 'normal scheduling (realtime_priority 0)'
    try:
        tids = [int(t) for t in os.listdir('/proc/self/task')]
    except OSError:
        tids = [0]
    try:
        for tid in tids:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f'SCHED_FIFO {priority} not available ({exc}); normal scheduling'
    return f'SCHED_FIFO priority {priority} on {len(tids)} threads'


def polled_subscription(node, msg_type, topic: str, qos, callback: Optional[Callable] = None):
    """A subscription that its owner takes in itself (:func:`take_messages`), never the executor.

    For inputs that need each message's DDS source timestamp: rclpy's EventsExecutor fails ("null
    argument to internal routine") on a callback that takes the message info. ``callback`` is kept
    as ``sub.callback`` for the owner. The owner destroys it (``Node.destroy_node`` no longer sees it).
    """
    sub = node.create_subscription(msg_type, topic, callback or (lambda msg: None), qos)
    node._subscriptions.remove(sub)
    return sub


def take_messages(sub, limit: int):
    """Yield ``(msg, info)`` for up to ``limit`` messages waiting in ``sub``.

    ``info`` holds the ``source_timestamp`` (ns, the publisher's system clock). Nothing once
    ``sub`` is destroyed.
    """
    try:
        with sub.handle:
            for _ in range(limit):
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
                if taken is None:
                    return
                yield taken
    except InvalidHandle:       # destroyed: the node is shutting down
        return


def make_executor(kind: str = 'events', context=None):
    """Return an executor: ``'events'`` (default) or ``'single'``.

    ``'events'`` is rclpy.experimental.EventsExecutor: about half the CPU of the polling
    SingleThreadedExecutor at 400 Hz (measured: 5 % against 13 % for a bare 400 Hz timer).
    ``'single'`` is SingleThreadedExecutor, e.g. for an rclpy without the EventsExecutor.
    """
    if kind == 'events':
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except ImportError:  # older rclpy: fall back to the polling executor
            pass
    elif kind != 'single':
        raise ValueError(f'executor = {kind!r} is not one of events, single')
    return rclpy.executors.SingleThreadedExecutor(context=context)


#: s from SIGINT/SIGTERM to the exit at the latest: the node's last words (0 V, disable) and
#: the DDS teardown must fit in it. Under fjm-run's 5 s before it escalates to SIGTERM.
STOP_DEADLINE = 3.0


class StopSignal:
    """SIGINT/SIGTERM handler that only records the signal, so the spin loop ends cleanly.

    Use with ``rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)``: the
    context then stays valid after the signal, so a node can still say its last words
    (``last_words``: the controller's 0 V, the bridge's disable) before it is destroyed, and
    the process exits 0.

    The stop is bounded, to the process's exit, because a hung stop must not keep a node alive
    until its runner kills it (a serial_bridge did so once in CI, through SIGINT and SIGTERM).
    The signal also wakes a watch thread (through :func:`signal.set_wakeup_fd`, written by the C
    handler, so it works while the main thread is stuck in a call). If the process is not gone
    ``deadline`` s later, the watch thread says the last words itself, if the main thread has
    not begun them, prints every thread's traceback and where the stop hung (``phase``) to
    stderr, and exits: 0 if the last words are out, else 1. ``faulthandler`` backs it 1 s later
    (exit 1), should the stuck thread hold the GIL. So this is for a process's main
    (:func:`run_nodes`).
    """

    def __init__(self, signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM), name: str = 'node',
                 deadline: float = STOP_DEADLINE):
        self.signum: Optional[int] = None
        self.name = name
        self.phase = 'spinning'
        #: ``() -> bool``, run once by :meth:`say_last_words`: True when every word is out.
        self.last_words: Optional[Callable[[], bool]] = None
        self._said = False
        self._words_begun = False
        self._words_lock = threading.Lock()
        self._wake_r, wake_w = os.pipe()
        os.set_blocking(wake_w, False)
        signal.set_wakeup_fd(wake_w, warn_on_full_buffer=False)
        for s in signals:
            signal.signal(s, self._handle)
        threading.Thread(target=self._watch, args=(deadline,), name='stop-deadline', daemon=True).start()

    def _handle(self, signum, frame) -> None:
        self.signum = signum

    def __bool__(self) -> bool:
        return self.signum is not None

    def say_last_words(self, timeout: float = -1) -> bool:
        """Run ``last_words`` once, in whichever thread comes first; True once they are out.

        ``timeout`` (s) bounds the wait for another thread that is saying them (-1: no bound).
        """
        if not self._words_lock.acquire(timeout=timeout):
            return self._said
        try:
            if not self._words_begun:
                self._words_begun = True
                self._said = self.last_words() if self.last_words is not None else True
            return self._said
        finally:
            self._words_lock.release()

    def _watch(self, deadline: float) -> None:
        try:
            os.read(self._wake_r, 1)    # the first signal
        except OSError:
            return
        faulthandler.dump_traceback_later(deadline + 1.0, exit=True)
        time.sleep(deadline)
        phase, begun = self.phase, self._words_begun
        said = self.say_last_words(timeout=0.2)
        status = 0 if said else 1
        sys.stderr.write(f'{self.name}: not stopped {deadline:g} s after the signal (in {phase}); '
                         + ('' if begun else 'said the last words from the watch thread; ')
                         + f'exiting {status}. Every thread:\n')
        sys.stderr.flush()
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        try:
            sys.stdout.flush()      # os._exit skips it, and the log wants the node's last lines
        except (OSError, ValueError):
            pass
        os._exit(status)


def spin_until_stopped(executor, stop: StopSignal, poll: float = 0.1) -> None:
    """Spin ``executor`` until ``stop`` has seen a signal or the context is shut down.

    ``spin_once`` with a short timeout lets the Python signal handler run between
    callbacks (it cannot run while the executor waits in C). Measured with this rclpy:
    ``EventsExecutor.spin_until_future_complete`` on a future completed by the signal
    handler, and ``spin()`` with an exception raised from it, both never return and
    busy-loop a core; this loop costs about 7 % of a core with a 400 Hz timer.
    """
    context = executor.context
    while not stop and context.ok():
        executor.spin_once(timeout_sec=poll)


def run_node(name: str, make_node: Callable[[], Any], args=None,
             on_stop: Optional[Callable[[Any], None]] = None) -> int:
    """The ``main`` of every fjm node: run ``make_node()`` until SIGINT/SIGTERM.

    Returns the exit status: 0 when stopped by a signal, 2 on malformed ``--ros-args`` or a
    bad parameter (:class:`ConfigError`, printed as ``name: reason``). The node's
    ``params['executor']`` picks the executor and ``params['realtime_priority']``, where the
    node has it, the SCHED_FIFO priority. ``on_stop(node)`` runs before the node is
    destroyed, while the context is still valid (e.g. the controller's last 0 V).
    """
    return run_nodes(name, [(make_node, on_stop)], args)


def run_nodes(name: str, makers: Sequence[tuple[Callable[[], Any], Optional[Callable[[Any], None]]]],
              args=None) -> int:
    """Run several nodes in one process under ONE executor until SIGINT/SIGTERM (``fjm-composed``).

    ``makers`` is a list of ``(make_node, on_stop)``; the nodes are made in this order and
    stopped in the reverse order, each ``on_stop(node)`` (or None) before it is destroyed. The
    first node's ``params['executor']`` picks the executor; the highest ``realtime_priority``
    of the nodes is the process's SCHED_FIFO priority. Exit status as :func:`run_node`.
    """
    import gc
    from rclpy.signals import SignalHandlerOptions
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # rcl refuses malformed --ros-args (e.g. a list mixing 0 and 0.1)
        print(f'{name}: {exc}', file=sys.stderr)
        return 2
    stop = StopSignal(name=name)
    nodes: list[tuple[Any, Optional[Callable[[Any], None]]]] = []

    def last_words() -> bool:
        said = True
        for node, on_stop in reversed(nodes):
            if on_stop is not None:
                stop.phase = f'{node.get_name()}: {getattr(on_stop, "__qualname__", "on stop")}'
                try:
                    on_stop(node)
                except Exception as exc:  # the context may already be gone
                    said = False
                    print(f'{name}: on stop: {exc}', file=sys.stderr)
        return said

    stop.last_words = last_words
    executor = None
    try:
        for make_node, on_stop in makers:
            nodes.append((make_node(), on_stop))
        params = [getattr(n, 'params', {}) for n, _ in nodes]
        executor = make_executor(params[0].get('executor', 'events'))
        for node, _ in nodes:
            executor.add_node(node)
        priorities = [p['realtime_priority'] for p in params if 'realtime_priority' in p]
        if priorities:
            nodes[0][0].get_logger().info(set_realtime_priority(max(priorities)))
        # what start-up allocated (imports, rclpy, numpy) leaves the collector's generations, so
        # a full collection walks only what the node allocates while running: no ms-long pauses
        gc.collect()
        gc.freeze()
        spin_until_stopped(executor, stop)
        return 0
    except ConfigError as exc:
        print(f'{name}: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    finally:
        stop.say_last_words()
        if executor is not None:
            # the executor lets go of every entity while the nodes and the context still exist. Left
            # to its destructor, the release came after rclpy's shutdown, as the function returned:
            # a sim hung there once, in EventHandler.__exit__ holding the GIL, until faulthandler's
            # exit 1 (a fresh-clone CI run, 22 Dec)
            stop.phase = 'executor shutdown'
            try:
                executor.shutdown(1.0)
            except Exception as exc:  # the nodes are destroyed and rclpy shut down all the same
                print(f'{name}: executor shutdown: {exc}', file=sys.stderr)
        for node, _ in reversed(nodes):
            stop.phase = f'{node.get_name()}: destroy_node'
            node.destroy_node()
        stop.phase = 'rclpy shutdown'
        rclpy.try_shutdown()


__all__ = [
    'JOINT_NAMES', 'LINK_JOINT', 'MOTOR_JOINT', 'joint_state_msg',
    'PUBLISHER_QOS', 'LATEST_QOS', 'TIMED_INPUT_QOS', 'RELIABLE_INPUT_QOS', 'REFERENCE_QOS',
    'labelled_array', 'array_fields',
    'DESCRIPTIONS', 'ParamSpec', 'validation_message', 'declare_parameters', 'unknown_overrides',
    'attach_parameter_validation', 'Diagnostics', 'polled_subscription', 'take_messages', 'make_executor',
    'set_realtime_priority', 'StopSignal', 'STOP_DEADLINE',
    'spin_until_stopped', 'run_node', 'run_nodes',
]
