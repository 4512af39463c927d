"""``synergetic``: the adaptive finite-time synergetic controller as a ROS 2 node (rclpy).

A wall-clock timer with period ``control_period`` (2.5 ms) calls
:meth:`fjm_controller.loop.ControlLoop.step` -- estimator, reference shaper and
law, the code every offline run uses -- with the newest ``/joint_states``
sample and the measured period. The node only wires ROS to it.

Topics
------
subscribes ``/joint_states`` (sensor_msgs/JointState; keep-last 1, best effort: the newest sample wins)
    positions of ``link_joint`` and ``motor_joint`` (rad), found by name.
subscribes ``/fjm/reference`` (trajectory_msgs/JointTrajectory, joint_names must hold ``link_joint``)
    **One point**: a streamed sample. positions, and velocities / accelerations where
    given (else 0), held and extrapolated to each tick as ``p + v tau + a tau^2/2``
    (``tau`` since receipt), so a stream is continuous between messages.
    **Several points**: a trajectory, sampled by ``time_from_start`` from
    ``header.stamp`` (zero stamp = on receipt) with
    :class:`fjm_controller.trajectories.PointTrajectory`; the last point is held after it.
    Before any reference arrives the controller holds the link angle measured at enable.
publishes ``/fjm/motor_voltage`` (std_msgs/Float64): u in V, clamped to +-``plant.u_max``;
    0 V while waiting, disabled or after a fault.
publishes ``/fjm/disturbance_estimate`` (std_msgs/Float64): d_hat in N*m.
publishes ``/fjm/controller_state`` (std_msgs/Float64MultiArray), one per tick (a tick held
    for a late sample once more when the sample runs it). The
    layout's ``dim[0].label`` lists the fields, comma-separated, in this order:

    ==============  ==========  ====================================================
    field           unit        meaning
    ==============  ==========  ====================================================
    psi1            --          first macro-variable, eq. (10)
    psi2            --          second macro-variable
    psi3            --          last manifold psi3 = x2 - K (x1 - x_sp)
    error           rad         x1_hat - x_ref (tracking error of the estimate)
    x1_hat          rad         estimated link angle
    x2_hat          rad/s       estimated link velocity
    x3_hat          rad         estimated motor-side angle
    x4_hat          rad/s       estimated motor-side velocity
    u_unsat         V           law output before saturation
    saturated       0/1         1 when abs(u_unsat) > u_max
    period          s           measured period of this tick (wall time); the law and the
                                observer integrate over the samples' spacing by their
                                stamps (``dt_source`` stamps, :mod:`fjm_controller.sample_clock`)
                                or, with ``clock``, the time since the previous step
    x_ref           rad         shaped reference the law used
    x_ref_dot       rad/s       its velocity
    phi1            --          phi1 of eq. (17)
    phi2            rad         phi2 of eq. (18)
    d_hat           N*m         disturbance estimate
    enabled         0/1         1 when the law drives the motor
    fault           code        0 none, 1 stale /joint_states, 2 NaN measurement,
                                3 NaN reference, 4 NaN output, 5 bad period, 6 other,
                                7 limit, 8 repeated transients, 9 implausible measurement
                                (1 and 5 are transient: they clear by themselves)
    sample_stamp    s           header stamp of the /joint_states sample used (ROS time)
    sample_age      s           time from that sample's receipt to this tick
    ==============  ==========  ====================================================

publishes ``/diagnostics`` at 1 Hz: OK running, WARN waiting / disabled / recovering from a transient
    fault / reference clamped to the soft limits, ERROR after a latched fault, with counters (samples,
    NaN and implausible samples, stale events, transients, recoveries, ticks, late, held and
    predicted ticks, commands (voltages sent), references, reference clamps, ...) and ``state``
    (waiting | running | recovering | fault | disabled).

Services
--------
``~/enable`` (std_srvs/SetBool): true clears any fault and restarts the loop at the measured
    angles (refused without a fresh sample); false outputs 0 V and stops automatic start and
    recovery until true.
``~/reset`` (std_srvs/Trigger): d_hat = 0 and the estimator restarts at the measured angles.

Faults
------
The policy is :mod:`fjm_controller.supervisor`'s. *Transient*: no fresh ``/joint_states`` for
``stale_timeout`` s (default 50 ms, the command timeout of the sim and the MCU), or a period
longer than 0.25 s (``bad_dt``: the controller itself stalled). 0 V from that tick on, WARN; once
fresh samples have flowed, unbroken, for ``recovery_time`` s the loop resumes by itself: the
estimator restarts from the measured angles and their motion (a fit over those samples), the
shaper merges from the link's state back onto the reference within its limits, d_hat is kept
(``recoveries`` on /diagnostics).
*Latched* until ``~/enable`` true (ERROR, one error log line): a NaN sample, a jump between two
samples that no joint can make at the URDF's velocity limit (``implausible_measurement``), a
measured angle beyond the URDF soft limits by more than ``limits.position_margin`` or an estimated
speed over the URDF velocity limit (``limit``), any other fault of the loop, and more than
``max_transients`` transients within ``transient_window`` s (``repeated_transients``). With
``fault_policy`` latch every fault latches. References are clamped to the soft limits.
Before the first sample: 0 V and WARN "waiting".
Time during which this node itself did not run (a tick later than two periods) does not
count against the publisher's freshness: after a stall of the whole machine the queued
samples arrive right after the tick. When a tick finds that it stalled since the newest
sample arrived, it holds the output for that tick instead of feeding the old angles to the
estimator as if they were current (``held_ticks`` on ``/diagnostics``). So does a tick, in the
``CATCH_UP_PERIODS`` after such a stall, whose newest sample is stamped more than two periods
ago: the first of the queued samples can come in before the late tick, the rest after it, and the
step waits for the newest (which spans the stall). A tick that finds
no sample newer than the one its last step used (the publisher a little late) is held the
same way, and runs when that sample arrives; if none arrives by the next tick, the
estimator predicts over the missing sample instead of correcting with the old angles
(``predicted_ticks``).

Parameters
----------
Everything of ``fjm_description/config/{plant,synergetic,pid,lqr}.yaml`` (same names), plus
``controller`` (synergetic | synergetic-nonadaptive | pid | lqr), ``stale_timeout`` (s),
``fault_policy`` (recover | latch), ``recovery_time`` (s), ``max_transients``,
``transient_window`` (s), ``limits.enabled``, ``limits.position_margin`` (rad; the limits
themselves are the URDF's, :mod:`fjm_description.limits`), ``autostart`` (enable at the first
valid sample), ``dt_source`` (stamps | clock: what a step integrates over), ``phase_lock`` /
``phase_offset`` (s; see below), ``realtime_priority`` (SCHED_FIFO priority, 0 = normal scheduling) and ``executor``
(events | single), the last two read-only. A change at runtime is validated in the
parameter callback (a bad value is refused with a reason naming the parameter, the value
and the allowed range; the old value stays) and applied at the start of the next tick:
gains with ``ControlLoop.set_gains`` (d_hat and the estimator state kept), PID gains with
``set_pid``, the law with ``set_controller``; a new ``control_period`` restarts the timer.

Phase lock: the latency from a sample to the voltage is the sample's age at the tick plus
the tick itself. A free-running timer sees samples of any age in [0, period). With
``phase_lock`` the timer is re-started once, ``phase_offset`` after a sample arrives,
whenever the median age of the last 32 samples leaves [offset/2, offset + 0.35 ms]; the
timer stays a plain periodic wall-clock timer between re-phasings (at most one per second).
"""

