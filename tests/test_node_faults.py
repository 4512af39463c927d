"""Faults: bad or missing input never reaches the motor.

* the controller dies (SIGKILL) -> the sim applies 0 V once the command timeout has passed;
* commands beyond +-u_max or NaN -> the sim applies +-u_max or 0 V;
* commands queued while the sim did not run -> applied from when they were sent, as on the rig;
* /joint_states stops -> a transient fault: 0 V, WARN, and the controller resumes by itself once
  samples flow again, from their measured motion; with ``fault_policy: latch``, or repeated faster
  than ``max_transients`` allows, it latches (ERROR) until ``~/enable`` true;
* a NaN measurement, a jump no joint can make, an angle beyond the URDF limits -> 0 V, latched;
* a reference beyond the soft limits -> clamped, and /diagnostics says so.
"""

from __future__ import annotations

import math
import time

import pytest

pytest.importorskip('rclpy')
pytest_plugins = ('nodeproc',)   # the `procs` fixture: node processes, always reaped

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from fjm_description.ros_common import joint_state_msg  # noqa: E402
from nodeproc import CONFIG, Probe, skip_if_stalled, wait_until_driving  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

FILES = [CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml', CONFIG / 'pid.yaml']
PERIOD = 0.0025
TIMEOUT = 0.05    # the sim's default command_timeout, s


def _stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _sim_clock_offset(js_items, true_items) -> float:
    """``stamp - t`` of the sim: /joint_states stamps and true_state sim times of one sample.

    The sim publishes the two messages of a sample back to back; each true_state is paired
    with the /joint_states received just before it, and the most common offset wins (a
    catch-up burst can mis-pair a few).
    """
    from collections import Counter
    import bisect
    rx = [t for _, t, _ in js_items]
    votes = Counter()
    for _, t, m in true_items:
        i = bisect.bisect_right(rx, t) - 1
        if i >= 0:
            votes[round(_stamp(js_items[i][2]) - m.data[0], 5)] += 1
    return votes.most_common(1)[0][0]


def test_sim_applies_zero_volts_once_the_controller_is_killed(procs):
    sim = procs.start('sim', params_files=FILES[:1], params={'disturbance.value': 50.0})
    ctl = procs.start('synergetic', params_files=FILES, params={'stale_timeout': 0.25})
    with Probe('kill_probe') as probe:
        js = probe.subscribe('/joint_states', JointState)
        true = probe.subscribe('/fjm/sim/true_state', Float64MultiArray)
        state = probe.subscribe('/fjm/controller_state', Float64MultiArray)
        # (this probe's own subscriptions match in their own time: beside two busy processes it had
        # 400 controller states and no true state yet)
        procs.wait_for(lambda: len(state) > 400 and len(true) > 10, 60, 'the controller and the sim to run')
        wait_until_driving(probe, state)
        fields = true.last().layout.dim[0].label.split(',')
        assert fields == ['t', 'x1', 'x2', 'x3', 'x4', 'u_applied', 'd']
        i_u = fields.index('u_applied')
        # the controller moves the link to 0.5 rad and holds it against 50 N*m (d acts while the
        # drive outputs a voltage): the motor gets a clearly non-zero voltage
        probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'],
                                                        points=[JointTrajectoryPoint(positions=[0.5])]))
        ok = probe.wait_for(lambda: abs(true.last().data[i_u]) > 1.0, timeout=5)
        skip_if_stalled(state)
        assert ok
        ctl.kill()
        t_kill, t_kill_wall = time.monotonic(), time.time()
        # the unpowered motor gets no disturbance: the link only sways under gravity, within
        # the URDF limits (before, d = 50 N*m spun it away at hundreds of rad/s)
        assert probe.wait_for(lambda: len(true.since(t_kill + 0.5)) > 600, timeout=30)   # 1.5 s at 400 Hz
        assert sim.alive()
        js_items, true_items, st_items = js.snapshot(), true.snapshot(), state.snapshot()
    i_x1, i_x2, i_d = fields.index('x1'), fields.index('x2'), fields.index('d')
    # 0.5 s after the kill on the sim's own clock, not by when this process received the samples
    # (a held-up probe receives samples of before the kill late; in CI on 22 Dec a sample received
    # 0.5 s after the kill still had a voltage: one of before the kill received late, or the sim
    # still driving, is not known)
    s_kill = t_kill_wall - _sim_clock_offset(js_items, true_items)
    late = [m.data for _, _, m in true_items if m.data[0] > s_kill + 0.5]
    assert late and all(abs(x[i_x1]) < 6.2832 and abs(x[i_x2]) < 30.0 for x in late)
    assert all(x[i_d] == 0.0 and x[i_u] == 0.0 for x in late)
    skip_if_stalled(st_items)
    # when the controller's last tick ran (host clock): the stamp of the sample it used plus
    # the sample's age at the tick (the delivery before it is left out: it can only add)
    cf = st_items[-1][2].layout.dim[0].label.split(',')
    last = st_items[-1][2].data
    last_cmd = last[cf.index('sample_stamp')] + last[cf.index('sample_age')]
    # when each true state held (host clock): sim time + the sim's stamp offset
    offset = _sim_clock_offset(js_items, true_items)
    states = [(m.data[0] + offset, m.data[i_u]) for _, _, m in true_items]
    after = [(t, v) for t, v in states if t > last_cmd]
    zero = [t for t, v in after if v == 0.0]
    assert zero, 'the sim kept a voltage after the controller died'
    assert all(v == 0.0 for t, v in after if t >= zero[0])
    assert any(v != 0.0 for t, v in after if t < zero[0]), 'the last command is held until the timeout'
    delay = zero[0] - last_cmd
    # 0 V from the first sample after command receipt + timeout; receipt came after the tick, and
    # the last state seen is at the latest the last command's: never before the timeout
    assert TIMEOUT <= delay, f'0 V {delay * 1e3:.1f} ms after the last command'
    # but the killed controller's last states can be lost on the way: a reliable writer that dies
    # resends nothing (the likely reading of a run beside a busy process where 0 V came 195 ms after
    # the last state seen). The sim's last change of voltage comes no earlier than the last command,
    # so that change less two periods is at most 5 ms before it: the later of the two times bounds
    # how long the voltage held (a sample holding the previous command marks no change: only earlier)
    changes = [t for (_, v0), (t, v1) in zip(states, states[1:]) if v1 != v0 and v1 != 0.0 and t < zero[0]]
    last_seen = max(last_cmd, changes[-1] - 2 * PERIOD) if changes else last_cmd
    held = zero[0] - last_seen
    assert held <= TIMEOUT + PERIOD + 0.01, (f'0 V {held * 1e3:.1f} ms after the last command '
                                             f'({delay * 1e3:.1f} ms after the last controller state seen)')


