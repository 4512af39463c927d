"""A hiccup never ends in a runaway or a dead stack: the sim, the controller and the setpoint as processes.

The sim's disturbance is the paper's 50 N*m from the start, as ``ros2 launch fjm_controller
sim.launch.py`` runs it. Whatever happens to the controller (frozen 5 s, disabled, started last),
the simulated link stays within the URDF limits (+-6.2832 rad, 30 rad/s), and the loop comes back by
itself: nobody calls ``~/enable``.
"""

from __future__ import annotations

import signal
import time

import pytest

pytest.importorskip('rclpy')
pytest_plugins = ('nodeproc',)   # the `procs` fixture: node processes, always reaped

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from fjm_description.limits import load_limits  # noqa: E402
from nodeproc import CONFIG, Probe, dump_recordings, ticks_before_fault, wait_until_driving  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

FILES = [CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml', CONFIG / 'pid.yaml']
SIM = {'disturbance.value': 50.0}
LIMITS = load_limits()
TARGET = 0.5    # rad


def _true_fields(rec):
    return rec.last().layout.dim[0].label.split(',')


def _within_limits(true_items):
    """The worst link angle and speed of /fjm/sim/true_state items, and whether both are within the URDF's."""
    x1 = max(abs(m.data[1]) for _, _, m in true_items)
    x2 = max(abs(m.data[2]) for _, _, m in true_items)
    return x1, x2, x1 <= LIMITS.link.upper and x2 <= LIMITS.link.velocity


def _hold(probe, target=TARGET):
    probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'],
                                                    points=[JointTrajectoryPoint(positions=[target])]))


def _at(true, target, tol=0.01):
    m = true.last()
    return m is not None and abs(m.data[1] - target) < tol and abs(m.data[2]) < 0.05


def _controller_values(diag):
    out = [{kv.key: kv.value for kv in s.values} for m in diag.messages() for s in m.status
           if s.name == 'synergetic']
    return out[-1] if out else {}


@pytest.fixture
def stack(procs):
    sim = procs.start('sim', params_files=FILES[:1], params=SIM)
    ctl = procs.start('synergetic', params_files=FILES)
    with Probe('robust_probe') as probe:
        true = probe.subscribe('/fjm/sim/true_state', Float64MultiArray)
        state = probe.subscribe('/fjm/controller_state', Float64MultiArray)
        diag = probe.subscribe('/diagnostics', DiagnosticArray)
        procs.wait_for(lambda: len(state) > 100 and probe.count_subscribers('/fjm/reference') > 0, 60,
                       'the controller to run')
        wait_until_driving(probe, state)
        _hold(probe)
        if not probe.wait_for(lambda: _at(true, TARGET), timeout=10):
            dump = dump_recordings(procs.log_dir / 'move.csv', state=state, true=true)
            pytest.fail(f'the link did not reach the target (the move: {dump}); ' + ticks_before_fault(state))
        yield probe, sim, ctl, true, state, diag


def _sim_time_at(true, t_wall):
    """The sim's time at wall time ``t_wall``, from the samples of the last 2 s before it.

    A sample leaves the sim at its sim time plus a fixed offset and arrives a delivery later; the
    smallest (receipt - sim time) is that offset plus the shortest delivery (~0.3 ms). The probe's
    last sample alone can be a hiccup late.
    """
    items = [(w, m.data[0]) for w, _, m in true.snapshot() if t_wall - 2.0 <= w <= t_wall]
    return t_wall - min(w - s for w, s in items)


def test_a_controller_frozen_for_5_s_leaves_the_link_within_its_limits_and_resumes_by_itself(stack):
    probe, sim, ctl, true, state, diag = stack
    t0 = time.monotonic()
    t_stop = time.time()
    ctl.signal_group(signal.SIGSTOP)
    try:
        # 5 s of the sim's own time with nobody driving the motor
        s0 = _sim_time_at(true, t_stop)
        assert probe.wait_for(lambda: true.last().data[0] > s0 + 5.0, timeout=30)
    finally:
        ctl.signal_group(signal.SIGCONT)
    frozen = [it for it in true.since(t0) if it[2].data[0] <= s0 + 5.0]
    x1, x2, ok = _within_limits(frozen)
    assert ok, f'link at up to {x1:.3f} rad, {x2:.3f} rad/s while the controller was frozen'
    # the motor got 0 V after the sim's command timeout (0.05 s, counted from when the sim took the
    # last command in: + 0.3 s for a hiccup of its own), and no disturbance with it
    i_u, i_d = _true_fields(true).index('u_applied'), _true_fields(true).index('d')
    late = [m.data for _, t, m in frozen if m.data[0] > s0 + 0.35]
    powered = [(x[0] - s0, x[i_u], x[i_d]) for x in late if x[i_u] != 0.0 or x[i_d] != 0.0]
    assert len(late) > 100 and not powered, f'{len(powered)} powered samples: {powered[:3]}'
    # it resumes by itself and brings the link back to the target
    assert probe.wait_for(lambda: _at(true, TARGET), timeout=15), \
        f'not back at {TARGET} rad: {true.last().data[1]:.4f} rad; controller {_controller_values(diag)}'
    assert ctl.alive()
    assert probe.wait_for(lambda: int(_controller_values(diag).get('recoveries', 0)) >= 1, timeout=3)
    x1, x2, ok = _within_limits(true.since(t0))
    assert ok, f'link at up to {x1:.3f} rad, {x2:.3f} rad/s after the freeze'