from __future__ import annotations

import math
import statistics
import sys
import time

from fjm_description.config import (ConfigError, Range, default_parameters, lqr_from_parameters,
                                    pid_from_parameters, plant_from_parameters, synergetic_from_parameters)
from fjm_description.limits import load_limits
from fjm_description.ros_common import (LATEST_QOS, LINK_JOINT, MOTOR_JOINT, PUBLISHER_QOS, RELIABLE_INPUT_QOS,
                                        Diagnostics, ParamSpec, attach_parameter_validation, declare_parameters,
                                        labelled_array, run_node, unknown_overrides)
from fjm_controller.loop import CONTROLLERS, ControlLoop
from fjm_controller.sample_clock import SOURCES, SampleClock
from fjm_controller.supervisor import POLICIES, FaultPolicy, MotionFit, implausible_jump
from fjm_controller.trajectories import PointTrajectory, ReferenceSample

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

#: Fields of /fjm/controller_state, in order (see the module docstring).
STATE_FIELDS = ('psi1', 'psi2', 'psi3', 'error', 'x1_hat', 'x2_hat', 'x3_hat', 'x4_hat', 'u_unsat',
                'saturated', 'period', 'x_ref', 'x_ref_dot', 'phi1', 'phi2', 'd_hat', 'enabled', 'fault',
                'sample_stamp', 'sample_age')

CONTROLLER_PARAMETERS = {
    'controller': ParamSpec('synergetic', Range(choices=CONTROLLERS),
                            'control law: synergetic (eq. 21), synergetic-nonadaptive (eq. 12), pid or lqr'),
    'stale_timeout': ParamSpec(0.05, Range(0.0, 10.0, low_open=True),
                               'fault when no /joint_states sample came for this long, s'),
    'fault_policy': ParamSpec('recover', Range(choices=POLICIES),
                              'recover: transient faults (stale samples, a stalled tick) clear by themselves; '
                              'latch: every fault waits for ~/enable true'),
    'recovery_time': ParamSpec(0.1, Range(0.0, 10.0),
                               'resume after a transient fault once fresh samples flowed for this long, s'),
    'max_transients': ParamSpec(5, Range(0, 1000),
                                'transient faults allowed within transient_window; one more latches'),
    'transient_window': ParamSpec(10.0, Range(0.1, 3600.0), 'window of max_transients, s'),
    'limits.enabled': ParamSpec(True, None, 'clamp references to the URDF soft limits and latch a limit fault '
                                'beyond them plus limits.position_margin or over the URDF velocity'),
    'limits.position_margin': ParamSpec(0.2, Range(0.0, 1.0),
                                        'measured angle beyond the soft limits by more than this is a fault, rad'),
    'autostart': ParamSpec(True, None, 'enable at the first valid /joint_states sample'),
    'dt_source': ParamSpec('stamps', Range(choices=SOURCES),
                           "a step's period: stamps (the samples' spacing, by their header stamps) or clock "
                           '(the wall time between ticks)'),
    'phase_lock': ParamSpec(True, None, 'start the timer phase_offset after a sample arrives'),
    'phase_offset': ParamSpec(0.00025, Range(0.0, 0.1), 'tick this long after a sample arrives, s'),
    'executor': ParamSpec('events', Range(choices=('events', 'single')), 'rclpy executor', read_only=True),
    'realtime_priority': ParamSpec(50, Range(0, 99), 'SCHED_FIFO priority of the node (0: normal scheduling; '
                                   'refused quietly without the privilege)', read_only=True),
}

