"""Test support for node tests: real node processes over DDS on loopback, always reaped.

* :class:`NodeProcess` -- one executable (a console script of the venv, e.g. ``sim``,
  or ``[sys.executable, '-m', module]``) in its own process group, with the test
  session's environment (tests/conftest.py sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
  and a private ``ROS_DOMAIN_ID``), stdout/stderr to a log file. :meth:`NodeProcess.stop`
  sends SIGINT, waits, then SIGTERM, then SIGKILL -- to its own group only.
* :class:`Processes` and the ``procs`` fixture -- every process started through them is
  stopped and reaped when the test ends, passed or failed; the log tails are printed
  (pytest shows them for a failed test).
* :class:`Probe` -- an in-test rclpy node, spun in a background thread in a context of its
  own: records messages with their receipt time, publishes, calls services and sets or
  gets parameters of other nodes, all with timeouts.

Use in a test module::

    from nodeproc import Probe, procs  # noqa: F401  (procs is a fixture)

    def test_x(procs):
        sim = procs.start('sim', params={'rate': 400.0})
        with Probe() as probe:
            js = probe.subscribe('/joint_states', JointState)
            assert probe.wait_for(lambda: len(js) > 10, timeout=10)
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Optional, Sequence

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
CONFIG = REPO / 'fjm_description' / 'config'


def session_env(extra: Optional[Mapping[str, str]] = None) -> dict:
    """The environment of a node process: this process's, DDS on loopback, unbuffered output."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # never leave the loopback interface
    env.pop('ROS_STATIC_PEERS', None)
    if 'ROS_DOMAIN_ID' not in env:
        raise RuntimeError('ROS_DOMAIN_ID is not set: run under pytest (tests/conftest.py) '
                           'or set a private one')
    env['PYTHONUNBUFFERED'] = '1'
    env.update(extra or {})
    return env


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (list, tuple)):
        if any(isinstance(v, float) for v in value):   # rcl wants one type per list: 0 -> 0.0
            value = [float(v) for v in value]
        return '[' + ','.join(_text(v) for v in value) + ']'
    return str(value)


def node_command(executable: str | Sequence[str], args: Sequence[str] = (),
                 params: Optional[Mapping[str, Any]] = None,
                 params_files: Iterable[str | Path] = ()) -> list[str]:
    """Command line of a node: ``BIN/executable args --ros-args --params-file F -p k:=v``.

    ``executable`` is a console script name of the venv, or a full argv list.
    """
    argv = [str(BIN / executable)] if isinstance(executable, str) else [str(a) for a in executable]
    argv += list(args)
    ros = []
    for f in params_files:
        ros += ['--params-file', str(f)]
    for k, v in (params or {}).items():
        ros += ['-p', f'{k}:={_text(v)}']
    if ros:
        argv += ['--ros-args'] + ros
    return argv


