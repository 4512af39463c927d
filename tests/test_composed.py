"""Composed mode: ``fjm-composed`` runs the sim and the controller as two nodes in ONE process.

The contract is the one of the separate processes: both nodes on the graph under their own
names, every topic, parameter and service there, per-node parameters where they belong, the
loop closed; the intra-process hand-over delivers each sample and each voltage once (a
duplicate would double the counters and feed the observer a stale angle as new). Then
``fjm-run --composed`` on the shortened case 1 meets the same floors as the separate layout.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time

import pytest

pytest.importorskip('rclpy')
pytest_plugins = ('nodeproc',)   # the `procs` fixture: node processes, always reaped

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nodeproc import CONFIG, Probe, skip_if_stalled, wait_until_driving  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

FILES = [CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml', CONFIG / 'pid.yaml']
COUNT = 2 * math.pi / 4000      # rad, one count of the link encoder
TARGET = 0.3                    # rad


def _diag_values(rec, name):
    """(stamp s, {key: value}) of every /diagnostics status of node ``name``.

    The node's stamp, taken with the counters, not the receipt time: a first status received late
    shortens the interval (most likely what made 400 samples/s read as 527 beside two busy processes).
    """
    out = []
    for _, _, msg in rec.snapshot():
        for st in msg.status:
            if st.name == name:
                stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                out.append((stamp, {kv.key: kv.value for kv in st.values}))
    return out


def _rate(values, key):
    """Increase of counter ``key`` per second of the node's clock between the first and the last status."""
    (t0, v0), (t1, v1) = values[0], values[-1]
    return (float(v1[key]) - float(v0[key])) / (t1 - t0)


def _until_services_answer(probe, attempts: int = 6) -> None:
    """Wait until both nodes' services answer this probe.

    The first call can go unanswered while discovery of the two nodes' 20-odd service
    endpoints is still under way on a loaded machine (the server does not yet know the
    client's response reader); a call repeated later is answered.
    """
    for node in ('/synergetic', '/sim'):
        for i in range(attempts):
            try:
                probe.get_parameters(node, ['plant.u_max'], timeout=5)
                break
            except TimeoutError:
                if i == attempts - 1:
                    raise


@pytest.fixture
def composed(procs):
    proc = procs.start('fjm-composed', args=['--plant-args=--ros-args -p disturbance.value:=50.0',
                                             '--controller-args=--ros-args -p stale_timeout:=0.25'],
                       params_files=FILES)
    with Probe('composed_probe') as probe:
        js = probe.subscribe('/joint_states', JointState)
        u = probe.subscribe('/fjm/motor_voltage', Float64)
        state = probe.subscribe('/fjm/controller_state', Float64MultiArray)
        true = probe.subscribe('/fjm/sim/true_state', Float64MultiArray)
        diag = probe.subscribe('/diagnostics', DiagnosticArray)
        d_hat = probe.subscribe('/fjm/disturbance_estimate', Float64)
        procs.wait_for(lambda: len(u) > 400 and probe.count_subscribers('/fjm/reference') > 0, 60,
                       'the composed process to run')
        _until_services_answer(probe)
        wait_until_driving(probe, state)
        yield proc, probe, {'js': js, 'u': u, 'state': state, 'true': true, 'diag': diag, 'd_hat': d_hat}


def test_both_nodes_are_on_the_graph_with_their_topics_parameters_and_services(composed):
    proc, probe, rec = composed
    names = {n for n, _ in probe.node.get_node_names_and_namespaces()}
    assert {'sim', 'synergetic'} <= names
    # who publishes and subscribes what: as with two processes
    by_topic = {}
    for topic in ('/joint_states', '/fjm/sim/true_state', '/fjm/motor_voltage', '/fjm/controller_state',
                  '/fjm/disturbance_estimate'):
        by_topic[topic] = {i.node_name for i in probe.node.get_publishers_info_by_topic(topic)}
    assert by_topic['/joint_states'] == {'sim'} and by_topic['/fjm/sim/true_state'] == {'sim'}
    for topic in ('/fjm/motor_voltage', '/fjm/controller_state', '/fjm/disturbance_estimate'):
        assert by_topic[topic] == {'synergetic'}, topic
    subs = {i.node_name for i in probe.node.get_subscriptions_info_by_topic('/fjm/motor_voltage')}
    assert 'sim' in subs
    subs = {i.node_name for i in probe.node.get_subscriptions_info_by_topic('/joint_states')}
    assert 'synergetic' in subs
    assert all(len(rec[k]) > 0 for k in ('js', 'true', 'd_hat')), {k: len(v) for k, v in rec.items()}
    # the shared files reach both nodes, the per-node arguments only their node
    sim = probe.get_parameters('/sim', ['rate', 'plant.u_max', 'disturbance.value'], timeout=15)
    assert sim == {'rate': 400.0, 'plant.u_max': 12.0, 'disturbance.value': 50.0}
    ctl = probe.get_parameters('/synergetic', ['synergetic.k1', 'stale_timeout', 'plant.u_max'], timeout=15)
    assert ctl == {'synergetic.k1': 100.0, 'stale_timeout': 0.25, 'plant.u_max': 12.0}
    res = probe.set_parameters('/synergetic', {'synergetic.beta': 1.2}, timeout=15)
    assert not res[0].successful and 'synergetic.beta' in res[0].reason
    assert probe.get_parameters('/synergetic', ['synergetic.beta'], timeout=15)['synergetic.beta'] == 0.9
    r = probe.call(Trigger, '/synergetic/reset', Trigger.Request(), timeout=15)
    assert r.success
    # both nodes report on /diagnostics
    assert probe.wait_for(lambda: _diag_values(rec['diag'], 'sim') and _diag_values(rec['diag'], 'synergetic'), 5)