_NS = 1e-9

#: Periods after a stall of this node during which a tick waits for the newest sample while the one
#: it has is stamped over two periods ago. The samples that queued up in DDS meanwhile come in after
#: the late tick, oldest first. A step on the oldest, over the stall's wall time (over the sample
#: clock's max_skew), put the observer ~45 ms ahead of the link and the reference on the wall clock:
#: case 1 with the controller frozen 44-45 ms, 50 ms into the move, overshot 237-279 % and latched a
#: motor over-speed: 2 of 23 freezes of 30-49 ms (10 of them 50 ms in), and none of 33 of 40-50 ms
#: (40-60 ms in) since. The newest sample spans the stall.
CATCH_UP_PERIODS = 4


def _extra_check(p) -> str:
    if p.name == 'estimator.kind' and p.value == 'exact':
        return "estimator.kind = 'exact' needs the true state, which the node does not get; " \
               "allowed here: 'kalman', 'levant', 'difference'"
    return ''


def _max_skew(period: float) -> float:
    """s: the longest gap the samples' stamps may span, one the actuator cannot have timed out in."""
    return max(ControlLoop.ACTUATOR_TIMEOUT - 2.0 * period, 0.0)


def _time_s(t) -> float:
    return t.sec + t.nanosec * _NS


class SynergeticNode(Node):
    """The controller; see the module docstring for the ROS interface."""

    def __init__(self, **node_options):
        # node_options (e.g. cli_args) for fjm-composed, which runs this node beside another in one process
        super().__init__('synergetic', **node_options)
        names = tuple(default_parameters()) + tuple(CONTROLLER_PARAMETERS)
        self.params = declare_parameters(self, names, specs=CONTROLLER_PARAMETERS)
        msg = _extra_check(self.get_parameter('estimator.kind'))
        if msg:
            raise ConfigError(msg)
        for name in unknown_overrides(self):
            self.get_logger().warn(f'ignoring parameter {name!r}: the controller has no such parameter')
        p = self.params
        self.joint_limits = load_limits()
        self.loop = ControlLoop(plant_from_parameters(p), synergetic_from_parameters(p),
                                controller=p['controller'], pid=pid_from_parameters(p), lqr=lqr_from_parameters(p))
        self.policy = FaultPolicy(p['fault_policy'], p['max_transients'], p['transient_window'])
        self.sample_clock = SampleClock(p['control_period'], p['dt_source'], ControlLoop.MAX_DT,
                                        max_skew=_max_skew(p['control_period']))
        self.motion = MotionFit(max(p['recovery_time'], 0.02))
        self._apply_limits()
        self._changed = False
        attach_parameter_validation(self, CONTROLLER_PARAMETERS, on_change=self._on_change,
                                    extra_check=_extra_check)

        # newest sample: angles (rad), header stamp (s), receipt (monotonic ns)
        self._y1 = self._y3 = math.nan
        self._stamp = 0.0
        self._rx_ns = None
        self._rx_used = None        # receipt time of the sample the last tick used
        self._slept_ns = 0          # time this node itself stalled since the newest sample, ns
        self._index = None          # (names, link index, motor index) of the last message layout
        # reference: mode None (hold the enable position) | 'stream' | 'trajectory'
        self._ref_mode = None
        self._hold = ReferenceSample(0.0)
        self._stream = (0.0, 0.0, 0.0, 0)
        self._traj = None
        self._traj_t0 = 0
        # state
        self.enabled = False
        self._autostarted = False
        self._user_disabled = False     # ~/enable false: no automatic start or recovery
        self._stream_since = None       # receipt of the first sample of the current unbroken stream, ns
        self._implausible = ''          # why the newest sample cannot be a real motion
        self._prev_sample = None        # (receipt ns, stamp s, y1, y3) of the previous sample
        # counters for /diagnostics
        self.samples = self.nan_samples = self.bad_samples = 0
        self.stale_events = self.faults = self.ticks = self.late_ticks = 0
        self.references = self.references_rejected = self.rephases = self.saturated_ticks = 0
        self.held_ticks = self.predicted_ticks = 0
        self.commands = 0           # /fjm/motor_voltage sent (a tick held for a sample that never came sends none)
        self.implausible_samples = 0
        self._clamps_reported = 0
        self._rx_stepped = None     # receipt time of the sample the last step used
        self._holding = False
        self._held_since = None     # first tick held for the newest sample (monotonic ns)
        self._catch_up_until = 0    # monotonic ns: after a stall of this node, until when a backlog is waited out
        self._stepped = False
        self._last_step_ns = 0
        self._period_max = 0.0
        self._last_u = 0.0
        # phase lock
        self._ages = []
        self._rephase_wanted = False
        self._last_rephase = 0

        self._u_msg = Float64()
        self._d_msg = Float64()
        self._state = labelled_array(STATE_FIELDS)
        self._u_pub = self.create_publisher(Float64, '/fjm/motor_voltage', PUBLISHER_QOS)
        self._d_pub = self.create_publisher(Float64, '/fjm/disturbance_estimate', PUBLISHER_QOS)
        self._state_pub = self.create_publisher(type(self._state), '/fjm/controller_state', PUBLISHER_QOS)
        self.create_subscription(JointState, '/joint_states', self._on_joint_state, LATEST_QOS)
        self.create_subscription(JointTrajectory, '/fjm/reference', self._on_reference, RELIABLE_INPUT_QOS)
        self.create_service(SetBool, '~/enable', self._on_enable)
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.diagnostics = Diagnostics(self, hardware_id='controller', update=self._fill_diagnostics)

        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = None
        self._oneshot = None
        self._start_timer()

    # -- timer ------------------------------------------------------------------------------
    def _start_timer(self) -> None:
        self.period = self.params['control_period']
        self._period_ns = int(round(self.period * 1e9))
        if self._timer is not None:
            self.destroy_timer(self._timer)
        if self._oneshot is not None:
            self.destroy_timer(self._oneshot)
        self._last_tick_ns = time.monotonic_ns()
        self._last_dt = self.period
        self._timer = self.create_timer(self.period, self._tick, clock=self._steady)
        # re-phasing: a one-shot timer, started phase_offset before the tick is wanted
        self._oneshot = self.create_timer(max(self.params['phase_offset'], 1e-6), self._on_oneshot,
                                          clock=self._steady, autostart=False)

    def _on_oneshot(self) -> None:
        self._oneshot.cancel()
        self._timer.reset()         # periodic again, from now
        self._tick()

    def _rephase(self) -> None:
        """Called on a sample's arrival: the next tick comes phase_offset from now."""
        self._rephase_wanted = False
        self._last_rephase = time.monotonic_ns()
        self.rephases += 1
        self._timer.cancel()
        self._oneshot.reset()

    def _track_phase(self, age_ns: int, now: int) -> None:
        ages = self._ages
        ages.append(age_ns)
        if len(ages) < 32:
            return
        med = statistics.median(ages) * _NS
        ages.clear()
        off = self.params['phase_offset']
        if (med > off + 0.00035 or med < 0.5 * off) and now - self._last_rephase > 1_000_000_000:
            self._rephase_wanted = True

    @property
    def fault(self) -> str:
        """The fault in force ('' none), transient or latched."""
        return self.policy.fault

    def _apply_limits(self) -> None:
        p = self.params
        self.loop.limits = self.joint_limits if p['limits.enabled'] else None
        self.loop.limit_margin = p['limits.position_margin']

    # -- parameters -------------------------------------------------------------------------
    def _on_change(self, params) -> None:
        for prm in params:
            self.params[prm.name] = prm.value
        self._changed = True        # applied at the start of the next tick

    def _apply_changes(self) -> None:
        self._changed = False
        p = self.params
        try:
            plant = plant_from_parameters(p)
            gains = synergetic_from_parameters(p)
            pid = pid_from_parameters(p)
            loop = self.loop
            if p['controller'] != loop.controller:
                loop.set_controller(p['controller'])
            loop.set_gains(gains, plant if plant != loop.plant else None)
            loop.set_pid(pid)
            loop.set_lqr(lqr_from_parameters(p))
            self.policy.configure(p['fault_policy'], p['max_transients'], p['transient_window'])
            self.motion.window = max(p['recovery_time'], 0.02)
            self._apply_limits()
            self.sample_clock.source = p['dt_source']
            self.sample_clock.period = p['control_period']
            self.sample_clock.max_skew = _max_skew(p['control_period'])
        except (ConfigError, ValueError) as exc:   # validated already; keep the old law
            self.get_logger().error(f'parameter change not applied: {exc}')
        if p['control_period'] != self.period or \
                abs(self._oneshot.timer_period_ns * _NS - max(p['phase_offset'], 1e-6)) > 1e-9:
            self._start_timer()

    # -- inputs -----------------------------------------------------------------------------
    def _on_joint_state(self, msg: JointState) -> None:
        now = time.monotonic_ns()
        names = msg.name
        idx = self._index
        if idx is None or idx[0] != names:
            try:
                idx = self._index = (list(names), names.index(LINK_JOINT), names.index(MOTOR_JOINT))
            except ValueError:
                self.bad_samples += 1
                self.get_logger().warn(f'/joint_states without {LINK_JOINT} and {MOTOR_JOINT}: {list(names)}',
                                       throttle_duration_sec=5.0)
                self._index = None
                return
        pos = msg.position
        if len(pos) <= max(idx[1], idx[2]):
            self.bad_samples += 1
            return
        y1, y3 = pos[idx[1]], pos[idx[2]]
        stamp = _time_s(msg.header.stamp)
        self._check_sample(now, stamp, y1, y3)
        self._y1, self._y3 = y1, y3
        self._stamp = stamp
        self._rx_ns = now
        self._slept_ns = 0
        self._held_since = None
        self.samples += 1
        if self._rephase_wanted and self.params['phase_lock']:
            self._rephase()
        behind = self._behind(stamp)
        if not behind:
            self._catch_up_until = 0
        if self._holding and not behind:
            self._holding = False
            self._tick(triggered=True)

    def _behind(self, stamp: float) -> bool:
        """Whether the sample stamped ``stamp`` (s) is one of a backlog, with newer ones to follow at once.

        A publisher that did not run for a while (the sim beside this node in one process,
        ``fjm-composed``, stopped with it) publishes the samples due meanwhile in one burst. A held
        tick run by the first of them (20 ms old, seen with the process stopped 20 ms of every 35)
        acts on that old state with a command that acts from now; it waits for the newest of the
        burst instead. Stamps on another clock than this machine's (more than 2 s off) are never
        taken for a backlog.
        """
        age = time.time() - stamp
        return 2.0 * self.period < age < 2.0

    def _check_sample(self, now: int, stamp: float, y1: float, y3: float) -> None:
        """Follow the stream's continuity and motion; flag a sample no joint could have produced."""
        prev = self._prev_sample
        self._prev_sample = (now, stamp, y1, y3)
        if not (math.isfinite(y1) and math.isfinite(y3)):
            self.nan_samples += 1
            self.motion.clear()
            self._stream_since = None
            return
        if prev is None or self._stream_since is None or (now - prev[0]) * _NS > self.params['stale_timeout']:
            # a new stream (the first sample, or after an outage): no motion carries over it, and
            # a restarted publisher may start anywhere (a sim starts at its initial state)
            self.motion.clear()
            self._stream_since = now
        else:
            # the time the joints had to move: the stamps' (a burst read at once has close stamps)
            dt = max(stamp - prev[1] if stamp and prev[1] else (now - prev[0]) * _NS, self.period)
            lim, plant = self.joint_limits, self.loop.plant
            why = ''
            if implausible_jump(y1 - prev[2], dt, lim.link.velocity, plant.link_encoder.resolution):
                why = f'link angle jumped {y1 - prev[2]:+.4g} rad in {dt * 1e3:.1f} ms'
            elif implausible_jump(y3 - prev[3], dt, lim.motor.velocity, plant.motor_encoder.resolution):
                why = f'motor angle jumped {y3 - prev[3]:+.4g} rad in {dt * 1e3:.1f} ms'
            if why:
                self.implausible_samples += 1
                self._implausible = why
        self.motion.add(stamp if stamp else now * _NS, y1, y3)

    def _on_reference(self, msg: JointTrajectory) -> None:
        try:
            j = list(msg.joint_names).index(LINK_JOINT)
        except ValueError:
            return self._reject(f'joint_names {list(msg.joint_names)} has no {LINK_JOINT}')
        pts = msg.points
        if not pts:
            return self._reject('no points')
        now = time.monotonic_ns()
        try:
            if len(pts) == 1:
                pt = pts[0]
                p = float(pt.positions[j])
                v = float(pt.velocities[j]) if len(pt.velocities) > j else 0.0
                a = float(pt.accelerations[j]) if len(pt.accelerations) > j else 0.0
                if not (math.isfinite(p) and math.isfinite(v) and math.isfinite(a)):
                    return self._reject('non-finite point')
                self._stream = (p, v, a, now)
                self._ref_mode = 'stream'
            else:
                times = [d.time_from_start.sec + d.time_from_start.nanosec * _NS for d in pts]
                pos = [pt.positions[j] for pt in pts]
                vel = [pt.velocities[j] for pt in pts] if all(len(pt.velocities) > j for pt in pts) else None
                acc = [pt.accelerations[j] for pt in pts] \
                    if vel is not None and all(len(pt.accelerations) > j for pt in pts) else None
                traj = self.loop.shaper.fit_trajectory(PointTrajectory(times, pos, vel, acc))
                stamp = msg.header.stamp
                if stamp.sec == 0 and stamp.nanosec == 0:
                    t0 = now
                else:  # header.stamp in ROS time -> the monotonic clock of the ticks
                    t0 = now - (self.get_clock().now().nanoseconds - (stamp.sec * 1_000_000_000 + stamp.nanosec))
                self._traj, self._traj_t0 = traj, t0
                self._ref_mode = 'trajectory'
        except (IndexError, ValueError, TypeError) as exc:
            return self._reject(str(exc))
        self.references += 1

    def _reject(self, why: str) -> None:
        self.references_rejected += 1
        self.get_logger().warn(f'/fjm/reference ignored: {why}', throttle_duration_sec=5.0)

    def _reference(self, now: int) -> ReferenceSample:
        mode = self._ref_mode
        if mode == 'stream':
            p, v, a, t_rx = self._stream
            tau = (now - t_rx) * _NS
            return ReferenceSample(p + v * tau + 0.5 * a * tau * tau, v + a * tau, a)
        if mode == 'trajectory':
            return self._traj.sample((now - self._traj_t0) * _NS)
        return self._hold

    # -- services ---------------------------------------------------------------------------
    def _fresh(self, now: int) -> bool:
        return self._rx_ns is not None and (now - self._rx_ns) * _NS <= self.params['stale_timeout'] \
            and math.isfinite(self._y1) and math.isfinite(self._y3)

    def _enable(self) -> None:
        self._last_step_ns = self._last_tick_ns      # the first step's dt: since the last tick
        self._stepped = False
        self.loop.reset(self._y1, self._y3)
        self._rx_stepped = self._rx_ns              # the reset used this sample
        self.sample_clock.anchor(self._stamp)
        self._hold = ReferenceSample(self._y1)
        self._implausible = ''
        self.policy.clear()
        self.enabled = True

    def _ready_to_recover(self, now: int) -> bool:
        """Fresh samples have flowed, unbroken, for ``recovery_time`` (and still do)."""
        return (self._fresh(now) and self._stream_since is not None and len(self.motion) > 0
                and (now - self._stream_since) * _NS >= self.params['recovery_time'])

    def _recover(self, now: int) -> None:
        """Back to driving after a transient fault, from the measured motion; d_hat kept."""
        y1, v1, y3, v3 = self.motion.estimate()
        was = self.policy.fault
        self.loop.recover(y1, y3, v1, v3)
        self.policy.recovered()
        self._rx_stepped = self._rx_ns              # the restart used this sample
        self.sample_clock.anchor(self._stamp)
        self._stepped = False
        self._last_step_ns = self._prev_tick_ns      # the first step's dt: one period
        if self._ref_mode is None:
            self._hold = ReferenceSample(y1)         # nothing to follow yet: hold where the link is
        self._implausible = ''
        self.enabled = True
        self.get_logger().info(f'recovered from {was}: driving again from {y1:.4g} rad, {v1:.3g} rad/s '
                               f'(recovery {self.policy.recoveries})')

    def _on_enable(self, request, response):
        if not request.data:
            self.enabled = False
            self._holding = False
            self._autostarted = True    # the user's choice wins over autostart ...
            self._user_disabled = True  # ... and over automatic recovery
            response.success, response.message = True, 'disabled: output 0 V'
            return response
        self._user_disabled = False
        if self.enabled:
            response.success, response.message = True, 'already enabled'
            return response
        if not self._fresh(time.monotonic_ns()):
            response.success = False
            response.message = ('not enabled: no fresh valid /joint_states sample '
                                f'(stale_timeout {self.params["stale_timeout"]:g} s)')
            return response
        was = self.fault
        self._enable()
        response.success = True
        response.message = f'enabled at link angle {self._y1:.6g} rad' + (f' (cleared fault {was})' if was else '')
        return response

    def _on_reset(self, request, response):
        self.loop.reset_adaptation()
        if self._fresh(time.monotonic_ns()):
            self.loop.reset(self._y1, self._y3)
            self._rx_stepped = self._rx_ns
            self.sample_clock.anchor(self._stamp)
            response.success, response.message = True, f'd_hat = 0; estimator restarted at {self._y1:.6g} rad'
        else:
            response.success, response.message = True, 'd_hat = 0; no fresh sample, estimator kept'
        return response

    # -- the tick ---------------------------------------------------------------------------
    def _on_fault(self, reason: str, now: int, dt: float) -> None:
        """0 V from this tick on; the policy decides whether it recovers by itself or latches."""
        was, was_latched = self.policy.fault, self.policy.latched
        latched = self.policy.report(reason, now * _NS)
        jump, self._implausible = self._implausible, ''
        self.enabled = False
        self._holding = False
        if not was:
            self.faults += 1
            if reason == 'stale_joint_states':
                self.stale_events += 1
        if was and latched == was_latched:
            return
        # once per fault, not per tick: the log says what the counters cannot
        age = (now - self._rx_ns) * _NS if self._rx_ns is not None else math.inf
        where = f'last sample {age * 1e3:.1f} ms ago, dt {dt * 1e3:.3f} ms'
        if self.policy.fault == 'limit':   # with the timing, to tell a runaway from an estimate that jumped
            where = (f'{self.loop.limit_violation}; {where}; {self.held_ticks} held, '
                     f'{self.predicted_ticks} predicted ticks')
        elif self.policy.fault == 'implausible_measurement':
            where = jump
        if latched:
            self.get_logger().error(f'fault {self.policy.fault}: output 0 V until ~/enable true ({where})')
        else:
            self.get_logger().warn(f'transient fault {reason}: output 0 V; resuming once samples have flowed '
                                   f'for {self.params["recovery_time"]:g} s ({where})')

    def _tick(self, triggered: bool = False) -> None:
        """One control period; ``triggered``: run by the arrival of the sample a held tick waited for."""
        now = time.monotonic_ns()
        if triggered:
            # the held timer tick's period stands: this is that tick, completed late
            dt = self._last_dt
        else:
            self._prev_tick_ns = self._last_tick_ns
            dt = self._last_dt = (now - self._last_tick_ns) * _NS
            self._last_tick_ns = now
            self.ticks += 1
            if dt > 1.5 * self.period:
                self.late_ticks += 1
            if dt > self._period_max:
                self._period_max = dt
        if self._changed:
            self._apply_changes()
        rx = self._rx_ns
        new_sample = rx is not None and rx != self._rx_used
        if new_sample:
            self._rx_used = rx
            self._track_phase(now - rx, now)

        stale_timeout = self.params['stale_timeout']
        if dt > 2.0 * self.period:
            # this node itself did not run for a while (a loaded or stalled machine): samples
            # may still be queued behind this tick, so the time it slept does not count
            # against the publisher
            self._slept_ns += now - self._prev_tick_ns - self._period_ns
            if not triggered:   # what queued up meanwhile comes in after this tick, oldest first
                self._catch_up_until = now + CATCH_UP_PERIODS * self._period_ns
        if self.enabled:
            if (now - rx - self._slept_ns) * _NS > stale_timeout:
                self._on_fault('stale_joint_states', now, dt)
            elif not (math.isfinite(self._y1) and math.isfinite(self._y3)):
                self._on_fault('nan_measurement', now, dt)
            elif self._implausible:
                self._on_fault('implausible_measurement', now, dt)
        elif self.policy.recovering:
            # a NaN or a jump while waiting to recover is as real a fault as while driving
            if self._rx_ns is not None and not (math.isfinite(self._y1) and math.isfinite(self._y3)):
                self._on_fault('nan_measurement', now, dt)
            elif self._implausible:
                self._on_fault('implausible_measurement', now, dt)
            elif not self._user_disabled and self._ready_to_recover(now):
                self._recover(now)
        elif (self.params['autostart'] and not self._autostarted and not self.fault
              and self._fresh(now)):
            self._autostarted = True
            self._enable()
            self._last_step_ns = self._prev_tick_ns
        self._implausible = ''     # only a jump while driving matters

        if not self.enabled:
            self._holding = False
            self._publish_idle(dt, now)
            return
        stalled = (self._slept_ns and now - rx > 2 * self._period_ns) or \
            (now < self._catch_up_until and self._behind(self._stamp))
        late = rx == self._rx_stepped       # no sample since the last step
        if late and not stalled and not triggered and now - self._last_step_ns < self._period_ns // 2:
            # this period's step ran already, when its late sample arrived; the next sample
            # belongs to the next tick (holding here would make every step wait for a sample)
            return
        if (stalled or late) and self._stepped \
                and (self._held_since is None or now - self._held_since < 0.75 * self._period_ns):
            # The sample this tick needs is not here: either this node stalled since the newest
            # sample arrived (the fresh one is queued behind this tick), or the publisher is a
            # little late (0.5 % of the ticks on this machine). Feeding the old angles as the
            # state "now" upsets the estimator (a one-tick kick of volts mid-move), so the
            # output is held; the fresh sample's arrival runs the law at once, over the whole
            # time since its previous step. For less than a period: the ticks a stalled timer
            # fires at once are held too, but if no sample comes by the next regular tick the
            # law goes on, the estimator predicting over the missing sample.
            self.held_ticks += 1
            if self._held_since is None:
                self._held_since = now
            self._holding = True        # the fresh sample's arrival runs the tick at once
            # no voltage now: the actuator keeps the last one (its timeout is 20 periods) and this
            # tick's command comes with the sample, so /fjm/motor_voltage stays one per period
            # (a second one per held tick was 130 extra in 8 s beside one busy process)
            self._state.data[10] = dt
            self._state_pub.publish(self._state)
            return
        self._stepped = True
        self._holding = False
        dt_step = (now - self._last_step_ns) * _NS
        self._last_step_ns = now
        # still no sample since the last step: predict, do not correct with old angles
        fresh = rx != self._rx_stepped
        self._rx_stepped = rx
        if not fresh:
            self.predicted_ticks += 1
        # the samples' spacing, and the reference read on the same clock (fjm_controller.sample_clock)
        clock = self.sample_clock
        dt_samples = clock.step(dt_step, self._stamp, fresh, now * _NS)
        out = self.loop.step(self._y1, self._y3, self._reference(int(clock.ref_time * 1e9)), dt_samples,
                             fresh=fresh, ref_dt=clock.ref_dt)
        if out.fault:
            self._on_fault(out.fault, now, dt_step)
            self._publish_idle(dt, now)
            return
        self._last_u = out.u
        if out.saturated:
            self.saturated_ticks += 1
        self._u_msg.data = out.u
        self._u_pub.publish(self._u_msg)
        self.commands += 1
        self._d_msg.data = out.d_hat
        self._d_pub.publish(self._d_msg)
        d = self._state.data
        x = out.x_hat
        ref = out.reference
        d[0] = out.psi1
        d[1] = out.psi2
        d[2] = out.psi3
        d[3] = out.error
        d[4], d[5], d[6], d[7] = x
        d[8] = out.u_unsat
        d[9] = 1.0 if out.saturated else 0.0
        d[10] = dt
        d[11] = ref[0]
        d[12] = ref[1]
        d[13] = out.phi1
        d[14] = out.phi2
        d[15] = out.d_hat
        d[16] = 1.0
        d[17] = 0.0
        d[18] = self._stamp
        d[19] = (now - rx) * _NS
        self._state_pub.publish(self._state)

    def _publish_idle(self, dt: float, now: int) -> None:
        """0 V, and a state message that says why (enabled 0, fault code)."""
        self._last_u = 0.0
        self._u_msg.data = 0.0
        self._u_pub.publish(self._u_msg)
        self.commands += 1
        self._d_msg.data = self.loop.d_hat
        self._d_pub.publish(self._d_msg)
        d = self._state.data
        for i in range(len(d)):
            d[i] = 0.0
        d[10] = dt
        d[15] = self.loop.d_hat
        d[17] = self.policy.code
        if self._rx_ns is not None:
            d[18] = self._stamp
            d[19] = (now - self._rx_ns) * _NS
        self._state_pub.publish(self._state)

    def publish_zero(self) -> None:
        """Send 0 V once (on shutdown, so the motor does not wait for the sim's timeout)."""
        self._u_msg.data = 0.0
        self._u_pub.publish(self._u_msg)

    def state_name(self) -> str:
        """State of the loop: waiting, running, recovering, fault or disabled."""
        if self.enabled:
            return 'running'
        if self.policy.latched:
            return 'fault'
        if self._user_disabled:
            return 'disabled'
        if self.policy.recovering:
            return 'recovering'
        return 'waiting' if not self._autostarted and self.params['autostart'] else 'disabled'

    def _fill_diagnostics(self, diag: Diagnostics) -> None:
        state = self.state_name()
        if state == 'fault':
            diag.level = diag.ERROR
            why = f' ({self.loop.limit_violation})' if self.fault == 'limit' else ''
            diag.message = f'fault: {self.fault}{why}; output 0 V until ~/enable true'
        elif state == 'recovering':
            diag.level = diag.WARN
            diag.message = (f'transient fault: {self.fault}; output 0 V, resuming once /joint_states has flowed '
                            f'for {self.params["recovery_time"]:g} s')
        elif self._rx_ns is None:
            diag.level, diag.message = diag.WARN, 'waiting for /joint_states; output 0 V'
        elif state == 'disabled':
            diag.level, diag.message = diag.WARN, 'disabled; output 0 V (call ~/enable)'
        elif state == 'waiting':
            diag.level, diag.message = diag.WARN, 'waiting for a valid /joint_states sample; output 0 V'
        elif self.loop.reference_clamps > self._clamps_reported:
            lim = self.joint_limits.link
            diag.level = diag.WARN
            diag.message = f'running; reference clamped to the soft limits [{lim.soft_lower:g}, {lim.soft_upper:g}] rad'
        else:
            diag.level, diag.message = diag.OK, 'running'
        self._clamps_reported = self.loop.reference_clamps
        age = (time.monotonic_ns() - self._rx_ns) * _NS if self._rx_ns is not None else math.inf
        pol = self.policy
        diag.values.update(
            controller=self.loop.controller, state=state, enabled=self.enabled, fault=self.fault or 'none',
            fault_policy=pol.policy, samples=self.samples, nan_samples=self.nan_samples,
            bad_samples=self.bad_samples, implausible_samples=self.implausible_samples,
            sample_age=age, stale_events=self.stale_events, faults=self.faults, transients=pol.transients,
            recoveries=pol.recoveries, latched_faults=pol.latches, ticks=self.ticks,
            late_ticks=self.late_ticks, held_ticks=self.held_ticks,
            predicted_ticks=self.predicted_ticks, commands=self.commands,
            dt_fallbacks=self.sample_clock.fallbacks, max_period=self._period_max,
            rephases=self.rephases, references=self.references,
            references_rejected=self.references_rejected, reference_clamps=self.loop.reference_clamps,
            saturated_ticks=self.saturated_ticks, u=self._last_u, d_hat=self.loop.d_hat,
            shaper_mode=self.loop.shaper.mode,
            trajectories_stretched=self.loop.shaper.stretched_trajectories,
            last_stretch_factor=self.loop.shaper.last_stretch,
            merges_slowed_for_stops=self.loop.shaper.slowed_for_stops)
        self._period_max = 0.0


def main(args=None) -> int:
    """Run the controller until SIGINT/SIGTERM; exit 0 when stopped, 2 on a bad parameter."""
    return run_node('synergetic', SynergeticNode, args, on_stop=SynergeticNode.publish_zero)


if __name__ == '__main__':
    sys.exit(main())