def run_to_end(cmd: Sequence[str], timeout: float, stop: int = signal.SIGINT,
               grace: float = 30.0) -> tuple[subprocess.Popen, str, bool]:
    """Run ``cmd`` in its own process group to its end; always reaped.

    After ``timeout`` s it gets ``stop`` (its own clean-up: nodes stopped, bag closed), after
    ``grace`` s more its group is killed. Returns (the process, its stdout+stderr, timed out).
    """
    proc = subprocess.Popen(list(cmd), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    timed_out = False
    try:
        stdout, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        proc.send_signal(stop)
        try:
            stdout, _ = proc.communicate(timeout=grace)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            stdout, _ = proc.communicate()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc, stdout, timed_out


class NodeProcess:
    """A node process in its own process group, logging to ``log_path``."""

    def __init__(self, argv: Sequence[str], log_path: str | Path, env: Optional[Mapping[str, str]] = None,
                 name: Optional[str] = None):
        self.argv = list(argv)
        self.log_path = Path(log_path)
        self.env = session_env(env)
        self.name = name or Path(self.argv[0]).name
        self.proc: Optional[subprocess.Popen] = None
        self.stop_signal: Optional[int] = None   # the signal that finally ended it in stop()

    def start(self) -> 'NodeProcess':
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, 'wb')
        try:
            # own session = own process group: stop() signals exactly this group
            self.proc = subprocess.Popen(self.argv, stdout=log, stderr=subprocess.STDOUT, env=self.env,
                                         start_new_session=True, cwd=str(REPO))
        finally:
            log.close()
        return self

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> Optional[int]:
        return self.proc.poll() if self.proc else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal_group(self, sig: int) -> None:
        """Send ``sig`` to this process's group (only the processes it started)."""
        if self.alive():
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def kill(self) -> int:
        """SIGKILL the group now (a crash, as the controller-death test needs); return the exit code."""
        self.signal_group(signal.SIGKILL)
        return self.proc.wait(timeout=10)

    def stop(self, timeout: float = 5.0) -> Optional[int]:
        """SIGINT, wait ``timeout`` s; then SIGTERM, wait; then SIGKILL. Return the exit code."""
        if self.proc is None:
            return None
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if not self.alive():
                break
            self.stop_signal = sig
            self.signal_group(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                continue
        try:
            # the group may hold children of the node; make sure none survives
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        return self.proc.wait(timeout=10)

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors='replace')
        except OSError:
            return ''


class Processes:
    """Starts node processes and guarantees they are all stopped and reaped (a context manager)."""

    def __init__(self, log_dir: str | Path):
        self.log_dir = Path(log_dir)
        self.started: list[NodeProcess] = []

    def start(self, executable: str | Sequence[str], args: Sequence[str] = (),
              params: Optional[Mapping[str, Any]] = None, params_files: Iterable[str | Path] = (),
              name: Optional[str] = None, env: Optional[Mapping[str, str]] = None) -> NodeProcess:
        """Start a node (see :func:`node_command`); its log is ``log_dir/<name>.log``."""
        argv = node_command(executable, args, params, params_files)
        name = name or Path(argv[0]).name
        n = sum(1 for p in self.started if p.name == name)
        log = self.log_dir / (f'{name}.log' if n == 0 else f'{name}-{n}.log')
        proc = NodeProcess(argv, log, env, name)
        self.started.append(proc)
        return proc.start()

    def wait_for(self, predicate: Callable[[], bool], timeout: float, what: str = 'the condition') -> None:
        """Poll ``predicate`` until true; fail at once, with its log, if a started node exits early.

        Raises AssertionError after ``timeout`` s or when a node died.
        """
        end = time.monotonic() + timeout
        while not predicate():
            dead = [p for p in self.started if p.returncode is not None and p.stop_signal is None]
            if dead:
                p = dead[0]
                raise AssertionError(f'{p.name} exited with {p.returncode} while waiting for {what}:\n'
                                     + '\n'.join(p.log().splitlines()[-20:]))
            if time.monotonic() > end:
                raise AssertionError(f'timed out after {timeout} s waiting for {what}')
            time.sleep(0.02)

    def stop_all(self, timeout: float = 5.0) -> None:
        for p in reversed(self.started):
            try:
                p.stop(timeout)
            except Exception as exc:  # keep reaping the others
                print(f'nodeproc: stopping {p.name} (pid {p.pid}) failed: {exc!r}')

    def dump_logs(self, tail: int = 40) -> None:
        for p in self.started:
            lines = p.log().splitlines()[-tail:]
            print(f'----- {p.name} (pid {p.pid}, exit {p.returncode}) {p.log_path}')
            print('\n'.join(lines))

    def __enter__(self) -> 'Processes':
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()
        self.dump_logs()


@pytest.fixture
def procs(tmp_path):
    """A :class:`Processes` whose nodes are stopped and reaped when the test ends."""
    with Processes(tmp_path / 'logs') as p:
        yield p


