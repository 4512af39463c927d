"""Across hosts: the rig, the control PC and the log host in three network namespaces on a bridge.

``scripts/multihost.py`` builds the namespaces (a private /24 assigned here, removed at the end),
runs ``sim`` on the rig, ``synergetic`` + ``setpoint`` on the control host and ``fjm-record`` on the
log host, with the discovery the README tells users (``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``,
the test session's private ``ROS_DOMAIN_ID``). Case 1 through the link must meet the floors of
one host and the log host's bag must be complete; a 300 ms partition of the rig must end in the
sim's 0 V and the controller's own recovery, one of the log host must leave control alone and
show up as a gap in the bag. Needs root (network namespaces); skipped otherwise.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip('rclpy')
from fjm_bridge.testing import STEAL_DISTURBS, FreezeMonitor  # noqa: E402
from nodeproc import run_to_end  # noqa: E402

# Part of `make test` since it passed beside busy processes (6 of 6 on 2026-12-17: quiet, beside one
# and beside two, 43-48 s each). Network namespaces need root and iproute2; the script exits 77
# when the kernel refuses them (e.g. a container without CAP_NET_ADMIN), and the test skips then.
pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which('ip') is None,
                                reason='the multi-host test needs root and iproute2 (ip netns)')

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / 'scripts' / 'multihost.py'
COUNT = 2 * math.pi / 4000      # rad, one count of the link encoder
RATE = 400.0
PERIOD = 1 / RATE
COMMAND_TIMEOUT = 0.05          # s, the sim's default


def _namespaces_of(pid: int) -> list[str]:
    out = subprocess.run(['ip', 'netns', 'list'], capture_output=True, text=True).stdout
    return [line.split()[0] for line in out.splitlines() if line.startswith(f'fjmh-{pid}-')]


def _run(tmp: Path, args) -> dict:
    js = tmp / 'result.json'
    cmd = [sys.executable, str(SCRIPT), '--domain', os.environ['ROS_DOMAIN_ID'], '--out', str(tmp / 'out'),
           '--startup-timeout', '100',
           '--json', str(js), *args]
    with FreezeMonitor(0.003) as monitor:
        # after 240 s: SIGTERM, the script stops its nodes and removes the namespaces
        proc, stdout, _ = run_to_end(cmd, 240, stop=signal.SIGTERM)
    left = _namespaces_of(proc.pid)
    for ns in left:   # the script was killed outright: do what its clean-up would have done
        subprocess.run(['ip', 'netns', 'del', ns], capture_output=True)
    if proc.returncode == 77:
        pytest.skip(stdout.strip().splitlines()[-1] if stdout.strip() else 'no network namespaces here')
    res = json.loads(js.read_text()) if js.is_file() else {}
    longest = max((b - a for a, b in monitor.freezes), default=0.0)
    return {'rc': proc.returncode, 'stdout': stdout, 'res': res, 'left': left, 'longest_freeze': longest,
            'steal': monitor.steal}


HICCUP = 0.015      # s: a sample -> command latency this long (6 periods) is the loop held up


def _disturbed(run) -> str:
    """Why the machine, not the link or the stack, may have decided this run ('' if nothing did):
    a freeze of the whole machine over 20 ms, or the loop held up on its own hosts (a sample ->
    command latency of 15 ms or more; 2 ms at p99 on a quiet machine; 25 ms, 7 % of ticks held and
    P.O. 0.56 % in the one run of CI that failed here), or a hypervisor that took 5 % of the CPU
    time or more (``STEAL_DISTURBS``; a quiet run in which all three attempts failed with 22-70 ms
    latencies fell in a spell of 1-23 % steal)."""
    why = []
    if run['longest_freeze'] >= 0.02:
        why.append(f"a {run['longest_freeze'] * 1e3:.0f} ms freeze of the machine")
    if run['steal'] >= STEAL_DISTURBS:
        why.append(f"{run['steal']:.1%} of the CPU time stolen by the hypervisor")
    worst = (run['res'].get('latency') or {}).get('max')
    if worst is not None and worst >= HICCUP:
        why.append(f'a {worst * 1e3:.0f} ms sample -> command latency')
    return '; '.join(why)


def _run_retrying(tmp_path_factory, args, ok) -> dict:
    """Run; again (up to 3) only while a failed run was disturbed by the machine (:func:`_disturbed`)."""
    earlier = []
    for i in range(3):
        run = _run(tmp_path_factory.mktemp('multihost'), args)
        run['disturbed'], run['earlier'] = _disturbed(run), earlier
        if (run['rc'] == 0 and ok(run['res'])) or not run['disturbed']:
            break
        earlier.append(f"run {i + 1} failed, disturbed by {run['disturbed']}")
    return run


def _floors_met(res: dict) -> bool:
    segs = (res.get('metrics') or {}).get('segments') or []
    return len(segs) == 2 and all(s['settling_time_s'] is not None and s['settling_time_s'] <= 0.45
                                  and s['overshoot_pct'] <= 0.5 and abs(s['steady_state_error_rad']) <= COUNT
                                  for s in segs)


def _bag_complete(res: dict) -> bool:
    counts = (res.get('bag') or {}).get('counts') or {}
    return bool(counts) and all(c['messages'] - c.get('held', 0) >= 0.97 * c['expected'] for c in counts.values())


@pytest.fixture(scope='module')
def case1(tmp_path_factory):
    return _run_retrying(tmp_path_factory, ['--duration', '8'], lambda res: _floors_met(res) and _bag_complete(res))


@pytest.fixture(scope='module')
def faults(tmp_path_factory):
    return _run_retrying(tmp_path_factory, ['--duration', '6', '--fault', 'log-partition@1.0',
                                            'rig-partition@3.5'], lambda res: True)


def test_case1_across_hosts_meets_the_floors_of_one_host(case1):
    assert case1['rc'] == 0, case1['stdout']
    out = case1['stdout']
    res = case1['res']
    for host, addr in (('rig', '.1'), ('control', '.2'), ('log', '.3')):
        info = res['hosts'][host]
        assert info['address'].endswith(addr) and info['address'] in out and host in out
    assert 'sample -> command latency across the link' in out
    segs = res['metrics']['segments']
    assert len(segs) == 2, segs
    assert segs[0]['to'] == pytest.approx(math.pi / 2) and segs[1]['to'] == pytest.approx(-math.pi / 2)
    why = f"{case1['earlier']}; this run disturbed by {case1['disturbed'] or 'nothing'}"
    for seg in segs:
        assert seg['settling_time_s'] is not None and seg['settling_time_s'] <= 0.45, (seg, why)
        assert seg['overshoot_pct'] <= 0.5, (seg, why)
        assert abs(seg['steady_state_error_rad']) <= COUNT, (seg, why)
    assert not case1['left'], 'namespaces left behind'


def test_the_log_hosts_bag_is_complete(case1):
    assert case1['rc'] == 0, case1['stdout']
    bag = case1['res']['bag']
    for topic in ('/joint_states', '/fjm/motor_voltage', '/fjm/controller_state', '/fjm/sim/true_state'):
        c = bag['counts'][topic]
        # one per period; a tick held for a late sample publishes its state once more (controller_node)
        n = c['messages'] - c.get('held', 0)
        assert n >= 0.97 * c['expected'], (topic, c, case1['earlier'], case1['disturbed'])
        assert n <= 1.03 * c['expected'], (topic, c)
    # every sample of the rig reached the log host: no stamp is missing
    assert bag['joint_states_missing'] <= 0.01 * RATE * 8, bag


def test_a_rig_partition_ends_in_zero_volts_and_the_controller_recovers_by_itself(faults):
    assert faults['rc'] == 0, faults['stdout']
    res = faults['res']
    rig = next(f for f in res['faults'] if f['host'] == 'rig')
    # (the partition lasted what was asked; how much longer the `ip` commands took is the machine's)
    assert rig['surely_cut'] >= 0.3 - 1e-3, rig
    # the sim stopped the motor one command timeout after the last command reached it
    zero = rig['sim_zero_volt_after_last_command_ms']
    assert zero is not None and COMMAND_TIMEOUT * 1e3 - 5 <= zero <= COMMAND_TIMEOUT * 1e3 + 25, rig
    # the controller saw stale samples (code 1), held 0 V, and ran again without ~/enable
    assert rig['controller_fault_code'] == 1, rig
    assert rig['auto_recovered'] and 'reenabled' not in rig, rig
    assert rig['controller_running_again_after_heal_ms'] is not None, rig
    assert not res['errors'] and res['restarted_nodes'] == [], res['errors']
    assert not faults['left'], 'namespaces left behind'


def test_a_log_partition_leaves_control_alone_and_the_bag_counts_the_gap(faults):
    assert faults['rc'] == 0, faults['stdout']
    res = faults['res']
    log = next(f for f in res['faults'] if f['host'] == 'log')
    # no controller fault while only the log host was cut off
    during = [e for e in res['observer_events'] if e['event'] == 'state' and e['fault']
              and log['cut'] <= e['t'] <= log['healed'] + 0.2]
    assert not during, during
    assert log['controller_fault_code'] == 0 or log['controller_fault_after_cut_ms'] > 1e3 * (log['length'] + 0.2)
    # the bag shows the gap: most of the 120 samples of the 300 ms surely cut are missing, not made up
    # (counted from when the cut was in effect: the `ip` command took 0.1 s and more beside a busy
    # process, and 35 missing of 158 "expected" from the command's start was a short cut, not a bag
    # that made samples up)
    expected = log['surely_cut'] * RATE
    assert log['log_bag_joint_states_missing_around_fault'] >= 0.5 * expected, log