def test_sim_clamps_commands_and_applies_zero_for_nan(procs):
    procs.start('sim', params_files=FILES[:1])
    with Probe('clamp_probe') as probe:
        true = probe.subscribe('/fjm/sim/true_state', Float64MultiArray)
        pub = probe.publisher('/fjm/motor_voltage', Float64)
        procs.wait_for(lambda: pub.get_subscription_count() > 0, 60, 'the sim to subscribe')
        command = Float64(data=0.0)
        probe.timer(0.01, lambda: pub.publish(command))    # a 100 Hz "controller"
        # the sim publishes from the first command it receives on
        procs.wait_for(lambda: len(true) > 10, 60, 'the sim to run')
        for cmd, expect in ((100.0, 12.0), (-100.0, -12.0), (float('nan'), 0.0), (3.5, 3.5)):
            command.data = cmd
            ok = probe.wait_for(lambda: true.last().data[5] == expect, timeout=2)
            assert ok, f'command {cmd} V: the sim applies {true.last().data[5]} V, expected {expect} V'


def _applied_against_sent(js, true, sent, t_from):
    """Share of the sim's samples from ``t_from`` (system time, s) whose applied voltage is not the command sent last.

    ``sent`` holds (system time of the publish, V). A sample's instant on that clock is its sim
    time plus the sim's stamp offset. Samples within 1 ms of a change of command (the stamps' and
    the sends' jitter), and those more than 40 ms after the last command (the test's own hiccup,
    which the sim's 50 ms command timeout ends in 0 V), are not judged.
    """
    import bisect
    offset = _sim_clock_offset(js.snapshot(), true.snapshot())
    times = [t for t, _ in sent]
    judged = wrong = 0
    for _, _, m in true.snapshot():
        w = m.data[0] + offset
        i = bisect.bisect_right(times, w) - 1
        if w < t_from or i < 1 or i + 1 >= len(times) or w - times[i] > 0.04:
            continue
        if sent[i][1] != sent[i - 1][1] and w - times[i] < 0.001 or \
                sent[i + 1][1] != sent[i][1] and times[i + 1] - w < 0.001:
            continue
        judged += 1
        wrong += m.data[5] != sent[i][1]
    return wrong / max(judged, 1), judged