def skip_if_stalled(state_items: Iterable) -> None:
    """Skip the test if the machine stalled the controller into ``bad_dt``; fail if it did not.

    ``state_items``: ``(t_wall, t_mono, msg)`` of ``/fjm/controller_state`` (a
    :meth:`Recording.snapshot`, or a :class:`Recording`). ControlLoop refuses a period longer
    than ControlLoop.MAX_DT (0.25 s): the controller then outputs 0 V until fresh samples have
    flowed for ``recovery_time`` (a transient fault, by design). A shared VM does that now and then,
    and the run then shows nothing about what the
    test checks. It is a stall only if this process, too, saw the controller's messages stop
    for about that long before the faulted one; a ``bad_dt`` without that gap is a bug.
    """
    items = list(state_items.snapshot() if isinstance(state_items, Recording) else state_items)
    if not items:
        return
    fields = items[-1][2].layout.dim[0].label.split(',')
    i_fault, i_period = fields.index('fault'), fields.index('period')
    first = next((k for k, (_, _, m) in enumerate(items) if m.data[i_fault] == 5.0), None)
    if first is None:
        return
    longest = max(m.data[i_period] for _, _, m in items)
    gap = items[first][1] - items[first - 1][1] if first > 0 else math.inf
    if gap < 0.2:
        pytest.fail(f'the controller latched bad_dt (longest tick {longest * 1e3:.0f} ms) but its '
                    f'messages kept coming (gap {gap * 1e3:.0f} ms): not a stall of the machine')
    pytest.skip(f'the controller latched bad_dt: this machine stalled it (longest tick {longest * 1e3:.0f} ms)')


def ticks_before_fault(rec: 'Recording', n: int = 12) -> str:
    """The last ``n`` /fjm/controller_state messages up to the first fault, for a failure message.

    Their period, sample age, speed estimates and voltage tell a runaway from an estimate that
    jumped ('' when no message has a fault).
    """
    items = rec.snapshot()
    if not items:
        return ''
    f = items[-1][2].layout.dim[0].label.split(',')
    k = next((i for i, (_, _, m) in enumerate(items) if m.data[f.index('fault')] != 0.0), None)
    if k is None:
        return ''
    keys = ('period', 'sample_age', 'x2_hat', 'x4_hat', 'u_unsat', 'error', 'fault')
    rows = [' '.join(f'{key} {m.data[f.index(key)]:.4g}' for key in keys) for _, _, m in items[max(0, k - n):k + 1]]
    return 'ticks up to the first fault:\n' + '\n'.join(rows) + '\n' + _before_fault_summary(items, k, f)


def _before_fault_summary(items, k: int, f: list, window: float = 2.0) -> str:
    """How the loop ran in the ``window`` s (receipt time) before tick ``k``: did starvation come
    first (old samples, long periods), and when did the law leave the drive's range."""
    t_fault = items[k][1]
    before = [(t, m.data) for _, t, m in items[:k] if t >= t_fault - window]
    if not before:
        return ''
    age = np.array([d[f.index('sample_age')] for _, d in before])
    period = np.array([d[f.index('period')] for _, d in before])
    u = np.array([d[f.index('u_unsat')] for _, d in before])
    over = np.flatnonzero(np.abs(u) > 12.0)
    first_over = f'{before[over[0]][0] - t_fault:.3f} s' if len(over) else 'never'
    return (f'the {window:g} s before it: {len(before)} ticks, sample_age p50 {np.median(age) * 1e3:.2f} / max '
            f'{age.max() * 1e3:.1f} ms ({int((age > 0.010).sum())} over 10 ms), period max {period.max() * 1e3:.1f} ms '
            f'({int((period > 0.010).sum())} over 10 ms); |u_unsat| first over 12 V at {first_over}, '
            f'{len(over)} ticks over')


