"""Swap: the controller closes the loop unchanged when /joint_states comes from another publisher.

This is the seam the hardware bridge uses. In the first test the test itself is the plant: its
probe node integrates fjm_sim.plant.Plant in real time with the latest /fjm/motor_voltage and
publishes encoder JointStates at 400 Hz; no sim node runs. The stream test, about the reference,
runs on the sim node.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

pytest.importorskip('rclpy')
pytest_plugins = ('nodeproc',)   # the `procs` fixture: node processes, always reaped

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from fjm_description.config import load_plant_config  # noqa: E402
from fjm_controller.loop import ControlLoop  # noqa: E402
from fjm_description.ros_common import (LINK_JOINT, TIMED_INPUT_QOS, joint_state_msg,  # noqa: E402
                                        polled_subscription, take_messages)
from fjm_sim.command_clock import CommandTimeline  # noqa: E402
from fjm_sim.encoder import Encoder  # noqa: E402
from fjm_sim.plant import Plant  # noqa: E402
from nodeproc import CONFIG, Probe, skip_if_stalled, ticks_before_fault, wait_until_driving  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402


class ProbePlant:
    """The plant inside the test: RK4 over the measured wall time, encoder JointStates at 400 Hz.

    Its actuator is the sim's (fjm_sim.command_clock.CommandTimeline): a command acts from when it
    was sent, for ``ControlLoop.ACTUATOR_TIMEOUT`` (50 ms) at most, then 0 V; as on the rig, whose
    MCU takes a command in the moment it arrives. Timed from its receipt here, a command reached the
    motor as late as this test process was starved: an actuator delay the rig does not have, most
    likely what left the link 0.057 rad off the setpoint 1.5 s after the move in CI's run of a801b95
    (26 % held ticks, saturation 0.5 s after the move ended).
    """

    #: s: a longer gap of this (starved) process is not integrated: the plant's time runs slower
    MAX_GAP = 0.05

    def __init__(self, probe: Probe, rate: float = 400.0):
        cfg = load_plant_config()
        self.plant = Plant(cfg, substeps=10)
        self.link = Encoder.from_config(cfg.link_encoder)
        self.motor = Encoder.from_config(cfg.motor_encoder)
        self.actuator = CommandTimeline(int(ControlLoop.ACTUATOR_TIMEOUT * 1e9))
        self.voltages = 0
        self.lock = threading.Lock()
        self.history: list[tuple[float, float]] = []     # (monotonic s, true link angle rad)
        self._pub = probe.publisher('/joint_states', JointState)
        # taken by the tick, with each command's send time (the probe's EventsExecutor cannot)
        self._sub = polled_subscription(probe.node, Float64, '/fjm/motor_voltage', TIMED_INPUT_QOS)
        self._msg = None
        self._clock = probe.node.get_clock()
        self._period_ns = int(1e9 / rate)
        self._t_int = time.monotonic_ns()
        self._deferred = False
        self.timer = probe.timer(1.0 / rate, self._tick)

    def _tick(self) -> None:
        now = time.monotonic_ns()
        if now - self._t_int > 2 * self._period_ns and not self._deferred:
            self._deferred = True    # woken late: the gap's commands may still be on their way in
            return
        self._deferred = False
        for msg, info in take_messages(self._sub, TIMED_INPUT_QOS.depth):
            self.actuator.add(msg.data, time.monotonic_ns(), time.time_ns(), info.get('source_timestamp'))
            self.voltages += 1
        now = time.monotonic_ns()
        t0 = max(self._t_int, now - int(self.MAX_GAP * 1e9))
        with self.lock:
            x = self.plant.x
            for u, dt_ns in self.actuator.segments(t0, now):
                if dt_ns > 0:
                    x = self.plant.step(u, dt_ns * 1e-9)
            self.history.append((now * 1e-9, x[0]))
        self._t_int = now
        self._msg = joint_state_msg(self._clock.now().to_msg(), self.link.measure(x[0]),
                                    self.motor.measure(x[2]), 0.0, 0.0, self._msg)
        self._pub.publish(self._msg)


def test_controller_closes_the_loop_on_another_joint_state_publisher(procs):
    from std_msgs.msg import Float64MultiArray
    target = 0.3  # rad
    # stale_timeout: this shared VM stalls now and then for tens of ms; the test is about the seam
    ctl = procs.start('synergetic', params_files=[CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml'],
                      params={'stale_timeout': 0.25})
    with Probe('swap_probe') as probe:
        plant = ProbePlant(probe)
        state = probe.subscribe('/fjm/controller_state', Float64MultiArray)
        diag = probe.subscribe('/diagnostics', DiagnosticArray)
        procs.wait_for(lambda: plant.voltages > 20 and probe.count_subscribers('/fjm/reference') > 0, 60,
                       "the controller to answer the probe's /joint_states")
        wait_until_driving(probe, state)
        pt = JointTrajectoryPoint(positions=[target])
        probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'], points=[pt]))
        t_sent = time.monotonic()
        time.sleep(3.0)
        with plant.lock:
            hist = list(plant.history)
        assert ctl.alive()
        rows = _state(state, t_sent)
        skip_if_stalled(state)
    end = hist[-1][0]
    last = [x for t, x in hist if t > end - 0.5]
    assert len(last) > 50
    assert not any(math.isnan(x) for _, x in hist)
    # the link reached the setpoint and stays there (the shaper plans a 0.5 s move)
    worst = max(rows, key=lambda r: r[1]['period'])
    sat = [t - t_sent for t, r in rows if r['saturated']]
    counters = [{kv.key: kv.value for kv in st.values} for m in diag.messages() for st in m.status
                if st.name == 'synergetic']
    why = (f'link at {last[-1]:.4f} rad, setpoint {target} rad; longest tick period '
           f'{worst[1]["period"] * 1e3:.1f} ms at {worst[0] - t_sent:.3f} s, first saturation at '
           f'{sat[0] if sat else None} s; controller {counters[-1] if counters else None}; faults '
           f'{sorted({(round(t - t_sent, 3), r["fault"]) for t, r in rows if r["fault"]})[:5]}; '
           f'{ticks_before_fault(state)}')
    # (30 mrad: this test process integrates the plant, and a hiccup of its own time-warps it)
    assert max(abs(x - target) for x in last) < 0.03, why
    # on a steady 400 Hz stream nearly every tick finds its sample: a tick waits for a late
    # one (held) only now and then, instead of every step waiting for the next sample
    counters = [{kv.key: kv.value for kv in st.values} for m in diag.messages() for st in m.status
                if st.name == 'synergetic']
    assert counters, 'no /diagnostics from the controller'
    ticks, held = int(counters[-1]['ticks']), int(counters[-1]['held_ticks'])
    # (a loaded machine delays the stream now and then: 8 % held seen beside four busy processes,
    # 30 % when this test process, which integrates the plant, is starved itself; a hold that made
    # every step wait would hold every other tick or more)
    assert ticks > 800 and held < 0.4 * ticks, counters[-1]


def _state(rec, since):
    f = rec.last().layout.dim[0].label.split(',')
    return [(t, dict(zip(f, m.data))) for _, t, m in rec.snapshot() if t >= since]


def _ticks(rec, since):
    """``(tau, state)`` of the controller's ticks from ``since`` (ROS time, s), tau on the controller's clock.

    A tick's time is the stamp of the sample it used plus that sample's age at the tick (the host
    clock), not when this process received the message: beside busy processes this process, which
    also integrates the plant, is starved and receives the messages late and in bursts (a tick
    0.5 s into a merge was received 0.6 s after the fault it followed, beside two busy processes).
    """
    f = rec.last().layout.dim[0].label.split(',')
    out = []
    for _, _, m in rec.snapshot():
        s = dict(zip(f, m.data))
        if s['sample_stamp'] > 0 and s['sample_stamp'] + s['sample_age'] >= since:
            out.append((s['sample_stamp'] + s['sample_age'] - since, s))
    return out


def _driving(samples, settle=0.6):
    """The ``(tau, state)`` samples of a driving controller, less those up to ``settle`` s after a
    tick that was not, or that came after a stall: a transient fault (this process's plant starved
    for ``stale_timeout``) recovers by itself, and a tick more than the actuator's timeout after the
    last one may find the link drifted off the reference (this process's plant, starved, time-warps
    it); either way the shaper then merges back onto the reference for 0.5 s, by design. (Beside a
    busy process, x_ref_dot read 0.2 rad/s - 1.03e-9 at 1.416 s, in the tail of such a merge.)"""
    out, t_off = [], -math.inf
    for tau, s in samples:
        if s['fault'] != 0.0 or s['enabled'] != 1.0 or s['period'] > ControlLoop.ACTUATOR_TIMEOUT:
            t_off = tau
        elif tau - t_off > settle:
            out.append((tau, s))
    return out


def test_streamed_samples_are_extrapolated_and_several_points_are_a_trajectory(procs):
    # The plant is the sim node, not this process: the test is about the reference, and a plant
    # integrated here ran away when this (normal-priority) process was starved (a joint-limit
    # fault in a quiet CI run of e3917bc, sample ages up to 8.4 ms in the last ticks)
    from std_msgs.msg import Float64MultiArray
    procs.start('sim', params_files=[CONFIG / 'plant.yaml'])
    procs.start('synergetic', params_files=[CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml'],
                params={'stale_timeout': 0.25})
    with Probe('ref_probe') as probe:
        js = probe.subscribe('/joint_states', JointState)
        state = probe.subscribe('/fjm/controller_state', Float64MultiArray)
        procs.wait_for(lambda: len(state) > 20 and probe.count_subscribers('/fjm/reference') > 0, 60,
                       'the controller')
        wait_until_driving(probe, state)
        # one point with a velocity: a stream sample, held and extrapolated as p + v tau
        pt = JointTrajectoryPoint(positions=[0.1], velocities=[0.2])
        t_sent_ros = probe.node.get_clock().now().nanoseconds * 1e-9
        probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'], points=[pt]))
        t_sent = time.monotonic()
        probe.sleep(2.6)
        ramp = _driving(_ticks(state, t_sent_ros))
        # several points: a trajectory from receipt (zero stamp), 0.6 rad at 1 s, then held
        pts = [JointTrajectoryPoint(positions=[0.4]), JointTrajectoryPoint(positions=[0.6])]
        pts[0].time_from_start.sec = 0
        pts[1].time_from_start.sec = 1
        probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'], points=pts))
        t_traj_ros = probe.node.get_clock().now().nanoseconds * 1e-9
        time.sleep(2.2)
        traj = _driving(_ticks(state, t_traj_ros))
        last_js = js.last()
        x1 = last_js.position[list(last_js.name).index(LINK_JOINT)]
        skip_if_stalled(item for item in state.snapshot() if item[1] >= t_sent)
        fault = ticks_before_fault(state)
    # after the shaper's merge the reference is the stream extrapolated at 0.2 rad/s: between two
    # ticks it grows by 0.2 rad/s times the controller's own measured periods in between (from 1 s
    # on: the merge starts at the receipt, up to 0.1 s after the publish, and one ended at 0.905 s)
    late = [(tau, s) for tau, s in ramp if tau > 1.0]
    assert len(late) > 100, fault
    for tau, s in late:
        assert s['x_ref_dot'] == pytest.approx(0.2, abs=1e-9), f'at {tau:.3f} s; {fault}'
    # x_ref grows at 0.2 rad/s of the controller's clock (the ticks' own times)
    t_tick = np.array([tau for tau, _ in late])
    x_ref = np.array([s['x_ref'] for _, s in late])
    assert np.polyfit(t_tick, x_ref, 1)[0] == pytest.approx(0.2, rel=0.02)
    # and it starts from the sample's position, 0.1 rad, at its receipt: after the publish, by the
    # delivery (~ms; 80 ms seen on a loaded machine, so up to 0.1 s here)
    # (and up to 5 mrad either way: the reference is read on the samples' clock, within 20 ms of the wall)
    assert 0.1 + 0.2 * (t_tick[0] - 0.1) - 5e-3 <= x_ref[0] <= 0.1 + 0.2 * t_tick[0] + 5e-3, (t_tick[0], x_ref[0])
    # the trajectory: from 0.4 towards 0.6 rad within 1 s, then held at 0.6 rad
    mid = [s['x_ref'] for tau, s in traj if 0.6 < tau < 0.9]
    assert mid and all(0.4 < x < 0.6 for x in mid)
    end = [s['x_ref'] for tau, s in traj if tau > 1.6]
    assert end and all(x == pytest.approx(0.6, abs=1e-3) for x in end), fault
    assert x1 == pytest.approx(0.6, abs=0.01)
