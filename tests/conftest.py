"""Session-wide test setup: DDS on loopback, a private ROS_DOMAIN_ID per test session.

Every process a test starts inherits this environment, so nodes never leave
the loopback interface and two test sessions on one machine never see each
other's topics.
"""

import os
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