def dump_recordings(path: 'str | Path', **recordings: 'Recording') -> Path:
    """Write Float64MultiArray recordings to one CSV (topic, receipt time, the message's fields).

    For a failure that the last ticks alone do not explain: the whole move, to read afterwards.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'w') as f:
        for name, rec in recordings.items():
            items = rec.snapshot()
            if not items:
                continue
            f.write(f'# {name}: t_mono,{items[-1][2].layout.dim[0].label}\n')
            for _, t_mono, m in items:
                f.write(f'{name},{t_mono:.6f},' + ','.join(f'{v:.6g}' for v in m.data) + '\n')
    return path


def wait_until_driving(probe: 'Probe', state: 'Recording', timeout: float = 60.0,
                       node: str = '/synergetic') -> None:
    """Wait until the controller drives the motor: ten state messages in a row enabled, no fault.

    Nothing is re-enabled here: a start-up stall of a loaded machine is a transient fault that the
    controller recovers from by itself (fault_policy recover). A latched fault fails at once.
    ``state`` records ``/fjm/controller_state``.
    """
    from fjm_controller.runner import FAULTS, TRANSIENT_CODES, controller_status
    end = time.monotonic() + timeout
    while True:
        state.clear()
        if not probe.wait_for(lambda: len(state) >= 10, max(0.0, end - time.monotonic())):
            raise AssertionError(f'{node} not driving the motor within {timeout} s')
        recent = [controller_status(m) for m in state.messages()[-10:]]
        if all(st['fault'] == 0.0 and st['enabled'] == 1.0 for st in recent):
            return
        latched = [int(st['fault']) for st in recent if st['fault'] and int(st['fault']) not in TRANSIENT_CODES]
        if latched:
            raise AssertionError(f'{node} latched a fault before the test began: {FAULTS.get(latched[0])}')


# --- the in-test node -----------------------------------------------------------------------

class Recording:
    """Messages of one topic with their receipt times: ``(t_wall, t_mono, msg)`` tuples.

    ``t_wall`` is ``time.time()`` (comparable with header stamps of nodes on this host),
    ``t_mono`` is ``time.monotonic()``.
    """

    def __init__(self, topic: str):
        self.topic = topic
        self.items: list[tuple[float, float, Any]] = []
        self._lock = threading.Lock()

    def _add(self, msg: Any) -> None:
        item = (time.time(), time.monotonic(), msg)
        with self._lock:
            self.items.append(item)

    def __len__(self) -> int:
        return len(self.items)

    def snapshot(self) -> list[tuple[float, float, Any]]:
        with self._lock:
            return list(self.items)

    def messages(self) -> list:
        return [m for _, _, m in self.snapshot()]

    def last(self) -> Any:
        with self._lock:
            return self.items[-1][2] if self.items else None

    def since(self, t_mono: float) -> list[tuple[float, float, Any]]:
        """Items received at or after ``t_mono`` (a ``time.monotonic()`` value)."""
        return [it for it in self.snapshot() if it[1] >= t_mono]

    def clear(self) -> None:
        with self._lock:
            self.items.clear()


class Probe:
    """An rclpy node inside the test process, spinning in a background thread.

    It uses an rclpy context of its own, so tests may create and close probes freely.
    Every blocking call has a timeout. Close it (or use ``with Probe() as probe``).
    """

    def __init__(self, name: str = 'fjm_probe', executor: str = 'events'):
        import rclpy
        from rclpy.signals import SignalHandlerOptions
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        if executor == 'events':
            from rclpy.experimental import EventsExecutor
            self.executor = EventsExecutor(context=self.context)
        else:
            self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.recordings: dict[str, Recording] = {}
        self._publishers: dict[str, Any] = {}
        self._clients: dict[str, Any] = {}
        self._closed = False
        self._thread = threading.Thread(target=self._spin, name=f'{name}-spin', daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._closed and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # context shut down while waiting
                if self._closed or not self.context.ok():
                    break
                raise

    # -- topics ---------------------------------------------------------------------------
    def subscribe(self, topic: str, msg_type, qos=None) -> Recording:
        """Record ``topic`` (default QoS: reliable, keep-last 1000 so no burst is lost)."""
        from rclpy.qos import QoSProfile
        rec = Recording(topic)
        self.node.create_subscription(msg_type, topic, rec._add, qos or QoSProfile(depth=1000))
        self.recordings[topic] = rec
        return rec

    def publisher(self, topic: str, msg_type, qos=None):
        """A publisher on ``topic`` (default QoS: reliable, keep-last 10)."""
        if topic not in self._publishers:
            self._publishers[topic] = self.node.create_publisher(msg_type, topic, qos or 10)
        return self._publishers[topic]

    def publish(self, topic: str, msg) -> None:
        self.publisher(topic, type(msg)).publish(msg)

    def timer(self, period: float, callback: Callable[[], None]):
        """A steady-clock timer run in the probe's thread (e.g. a plant publishing at 400 Hz)."""
        from rclpy.clock import Clock, ClockType
        return self.node.create_timer(period, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def count_subscribers(self, topic: str) -> int:
        return self.node.count_subscribers(topic)

    def count_publishers(self, topic: str) -> int:
        return self.node.count_publishers(topic)

    # -- waiting --------------------------------------------------------------------------
    @staticmethod
    def wait_for(predicate: Callable[[], bool], timeout: float, interval: float = 0.01) -> bool:
        """Poll ``predicate`` until true (return True) or ``timeout`` s pass (return False)."""
        end = time.monotonic() + timeout
        while True:
            if predicate():
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(interval)

    @staticmethod
    def sleep(seconds: float) -> None:
        time.sleep(seconds)

    # -- services and parameters ----------------------------------------------------------
    def call(self, srv_type, name: str, request, timeout: float = 5.0, attempts: int = 3):
        """Call service ``name``; return the response, or raise TimeoutError.

        A request unanswered for ``timeout`` s is sent again, up to ``attempts`` times in all, as
        a user repeats ``ros2 param get``. Only for idempotent calls (parameters, enable, reset).
        Why: the service is "available" once its request reader matches, and a response sent
        before the server has matched this client's response reader is dropped. Beside two busy
        processes one ``get_parameters`` went unanswered for 5 s right after the node came up.
        """
        client = self._clients.get(name)
        if client is None:
            client = self._clients[name] = self.node.create_client(srv_type, name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f'service {name} not available after {timeout} s')
        for attempt in range(1, attempts + 1):
            done = threading.Event()
            future = client.call_async(request)
            future.add_done_callback(lambda _f: done.set())
            if done.wait(timeout):
                return future.result()
            client.remove_pending_request(future)
            print(f'service {name}: no response after {timeout} s (attempt {attempt} of {attempts})', flush=True)
        raise TimeoutError(f'service {name}: no response after {attempts} requests, {timeout} s each')

    def set_parameters(self, node_name: str, values: Mapping[str, Any], timeout: float = 5.0) -> list:
        """Set parameters of ``node_name`` one by one; return their ``SetParametersResult`` list."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        req = SetParameters.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        return list(self.call(SetParameters, f'/{node_name.lstrip("/")}/set_parameters', req, timeout).results)

    def get_parameters(self, node_name: str, names: Sequence[str], timeout: float = 5.0) -> dict:
        """Current values of parameters of ``node_name``, as Python values."""
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python
        req = GetParameters.Request()
        req.names = list(names)
        res = self.call(GetParameters, f'/{node_name.lstrip("/")}/get_parameters', req, timeout)
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values)}

    # -- lifetime -------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._thread.join(timeout=2.0)
        try:
            self.executor.shutdown()
        except Exception:
            pass
        self.node.destroy_node()
        self.context.try_shutdown()

    def __enter__(self) -> 'Probe':
        return self

    def __exit__(self, *exc) -> None:
        self.close()
