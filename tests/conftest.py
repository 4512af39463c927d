"""Session-wide test setup: DDS on loopback, a private ROS_DOMAIN_ID per test session.

Every process a test starts inherits this environment, so nodes never leave
the loopback interface and two test sessions on one machine never see each
other's topics.
"""

import os
import tempfile

import pytest

_LOCK_DIR = os.path.join(tempfile.gettempdir(), 'fjm-ros-domains')


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _claim_domain_id() -> int:
    """Claim a ROS_DOMAIN_ID in 1..100 no other live test session holds (a lock file per id)."""
    os.makedirs(_LOCK_DIR, exist_ok=True)
    start = os.getpid() % 100
    for i in range(100):
        domain = 1 + (start + i) % 100
        path = os.path.join(_LOCK_DIR, f'{domain}.lock')
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                with open(path) as f:
                    owner = int(f.read().strip() or 0)
            except (OSError, ValueError):
                owner = 0
            if owner and _pid_alive(owner):
                continue
            try:
                os.unlink(path)  # stale lock of a finished session
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except OSError:
                continue
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        return domain
    raise RuntimeError('no free ROS_DOMAIN_ID in 1..100')


def pytest_configure(config):
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.pop('ROS_STATIC_PEERS', None)
    if 'FJM_TEST_DOMAIN_ID' in os.environ:
        os.environ['ROS_DOMAIN_ID'] = os.environ['FJM_TEST_DOMAIN_ID']
    else:
        domain = _claim_domain_id()
        os.environ['ROS_DOMAIN_ID'] = str(domain)
        config._fjm_domain_lock = os.path.join(_LOCK_DIR, f'{domain}.lock')
    os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='fjm-roslog-'))
    os.environ.setdefault('MPLBACKEND', 'Agg')


def pytest_unconfigure(config):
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
