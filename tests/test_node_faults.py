"""Faults: bad or missing input never reaches the motor.

* the controller dies (SIGKILL) -> the sim applies 0 V once the command timeout has passed;
* commands beyond +-u_max or NaN -> the sim applies +-u_max or 0 V;
* /joint_states stops -> the controller outputs 0 V, reports ERROR, and stays at 0 V until
  ``~/enable`` true;
* a NaN measurement -> 0 V, latched.
"""

from __future__ import annotations

import math
import time

import pytest

pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from fjm_description.ros_common import joint_state_msg  # noqa: E402
from nodeproc import CONFIG, Probe, procs  # noqa: E402,F401
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

FILES = [CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml', CONFIG / 'pid.yaml']
PERIOD = 0.0025
TIMEOUT = 0.05    # the sim's default command_timeout, s


def test_sim_applies_zero_volts_once_the_controller_is_killed(procs):
    sim = procs.start('sim', params_files=FILES[:1], params={'disturbance.value': 50.0})
    ctl = procs.start('synergetic', params_files=FILES, params={'stale_timeout': 0.25})
    with Probe('kill_probe') as probe:
        true = probe.subscribe('/fjm/sim/true_state', Float64MultiArray)
        u = probe.subscribe('/fjm/motor_voltage', Float64)
        procs.wait_for(lambda: len(u) > 400, 30, 'the controller to run')
        fields = true.last().layout.dim[0].label.split(',')
        assert fields == ['t', 'x1', 'x2', 'x3', 'x4', 'u_applied', 'd']
        i_u = fields.index('u_applied')
        # the controller holds the link against 50 N*m: the motor gets a clearly non-zero voltage
        assert probe.wait_for(lambda: abs(true.last().data[i_u]) > 1.0, timeout=5)
        ctl.kill()
        time.sleep(0.5)
        assert sim.alive()
        last_cmd = u.snapshot()[-1][1]              # receipt of the controller's last voltage
        after = [(t, m.data[i_u]) for _, t, m in true.snapshot() if t > last_cmd]
    zero = [t for t, v in after if v == 0.0]
    assert zero, 'the sim kept a voltage after the controller died'
    assert all(v == 0.0 for t, v in after if t >= zero[0])
    assert any(v != 0.0 for t, v in after if t < zero[0]), 'the last command was held until the timeout'
    delay = zero[0] - last_cmd
    # receipt times (probe) of the last command and of the first 0 V sample: 0 V comes with the
    # first sample after command receipt + timeout; the slack covers delivery on a loaded machine
    assert TIMEOUT - 0.005 <= delay <= TIMEOUT + PERIOD + 0.015, f'0 V {delay * 1e3:.1f} ms after the last command'


def test_sim_clamps_commands_and_applies_zero_for_nan(procs):
    procs.start('sim', params_files=FILES[:1])
    with Probe('clamp_probe') as probe:
        true = probe.subscribe('/fjm/sim/true_state', Float64MultiArray)
        procs.wait_for(lambda: len(true) > 10 and probe.count_subscribers('/fjm/motor_voltage') > 0, 30,
                       'the sim to run')
        seen = {}
        for cmd, expect in ((100.0, 12.0), (-100.0, -12.0), (float('nan'), 0.0), (3.5, 3.5)):
            probe.publish('/fjm/motor_voltage', Float64(data=cmd))
            ok = probe.wait_for(lambda: true.last().data[5] == expect, timeout=2)
            seen[cmd] = true.last().data[5]
            assert ok, f'command {cmd} V: the sim applies {seen[cmd]} V, expected {expect} V'


class FakeEncoders:
    """The probe publishes /joint_states at 400 Hz with angles the test sets (no plant moves)."""

    def __init__(self, probe: Probe):
        self.link = 0.0
        self.motor = 0.0
        self.running = True
        self.published: list[float] = []     # monotonic receipt-side times of the samples sent
        self._pub = probe.publisher('/joint_states', JointState)
        self._clock = probe.node.get_clock()
        self._msg = None
        self.timer = probe.timer(PERIOD, self._tick)

    def _tick(self) -> None:
        if not self.running:
            return
        self._msg = joint_state_msg(self._clock.now().to_msg(), self.link, self.motor, 0.0, 0.0, self._msg)
        self._pub.publish(self._msg)
        self.published.append(time.monotonic())


def _start_controller(procs, probe, stale_timeout):
    procs.start('synergetic', params_files=FILES, params={'stale_timeout': stale_timeout})
    enc = FakeEncoders(probe)
    u = probe.subscribe('/fjm/motor_voltage', Float64)
    state = probe.subscribe('/fjm/controller_state', Float64MultiArray)
    diag = probe.subscribe('/diagnostics', DiagnosticArray)
    procs.wait_for(lambda: len(u) > 50 and probe.count_subscribers('/fjm/reference') > 0, 30,
                   'the controller to answer the probe')
    # a setpoint away from the (frozen) measured angle: the law pushes a clearly non-zero voltage
    pt = JointTrajectoryPoint(positions=[0.3])
    probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'], points=[pt]))
    assert probe.wait_for(lambda: abs(u.last().data) > 1.0, timeout=5), 'no voltage before the fault'
    return enc, u, state, diag


def _controller_status(diag, since):
    out = []
    for _, t, m in diag.snapshot():
        if t >= since:
            out += [s for s in m.status if s.name == 'synergetic']
    return out


def test_controller_outputs_zero_and_reports_error_when_joint_states_stop(procs):
    stale = 0.05
    with Probe('stale_probe') as probe:
        enc, u, state, diag = _start_controller(procs, probe, stale)
        enc.running = False
        t_stop = time.monotonic()
        last_sample = enc.published[-1]
        assert probe.wait_for(lambda: any(s.level == DiagnosticStatus.ERROR
                                          for s in _controller_status(diag, t_stop)), timeout=3), \
            'no ERROR on /diagnostics'
        err = [s for s in _controller_status(diag, t_stop) if s.level == DiagnosticStatus.ERROR][0]
        assert 'stale' in err.message
        values = {kv.key: kv.value for kv in err.values}
        assert int(values['stale_events']) == 1
        volts = [(t, m.data) for _, t, m in u.snapshot() if t > t_stop]
        first_zero = next(t for t, v in volts if v == 0.0)
        # 0 V once stale_timeout has passed without a sample (plus a tick and delivery)
        assert first_zero - last_sample < stale + 2 * PERIOD + 0.02
        assert all(v == 0.0 for t, v in volts if t >= first_zero)
        f = state.last().layout.dim[0].label.split(',')
        assert state.last().data[f.index('fault')] == 1.0
        assert state.last().data[f.index('enabled')] == 0.0

        # samples come back: the fault is latched, the output stays at 0 V ...
        enc.running = True
        t_back = time.monotonic()
        time.sleep(0.3)
        assert all(m.data == 0.0 for _, t, m in u.snapshot() if t > t_back)
        # ... until ~/enable true
        res = probe.call(SetBool, '/synergetic/enable', SetBool.Request(data=True))
        assert res.success, res.message
        t_en = time.monotonic()
        assert probe.wait_for(lambda: abs(u.last().data) > 1.0, timeout=2), 'not running after ~/enable'
        assert any(abs(m.data) > 1.0 for _, t, m in u.snapshot() if t > t_en)


def test_nan_measurement_gives_zero_volts(procs):
    with Probe('nan_probe') as probe:
        enc, u, state, diag = _start_controller(procs, probe, 0.25)
        enc.link = math.nan
        t_nan = time.monotonic()
        time.sleep(0.2)
        enc.link = 0.0            # valid again: the fault stays latched
        time.sleep(0.3)
        volts = [m.data for _, t, m in u.snapshot() if t > t_nan + 0.05]
        assert volts and all(v == 0.0 for v in volts)
        f = state.last().layout.dim[0].label.split(',')
        assert state.last().data[f.index('fault')] == 2.0
        assert probe.wait_for(lambda: any('nan_measurement' in s.message and s.level == DiagnosticStatus.ERROR
                                          for s in _controller_status(diag, t_nan)), timeout=3)
