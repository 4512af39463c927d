"""Parameters of the running controller: a bad value is refused with the reason, a good one acts.

The sim and the controller run as processes; the probe sets parameters through the
controller's rcl_interfaces/SetParameters service, as ``ros2 param set`` does.
"""

from __future__ import annotations

import time

import pytest

pytest.importorskip('rclpy')
pytest_plugins = ('nodeproc',)   # the `procs` fixture: node processes, always reaped

from nodeproc import CONFIG, Probe, skip_if_stalled, wait_until_driving  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

FILES = [CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml', CONFIG / 'pid.yaml']


@pytest.fixture
def stack(procs):
    """sim (d = 50 N*m, so holding the link at 0.3 rad needs about -1.7 V) + controller, and a probe.

    The disturbance acts while the drive outputs a voltage (fjm_sim.plant.Plant): a reference
    away from the resting link makes the controller drive.
    """
    procs.start('sim', params_files=FILES[:1], params={'disturbance.value': 50.0})
    ctl = procs.start('synergetic', params_files=FILES, params={'stale_timeout': 0.25})
    with Probe('param_probe') as probe:
        u = probe.subscribe('/fjm/motor_voltage', Float64)
        state = probe.subscribe('/fjm/controller_state', Float64MultiArray)
        procs.wait_for(lambda: len(u) > 400 and probe.count_subscribers('/fjm/reference') > 0, 60,
                       'the controller to run')
        wait_until_driving(probe, state)
        probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'],
                                                        points=[JointTrajectoryPoint(positions=[0.3])]))
        assert probe.wait_for(lambda: abs(u.last().data) > 1.0, timeout=5), 'the controller does not drive'
        yield probe, u, state, ctl


def _fields(rec):
    return rec.last().layout.dim[0].label.split(',')


def test_bad_values_are_refused_with_the_reason_and_the_old_value_stays(stack):
    probe, u, state, ctl = stack
    bad = {
        'synergetic.beta': 1.0,            # open interval (0.5, 1): the callback refuses it
        'plant.u_max': 0.0,                # (0, 48]
        'control_period': 1.0,             # [1e-4, 0.1]: rclpy's descriptor range refuses it
        'synergetic.manifold': 'spiral',   # string choice
        'synergetic.k1': float('nan'),
        'estimator.kind': 'exact',         # needs the true state, which a node has not
        'controller': 'mpc',
    }
    before = probe.get_parameters('synergetic', list(bad))
    results = probe.set_parameters('synergetic', bad)
    for (name, value), res in zip(bad.items(), results):
        assert not res.successful, f'{name} = {value!r} was accepted'
        assert name in res.reason, f'reason for {name} does not name it: {res.reason!r}'
    reasons = dict(zip(bad, (r.reason for r in results)))
    assert '(0.5, 1)' in reasons['synergetic.beta']
    assert '(0, 48]' in reasons['plant.u_max']
    assert '0.1' in reasons['control_period'] and '0.0001' in reasons['control_period']
    assert 'printed' in reasons['synergetic.manifold'] and 'tracking' in reasons['synergetic.manifold']
    assert 'synergetic-nonadaptive' in reasons['controller']
    assert probe.get_parameters('synergetic', list(bad)) == before
    # and the controller still runs with the old values
    n = len(u)
    assert probe.wait_for(lambda: len(u) > n + 100, timeout=5)
    assert ctl.alive()


