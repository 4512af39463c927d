"""fjm-report on bags like the stack writes them (MCAP from fjm-record, sqlite3 or MCAP from ros2 bag).

The bags are synthetic — a first-order step response with a known settling
time — written with rosbags, so the numbers the report prints can be checked
against the analytic ones. No ROS process is started.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from fjm_controller.report import signals_from_bag

TS = get_typestore(Stores.ROS2_JAZZY)
M = TS.types
TAU = 0.1           # s, time constant of the synthetic response
STEP_AT = 0.5       # s after the bag starts: the first /fjm/reference message
RATE = 400.0        # Hz
T_END = 3.0         # s of bag
T_BASE = 1_700_000_000 * 10**9   # ns, receive times as a real bag has them


def _time(ns: int):
    return M['builtin_interfaces/msg/Time'](sec=ns // 10**9, nanosec=ns % 10**9)


def _labelled(values: dict, one_dim: bool = True):
    """The stack's layout (ros_common.labelled_array: one dimension labelled 't,x1,...'), or one per field."""
    Dim = M['std_msgs/msg/MultiArrayDimension']
    n = len(values)
    dims = [Dim(label=','.join(values), size=n, stride=n)] if one_dim \
        else [Dim(label=k, size=1, stride=1) for k in values]
    layout = M['std_msgs/msg/MultiArrayLayout'](dim=dims, data_offset=0)
    return M['std_msgs/msg/Float64MultiArray'](layout=layout, data=np.array(list(values.values()), dtype=float))


def _traj(points, stamp_ns=0, derivatives=None):
    """JointTrajectory of ``[(time_from_start, position)]``; ``derivatives``: ``(v, a)`` of a one-point sample."""
    P = M['trajectory_msgs/msg/JointTrajectoryPoint']
    D = M['builtin_interfaces/msg/Duration']
    header = M['std_msgs/msg/Header'](stamp=_time(stamp_ns), frame_id='')
    v, a = ([derivatives[0]], [derivatives[1]]) if derivatives else ([], [])
    pts = [P(positions=np.array([p], dtype=float), velocities=np.array(v, dtype=float),
             accelerations=np.array(a, dtype=float), effort=np.array([], dtype=float),
             time_from_start=D(sec=int(t), nanosec=int(round((t % 1) * 1e9)))) for t, p in points]
    return M['trajectory_msgs/msg/JointTrajectory'](header=header, joint_names=['link_joint'], points=pts)


def write_bag(path: Path, storage: StoragePlugin, true_state: bool = True, reference=None, lag=None) -> None:
    """A run: x_sp steps 0 -> 1 rad at STEP_AT, x1 = 1 - exp(-(t - STEP_AT)/TAU), d_hat -> 50.

    ``lag(t)`` (s) delays the receive times of the sim's topics, as a recorder starved on a
    loaded machine receives them; the header stamps stay the publication times.
    """
    with Writer(path, version=8 if storage == StoragePlugin.SQLITE3 else 9, storage_plugin=storage) as w:
        c = {name: w.add_connection(name, typ, typestore=TS) for name, typ in (
            ('/joint_states', 'sensor_msgs/msg/JointState'), ('/fjm/motor_voltage', 'std_msgs/msg/Float64'),
            ('/fjm/reference', 'trajectory_msgs/msg/JointTrajectory'),
            ('/fjm/disturbance_estimate', 'std_msgs/msg/Float64'),
            ('/fjm/controller_state', 'std_msgs/msg/Float64MultiArray'),
            ('/fjm/sim/true_state', 'std_msgs/msg/Float64MultiArray'))}

        def put(topic, t, msg):
            if lag is not None and topic in ('/fjm/sim/true_state', '/joint_states'):
                t = t + lag(t)
            w.write(c[topic], T_BASE + int(round(t * 1e9)), TS.serialize_cdr(msg, c[topic].msgtype))

        for k in range(int(T_END * RATE)):
            t = k / RATE
            x1 = 0.0 if t < STEP_AT else 1.0 - math.exp(-(t - STEP_AT) / TAU)
            x2 = 0.0 if t < STEP_AT else math.exp(-(t - STEP_AT) / TAU) / TAU
            if true_state:
                put('/fjm/sim/true_state', t, _labelled(
                    {'t': t, 'x1': x1, 'x2': x2, 'x3': 1.1 * x1, 'x4': 1.1 * x2, 'u_applied': 5.0, 'd': 50.0}))
            js = M['sensor_msgs/msg/JointState'](
                header=M['std_msgs/msg/Header'](stamp=_time(T_BASE + int(t * 1e9)), frame_id=''),
                name=['link_joint', 'motor_joint'], position=np.array([x1, 1.1 * x1]),
                velocity=np.array([x2, 1.1 * x2]), effort=np.array([], dtype=float))
            put('/joint_states', t + 1e-4, js)
            put('/fjm/motor_voltage', t + 2e-4, M['std_msgs/msg/Float64'](data=5.0))
            put('/fjm/disturbance_estimate', t + 2e-4,
                M['std_msgs/msg/Float64'](data=50.0 * (1 - math.exp(-t / 0.3))))
            put('/fjm/controller_state', t + 2e-4, _labelled({'x_ref': x1, 'x_hat2': x2 + 0.01, 'x_hat4': 7.0},
                                                             one_dim=False))
            if t >= STEP_AT and reference is None:
                put('/fjm/reference', t, _traj([(0.0, 1.0)], stamp_ns=T_BASE + int(round(t * 1e9))))
        for t, msg in reference or ():
            put('/fjm/reference', t, msg)