@pytest.mark.parametrize('command_time, worst', [('sent', 0.03), ('received', None)])
def test_commands_sent_while_the_sim_did_not_run_act_from_when_they_were_sent(procs, command_time, worst):
    """A sim descheduled for 12 ms of every 30 (beside other real-time work) drives the motor as a rig would.

    On the rig the MCU takes each command when it arrives. The sim takes the ones queued while it
    did not run from their DDS send time, and a tick that wakes late leaves the catch-up to the
    next one, by when they have come in (0-0.2 % of the samples judged wrong in 5 runs here).
    Timed from their receipt (``command_time: received``, as before 20 Dec) the motor ran each
    gap on the command before it: 11-22 % wrong, and the closed loop ran away (the motor past
    30 rad/s) in 2 of 3 runs under this stop pattern.
    """
    import signal
    sim = procs.start('sim', params_files=FILES[:1], params={'command_time': command_time})
    with Probe('sent_probe') as probe:
        js = probe.subscribe('/joint_states', JointState)
        true = probe.subscribe('/fjm/sim/true_state', Float64MultiArray)
        pub = probe.publisher('/fjm/motor_voltage', Float64)
        procs.wait_for(lambda: pub.get_subscription_count() > 0, 60, 'the sim to subscribe')
        sent = []
        command = Float64()

        def send():    # a 400 Hz "controller": +-1 V, a square wave of 40 ms
            command.data = 1.0 if (len(sent) // 8) % 2 == 0 else -1.0
            sent.append((time.time(), command.data))
            pub.publish(command)
        probe.timer(PERIOD, send)
        procs.wait_for(lambda: len(true) > 40, 60, 'the sim to run')
        t_from = time.time()
        # this "controller" shares the test's process: beside busy processes its sends can lag, and a
        # sample over 40 ms after a send is not judged (147 of 200 once): stop the sim longer then
        for _ in range(3):
            try:
                for _ in range(40):
                    sim.signal_group(signal.SIGSTOP)
                    time.sleep(0.012)
                    sim.signal_group(signal.SIGCONT)
                    time.sleep(0.018)
            finally:
                sim.signal_group(signal.SIGCONT)
            t_end = time.time()
            assert probe.wait_for(lambda: true.last().data[0] + _sim_clock_offset(js.snapshot(), true.snapshot())
                                  > t_end, timeout=10)
            share, judged = _applied_against_sent(js, true, [c for c in sent if c[0] <= t_end], t_from)
            if judged > 200:
                break
        assert judged > 200, f'{judged} samples judged'
        if worst is not None:
            assert share < worst, f'{share:.1%} of {judged} samples got another voltage than the one sent last'
        else:       # the receipt's time: the gaps ran on the old command
            assert share > 0.05, f'{share:.1%} of {judged} samples wrong: the stops did not bite'


class FakeEncoders:
    """The probe publishes /joint_states at 400 Hz with angles the test sets (no plant moves)."""

    def __init__(self, probe: Probe):
        self.link = 0.0
        self.motor = 0.0
        self.velocity = 0.0         # rad/s of both angles while running
        self.names = ('link_joint', 'motor_joint')
        self.running = True
        self.published: list[float] = []     # monotonic receipt-side times of the samples sent
        self.stamps: list[float] = []        # their header stamps, ROS time s (the controller's clock)
        self._pub = probe.publisher('/joint_states', JointState)
        self._clock = probe.node.get_clock()
        self._msg = None
        self.timer = probe.timer(PERIOD, self._tick)

    def _tick(self) -> None:
        now = time.monotonic()
        dt, self._t_last = now - getattr(self, '_t_last', now), now
        if not self.running:
            return
        # the angles move at `velocity` over wall time, late timer ticks or not
        self.link += self.velocity * dt
        self.motor += self.velocity * dt
        stamp = self._clock.now()
        self._msg = joint_state_msg(stamp.to_msg(), self.link, self.motor, 0.0, 0.0, self._msg)
        self._msg.name = list(self.names)
        self._pub.publish(self._msg)
        self.published.append(time.monotonic())
        self.stamps.append(stamp.nanoseconds * 1e-9)


def _start_controller(procs, probe, stale_timeout, **params):
    procs.start('synergetic', params_files=FILES, params={'stale_timeout': stale_timeout, **params})
    enc = FakeEncoders(probe)
    u = probe.subscribe('/fjm/motor_voltage', Float64)
    state = probe.subscribe('/fjm/controller_state', Float64MultiArray)
    diag = probe.subscribe('/diagnostics', DiagnosticArray)
    procs.wait_for(lambda: len(u) > 50 and probe.count_subscribers('/fjm/reference') > 0, 60,
                   'the controller to answer the probe')
    if params.get('fault_policy') == 'latch':
        # the fake encoders share this process: beside a busy process they lagged past
        # stale_timeout at start-up once (251 ms), which under this policy latches until
        # ~/enable true, as a user of it would then send
        for attempt in range(3):
            try:
                wait_until_driving(probe, state, timeout=20.0)
                break
            except AssertionError:
                if attempt == 2:
                    raise
                probe.call(SetBool, '/synergetic/enable', SetBool.Request(data=True))
    else:
        wait_until_driving(probe, state)
    # a setpoint away from the (frozen) measured angle: the law pushes a clearly non-zero voltage
    pt = JointTrajectoryPoint(positions=[0.3])
    probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'], points=[pt]))
    ok = probe.wait_for(lambda: abs(u.last().data) > 1.0, timeout=5)
    skip_if_stalled(state)
    assert ok, 'no voltage before the fault'
    return enc, u, state, diag


def _controller_status(diag, since):
    out = []
    for _, t, m in diag.snapshot():
        if t >= since:
            out += [s for s in m.status if s.name == 'synergetic']
    return out


def _values(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


def _field(state, name):
    return state.last().data[state.last().layout.dim[0].label.split(',').index(name)]


def _stop_samples(probe, enc, diag, state, u, stale):
    """Stop the encoders; check 0 V from stale_timeout after the last sample (plus the controller's
    own stalls, which do not count against the publisher). Returns (t_stop, the status in force)."""
    t_ready = time.monotonic()
    assert probe.wait_for(lambda: _controller_status(diag, t_ready), timeout=3), 'no /diagnostics'
    before = _values(_controller_status(diag, t_ready)[-1])
    enc.running = False
    t_stop = time.monotonic()
    skip_if_stalled(item for item in state.snapshot() if item[1] < t_stop + stale)
    # the first report of this outage, by its content (a report sent before it may arrive late)
    assert probe.wait_for(lambda: any('stale' in s.message for s in _controller_status(diag, t_stop)), timeout=3)
    status = [s for s in _controller_status(diag, t_stop) if 'stale' in s.message][0]
    assert int(_values(status)['stale_events']) >= int(before['stale_events']) + 1
    last_sample, last_stamp = enc.published[-1], enc.stamps[-1]   # (a tick may have been under way at t_stop)
    volts = [(t, m.data) for _, t, m in u.snapshot() if t > t_stop]
    first_zero = next(t for t, v in volts if v == 0.0)
    # 0 V once stale_timeout has passed without a sample: not before (delays only add) ...
    assert first_zero - last_sample >= stale
    # ... and within a couple of ticks after, on the controller's clock: a tick's time is the stamp
    # of the sample it used plus that sample's age (this process, which also runs the encoders,
    # receives the ticks late beside busy processes: the first 0 V 426 ms after the last sample,
    # received here, with no stall in the controller's ticks). The controller's own stalls do not
    # count against the publisher (its tick periods show them).
    assert probe.wait_for(lambda: any(s['enabled'] == 0.0 for _, s in _ticks_since(state, last_stamp)), timeout=3)
    ticks = _ticks_since(state, last_stamp)
    tau_off = next(tau for tau, s in ticks if s['enabled'] == 0.0)
    assert tau_off >= stale
    slept = sum(s['period'] - PERIOD for tau, s in ticks if tau <= tau_off and s['period'] > 2 * PERIOD)
    assert tau_off <= stale + slept + 2 * PERIOD + 0.02, (tau_off, slept)
    assert all(v == 0.0 for t, v in volts if t >= first_zero)
    assert _field(state, 'fault') == 1.0 and _field(state, 'enabled') == 0.0
    return t_stop, status, before


def _ticks_since(state, since):
    """``(tau, fields)`` of the controller's ticks after ROS time ``since`` (s), tau on its clock."""
    f = state.last().layout.dim[0].label.split(',')
    out = []
    for _, _, m in state.snapshot():
        s = dict(zip(f, m.data))
        tau = s['sample_stamp'] + s['sample_age'] - since
        if s['sample_stamp'] > 0 and tau > 0:
            out.append((tau, s))
    return out


def test_a_stale_stream_is_a_transient_fault_that_recovers_from_the_measured_motion(procs):
    # (a stale timeout longer than this process's own scheduling hiccups on a loaded machine: the
    # fake encoders run in the test process)
    stale, recovery = 0.25, 0.1
    with Probe('stale_probe') as probe:
        enc, u, state, diag = _start_controller(procs, probe, stale, recovery_time=recovery)
        t_stop, status, before = _stop_samples(probe, enc, diag, state, u, stale)
        assert status.level == DiagnosticStatus.WARN and 'resuming' in status.message
        # samples come back, the link moving at 0.8 rad/s (as a link swinging while the drive was off)
        enc.velocity = 0.8
        enc.running = True
        t_back = time.monotonic()
        assert probe.wait_for(lambda: _field(state, 'enabled') == 1.0, timeout=5), 'no automatic recovery'
        t_up = time.monotonic()
        # not before recovery_time of fresh samples (the probe's first sample came after t_back)
        assert t_up - t_back >= recovery
        # the estimator starts from the measured motion, not at rest
        probe.wait_for(lambda: len(state.since(t_up)) > 4, timeout=2)
        first = [m for _, t, m in state.since(t_up) if m.data[16] == 1.0][:5]
        i_x2 = state.last().layout.dim[0].label.split(',').index('x2_hat')
        assert first and all(abs(m.data[i_x2] - 0.8) < 0.2 for m in first), [m.data[i_x2] for m in first]
        assert probe.wait_for(lambda: abs(u.last().data) > 1.0, timeout=2), 'no voltage after recovery'
        assert probe.wait_for(lambda: any(int(_values(s)['recoveries']) >= int(before['recoveries']) + 1
                                          for s in _controller_status(diag, t_up)), timeout=3), \
            'the recovery is not counted on /diagnostics'


def test_with_fault_policy_latch_a_stale_stream_waits_for_enable(procs):
    stale = 0.25
    with Probe('latch_probe') as probe:
        enc, u, state, diag = _start_controller(procs, probe, stale, fault_policy='latch')
        t_stop, status, _ = _stop_samples(probe, enc, diag, state, u, stale)
        assert status.level == DiagnosticStatus.ERROR and '~/enable' in status.message
        # samples come back: the fault is latched, the output stays at 0 V ...
        enc.running = True
        t_back = time.monotonic()
        probe.wait_for(lambda: len(enc.published) and enc.published[-1] > t_back + 0.4, timeout=5)
        assert all(m.data == 0.0 for _, t, m in u.snapshot() if t > t_back)
        # ... until ~/enable true (with a fresh sample there: the probe's own timer may run late)
        assert probe.wait_for(lambda: probe.call(SetBool, '/synergetic/enable', SetBool.Request(data=True)).success,
                              timeout=10), 'not enabled'
        t_en = time.monotonic()
        assert probe.wait_for(lambda: abs(u.last().data) > 1.0, timeout=2), 'not running after ~/enable'
        assert any(abs(m.data) > 1.0 for _, t, m in u.snapshot() if t > t_en)


def test_transients_faster_than_allowed_latch(procs):
    """max_transients 2 in 60 s: the outages recover until the third, which latches (a loaded
    machine may add transients of its own: then it latches sooner, never later)."""
    with Probe('repeat_probe') as probe:
        enc, u, state, diag = _start_controller(procs, probe, 0.25, max_transients=2, transient_window=60.0)
        outages = 0
        while _field(state, 'fault') != 8.0 and outages < 3:
            enc.running = False
            outages += 1
            assert probe.wait_for(lambda: _field(state, 'fault') != 0.0, timeout=5)
            enc.running = True
            probe.wait_for(lambda: _field(state, 'enabled') == 1.0 or _field(state, 'fault') == 8.0, timeout=5)
        t3 = time.monotonic()
        assert _field(state, 'fault') == 8.0, f'not latched after {outages} outages'
        probe.wait_for(lambda: enc.published[-1] > t3 + 0.5, timeout=5)
        assert _field(state, 'enabled') == 0.0 and u.last().data == 0.0
        assert probe.wait_for(lambda: any(s.level == DiagnosticStatus.ERROR and 'repeated_transients' in s.message
                                          for s in _controller_status(diag, t3 - 1.0)), timeout=3)
        counts = _values([s for s in _controller_status(diag, t3 - 1.0) if 'repeated' in s.message][-1])
        assert int(counts['transients']) == 3 and int(counts['recoveries']) == 2


def _latches(probe, state, diag, u, since, code, word):
    assert probe.wait_for(lambda: _field(state, 'fault') == code, timeout=3), _field(state, 'fault')
    t_f = time.monotonic()
    probe.wait_for(lambda: len(u.since(t_f)) > 100, timeout=5)
    assert all(m.data == 0.0 for _, t, m in u.snapshot() if t > t_f + 0.01)
    assert _field(state, 'fault') == code and _field(state, 'enabled') == 0.0
    assert probe.wait_for(lambda: any(word in s.message and s.level == DiagnosticStatus.ERROR
                                      for s in _controller_status(diag, since)), timeout=3)


def test_nan_measurement_gives_zero_volts(procs):
    with Probe('nan_probe') as probe:
        enc, u, state, diag = _start_controller(procs, probe, 0.25)
        enc.link = math.nan
        t_nan = time.monotonic()
        probe.wait_for(lambda: _field(state, 'fault') != 0.0, timeout=3)
        enc.link = 0.0            # valid again: the fault stays latched
        _latches(probe, state, diag, u, t_nan, 2.0, 'nan_measurement')


def test_a_jump_no_joint_can_make_latches(procs):
    with Probe('jump_probe') as probe:
        enc, u, state, diag = _start_controller(procs, probe, 0.25)
        t_j = time.monotonic()
        # 20 rad in one sample: more than twice the URDF's 30 rad/s allow even over a 0.25 s gap
        # (the stale timeout here; a gap as long as that is a new stream)
        enc.link += 20.0
        _latches(probe, state, diag, u, t_j, 9.0, 'implausible_measurement')


def test_an_angle_beyond_the_urdf_limits_latches_a_limit_fault(procs):
    with Probe('limit_probe') as probe:
        enc, u, state, diag = _start_controller(procs, probe, 0.25)
        i_x1 = state.last().layout.dim[0].label.split(',').index('x1_hat')
        for attempt in range(3):
            assert probe.wait_for(lambda: _controller_status(diag, 0.0), timeout=3), 'no /diagnostics'
            before = int(_values(_controller_status(diag, 0.0)[-1])['predicted_ticks'])
            t_l = time.monotonic()
            enc.velocity = 10.0       # the link runs away at 10 rad/s (the fake encoders ignore the volts)
            _latches(probe, state, diag, u, t_l, 7.0, 'limit')
            driving = [m.data[i_x1] for _, t, m in state.since(t_l) if m.data[16] == 1.0]
            status = [s for s in _controller_status(diag, t_l) if 'limit' in s.message][-1]
            predicted = int(_values(status)['predicted_ticks']) - before
            if (driving and max(driving) > 5.9) or predicted < 20 or attempt == 2:
                break
            # The speed limit tripped first, on the estimate: beside a busy process this test
            # process, which runs the fake encoders, left the controller without samples for tens
            # of ticks (72 predicted ticks, 36 rad/s estimated of a motor the fakes move at 10), and
            # the observer predicts with the 12 V the law puts on a link that ignores them. Again,
            # from 0 rad: the position limit is what this test is about.
            enc.velocity, enc.link, enc.motor = 0.0, 0.0, 0.0
            t_r = time.monotonic()    # (enabled on a sample of before, it trips again at once)
            probe.wait_for(lambda: enc.published[-1] > t_r + 0.2, timeout=5)
            assert probe.wait_for(lambda: probe.call(SetBool, '/synergetic/enable',
                                                     SetBool.Request(data=True)).success, timeout=10), 'not enabled'
            assert probe.wait_for(lambda: _field(state, 'enabled') == 1.0, timeout=5)
        # tripped past the soft limit (5.9 rad) plus the margin (0.2 rad), well short of the stops
        assert driving and 5.9 < max(driving) <= 6.1 + 10.0 * 0.01, (attempt, predicted, status.message)


def test_wrong_joint_names_are_counted_and_the_loop_resumes_with_the_right_ones(procs):
    with Probe('names_probe') as probe:
        enc, u, state, diag = _start_controller(procs, probe, 0.05)
        t_w = time.monotonic()
        enc.names = ('shoulder', 'elbow')      # another robot's /joint_states on the same graph
        assert probe.wait_for(lambda: _field(state, 'fault') == 1.0, timeout=3), 'no stale fault'
        # 0 V from the tick that saw the stream stale on (by content: a starved controller sees it
        # later than stale_timeout after the switch; +50 ms for its last command still in flight)
        i_fault = state.last().layout.dim[0].label.split(',').index('fault')
        t_fault = next(t for _, t, m in state.since(t_w) if m.data[i_fault] == 1.0)
        probe.wait_for(lambda: len(u.since(t_fault + 0.05)) > 100, timeout=5)
        after = [m.data for _, t, m in u.since(t_fault + 0.05)]
        assert len(after) > 100 and all(v == 0.0 for v in after)
        assert probe.wait_for(lambda: any(int(_values(s).get('bad_samples', 0)) > 0
                                          for s in _controller_status(diag, t_w)), timeout=3)
        enc.names = ('motor_joint', 'link_joint')  # the right joints, in another order
        enc.link, enc.motor = 0.2, 0.21
        assert probe.wait_for(lambda: _field(state, 'enabled') == 1.0, timeout=5), 'no recovery'
        assert probe.wait_for(lambda: abs(_field(state, 'x1_hat') - 0.21) < 0.01, timeout=2), \
            'the angles are not found by name'
