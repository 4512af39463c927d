"""Session-wide test setup: DDS on loopback, a private ROS_DOMAIN_ID per test session.

Every process a test starts inherits this environment, so nodes never leave
the loopback interface and two test sessions on one machine never see each
other's topics.

``FJM_TEST_LOAD=N`` runs the session beside N CPU-bound processes (a busy loop each, started
here and ended by PID when the session ends), as a laptop with a browser and a compiler beside
the stack: ``FJM_TEST_LOAD=1 make test``.

A test that starts node processes (the ``procs`` fixture) and fails while the hypervisor took
``STEAL_DISTURBS`` (5 %) of the CPU time or more runs again (pytest-rerunfailures, twice at most),
once a 5-s stretch has been calm: spells of 15-40 % steal last minutes on this VM. A failure with
less steal than that is a failure.
"""

import os
import shutil
import signal
import subprocess
import sys
import tempfile

import pytest
from fjm_bridge.testing import STEAL_DISTURBS, StealMeter, wait_for_calm
from fjm_description.dds_env import use_loopback_profile

# one lock scheme for the runner and the tests: a run and a test session never share a domain
from fjm_controller.runner import claim_domain_id


def pytest_configure(config):
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.pop('ROS_STATIC_PEERS', None)
    use_loopback_profile(os.environ)    # the nodes and the in-process probes: data over UDP on loopback
    if 'FJM_TEST_DOMAIN_ID' in os.environ:
        os.environ['ROS_DOMAIN_ID'] = os.environ['FJM_TEST_DOMAIN_ID']
    else:
        domain, lock = claim_domain_id()
        os.environ['ROS_DOMAIN_ID'] = str(domain)
        config._fjm_domain_lock = lock
    if 'ROS_LOG_DIR' not in os.environ:   # the nodes' log files, removed with the session
        config._fjm_log_dir = os.environ['ROS_LOG_DIR'] = tempfile.mkdtemp(prefix='fjm-roslog-')
    os.environ.setdefault('MPLBACKEND', 'Agg')
    config._fjm_load = _start_load(int(os.environ.get('FJM_TEST_LOAD', '0') or 0))


def _start_load(n: int) -> list:
    """N busy processes, each in its own process group, not inheriting pytest's stdio."""
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass'], start_new_session=True,
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for _ in range(max(0, n))]


def pytest_report_header(config):
    load = getattr(config, '_fjm_load', [])
    if load:
        return f'fjm: {len(load)} CPU-bound process(es) beside the tests (FJM_TEST_LOAD), pids ' + \
            ', '.join(str(p.pid) for p in load)


def pytest_unconfigure(config):
    for proc in getattr(config, '_fjm_load', []):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    log_dir = getattr(config, '_fjm_log_dir', None)
    if log_dir:
        shutil.rmtree(log_dir, ignore_errors=True)
    lock = getattr(config, '_fjm_domain_lock', None)
    if lock:
        try:
            os.unlink(lock)
        except OSError:
            pass


@pytest.fixture(scope='session')
def ros_domain_id() -> int:
    """The ROS_DOMAIN_ID of this test session."""
    return int(os.environ['ROS_DOMAIN_ID'])


# -- a node test the hypervisor spoiled runs again, once the machine is calm -------------------

#: attempts after the first, for a test that starts node processes (the ``procs`` fixture)
NODE_TEST_RERUNS = 2
#: s: the longest wait for a calm machine before one rerun, and before all of them in a session
CALM_LIMIT, SESSION_CALM_LIMIT = 180.0, 900.0

_judge = {'item': None, 'meter': None, 'waited': 0.0, 'notes': []}


def _spoiled_by_the_machine(error=None) -> bool:
    """pytest-rerunfailures' condition: this attempt ran while the hypervisor took STEAL_DISTURBS or more."""
    item, meter = _judge['item'], _judge['meter']
    share = meter.share() if meter is not None else 0.0
    if share < STEAL_DISTURBS:
        return False
    item._fjm_spoiled = share
    return True


def pytest_collection_modifyitems(config, items):
    if not config.pluginmanager.hasplugin('rerunfailures'):
        return
    for item in items:
        if 'procs' in item.fixturenames and item.get_closest_marker('flaky') is None:
            item.add_marker(pytest.mark.flaky(reruns=NODE_TEST_RERUNS, condition=_spoiled_by_the_machine))


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    spoiled = getattr(item, '_fjm_spoiled', None)
    if spoiled is not None:      # a rerun: first wait for the spell to end
        item._fjm_spoiled = None
        budget = min(CALM_LIMIT, SESSION_CALM_LIMIT - _judge['waited'])
        calm, waited = wait_for_calm(limit=budget) if budget > 0 else (False, 0.0)
        _judge['waited'] += waited
        _judge['notes'].append(f'{item.nodeid}: failed while the hypervisor took {spoiled:.1%} of the CPU '
                               f'time; run again after {waited:.0f} s ({"calm" if calm else "not calm yet"})')
    _judge['item'] = item
    _judge['meter'] = StealMeter()


def pytest_terminal_summary(terminalreporter):
    if _judge['notes']:
        terminalreporter.write_sep('=', 'run again: the machine spoiled the first attempt')
        for note in _judge['notes']:
            terminalreporter.write_line(note)
