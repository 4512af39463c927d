"""A node asked to stop is gone within its stop deadline, whatever hangs in its stop.

Every fjm node's main is ``fjm_description.ros_common.run_node``. Once CI saw a serial_bridge
that SIGINT and then SIGTERM did not end (fjm-run killed it after 8 s). Here a node hangs for
good at each step of its stop: in a callback when the signal comes, in its last words
(``on_stop``), or in the DDS teardown. Each time, after one SIGINT, the process must exit by
itself, print every thread's traceback, and say where it hung. If the main thread never got to
the last words (the controller's 0 V, the bridge's disable), the watch thread says them. The exit
status is 0 only if the last words are out.
"""

from __future__ import annotations

import signal
import sys
import textwrap
import time

import pytest

pytest.importorskip('rclpy')
pytest_plugins = ('nodeproc',)   # the `procs` fixture: node processes, always reaped

from fjm_description.ros_common import STOP_DEADLINE  # noqa: E402

STUCK_NODE = textwrap.dedent('''
    import sys, threading
    from fjm_description.ros_common import run_node
    from rclpy.node import Node

    HOW = sys.argv[1]

    def hang_for_good():
        threading.Event().wait()

    class Stuck(Node):
        def __init__(self):
            super().__init__('stuck')
            self.ticks = 0
            self.create_timer(0.05, self.tick)

        def tick(self):
            self.ticks += 1
            if self.ticks == 2:
                print('ready', flush=True)
                if HOW == 'callback':
                    hang_for_good()

        def destroy_node(self):
            if HOW == 'teardown':
                hang_for_good()
            print(f'destroyed with the executor holding {len(self.executor.get_nodes())} node(s)', flush=True)
            super().destroy_node()

    def last_words(node):
        if HOW == 'last_words':
            hang_for_good()
        print('last words out', flush=True)

    sys.exit(run_node('stuck', Stuck, on_stop=last_words))
''')


def _wait_for_text(proc, text: str, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.alive():
        if text in proc.log():
            return True
        time.sleep(0.05)
    return text in proc.log()


@pytest.mark.parametrize('how, phase, status', [
    # the main thread never came back from the callback: the watch thread says the last words
    ('callback', 'spinning', 0),
    # hung in them: 0 V / disable is not known to be out, so not a clean stop
    ('last_words', 'stuck: last_words', 1),
    # the last words were out; only the DDS teardown hung
    ('teardown', 'stuck: destroy_node', 0),
])
def test_a_node_hung_in_its_stop_exits_by_itself_and_says_where(procs, tmp_path, how, phase, status):
    script = tmp_path / 'stuck_node.py'
    script.write_text(STUCK_NODE)
    node = procs.start([sys.executable, str(script), how], name=f'stuck-{how}')
    assert _wait_for_text(node, 'ready', 60.0), node.log()
    node.proc.send_signal(signal.SIGINT)     # one signal, as a user's Ctrl-C; no SIGTERM, no SIGKILL
    # without the deadline the process never exits (each case hangs for good): wait far longer
    returncode = node.proc.wait(timeout=10 * STOP_DEADLINE + 30)
    log = node.log()
    assert returncode == status, log
    assert f'stuck: not stopped {STOP_DEADLINE:g} s after the signal (in {phase})' in log, log
    assert ('said the last words from the watch thread' in log) == (how == 'callback'), log
    assert 'hang_for_good' in log, log                # every thread's traceback, the hung one included
    assert ('last words out' in log) == (status == 0), log


def test_a_stopped_node_is_destroyed_after_its_executor_let_go_of_it(procs, tmp_path):
    """The executor shuts down first, while the node and the context exist. Left to the executor's
    destructor, after rclpy's shutdown, its release of the entities hung a sim once (4 s, holding
    the GIL, exit 1)."""
    script = tmp_path / 'stuck_node.py'
    script.write_text(STUCK_NODE)
    node = procs.start([sys.executable, str(script), 'none'], name='stop-order')
    assert _wait_for_text(node, 'ready', 60.0), node.log()
    node.proc.send_signal(signal.SIGINT)
    assert node.proc.wait(timeout=10 * STOP_DEADLINE) == 0, node.log()
    assert 'destroyed with the executor holding 0 node(s)' in node.log(), node.log()
