"""A node test that failed while the hypervisor took the CPU runs again; one that failed on a calm machine fails.

The suite's own conftest runs in an inner pytest session (pytester), with the steal it measures
set by the test: 30 % (a spell as in the CI run of bc03584) or none.
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip('pytest_rerunfailures')
pytest_plugins = ('pytester',)

CONFTEST = Path(__file__).with_name('conftest.py')

INNER_CONFTEST = f'''
import importlib.util
import pytest

spec = importlib.util.spec_from_file_location('fjm_suite_conftest', {str(CONFTEST)!r})
suite = importlib.util.module_from_spec(spec)
spec.loader.exec_module(suite)
globals().update({{k: v for k, v in vars(suite).items() if k.startswith('pytest_')}})


class FakeMeter:
    def share(self):
        return float(open('steal').read())


suite.StealMeter = FakeMeter
suite.wait_for_calm = lambda limit: (True, 5.0)


@pytest.fixture
def procs():
    return None
'''

INNER_TESTS = '''
from pathlib import Path


def test_fails_once(procs):
    runs = Path('runs')
    n = int(runs.read_text()) + 1 if runs.exists() else 1
    runs.write_text(str(n))
    assert n > 1, 'the first attempt fails'


def test_without_nodes_fails_once():
    runs = Path('runs_plain')
    n = int(runs.read_text()) + 1 if runs.exists() else 1
    runs.write_text(str(n))
    assert n > 1, 'the first attempt fails'
'''


@pytest.fixture
def inner(pytester):
    pytester.makeconftest(INNER_CONFTEST)
    pytester.makepyfile(test_inner=INNER_TESTS)
    pytester.makeini('[pytest]\n')
    return pytester


def _run(inner, steal):
    (inner.path / 'steal').write_text(str(steal))
    return inner.runpytest_subprocess('-p', 'no:cacheprovider', '-rA')


def test_a_failure_while_the_hypervisor_took_30_percent_runs_again_and_says_why(inner):
    res = _run(inner, 0.30)
    res.assert_outcomes(passed=1, failed=1)
    assert res.parseoutcomes().get('rerun') == 1
    assert (inner.path / 'runs').read_text() == '2'
    # a test that starts no nodes is not run again
    assert (inner.path / 'runs_plain').read_text() == '1'
    res.stdout.fnmatch_lines(['*test_fails_once: failed while the hypervisor took 30.0% of the CPU time; '
                              'run again after 5 s (calm)*'])


def test_a_failure_on_a_calm_machine_is_a_failure(inner):
    res = _run(inner, 0.01)
    res.assert_outcomes(failed=2)
    assert 'rerun' not in res.parseoutcomes()
    assert (inner.path / 'runs').read_text() == '1'