def test_the_loop_closes_and_each_message_is_delivered_once(composed):
    proc, probe, rec = composed
    pt = JointTrajectoryPoint(positions=[TARGET])
    probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'], points=[pt]))
    rec['diag'].clear()
    t_sent = time.monotonic()
    probe.sleep(3.0)
    skip_if_stalled(rec['state'])
    # the true link angle (not the controller's estimate) is at the target after the 0.5 s merge
    late = [m.data[1] for _, t, m in rec['true'].snapshot() if t > t_sent + 2.0]
    assert late, 'no /fjm/sim/true_state after the reference'
    assert max(abs(x - TARGET) for x in late) <= 2 * COUNT, (min(late), max(late))
    # each sample reaches the controller once and each voltage the sim once: 400 a second,
    # the rate at which the probe (another process) receives them, not twice that
    ctl, sim = _diag_values(rec['diag'], 'synergetic'), _diag_values(rec['diag'], 'sim')
    assert len(ctl) >= 2 and len(sim) >= 2
    samples, commands = _rate(ctl, 'samples'), _rate(sim, 'commands_received')
    assert 0.8 * 400 <= samples <= 1.1 * 400, f'the controller took {samples:.0f} samples/s'
    assert 0.8 * 400 <= commands <= 1.1 * 400, f'the sim took {commands:.0f} commands/s'


def test_sigint_stops_both_nodes_cleanly(procs):
    """SIGINT: exit 0, and both nodes leave the graph.

    Its own process, with node names no other test uses: a node of an earlier test that was
    killed (SIGKILL) stays on the graph until its DDS lease ends (Fast DDS: 20 s), under the
    same name ('sim' stayed 30 s once, beside one busy process).
    """
    names_wanted = {'sim_sigint', 'synergetic_sigint'}
    proc = procs.start('fjm-composed', args=['--plant-args=--ros-args -r __node:=sim_sigint',
                                             '--controller-args=--ros-args -r __node:=synergetic_sigint'],
                       params_files=FILES)
    with Probe('sigint_probe') as probe:
        names = probe.node.get_node_names_and_namespaces
        procs.wait_for(lambda: names_wanted <= {n for n, _ in names()}, 60, 'both nodes on the graph')
        proc.signal_group(signal.SIGINT)
        assert proc.proc.wait(timeout=20) == 0, proc.log()
        # a clean exit announces that its participant left (the nodes leave at once: 9 of 9 runs
        # of this process, quiet and beside a busy process); should that datagram be lost, the
        # lease ends 20 s after its last announcement
        t_exit = time.monotonic()
        left = probe.wait_for(lambda: not names_wanted & {n for n, _ in names()}, 30)
        took = time.monotonic() - t_exit
        if took > 1.0:
            print(f'\nthe stopped nodes left the graph {took:.1f} s after the exit', file=sys.stderr)
        if not left:
            # In about 1 of 6 CI runs this probe still listed both nodes 30-60 s after the exit, past
            # the 20 s lease of a participant that stopped announcing itself: what holds them then is
            # this probe's view (cause not found). A participant that joins now learns the graph
            # from what is alive: it must find this probe and not the stopped nodes.
            with Probe('sigint_probe_after') as fresh:
                now = fresh.node.get_node_names_and_namespaces
                assert fresh.wait_for(lambda: 'sigint_probe' in {n for n, _ in now()}, 30), \
                    f'a new participant discovered nothing: {sorted(now())}'
                found = fresh.wait_for(lambda: names_wanted & {n for n, _ in now()}, 5)
                assert not found, f'the stopped nodes are alive: a new participant found {sorted(now())}'
            print('\nthe first probe kept the stopped nodes in its graph; a new participant did not find them',
                  file=sys.stderr)


def test_a_disabled_controller_in_the_composed_process_holds_zero_volts(composed):
    proc, probe, rec = composed
    r = probe.call(SetBool, '/synergetic/enable', SetBool.Request(data=False), timeout=15)
    assert r.success
    rec['u'].clear()
    assert probe.wait_for(lambda: len(rec['u']) >= 100, 10)
    assert all(m.data == 0.0 for m in rec['u'].messages()[10:])


def test_runner_composed_meets_the_case_1_floors(tmp_path):
    from test_e2e_runner import ESS_MAX, PO_MAX, TS_MAX, judged_run
    # as the separate layout: run again only while a failed run was hit by a freeze of the machine
    res = judged_run(lambda i: tmp_path / f'run{i}', extra=['--composed'])
    assert res['rc'] == 0, (res['attempts'], res['stdout'])
    assert 'fjm-composed' in res['stdout']
    run = json.loads((res['out'] / 'run.json').read_text())
    assert 'sim' not in run['processes'] and 'fjm-composed' in ' '.join(run['processes']['controller']['argv'])
    metrics = json.loads((res['out'] / 'report' / 'metrics.json').read_text())
    segs = metrics['segments']
    assert len(segs) == 2, segs
    for seg in segs:
        assert seg['settling_time_s'] is not None and seg['settling_time_s'] <= TS_MAX, (seg, res['attempts'])
        assert seg['overshoot_pct'] <= PO_MAX, (seg, res['attempts'])
        assert abs(seg['steady_state_error_rad']) <= ESS_MAX, (seg, res['attempts'])