def test_a_new_voltage_limit_takes_effect_on_the_next_ticks(stack):
    probe, u, state, ctl = stack
    f = _fields(state)
    i_sat, i_unsat, i_en = f.index('saturated'), f.index('u_unsat'), f.index('enabled')
    i_ref, i_err = f.index('x_ref'), f.index('error')

    def settled():
        m = state.last()
        return m is not None and m.data[i_en] == 1.0 and abs(m.data[i_ref] - 0.3) < 1e-9 and abs(m.data[i_err]) < 0.01
    assert probe.wait_for(settled, timeout=5), 'the link did not settle at 0.3 rad'
    t_settled = time.monotonic()
    probe.wait_for(lambda: time.monotonic() > t_settled + 0.2, 5)
    skip_if_stalled(state)
    # the voltages of 0.2 s at rest (a time, not a count: a count reached back before the move)
    held = [m.data for _, t, m in u.snapshot() if t >= t_settled]
    assert len(held) > 20
    # holding against 50 N*m needs about -50/30 V: more than the 1 V limit set below
    assert sum(held) / len(held) < -1.2, f'mean u {sum(held) / len(held):.2f} V'

    t_req = time.monotonic()
    res = probe.set_parameters('synergetic', {'plant.u_max': 1})   # an integer, as `ros2 param set` sends it
    assert res[0].successful, res[0].reason
    assert probe.get_parameters('synergetic', ['plant.u_max']) == {'plant.u_max': 1.0}
    # judged from the controller's first voltage at the new limit, not from the service's answer:
    # 1 V cannot hold the link against d, which reaches the position limit (a latched fault)
    # 0.86 s after the change (fjm_sim.plant.Plant), and a loaded machine delays the answer
    # (a window from the answer on held 91 voltages, the fault cutting it short)
    assert probe.wait_for(lambda: any(m.data == -1.0 for _, t, m in u.snapshot() if t > t_req), 5), \
        'no voltage at the new limit'
    t_eff = next(t for _, t, m in u.snapshot() if t > t_req and m.data == -1.0)
    probe.wait_for(lambda: time.monotonic() > t_eff + 0.45, 5)
    skip_if_stalled(state)
    after = [m.data for _, t, m in u.snapshot() if t_eff <= t <= t_eff + 0.45]
    assert len(after) > 100
    assert max(abs(v) for v in after) <= 1.0 + 1e-12
    assert sum(v == -1.0 for v in after) > 0.5 * len(after), 'the law asks for more than 1 V, so u sits at the limit'
    st = [m.data for _, t, m in state.snapshot() if t_eff <= t <= t_eff + 0.45]
    assert all(s[i_en] == 1.0 for s in st)
    assert sum(s[i_sat] for s in st) > 0.5 * len(st)
    assert min(s[i_unsat] for s in st) < -1.0


def test_reset_forgets_the_disturbance_estimate(stack):
    from std_srvs.srv import Trigger
    probe, u, state, ctl = stack
    i_d = _fields(state).index('d_hat')
    # d_hat adapts towards the 50 N*m the sim applies
    ok = probe.wait_for(lambda: state.last().data[i_d] > 5.0, timeout=5)
    skip_if_stalled(state)
    assert ok, f'd_hat = {state.last().data[i_d]:.2f} N*m'
    d_before = state.last().data[i_d]
    t_call = time.monotonic()
    res = probe.call(Trigger, '/synergetic/reset', Trigger.Request())
    assert res.success, res.message
    # the reset takes d_hat from its value to 0, and the tick after it adapts it by one step
    # (up to about 2 N*m: rate psi1 / (gamma J) over 2.5 ms); messages from before the reset may
    # still be in flight, and the one after it may come before the service's answer: look at all
    # that arrived since the call, by their content
    low = min(2.5, 0.5 * d_before)

    def dropped():
        after = [m.data[i_d] for _, t, m in state.since(t_call)]
        return any(d < low for d in after)
    assert probe.wait_for(dropped, timeout=5), \
        f'd_hat after ~/reset: {[round(m.data[i_d], 2) for _, t, m in state.since(t_call)][:10]} N*m'
    after = [m.data[i_d] for _, t, m in state.since(t_call)]
    i0 = next(i for i, d in enumerate(after) if d < low)
    assert all(d > 5.0 for d in after[:i0]), 'd_hat fell before the reset took effect'
    # ... and it adapts again from there
    assert probe.wait_for(lambda: state.last().data[i_d] > after[i0] + 1.0, timeout=5)
