"""``setpoint``: publishes the link-angle reference on ``/fjm/reference`` (rclpy).

Profiles (parameter ``profile``), all from :mod:`fjm_controller.trajectories`:

``paper-step``    the paper's case 1: raw steps 0 -> pi/2 at 0 s, -> -pi/2 at 5 s
``paper-cosine``  the paper's case 2: x_sp = cos t
``smooth-steps``  the case 1 steps as rest-to-rest septic moves of ``move_duration`` s
``constant``      x_sp = ``value`` (rad)
``yaml``          the file ``profile_file``: a scenario file of fjm_controller.experiment
                  (its ``trajectory:``), a trajectory spec ``{kind: ..., ...}``
                  (:func:`fjm_controller.trajectories.trajectory_from_spec`), or the short forms
                  ``{profile: steps, steps: [[t, value], ...]}`` and
                  ``{points: [{t: 0, position: 0, velocity: 0, acceleration: 0}, ...]}``

Modes (parameter ``mode``):

``stream``      one-point ``JointTrajectory`` messages at ``rate`` Hz: positions, velocities and
                accelerations of the profile at the time of the message (t = 0 at the first
                message, sent ``start_delay`` s after start, and with ``wait_for_subscriber``
                once ``min_subscribers`` subscriptions have matched the publisher, for
                ``match_settle`` s). After a profile's end its last value is held.
``trajectory``  for a list of points: one multi-point ``JointTrajectory`` (time_from_start of
                each point, header stamp = when it is sent), sent once ``min_subscribers``
                subscriptions have matched the publisher, for ``match_settle`` s (whatever
                ``wait_for_subscriber`` says).
``auto``        (default) trajectory for a list of points, stream otherwise.

joint_names is ``[link_joint]``; angles in rad, times in s.

QoS: reliable, transient local, keep-last 1000 (:data:`fjm_description.ros_common.REFERENCE_QOS`).
A subscriber that asks for transient local (the recorder, ``ros2 bag record``) receives the
profile from its first message even when its side of the match comes after the start; a volatile
one (the controller) receives what is sent after its match.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import yaml

from fjm_description.config import ConfigError, Range
from fjm_description.ros_common import (LINK_JOINT, REFERENCE_QOS, Diagnostics, ParamSpec,
                                        attach_parameter_validation, declare_parameters, run_node, unknown_overrides)
from fjm_controller.trajectories import (Constant, PointTrajectory, SmoothStepSequence, paper_case1,
                                         paper_case2, trajectory_from_spec)

from builtin_interfaces.msg import Duration
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

PROFILES = ('paper-step', 'paper-cosine', 'smooth-steps', 'constant', 'yaml')
MODES = ('auto', 'stream', 'trajectory')

SETPOINT_PARAMETERS = {
    'profile': ParamSpec('paper-step', Range(choices=PROFILES), 'reference profile', read_only=True),
    'profile_file': ParamSpec('', None, 'YAML profile for profile = yaml', read_only=True),
    'value': ParamSpec(0.0, Range(-1000.0, 1000.0), 'x_sp of profile = constant, rad'),
    'move_duration': ParamSpec(0.5, Range(0.0, 60.0, low_open=True),
                               'duration of each move of smooth-steps, s', read_only=True),
    'mode': ParamSpec('auto', Range(choices=MODES), 'stream samples or send a trajectory', read_only=True),
    'rate': ParamSpec(100.0, Range(0.1, 1000.0), 'stream rate, Hz', read_only=True),
    'start_delay': ParamSpec(0.0, Range(0.0, 3600.0), 'wait this long before the first message, s',
                             read_only=True),
    'wait_for_subscriber': ParamSpec(True, None, 'start the profile (t = 0) only once /fjm/reference has a '
                                     'subscriber, so its beginning is not lost', read_only=True),
    'min_subscribers': ParamSpec(1, Range(1, 64), 'with wait_for_subscriber: start only once this many '
                                 'subscriptions have matched the publisher (e.g. controller and recorder)',
                                 read_only=True),
    'match_settle': ParamSpec(0.25, Range(0.0, 10.0), 'and once they have stayed matched this long, s (the '
                              "readers' side of the match comes a little after the publisher's)", read_only=True),
    'executor': ParamSpec('events', Range(choices=('events', 'single')), 'rclpy executor', read_only=True),
}

_SHORT_KINDS = ('steps', 'smooth-steps', 'cosine', 'constant', 'rest-to-rest', 'points',
                'paper-case1', 'paper-case2')


def load_profile(path: str | Path):
    """The trajectory of a YAML profile file (see the module docstring); ValueError naming the key."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f'{path}: cannot read: {exc}') from None
    if not isinstance(doc, dict):
        raise ValueError(f'{path}: expected a mapping (trajectory:, kind:, profile: or points:)')
    if 'trajectory' in doc:
        spec = doc['trajectory']
    elif 'kind' in doc:
        spec = doc
    elif 'profile' in doc:
        spec = {('kind' if k == 'profile' else k): v for k, v in doc.items()}
        if spec['kind'] not in _SHORT_KINDS:
            raise ValueError(f'{path}: profile = {spec["kind"]!r} is not one of {", ".join(_SHORT_KINDS)}')
    elif 'points' in doc:
        spec = {'kind': 'points', **doc}
    else:
        raise ValueError(f'{path}: no trajectory:, kind:, profile: or points: key')
    try:
        return trajectory_from_spec(spec)
    except ValueError as exc:
        raise ValueError(f'{path}: {exc}') from None


