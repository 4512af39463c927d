"""Session-wide test setup: DDS on loopback, a private ROS_DOMAIN_ID per test session.

Every process a test starts inherits this environment, so nodes never leave
the loopback interface and two test sessions on one machine never see each
other's topics.

``FJM_TEST_LOAD=N`` runs the session beside N CPU-bound processes (a busy loop each, started
here and ended by PID when the session ends), as a laptop with a browser and a compiler beside
the stack: ``FJM_TEST_LOAD=1 make test``.
"""

import os
import shutil
import signal
import subprocess
import sys
import tempfile

import pytest

# one lock scheme for the runner and the tests: a run and a test session never share a domain
from fjm_controller.runner import claim_domain_id


def pytest_configure(config):
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.pop('ROS_STATIC_PEERS', None)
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