def test_disabled_the_link_rests_within_its_limits_and_enable_brings_it_back(stack):
    probe, sim, ctl, true, state, diag = stack
    t0 = time.monotonic()
    res = probe.call(SetBool, '/synergetic/enable', SetBool.Request(data=False))
    assert res.success
    s0 = true.last().data[0]
    assert probe.wait_for(lambda: true.last().data[0] > s0 + 3.0, timeout=20)
    x1, x2, ok = _within_limits(true.since(t0))
    assert ok, f'link at up to {x1:.3f} rad, {x2:.3f} rad/s while disabled'
    assert _controller_values(diag).get('state') == 'disabled'
    # ~/enable false is the user's choice: no automatic recovery overrides it (from the first
    # message that shows it: messages sent before may arrive late)
    after = [m.data[16] for _, t, m in state.since(t0)]
    assert 0.0 in after and all(e == 0.0 for e in after[after.index(0.0):])
    res = probe.call(SetBool, '/synergetic/enable', SetBool.Request(data=True))
    assert res.success, res.message
    _hold(probe)
    assert probe.wait_for(lambda: _at(true, TARGET), timeout=15)


def test_a_reference_beyond_the_soft_limits_is_clamped_and_reported(stack):
    probe, sim, ctl, true, state, diag = stack
    t0 = time.monotonic()
    _hold(probe, 10.0)
    soft = LIMITS.link.soft_upper
    assert probe.wait_for(lambda: _at(true, soft, tol=0.02), timeout=15), true.last().data[1]
    refs = [m.data[11] for _, t, m in state.since(t0) if m.data[16] == 1.0]
    assert refs and max(refs) <= soft + 1e-9
    assert probe.wait_for(lambda: any('clamped' in s.message for m in diag.messages() for s in m.status
                                      if s.name == 'synergetic'), timeout=3)
    assert int(_controller_values(diag)['reference_clamps']) > 0
    x1, x2, ok = _within_limits(true.since(t0))
    assert ok, (x1, x2)


def test_any_start_order_drives_with_no_further_action(procs):
    """Setpoint first, then the controller, then the sim, seconds apart, as by hand with ros2 run."""
    with Probe('order_probe') as probe:
        true = probe.subscribe('/fjm/sim/true_state', Float64MultiArray)
        state = probe.subscribe('/fjm/controller_state', Float64MultiArray)
        procs.start('setpoint', params_files=[CONFIG / 'synergetic.yaml'],
                    params={'profile': 'constant', 'value': TARGET})
        procs.wait_for(lambda: probe.count_publishers('/fjm/reference') > 0, 60, 'the setpoint')
        procs.start('synergetic', params_files=FILES)
        procs.wait_for(lambda: len(state) > 200, 60, 'the controller to tick')
        assert all(m.data[16] == 0.0 for m in state.messages()), 'driving without a plant'
        procs.start('sim', params_files=FILES[:1], params=SIM)
        assert probe.wait_for(lambda: _at(true, TARGET), timeout=30), \
            f'link at {true.last().data[1] if true.last() else None} rad'
        x1, x2, ok = _within_limits(true.snapshot())
        assert ok, (x1, x2)


def test_a_sim_killed_and_started_again_is_driven_again_by_itself(stack, procs):
    probe, sim, ctl, true, state, diag = stack
    sim.kill()
    t_kill = time.monotonic()
    assert probe.wait_for(lambda: state.last().data[17] == 1.0, timeout=3), 'no stale fault'
    true.clear()
    procs.start('sim', params_files=FILES[:1], params=SIM)   # a new plant, at rest at 0 rad
    assert probe.wait_for(lambda: _at(true, TARGET), timeout=60), \
        f'link at {true.last().data[1] if true.last() else None} rad'
    assert all(m.data[17] in (0.0, 1.0) for _, t, m in state.since(t_kill)), 'a fault latched'


def test_the_sim_switches_its_disturbance_on_at_the_first_reference(procs):
    """fjm-run's t = 0: d acts from the first /fjm/reference the sim receives, however late the
    process that started the stack sees it (4.2 s late once, beside one busy process)."""
    procs.start('sim', params_files=FILES[:1],
                params={'disturbance.value': 50.0, 'disturbance.start_on_reference': True,
                        'wait_for_command': False, 'drive_gates_disturbance': False})
    with Probe('dstart_probe') as probe:
        true = probe.subscribe('/fjm/sim/true_state', Float64MultiArray)
        procs.wait_for(lambda: len(true) > 200 and probe.count_subscribers('/fjm/reference') > 0, 60,
                       'the sim to run and subscribe to /fjm/reference')
        i_d = _true_fields(true).index('d')
        assert all(m.data[i_d] == 0.0 for _, _, m in true.snapshot()), 'd acted before any reference'
        t_pub = time.time()
        _hold(probe, 0.0)
        assert probe.wait_for(lambda: true.last().data[i_d] == 50.0, timeout=10), 'd never came on'
        items = true.snapshot()
        first = next(k for k, (_, _, m) in enumerate(items) if m.data[i_d] != 0.0)
        assert all(m.data[i_d] == 50.0 for _, _, m in items[first:]), 'd went off again'
        # on from the sim's tick before it took the reference in: within a period of the
        # publication, plus a scheduling hiccup of the sim (0.3 s)
        s_on, s_pub = items[first][2].data[0], _sim_time_at(true, t_pub)
        assert s_pub - 0.01 <= s_on <= s_pub + 0.3, (s_on, s_pub)