def make_profile(params: dict):
    """The trajectory object of the ``profile`` parameters."""
    name = params['profile']
    if name == 'paper-step':
        return paper_case1()
    if name == 'paper-cosine':
        return paper_case2()
    if name == 'smooth-steps':
        steps = paper_case1().steps
        return SmoothStepSequence(steps, params['move_duration'])
    if name == 'constant':
        return Constant(params['value'])
    if not params['profile_file']:
        raise ConfigError('profile = yaml needs profile_file (a YAML file)')
    try:
        return load_profile(params['profile_file'])
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _duration(t: float) -> Duration:
    sec = math.floor(t)
    return Duration(sec=int(sec), nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)


def trajectory_message(traj: PointTrajectory) -> JointTrajectory:
    """One multi-point ``JointTrajectory`` of a :class:`PointTrajectory` (stamp left to the sender)."""
    msg = JointTrajectory(joint_names=[LINK_JOINT])
    for i, t in enumerate(traj.times):
        pt = JointTrajectoryPoint(positions=[traj.positions[i]], time_from_start=_duration(t))
        if traj.velocities is not None:
            pt.velocities = [traj.velocities[i]]
        if traj.accelerations is not None:
            pt.accelerations = [traj.accelerations[i]]
        msg.points.append(pt)
    return msg