@pytest.mark.parametrize('storage', [StoragePlugin.MCAP, StoragePlugin.SQLITE3], ids=['mcap', 'sqlite3'])
def test_report_gives_the_settling_time_of_the_recorded_response(tmp_path, storage):
    bag = tmp_path / 'bag'
    write_bag(bag, storage)
    out = tmp_path / 'report'
    res = subprocess.run([str(Path(sys.executable).parent / 'fjm-report'), str(bag), '--out', str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    metrics = json.loads((out / 'metrics.json').read_text())
    (seg,) = metrics['segments']
    # t = 0 is the first reference message; Ts(2 %) of 1 - exp(-t/tau) is tau ln 50
    assert seg['t_start'] == pytest.approx(0.0, abs=1e-3)
    assert seg['from'] == 0.0 and seg['to'] == 1.0
    assert seg['settling_time_s'] == pytest.approx(TAU * math.log(50), abs=3e-3)
    assert seg['overshoot_pct'] == 0.0
    assert abs(seg['steady_state_error_rad']) < 1e-4
    assert (out / 'metrics.md').read_text().startswith('|')
    assert '0.391' in res.stdout  # the Table 1 line printed
    pngs = sorted(p.name for p in out.glob('*.png'))
    assert {'angles.png', 'voltage.png', 'disturbance.png'} <= set(pngs)


def test_without_true_state_the_joint_states_and_estimates_are_used(tmp_path):
    bag = tmp_path / 'bag'
    write_bag(bag, StoragePlugin.MCAP, true_state=False)
    data, info = signals_from_bag(bag)
    assert info['state_source'] == '/joint_states'
    k = np.searchsorted(data['t'], 0.2)
    assert data['x1'][k] == pytest.approx(1 - math.exp(-data['t'][k] / TAU), abs=0.02)
    assert data['x3'][k] == pytest.approx(1.1 * data['x1'][k], abs=1e-9)
    # velocities come from the controller's estimates, not the joint states' simple differences
    assert data['x4'][k] == 7.0
    assert 'd' not in data


def test_multi_point_reference_is_sampled_as_a_trajectory(tmp_path):
    """A two-point JointTrajectory 0 -> 1 rad over 1 s (positions only: linear) gives x_sp = t."""
    bag = tmp_path / 'bag'
    write_bag(bag, StoragePlugin.MCAP, reference=[(STEP_AT, _traj([(0.0, 0.0), (1.0, 1.0)]))])
    data, _ = signals_from_bag(bag)
    for t in (0.25, 0.5, 0.75):
        k = np.searchsorted(data['t'], t)
        assert data['x_sp'][k] == pytest.approx(data['t'][k], abs=1e-3)
    assert data['x_sp'][-1] == 1.0


def test_streamed_moving_setpoint_is_read_as_the_controller_reads_it(tmp_path):
    """cos t streamed at 50 Hz with velocity and acceleration: x_sp on the 400 Hz samples is cos t.

    Held flat between messages it would lag by up to |x_sp'| / 50 Hz = 0.02 rad, the whole
    tracking band of the paper's case 2.
    """
    stream = []
    for k in range(int((T_END - STEP_AT) * 50)):
        t = STEP_AT + k / 50
        tau = t - STEP_AT
        stream.append((t, _traj([(0.0, math.cos(tau))], stamp_ns=T_BASE + int(round(t * 1e9)),
                                derivatives=(-math.sin(tau), -math.cos(tau)))))
    bag = tmp_path / 'bag'
    write_bag(bag, StoragePlugin.MCAP, reference=stream)
    data, _ = signals_from_bag(bag)
    assert np.max(np.abs(data['x_sp'] - np.cos(data['t']))) < 1e-3


def test_a_bag_without_voltage_is_refused_with_a_reason(tmp_path):
    bag = tmp_path / 'bag'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection('/joint_states', 'sensor_msgs/msg/JointState', typestore=TS)
        js = M['sensor_msgs/msg/JointState'](
            header=M['std_msgs/msg/Header'](stamp=_time(T_BASE), frame_id=''), name=['link_joint'],
            position=np.array([0.0]), velocity=np.array([], dtype=float), effort=np.array([], dtype=float))
        w.write(conn, T_BASE, TS.serialize_cdr(js, conn.msgtype))
    res = subprocess.run([str(Path(sys.executable).parent / 'fjm-report'), str(bag), '--out', str(tmp_path / 'r')],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1
    assert '/fjm/motor_voltage' in res.stderr


def test_a_lagging_recorder_does_not_shift_the_settling_time(tmp_path):
    """Samples around the band entry received in one burst 60 ms late: stamps keep Ts right."""
    t_entry = STEP_AT + TAU * math.log(50)
    burst_end = t_entry + 0.06

    def lag(t):
        return burst_end - t if t_entry - 0.1 <= t < burst_end else 0.0

    bag = tmp_path / 'bag'
    write_bag(bag, StoragePlugin.MCAP, lag=lag)
    from fjm_controller.report import make_report
    ts = make_report(bag, tmp_path / 'stamp').metrics['segments'][0]['settling_time_s']
    assert ts == pytest.approx(TAU * math.log(50), abs=3e-3)
    # on receive times alone the burst moves the entry to the end of the burst
    ts_rx = make_report(bag, tmp_path / 'rx', time_base='receive').metrics['segments'][0]['settling_time_s']
    assert ts_rx > TAU * math.log(50) + 0.03
