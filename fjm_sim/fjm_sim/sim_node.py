"""``sim``: the flexible-joint manipulator in real time (rclpy).

A wall-clock timer at ``rate`` Hz advances :class:`fjm_sim.plant.Plant` by the
measured elapsed time (RK4, ``substeps`` sub-steps per nominal period) and
publishes what the encoders read. The node only wires ROS to
:mod:`fjm_sim.plant`, :mod:`fjm_sim.encoder` and :mod:`fjm_sim.disturbance`.

Timing: sample ``k`` is due at ``start + k / rate``. Each timer callback
integrates the plant to every sample that is due and publishes it, so a late
wake-up (a loaded or stalled machine) delays samples but drops none (up to
0.25 s behind; older ones are skipped and counted). With ``wait_for_command``
(default) the plant rests at ``initial_state`` and sim time stays 0 until the
first ``/fjm/motor_voltage`` arrives, so a disturbance cannot push the link
away before a controller runs; until then it publishes nothing (a controller
sends 0 V while it waits for samples, which starts the sim), so samples on
``/joint_states`` always come from a plant that takes the commands.

The drive, as on the rig: the input disturbance d (the paper's stand-in for the actuator's model
errors) acts only while the drive outputs a voltage; at 0 V -- the controller idle or faulted, no
command for ``command_timeout`` -- the unpowered motor gets neither ``N u`` nor d
(``drive_gates_disturbance``, :class:`fjm_sim.plant.Plant`), and the shorted motor brakes the motor
side (``drive_off_damping``), so the link sways under gravity and the spring and cannot run away.
Both joints have mechanical end stops at the URDF's ``lower``/``upper`` limits (``end_stops``,
inelastic by default: :class:`fjm_sim.plant.EndStops`). The drive's over-speed protection
(``overspeed_cutout``, :class:`fjm_sim.coasting.OverspeedCutout`) turns it off, between the
controller's ticks, once the plant coasting from its true state could pass the URDF's velocity
limits, and on again below 80 % of them: a host that stalls with 12 V on the motor cannot take a
joint over 30 rad/s (the controller's own check comes a tick late at best).

Topics
------
subscribes ``/fjm/motor_voltage`` (std_msgs/Float64, V; depth 100, each at its time)
    Applied from the moment it was sent (``command_time: sent``, the DDS source timestamp,
    :func:`fjm_sim.command_clock.effective_time`; the integration splits there), clamped to
    +-``plant.u_max``; NaN is applied as 0 V. ``command_timeout`` s after the last command
    the motor gets 0 V. Why the send time: on the rig the MCU takes a command in the moment it
    arrives, whatever the host does. A sim process that does not run for a while (beside other
    real-time work) finds the commands of the gap queued when it wakes; timed from their receipt
    the motor ran the gap on an old command, an actuator delay no rig has (tests/test_node_faults.py),
    and with the sim stopped for 12 ms of every 30 the closed loop ran away (the motor past
    30 rad/s, a latched ``limit`` fault) in 2 of 3 runs; with the send time in none of 4 (none
    of 3 at 15 ms of every 30; at 20 ms of every 35 it still does).
    The tick takes the commands in itself, before it integrates; one that wakes more than two
    periods late leaves the catch-up to the next tick, by when the commands of the gap have come
    in (the DDS threads woke with it). ``command_time: received``: from the receipt (the tick
    that takes it in).
publishes ``/joint_states`` (sensor_msgs/JointState)
    ``link_joint``, ``motor_joint``: position = the encoder reading (rad,
    quantised, :class:`fjm_sim.encoder.Encoder`), velocity = the backward
    difference of the published angles over ``velocity_window`` samples (rad/s,
    :class:`fjm_sim.encoder.DifferenceVelocity`; for tools, the controller
    ignores it). Header stamp = when the sample was due, on the node clock (the
    instant whose state it holds).
publishes ``/fjm/sim/true_state`` (std_msgs/Float64MultiArray), if ``publish_true_state``
    One per ``/joint_states`` sample. Fields (``layout.dim[0].label``, comma-separated):
    ``t`` (s of sim time since the first command), ``x1`` (rad), ``x2`` (rad/s),
    ``x3`` (rad), ``x4`` (rad/s), ``u_applied`` (V, the voltage on the motor at that
    instant), ``d`` (N*m, the disturbance acting then: 0 while the drive is off).
publishes ``/diagnostics`` at 1 Hz: commands received, NaN commands, command timeouts,
    applied voltage, samples, missed samples, worst wake-up delay, end-stop impacts, over-speed trips.

Parameters
----------
``plant.*``, ``link_encoder.*``, ``motor_encoder.*`` as in
``fjm_description/config/plant.yaml`` (``--params-file`` loads it); ``rate``
(Hz), ``substeps``, ``command_timeout`` (s); ``disturbance.kind`` (constant |
step | sinusoid) with ``disturbance.value`` (constant, N*m), ``.time``,
``.before``, ``.after`` (step: s of sim time, N*m), ``.amplitude``, ``.omega``,
``.phase``, ``.offset`` (sinusoid: N*m, rad/s, rad, N*m), ``.start_on_reference`` (d from
the first ``/fjm/reference`` on, its time counted from there); ``friction.coulomb``
(N*m), ``friction.viscous`` (N*m*s/rad) on the motor; ``initial_state`` [x1, x2,
x3, x4]; ``drive_gates_disturbance``; ``drive_off_damping``; ``end_stops``, ``end_stops_restitution``;
``overspeed_cutout``;
``wait_for_command``; ``publish_true_state``; ``velocity_window``; ``command_time`` (sent | received);
``realtime_priority`` (SCHED_FIFO, 0 = off); ``executor``. Changes at runtime are
validated (a bad value is refused with the allowed range) and take effect at the
next tick; ``initial_state``, ``wait_for_command``, ``disturbance.start_on_reference``,
``realtime_priority`` and ``executor`` are read-only.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Optional

from fjm_description.config import ConfigError, Range, plant_from_parameters
from fjm_description.limits import load_limits
from fjm_description.ros_common import (PUBLISHER_QOS, RELIABLE_INPUT_QOS, TIMED_INPUT_QOS, Diagnostics, ParamSpec,
                                        attach_parameter_validation, declare_parameters, joint_state_msg,
                                        labelled_array, polled_subscription, run_node, take_messages,
                                        unknown_overrides)
from fjm_sim.coasting import OverspeedCutout
from fjm_sim.command_clock import COMMAND_TIMES, CommandTimeline
from fjm_sim.disturbance import StartingAt, from_spec
from fjm_sim.encoder import DifferenceVelocity, Encoder
from fjm_sim.plant import DRIVE_OFF_DAMPING, EndStops, Friction, Plant, clamp

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from trajectory_msgs.msg import JointTrajectory

#: Fields of /fjm/sim/true_state, in order.
TRUE_STATE_FIELDS = ('t', 'x1', 'x2', 'x3', 'x4', 'u_applied', 'd')

_NONNEG = Range(0.0, 1e6)
_ANY = Range(-1e4, 1e4)   # finite: an infinite torque or frequency is a typo

#: Longest delay of a timer callback (s) whose due samples are all still published, late;
#: samples further behind are skipped (a machine that stalls for 100 ms is common in VMs).
MAX_CATCHUP = 0.25


def _state_check(value) -> str:
    if len(value) != 4 or not all(math.isfinite(v) for v in value):
        return f'initial_state = {list(value)!r} must be 4 finite numbers [x1, x2, x3, x4] (rad, rad/s, rad, rad/s)'
    return ''


#: The sim's own parameters (the plant ones come from fjm_description.config).
SIM_PARAMETERS = {
    'rate': ParamSpec(400.0, Range(1.0, 10000.0), 'timer and /joint_states rate, Hz'),
    'substeps': ParamSpec(10, Range(1, 1000), 'RK4 sub-steps per nominal period 1/rate'),
    'command_timeout': ParamSpec(0.05, Range(0.0, 10.0, low_open=True),
                                 'apply 0 V when no /fjm/motor_voltage came for this long, s'),
    'disturbance.kind': ParamSpec('constant', Range(choices=('constant', 'step', 'sinusoid')),
                                  'input disturbance d(t) model (fjm_sim.disturbance)'),
    'disturbance.value': ParamSpec(0.0, _ANY, 'constant disturbance, N*m'),
    'disturbance.time': ParamSpec(0.0, _NONNEG, 'step: time of the step, s since start'),
    'disturbance.before': ParamSpec(0.0, _ANY, 'step: d before the step, N*m'),
    'disturbance.after': ParamSpec(0.0, _ANY, 'step: d from the step on, N*m'),
    'disturbance.amplitude': ParamSpec(0.0, _ANY, 'sinusoid: amplitude, N*m'),
    'disturbance.omega': ParamSpec(1.0, Range(-1e4, 1e4), 'sinusoid: angular frequency, rad/s'),
    'disturbance.phase': ParamSpec(0.0, _ANY, 'sinusoid: phase, rad'),
    'disturbance.offset': ParamSpec(0.0, _ANY, 'sinusoid: offset, N*m'),
    'disturbance.start_on_reference': ParamSpec(False, None, 'd is 0 until the first /fjm/reference, and its '
                                                'time (step, sinusoid) counts from that sample: the '
                                                "scenario's t = 0 (fjm-run sets it)", read_only=True),
    'friction.coulomb': ParamSpec(0.0, _NONNEG, 'motor Coulomb friction, N*m'),
    'friction.viscous': ParamSpec(0.0, _NONNEG, 'motor viscous friction, N*m*s/rad'),
    'drive_gates_disturbance': ParamSpec(True, None, 'the input disturbance d acts only while the drive outputs '
                                         'a voltage (an unpowered motor gives no torque); false: always, as in the '
                                         'paper'),
    'drive_off_damping': ParamSpec(DRIVE_OFF_DAMPING, Range(0.0, 1e4), 'brake of the unpowered motor at 0 V '
                                   '(back-EMF of the shorted motor through the gear), N*m*s/rad at the output'),
    'end_stops': ParamSpec(True, None, 'mechanical end stops of both joints at the URDF limits (lower/upper)'),
    'overspeed_cutout': ParamSpec(True, None, "the drive's over-speed protection: 0 V while the coasting plant "
                                  'could pass the URDF velocity limits (fjm_sim.coasting.OverspeedCutout)'),
    'end_stops_restitution': ParamSpec(0.0, Range(0.0, 1.0), 'coefficient of restitution of an end-stop impact'),
    'initial_state': ParamSpec([0.0, 0.0, 0.0, 0.0], None,
                               'initial [x1, x2, x3, x4], rad, rad/s, rad, rad/s', _state_check, read_only=True),
    'wait_for_command': ParamSpec(True, None, 'hold the initial state (sim time 0) until the first '
                                  '/fjm/motor_voltage, so a disturbance cannot act before a controller runs',
                                  read_only=True),
    'publish_true_state': ParamSpec(True, None, 'publish /fjm/sim/true_state (for evaluation)'),
    'command_time': ParamSpec('sent', Range(choices=COMMAND_TIMES),
                              'a command acts from when it was sent (the DDS source timestamp, as on the rig, '
                              'whose MCU is never descheduled) or from when this node received it'),
    'velocity_window': ParamSpec(8, Range(1, 1000), 'samples of the /joint_states velocity difference'),
    'executor': ParamSpec('events', Range(choices=('events', 'single')), 'rclpy executor', read_only=True),
    'realtime_priority': ParamSpec(50, Range(0, 99), 'SCHED_FIFO priority of the node (0: normal scheduling; '
                                   'refused quietly without the privilege)', read_only=True),
}

PLANT_NAMES = ('plant.m', 'plant.k', 'plant.J', 'plant.I', 'plant.g', 'plant.l', 'plant.N', 'plant.u_max',
               'link_encoder.counts_per_rev', 'link_encoder.direction', 'link_encoder.offset',
               'motor_encoder.counts_per_rev', 'motor_encoder.gear_ratio', 'motor_encoder.direction',
               'motor_encoder.offset')

_DIST_FIELDS = {'constant': ('value',), 'step': ('time', 'after', 'before'),
                'sinusoid': ('amplitude', 'omega', 'phase', 'offset')}


def disturbance_spec(params: dict) -> dict:
    """The :func:`fjm_sim.disturbance.from_spec` dict of the ``disturbance.*`` parameters."""
    kind = params['disturbance.kind']
    return {'kind': kind, **{f: params[f'disturbance.{f}'] for f in _DIST_FIELDS[kind]}}


class SimNode(Node):
    """The plant in real time; see the module docstring for topics and parameters."""

    def __init__(self, **node_options):
        # node_options (e.g. cli_args) for fjm-composed, which runs this node beside another in one process
        super().__init__('sim', **node_options)
        self.params = declare_parameters(self, PLANT_NAMES + tuple(SIM_PARAMETERS), specs=SIM_PARAMETERS)
        for name in unknown_overrides(self):
            self.get_logger().warn(f'ignoring parameter {name!r}: the sim has no such parameter')
        self._limits = load_limits()
        self._d_start = None        # sim time of the first /fjm/reference (disturbance.start_on_reference)
        self._build()
        self.plant.reset(self.params['initial_state'])
        self._changed = False
        attach_parameter_validation(self, SIM_PARAMETERS, on_change=self._on_change)

        self.actuator = CommandTimeline(self.timeout_ns)   # the voltage on the motor over time
        self._deferred = False      # this late tick left the catch-up to the next one
        #: leave a late tick's catch-up to the next tick, for the commands of the gap to come in
        #: through DDS; fjm-composed, which hands the controller's voltages over in the one thread
        #: that also stopped, turns it off
        self.defer_catchup = True
        self.commands = 0
        self.bad_commands = 0
        self.ticks = 0
        self.missed = 0
        self.stalls = 0
        self._max_late = 0          # worst wake-up delay behind the due sample since the last report, ns
        self._t_int = None          # the plant is integrated up to this monotonic time, ns
        self._started = not self.params['wait_for_command']

        self._js = joint_state_msg(self.get_clock().now().to_msg(), 0.0, 0.0, 0.0, 0.0)
        self._js_pub = self.create_publisher(JointState, '/joint_states', PUBLISHER_QOS)
        self._true = labelled_array(TRUE_STATE_FIELDS)
        self._true_pub = self.create_publisher(type(self._true), '/fjm/sim/true_state', PUBLISHER_QOS)
        # taken by the tick itself, with each command's send time (_take_commands), not by the
        # executor: rclpy's EventsExecutor cannot hand a callback the message info, and taken
        # before the tick, the commands queued while this process did not run would act late
        self.command_subscription = polled_subscription(self, Float64, '/fjm/motor_voltage', TIMED_INPUT_QOS,
                                                        self._on_command)
        # the scenario's t = 0 seen here, not by whoever started the stack: a runner on a loaded
        # machine may see the first setpoint seconds late (measured: 4.2 s beside one busy process)
        self._ref_sub = self.create_subscription(JointTrajectory, '/fjm/reference', self._on_first_reference,
                                                 RELIABLE_INPUT_QOS) \
            if self.params['disturbance.start_on_reference'] else None
        self.diagnostics = Diagnostics(self, hardware_id='sim', update=self._fill_diagnostics)
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = None
        self._start_timer()

    # -- configuration ---------------------------------------------------------------------
    def _build(self) -> None:
        """(Re)build plant model, encoders, disturbance and friction from ``self.params``."""
        p = self.params
        cfg = plant_from_parameters(p)
        dist = from_spec(disturbance_spec(p))
        if p['disturbance.start_on_reference']:
            dist = StartingAt(dist, self._d_start)
        fr = Friction(p['friction.coulomb'], p['friction.viscous']) \
            if p['friction.coulomb'] > 0 or p['friction.viscous'] > 0 else None
        stops = EndStops.from_limits(self._limits, p['end_stops_restitution']) if p['end_stops'] else None
        cutout = None
        if p['overspeed_cutout']:
            current = getattr(getattr(self, 'plant', None), 'overspeed', None)
            key = (cfg, p['drive_off_damping'])
            # a change of anything else keeps it (5-15 ms to build, in the tick that applies the change)
            cutout = current if current is not None and getattr(self, '_cutout_key', None) == key else \
                OverspeedCutout.from_limits(cfg, self._limits, p['drive_off_damping'])
            self._cutout_key = key
        if getattr(self, 'plant', None) is None:
            self.plant = Plant(cfg, disturbance=dist, friction=fr, substeps=p['substeps'], end_stops=stops,
                               drive_gates_disturbance=p['drive_gates_disturbance'],
                               drive_off_damping=p['drive_off_damping'], overspeed=cutout)
        else:  # keep the state: a new model from the next tick on
            self.plant.p, self.plant.disturbance, self.plant.friction = cfg, dist, fr
            if stops is not None and self.plant.end_stops is not None:
                stops.impacts = self.plant.end_stops.impacts
            self.plant.end_stops = stops
            if cutout is not None and self.plant.overspeed not in (None, cutout):
                cutout.trips, cutout.tripped = self.plant.overspeed.trips, self.plant.overspeed.tripped
            self.plant.overspeed = cutout
            self.plant.drive_gates_disturbance = p['drive_gates_disturbance']
            self.plant.drive_off_damping = p['drive_off_damping']
        self.link_enc = Encoder.from_config(cfg.link_encoder)
        self.motor_enc = Encoder.from_config(cfg.motor_encoder)
        if getattr(self, '_vel_window', None) != p['velocity_window']:
            self._vel_window = p['velocity_window']
            self.link_vel = DifferenceVelocity(self._vel_window)
            self.motor_vel = DifferenceVelocity(self._vel_window)
        self.period = 1.0 / p['rate']
        self.timeout_ns = int(p['command_timeout'] * 1e9)
        if getattr(self, 'actuator', None) is not None:
            self.actuator.timeout_ns = self.timeout_ns

    def _on_change(self, params) -> None:
        for prm in params:
            self.params[prm.name] = prm.value
        self._changed = True      # applied at the start of the next tick

    def _apply_changes(self) -> None:
        self._changed = False
        old_period = self.period
        try:
            self._build()
        except (ConfigError, ValueError) as exc:  # validated already; keep running on the old model
            self.get_logger().error(f'parameter change not applied: {exc}')
            return
        if self.period != old_period:
            self._start_timer()

    def _start_timer(self) -> None:
        if self._timer is not None:
            self.destroy_timer(self._timer)
        self._period_ns = int(round(self.period * 1e9))
        now = time.monotonic_ns()
        if self._t_int is None:
            self._t_int = now
        self._next_due = now + self._period_ns
        self._timer = self.create_timer(self.period, self._tick, clock=self._steady)

    # -- input ------------------------------------------------------------------------------
    def _on_command(self, msg: Float64, info: Optional[dict] = None) -> None:
        u = msg.data
        if not math.isfinite(u):
            self.bad_commands += 1   # never reaches the motor: 0 V
        sent = self.params['command_time'] == 'sent' and info is not None
        self.actuator.add(clamp(u, self.plant.p.u_max), time.monotonic_ns(), time.time_ns() if sent else None,
                          info.get('source_timestamp') if sent else None)
        self.commands += 1

    def _take_commands(self) -> None:
        """Take in the commands that arrived and wait in the subscription, before integrating.

        Each acts from its send time (``command_time: sent``). Taken by the executor, the commands
        queued while this process did not run would come without it (and, if after the timer, once
        the gap had been integrated on the old command).
        """
        sub = self.command_subscription
        deliver = sub.callback      # fjm-composed hands its own voltages over and filters their DDS copies
        for msg, info in take_messages(sub, TIMED_INPUT_QOS.depth):
            if deliver == self._on_command:
                self._on_command(msg, info)
            else:
                deliver(msg)

    def destroy_node(self) -> None:
        """Also the command subscription, which the node's own list no longer holds."""
        self.command_subscription.destroy()
        super().destroy_node()

    def _on_first_reference(self, msg: JointTrajectory) -> None:
        if self._d_start is not None:
            return                       # the subscription ends at the next tick
        self._d_start = self.plant.t     # sim time of the last tick: within one period of the receipt
        self.plant.disturbance = StartingAt(self.plant.disturbance.inner, self._d_start)
        self.get_logger().info(f'first /fjm/reference: disturbance on from sim time {self._d_start:.4f} s')

    # -- the tick ---------------------------------------------------------------------------
    def _integrate(self, u: float, dt_ns: int) -> None:
        dt = dt_ns * 1e-9
        # sub-steps in proportion to the nominal period, so a short segment stays cheap
        self.plant.substeps = max(1, math.ceil(self.params['substeps'] * dt / self.period - 1e-9))
        self.plant.step(u, dt)

    def _tick(self) -> None:
        if self._changed:
            self._apply_changes()
        if self._ref_sub is not None and self._d_start is not None:
            self.destroy_subscription(self._ref_sub)   # not from its own callback
            self._ref_sub = None
        now = time.monotonic_ns()
        period_ns = self._period_ns
        due = self._next_due
        if now - due > 2 * period_ns and not self._deferred and self._started and self.defer_catchup:
            # woken late (this process did not run): the commands sent meanwhile may still be on
            # their way into the subscription (the DDS threads woke with this one); integrated now,
            # the gap would run on the old command. The next tick, a period on at most, catches up
            self._deferred = True
            return
        self._deferred = False
        self._take_commands()
        now = time.monotonic_ns()
        ros_now = self.get_clock().now().nanoseconds
        if now - due > 1_000_000_000:   # stalled > 1 s (suspended?): do not integrate the gap
            self.stalls += 1
            self._t_int = due = now
            self.actuator.pending = [(max(t, now), u) for t, u in self.actuator.pending]
        # every sample that is due is published, each with the state at its own time: a late
        # wake-up (a loaded machine) delays samples but drops none, up to MAX_CATCHUP
        late = now - due
        if late > self._max_late:
            self._max_late = late
        behind = now - int(MAX_CATCHUP * 1e9)
        if due < behind:   # too far behind: skip the oldest samples
            missed = (behind - due) // period_ns + 1
            self.missed += missed
            due += missed * period_ns
        while due <= now + period_ns // 2:
            self._integrate_to(due)
            self._publish(due, now, ros_now)
            due += period_ns
        self._next_due = due

    def _integrate_to(self, t: int) -> None:
        """Advance the plant to monotonic time ``t`` (ns), each command acting from its own time."""
        t0 = self._t_int
        pending = self.actuator.pending
        if not self._started:
            if not pending or pending[0][0] > t:
                self._t_int = t      # held at the initial state until the first command
                return
            self._started = True     # sim time 0 = the first command
            t0 = pending[0][0]
        for u, dt_ns in self.actuator.segments(t0, t):
            self._integrate(u, dt_ns)
        self._t_int = max(t, t0)

    def _publish(self, due: int, now: int, ros_now: int) -> None:
        if not self._started:
            # nothing before the first command: a controller that took the held samples for a
            # running plant drove into one that did not move yet (its voltage subscription was
            # matched 1.2 s after its samples beside two busy processes), wound up at 12 V and
            # threw the link past 30 rad/s once it started
            return
        self.ticks += 1
        plant = self.plant
        x = plant.x
        t = plant.t
        y1 = self.link_enc.measure(x[0])
        y3 = self.motor_enc.measure(x[2])
        # stamp = when the sample was due (the state it holds), on the node clock
        # (the node clock read once per tick, with `now`: the stamps of a backlog published in one
        # tick are then exactly one period apart, however long the publishing takes)
        stamp_ns = ros_now - (now - due)
        st = self._js.header.stamp
        st.sec, st.nanosec = divmod(stamp_ns, 1_000_000_000)
        self._js_pub.publish(joint_state_msg(st, y1, y3, self.link_vel.update(y1, t),
                                             self.motor_vel.update(y3, t), self._js))
        if self.params['publish_true_state']:
            d = self._true.data
            d[0] = t
            d[1], d[2], d[3], d[4] = x
            d[5] = plant.applied_voltage
            d[6] = plant.disturbance_applied(t)
            self._true_pub.publish(self._true)

    def _fill_diagnostics(self, diag: Diagnostics) -> None:
        if self.commands == 0:
            diag.level, diag.message = diag.WARN, ('waiting for /fjm/motor_voltage; ' +
                                                   ('holding the initial state' if not self._started
                                                    else 'applying 0 V'))
        elif self.actuator.timed_out:
            diag.level, diag.message = diag.WARN, (f'no /fjm/motor_voltage for {self.params["command_timeout"]:g} s; '
                                                   'applying 0 V')
        elif self.plant.overspeed is not None and self.plant.overspeed.tripped:
            diag.level, diag.message = diag.WARN, ('over-speed cut-out: 0 V until the coasting joints are back '
                                                   'under the velocity limits')
        elif self.bad_commands:
            diag.level, diag.message = diag.WARN, 'running; NaN commands were applied as 0 V'
        else:
            diag.level, diag.message = diag.OK, 'running'
        diag.values.update(commands_received=self.commands, bad_commands=self.bad_commands,
                           command_timeouts=self.actuator.timeouts, applied_voltage=self.plant.applied_voltage,
                           samples=self.ticks, missed_samples=self.missed, stalls=self.stalls, sim_time=self.plant.t,
                           max_wakeup_delay=self._max_late * 1e-9,
                           link_angle=self.plant.x[0], disturbance=self.plant.disturbance_applied(self.plant.t),
                           end_stop_impacts=self.plant.end_stops.impacts if self.plant.end_stops else 0,
                           overspeed_trips=self.plant.overspeed.trips if self.plant.overspeed else 0)
        self._max_late = 0


def main(args=None) -> int:
    """Run the sim until SIGINT/SIGTERM; exit 0 when stopped, 2 on a bad parameter."""
    return run_node('sim', SimNode, args)


if __name__ == '__main__':
    sys.exit(main())