class SetpointNode(Node):
    """Streams a profile or sends a trajectory; see the module docstring."""

    def __init__(self):
        super().__init__('setpoint')
        self.params = declare_parameters(self, tuple(SETPOINT_PARAMETERS), specs=SETPOINT_PARAMETERS)
        for name in unknown_overrides(self):
            self.get_logger().warn(f'ignoring parameter {name!r}: the setpoint node has no such parameter')
        self.profile = make_profile(self.params)
        mode = self.params['mode']
        points = isinstance(self.profile, PointTrajectory)
        if mode == 'trajectory' and not points:
            raise ConfigError(f'mode = trajectory needs a list of points (profile_file with points:); '
                              f'profile {self.params["profile"]!r} is streamed (mode = stream or auto)')
        self.mode = 'trajectory' if points and mode != 'stream' else 'stream'
        attach_parameter_validation(self, SETPOINT_PARAMETERS, on_change=self._on_change)
        self.sent = 0
        self._t0 = None             # monotonic ns of the first message: t = 0 of the profile
        self._matched_since = None  # monotonic ns since min_subscribers have been matched
        self._start_ns = time.monotonic_ns() + int(self.params['start_delay'] * 1e9)
        self._pub = self.create_publisher(JointTrajectory, '/fjm/reference', REFERENCE_QOS)
        self._msg = JointTrajectory(joint_names=[LINK_JOINT])
        self._msg.points = [JointTrajectoryPoint(positions=[0.0], velocities=[0.0], accelerations=[0.0])]
        self.diagnostics = Diagnostics(self, hardware_id='setpoint', update=self._fill_diagnostics)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        period = 1.0 / self.params['rate'] if self.mode == 'stream' else 0.05
        self._timer = self.create_timer(period, self._tick, clock=steady)
        self.get_logger().info(f'{self.params["profile"]} profile, {self.mode} mode')

    def _on_change(self, params) -> None:
        for p in params:
            self.params[p.name] = p.value
        if self.params['profile'] == 'constant' and isinstance(self.profile, Constant):
            self.profile = Constant(self.params['value'])

    def _tick(self) -> None:
        now = time.monotonic_ns()
        if now < self._start_ns:
            return
        if self.mode == 'trajectory':
            if self.sent or not self._subscribers_ready(now):
                return
            msg = trajectory_message(self.profile)
            msg.header.stamp = self.get_clock().now().to_msg()
            self._pub.publish(msg)
            self._t0 = now
            self.sent = 1
            self._timer.cancel()
            return
        if self._t0 is None:
            if self.params['wait_for_subscriber'] and not self._subscribers_ready(now):
                return
            self._t0 = now
            self._t0_ros = self.get_clock().now().nanoseconds
        s = self.profile.sample((now - self._t0) * 1e-9)
        pt = self._msg.points[0]
        pt.positions[0] = s.position
        pt.velocities[0] = s.velocity
        pt.accelerations[0] = s.acceleration
        # stamp = the instant the sample belongs to, on the node clock (start + profile time)
        st = self._msg.header.stamp
        st.sec, st.nanosec = divmod(self._t0_ros + (now - self._t0), 1_000_000_000)
        self._pub.publish(self._msg)
        self.sent += 1

    def _matched(self) -> int:
        # subscriptions matched with this publisher, not the graph's count: a subscriber the graph
        # shows but DDS has not matched yet would miss the profile's first messages
        return self._pub.get_subscription_count()

    def _subscribers_ready(self, now: int) -> bool:
        """``min_subscribers`` matched for ``match_settle`` s up to ``now`` (monotonic ns).

        The publisher counts a reader as matched before that reader has matched it back, and a
        volatile reader drops what comes before: the second of two probes missed the first
        message, 10 ms ahead of its own match, and in a CI run on a loaded machine the first
        110 ms after 0.25 s of settling (tests/test_node_setpoint.py). The settle covers the
        usual case for volatile readers; transient-local ones get the history anyway.
        """
        if self._matched() < self.params['min_subscribers']:
            self._matched_since = None
            return False
        if self._matched_since is None:
            self._matched_since = now
        return now - self._matched_since >= self.params['match_settle'] * 1e9

    def _fill_diagnostics(self, diag: Diagnostics) -> None:
        t = (time.monotonic_ns() - self._t0) * 1e-9 if self._t0 is not None else 0.0
        if self._t0 is None:
            diag.level, diag.message = diag.OK, 'waiting for start_delay / subscribers'
        else:
            diag.level, diag.message = diag.OK, ('trajectory sent' if self.mode == 'trajectory' else 'streaming')
        diag.values.update(profile=self.params['profile'], mode=self.mode, messages=self.sent, t=t,
                           matched_subscribers=self._matched(), min_subscribers=self.params['min_subscribers'])


def main(args=None) -> int:
    """Run the setpoint node until SIGINT/SIGTERM; exit 0 when stopped, 2 on a bad parameter or profile."""
    return run_node('setpoint', SetpointNode, args)


if __name__ == '__main__':
    sys.exit(main())
