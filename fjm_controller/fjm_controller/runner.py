"""``fjm-run``: the experiment runner — sim, controller, setpoint and recorder as separate processes.

What it does, in order:

1. Prepares the environment of every child: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
   unless ``--discovery-range`` says otherwise (multi-host), ``ROS_STATIC_PEERS`` dropped
   while on loopback, and a ``ROS_DOMAIN_ID`` (the caller's, else a free one it claims).
2. Starts the recorder (``fjm-record``, MCAP bag in ``OUT/bag``), the controller
   (``synergetic``), then the plant (``sim``, or ``serial_bridge`` with ``--hardware PORT``),
   each with the YAML configs of fjm_description (``--ros-args --params-file ...``). With
   ``--composed`` the plant and the controller are one process, ``fjm-composed``, in the
   controller's role (same parameters per node; the sample -> command hop stays in the process).
3. Waits until the loop is live and the bag will hold the whole run: the controller drives
   the motor (``/fjm/controller_state``: enabled, no fault — a transient fault of a start-up
   stall clears by itself while the plant still rests; a latched one ends the start) and the recorder reports
   (on ``/diagnostics``) that it receives ``/joint_states`` and ``/fjm/motor_voltage``. Only
   then it starts the setpoint node; t = 0 is its first ``/fjm/reference`` message.
4. At t = 0 the sim switches its disturbance on by itself (``disturbance.start_on_reference``: the
   plant rests without it while the stack comes up, so d acts on a loop with d_hat = 0, as in the
   paper; d's time counts from there). After ``--duration`` s it
   stops the setpoint, the controller and the plant, then the recorder (which drains its
   queues and closes the bag) — SIGINT, then SIGTERM, then SIGKILL after a timeout, each by
   the process group it created.
5. Runs the report (:mod:`fjm_controller.report`) on the bag into ``OUT/report`` and prints
   where the bag and the report are, and the Table 1 lines.

The exit status is non-zero when a node crashed (exited before it was stopped, or did not
exit cleanly when stopped), when the stack did not come up, or when the report failed.
Node output goes to ``OUT/logs/<node>.log``; while the run lasts, ``OUT/pids.json`` lists the
PIDs of the nodes (each leads its own process group), for a supervisor that has to clean up
after a runner killed with SIGKILL.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from fjm_controller.recorder import DIAGNOSTIC_NAME, parse_topics
from fjm_controller.supervisor import FAULT_CODES, TRANSIENT_FAULTS
from fjm_description.dds_env import use_loopback_profile

#: Executables the runner starts: role -> (package, executable).
EXECUTABLES = {
    'recorder': ('fjm_controller', 'fjm-record'),
    'sim': ('fjm_sim', 'sim'),
    'bridge': ('fjm_bridge', 'serial_bridge'),
    'controller': ('fjm_controller', 'synergetic'),
    'setpoint': ('fjm_controller', 'setpoint'),
    'composed': ('fjm_controller', 'fjm-composed'),
}

#: Scenario names the setpoint node plays as built-in profiles (the rest are YAML scenario files).
PROFILES = ('paper-step', 'paper-cosine', 'smooth-steps')

#: Exit statuses that count as a clean stop after SIGINT/SIGTERM.
_CLEAN_EXIT = {0, -signal.SIGINT, 128 + signal.SIGINT, -signal.SIGTERM, 128 + signal.SIGTERM}

_DOMAIN_LOCK_DIR = Path(tempfile.gettempdir()) / 'fjm-ros-domains'


class RunError(RuntimeError):
    """The stack did not come up or a node crashed."""


# -- environment ------------------------------------------------------------------------------

def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def claim_domain_id(low: int = 1, high: int = 100) -> tuple[int, Path | None]:
    """A ROS_DOMAIN_ID in ``[low, high]`` no other live fjm run or test session holds.

    One lock file per id, holding the owner's PID; tests/conftest.py claims its session's
    domain here too, so a run and a test session on one machine never share a domain.
    Returns the id and its lock file (the caller removes it when done).
    """
    _DOMAIN_LOCK_DIR.mkdir(parents=True, exist_ok=True)
    span = high - low + 1
    start = os.getpid() % span
    for i in range(span):
        domain = low + (start + i) % span
        path = _DOMAIN_LOCK_DIR / f'{domain}.lock'
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                owner = int(path.read_text().strip() or 0)
            except (OSError, ValueError):
                owner = 0
            if owner and _pid_alive(owner):
                continue
            try:
                path.unlink()  # stale lock of a finished run
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except OSError:
                continue
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        return domain, path
    raise RunError(f'no free ROS_DOMAIN_ID in {low}..{high}')


def child_environment(base: dict[str, str], discovery_range: str, log_dir: Path) -> tuple[dict, Path | None]:
    """The environment of every process the runner starts (and of its own probe node).

    DDS stays on loopback unless ``discovery_range`` is something else than LOCALHOST; the
    domain is the caller's ``ROS_DOMAIN_ID`` or a free one claimed here (lock path returned).
    """
    env = dict(base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = discovery_range
    if discovery_range == 'LOCALHOST':
        # static peers would send traffic to other hosts even with LOCALHOST discovery
        env.pop('ROS_STATIC_PEERS', None)
    use_loopback_profile(env)      # on one host: data over UDP on loopback (fjm_description.dds_env)
    lock = None
    if not env.get('ROS_DOMAIN_ID', '').strip():
        domain, lock = claim_domain_id()
        env['ROS_DOMAIN_ID'] = str(domain)
    env.setdefault('ROS_LOG_DIR', str(log_dir / 'ros'))
    env['PYTHONUNBUFFERED'] = '1'  # node logs reach the log files as they happen
    env.setdefault('MPLBACKEND', 'Agg')
    return env, lock


# -- executables and parameters ---------------------------------------------------------------

def find_executable(package: str, name: str) -> list[str]:
    """Command that runs console script ``name`` of ``package``.

    Looks, in order, in the colcon install (ament index: ``<prefix>/lib/<package>/<name>``), next
    to this Python interpreter (a venv's ``bin``), and finally runs the entry point of the
    installed distribution with this interpreter.
    """
    try:
        from ament_index_python.packages import get_package_prefix
        exe = Path(get_package_prefix(package)) / 'lib' / package / name
        if exe.is_file() and os.access(exe, os.X_OK):
            return [str(exe)]
    except Exception:  # not a colcon install: the venv is next
        pass
    exe = Path(sys.executable).parent / name
    if exe.is_file() and os.access(exe, os.X_OK):
        return [str(exe)]
    from importlib.metadata import entry_points
    for ep in entry_points(group='console_scripts'):
        if ep.name == name and ep.value.split('.')[0] == package:
            module, _, func = ep.value.partition(':')
            code = f'import sys; from {module} import {func} as m; sys.exit(m())'
            return [sys.executable, '-c', code]
    raise RunError(f'executable {name} of package {package} not found (is the package installed?)')


def config_files() -> dict[str, Path]:
    """The YAML parameter files of fjm_description (installed share dir, else the source tree)."""
    from fjm_description.config import config_path
    files = {name: config_path(f'{name}.yaml') for name in ('plant', 'synergetic', 'pid')}
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        raise RunError(f'config files missing: {", ".join(missing)}')
    return files


def ros_args(params_files: Sequence[Path], params: dict[str, Any]) -> list[str]:
    """``--ros-args --params-file F ... -p name:=value ...``."""
    out = ['--ros-args']
    for f in params_files:
        out += ['--params-file', str(f)]
    for name, value in params.items():
        if isinstance(value, bool):
            text = 'true' if value else 'false'
        else:
            text = str(value)
        out += ['-p', f'{name}:={text}']
    return out


@dataclass
class Scenario:
    """What the runner runs: the setpoint node's profile and how the report judges it."""

    name: str
    profile: str
    duration: float
    tracking: bool
    profile_file: str | None = None
    segments: list | None = None
    disturbance: float | None = None
    parameters: dict = field(default_factory=dict)
    controller: str | None = None
    disturbance_spec: Any = None
    initial_state: tuple | None = None
    friction: dict | None = None


def resolve_scenario(spec: str, duration: float | None) -> Scenario:
    """The scenario to run: a setpoint profile name, a named scenario or a scenario YAML file.

    Duration, disturbance and how the run is judged come from the scenario file of
    :mod:`fjm_controller.experiment` (``paper-step`` and ``paper-cosine`` are such files too), so an
    offline run and a node run of one scenario are the same experiment. A file that is not a
    built-in profile is played by the setpoint node as ``profile:=yaml``.
    """
    from fjm_controller.experiment import ScenarioError, load_scenario
    from fjm_controller.trajectories import StepSequence, segments_of
    try:
        sc = load_scenario(spec)
    except ScenarioError as exc:
        if spec not in PROFILES:
            raise RunError(f'--scenario {spec}: {exc}') from None
        sc = None
    if sc is None:  # a built-in profile without a scenario file (smooth-steps)
        dur = float(duration if duration is not None else 10.0)
        return Scenario(spec, spec, dur, tracking=False)
    dur = float(duration if duration is not None else sc.duration)
    raw_steps = type(sc.trajectory) is StepSequence
    # raw steps are found in the recorded setpoint (what the controller really saw, and when);
    # smoothed moves cannot be, so their nominal segments go with the bag
    segments = None if raw_steps else [list(seg) for seg in segments_of(sc.trajectory, dur)] or None
    tracking = sc.tracking if sc.tracking is not None else not segments_of(sc.trajectory, dur)
    disturbance = sc.disturbance_spec if isinstance(sc.disturbance_spec, (int, float)) else None
    is_profile = spec in PROFILES
    return Scenario(sc.name, spec if is_profile else 'yaml', dur, bool(tracking),
                    profile_file=None if is_profile else str(Path(sc.source).resolve()),
                    segments=segments, disturbance=disturbance, parameters=dict(sc.parameters),
                    controller=sc.controller, disturbance_spec=sc.disturbance_spec,
                    initial_state=tuple(sc.initial_state), friction=sc.friction_spec)


def sim_disturbance_parameters(spec: Any) -> dict[str, Any]:
    """The sim's ``disturbance.*`` parameters of a :func:`fjm_sim.disturbance.from_spec` spec.

    A number is a constant torque (N*m); a mapping ``{kind: step, time: 3, after: 50}`` sets its
    kind and fields. The sim's clock starts with the sim, a little before the run's t = 0.
    """
    if spec is None:
        return {}
    if isinstance(spec, (int, float)):
        return {'disturbance.kind': 'constant', 'disturbance.value': float(spec)}
    spec = dict(spec)
    out: dict[str, Any] = {'disturbance.kind': str(spec.pop('kind', 'constant'))}
    out.update({f'disturbance.{k}': float(v) for k, v in spec.items()})
    return out


# -- child processes --------------------------------------------------------------------------

@dataclass
class Child:
    """A node process the runner started, in its own process group (so its children stop too)."""

    name: str
    argv: list
    log_path: Path
    proc: subprocess.Popen | None = None
    stopping: bool = False
    returncode: int | None = None
    killed: bool = False
    notes: list = field(default_factory=list)

    def start(self, env: dict) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = self.log_path.open('wb')
        try:
            self.proc = subprocess.Popen(self.argv, env=env, stdin=subprocess.DEVNULL, stdout=log,
                                         stderr=subprocess.STDOUT, start_new_session=True)
        finally:
            log.close()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def poll(self) -> int | None:
        if self.proc is None:
            return None
        rc = self.proc.poll()
        if rc is not None:
            self.returncode = rc
        return rc

    def crashed(self) -> bool:
        """Exited before the runner stopped it, or not cleanly when stopped."""
        if self.proc is None:
            return False
        rc = self.poll()
        if rc is None:
            return False
        if not self.stopping:
            return True
        return self.killed or rc not in _CLEAN_EXIT

    def _signal(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)  # the group this runner created for the child
        except ProcessLookupError:
            pass

    def send(self, sig: int) -> None:
        """Mark as stopping and send ``sig`` to the child's process group (no-op once it exited)."""
        if self.proc is None:
            return
        if not self.stopping and self.poll() is not None:
            return  # died on its own: a crash, keep it so
        self.stopping = True
        if self.poll() is None:
            self._signal(sig)

    def wait(self, timeout: float) -> int | None:
        """Wait for the exit; SIGTERM, then SIGKILL the group when ``timeout`` runs out. Reaps."""
        if self.proc is None:
            return None
        try:
            self.returncode = self.proc.wait(timeout)
            return self.returncode
        except subprocess.TimeoutExpired:
            pass
        waited = f'{timeout:g} s after SIGINT'
        for sig in (signal.SIGTERM, signal.SIGKILL):
            self.notes.append(f'no exit {waited}, sent {signal.Signals(sig).name}')
            self.killed = self.killed or sig == signal.SIGKILL
            self._signal(sig)
            try:
                self.returncode = self.proc.wait(3.0)
                return self.returncode
            except subprocess.TimeoutExpired:
                waited = '3 s after SIGTERM'
        self.returncode = self.proc.wait()
        return self.returncode

    def stop(self, timeout: float) -> int | None:
        """SIGINT, then escalate (see :meth:`wait`)."""
        self.send(signal.SIGINT)
        return self.wait(timeout)

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors='replace').splitlines()
        except OSError:
            return ''
        return '\n'.join(text[-lines:])


# -- readiness probe --------------------------------------------------------------------------

class Probe:
    """The runner's own rclpy node: watches the graph and a few messages, never publishes.

    Subscriptions exist only while a start-up stage needs them, so the runner adds no load
    to the machine while the loop runs.
    """

    def __init__(self, env: dict):
        for key in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID'):
            os.environ[key] = env[key]
        if 'ROS_STATIC_PEERS' not in env:
            os.environ.pop('ROS_STATIC_PEERS', None)
        use_loopback_profile(os.environ)
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('fjm_runner', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._subs: dict[str, Any] = {}
        self.last: dict[str, Any] = {}
        self.count: dict[str, int] = {}
        self.first_at: dict[str, float] = {}
        self.recorder_counts: dict[str, int] = {}

    def watch(self, topic: str, msg_type) -> None:
        """Keep the newest message, the count and the first receipt time (monotonic) of ``topic``."""
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        if topic in self._subs:
            return
        # best effort matches reliable and best-effort publishers alike
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)

        def callback(msg, _topic=topic):
            self.last[_topic] = msg
            self.count[_topic] = self.count.get(_topic, 0) + 1
            self.first_at.setdefault(_topic, time.monotonic())
            if _topic == '/diagnostics':
                self._on_diagnostics(msg)

        self._subs[topic] = self.node.create_subscription(msg_type, topic, callback, qos)

    def unwatch(self, topic: str) -> None:
        sub = self._subs.pop(topic, None)
        if sub is not None:
            self.node.destroy_subscription(sub)

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name.endswith(DIAGNOSTIC_NAME):
                for kv in status.values:
                    try:
                        self.recorder_counts[kv.key] = int(kv.value)
                    except ValueError:
                        pass

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            self.executor.spin_once(timeout_sec=min(left, 0.05))

    def subscriber_nodes(self, topic: str) -> set[str]:
        """Nodes subscribed to ``topic``, this probe excluded."""
        return {i.node_name for i in self.node.get_subscriptions_info_by_topic(topic)} - {'fjm_runner'}

    def close(self) -> None:
        import rclpy
        for topic in list(self._subs):
            self.unwatch(topic)
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        if self.context.ok():
            rclpy.shutdown(context=self.context)


def controller_status(msg) -> dict[str, float]:
    """Fields of a ``/fjm/controller_state`` message (labelled layout) by name."""
    from fjm_controller.report import multiarray_labels
    return dict(zip(multiarray_labels(msg), msg.data))


#: Codes of the controller_state ``fault`` field (fjm_controller.supervisor.FAULT_CODES).
FAULTS = {1: 'stale /joint_states', 2: 'NaN measurement', 3: 'NaN reference', 4: 'NaN output',
          5: 'bad period', 6: 'other', 7: 'joint limit', 8: 'repeated transients', 9: 'implausible measurement'}
#: Codes of the faults the controller recovers from by itself (fault_policy recover).
TRANSIENT_CODES = tuple(sorted(FAULT_CODES[f] for f in TRANSIENT_FAULTS))


# -- the run ----------------------------------------------------------------------------------

@dataclass
class RunResult:
    """Where things are and how the run went."""

    out_dir: Path
    bag: Path
    report_dir: Path
    metrics: dict | None = None
    markdown: str = ''
    crashed: list = field(default_factory=list)
    errors: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    processes: dict = field(default_factory=dict)
    domain_id: str = ''

    @property
    def ok(self) -> bool:
        return not self.crashed and not self.errors


class Runner:
    """Start, sequence, stop and report one experiment (see the module docstring)."""

    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.scenario = resolve_scenario(args.scenario, args.duration)
        # --controller, else the scenario's, else the paper's law
        args.controller = args.controller or self.scenario.controller or 'synergetic'
        self.out = Path(args.out)
        self.bag = self.out / 'bag'
        self.report_dir = self.out / 'report'
        self.logs = self.out / 'logs'
        self.children: dict[str, Child] = {}
        self.lock: Path | None = None
        self.probe: Probe | None = None
        self.interrupted: str | None = None
        self.recorded = parse_topics(args.topics)
        self.disturbance: dict[str, Any] = {}

    # building the command lines
    def _commands(self, files: dict[str, Path]) -> dict[str, list]:
        a, s = self.args, self.scenario
        extra = [Path(p).resolve() for p in a.params_file]
        meta = {'fjm.scenario': s.name, 'fjm.duration': f'{s.duration:g}',
                'fjm.tracking': str(s.tracking).lower(), 'fjm.controller': a.controller,
                'fjm.plant': 'hardware' if a.hardware else 'sim'}
        if s.segments:
            meta['fjm.segments'] = json.dumps(s.segments)
        disturbance = a.disturbance if a.disturbance is not None else s.disturbance
        if disturbance is not None and not a.hardware:
            meta['fjm.disturbance'] = f'{disturbance:g}'
        rec = find_executable(*EXECUTABLES['recorder']) + ['-o', str(self.bag)]
        for k, v in meta.items():
            rec += ['--meta', f'{k}={v}']
        if a.topics:
            rec += ['--topics', *a.topics]
        cmds = {'recorder': rec}
        if a.hardware:
            cmds['bridge'] = find_executable(*EXECUTABLES['bridge']) + ros_args(
                [files['plant'], files['synergetic'], *extra], {'port': a.hardware})
        else:
            sim_params: dict[str, Any] = dict(s.parameters)  # plant.* overrides of the scenario
            # No disturbance until t = 0 of the run: the plant rests while the stack comes up (so a
            # controller that recovers from a start-up hiccup finds it where it started), and at
            # t = 0 d acts on a loop with d_hat = 0, as in the paper. The sim itself switches d on
            # at the first /fjm/reference it receives (this process may see it seconds late on a
            # loaded machine: 4.2 s once, beside one busy process).
            self.disturbance = sim_disturbance_parameters(
                float(disturbance) if disturbance is not None else s.disturbance_spec)
            if self.disturbance:
                sim_params.update(self.disturbance)
                sim_params['disturbance.start_on_reference'] = True
            if s.initial_state is not None:
                sim_params['initial_state'] = [float(v) for v in s.initial_state]
            for key, value in (s.friction or {}).items():
                if key in ('coulomb', 'viscous'):
                    sim_params[f'friction.{key}'] = float(value)
            cmds['sim'] = find_executable(*EXECUTABLES['sim']) + ros_args(
                [files['plant'], files['synergetic'], *extra], sim_params)
        # the scenario's dotted overrides (e.g. synergetic.manifold) go to the controller
        cmds['controller'] = find_executable(*EXECUTABLES['controller']) + ros_args(
            [files['plant'], files['synergetic'], files['pid'], *extra],
            {**s.parameters, 'controller': a.controller})
        # the first message start_delay after the setpoint's start and once every subscription
        # has matched its publisher (min_subscribers, set in _start_stack), so all see the run
        # from its first sample
        sp_params: dict[str, Any] = {'profile': s.profile, 'start_delay': a.start_delay}
        if s.profile_file:
            sp_params['profile_file'] = s.profile_file
        cmds['setpoint'] = find_executable(*EXECUTABLES['setpoint']) + ros_args(
            [files['synergetic'], *extra], sp_params)
        if a.composed:
            # one process (fjm-composed) for the plant and the controller, same arguments per node;
            # it takes the controller's role (its log, its crash check) and the plant is not started
            plant = cmds.pop('bridge' if a.hardware else 'sim')
            ctl = cmds['controller']
            cmds['controller'] = find_executable(*EXECUTABLES['composed']) + [
                f'--plant-args={shlex.join(plant[plant.index("--ros-args"):])}',
                f'--controller-args={shlex.join(ctl[ctl.index("--ros-args"):])}']
        return cmds

    def _prepare_out(self) -> None:
        # only what an earlier run of this runner wrote is replaced
        for path in (self.bag, self.report_dir, self.logs):
            if path.is_dir():
                shutil.rmtree(path)
        (self.out / 'run.json').unlink(missing_ok=True)
        self.out.mkdir(parents=True, exist_ok=True)

    def _check_alive(self, stage: str) -> None:
        if self.interrupted:
            raise RunError(f'{stage}: interrupted by {self.interrupted}')
        dead = [c for c in self.children.values() if c.crashed()]
        if dead:
            names = ', '.join(f'{c.name} (exit {c.returncode})' for c in dead)
            raise RunError(f'{stage}: {names} exited; see {dead[0].log_path}:\n{dead[0].log_tail()}')

    def _wait(self, what: str, cond, timeout: float) -> None:
        end = time.monotonic() + timeout
        while not cond():
            self._check_alive(f'waiting for {what}')
            if time.monotonic() > end:
                raise RunError(f'timed out after {timeout:g} s waiting for {what}')
            self.probe.spin_for(0.05)

    def _start(self, role: str, argv: list, env: dict) -> None:
        child = Child(role, argv, self.logs / f'{role}.log')
        self.children[role] = child
        child.start(env)
        # live list for a supervisor that must clean up if this runner is killed outright
        (self.out / 'pids.json').write_text(json.dumps({c.name: c.pid for c in self.children.values()}) + '\n')
        self._say(f'started {role} (pid {child.pid}): {Path(argv[0]).name}')

    def _say(self, text: str) -> None:
        if not self.args.quiet:
            print(f'fjm-run: {text}', flush=True)

    def run(self) -> RunResult:
        a, s = self.args, self.scenario
        result = RunResult(self.out, self.bag, self.report_dir)
        self._prepare_out()
        env, self.lock = child_environment(dict(os.environ), a.discovery_range, self.logs)
        result.domain_id = env['ROS_DOMAIN_ID']
        self._say(f'scenario {s.name}, {s.duration:g} s, controller {a.controller}, '
                  f'{"hardware " + a.hardware if a.hardware else "sim"}; '
                  f'ROS_DOMAIN_ID={env["ROS_DOMAIN_ID"]} '
                  f'ROS_AUTOMATIC_DISCOVERY_RANGE={env["ROS_AUTOMATIC_DISCOVERY_RANGE"]}')
        try:
            cmds = self._commands(config_files())
            self.probe = Probe(env)
            self._start_stack(cmds, env)
            t0 = self.probe.first_at['/fjm/reference']
            self.probe.unwatch('/fjm/reference')
            self.probe.unwatch('/diagnostics')
            self._say(f'running {s.duration:g} s')
            # a little past the end so the last samples of the window are in the bag
            end = t0 + s.duration + a.tail
            while time.monotonic() < end:
                self._check_alive('during the run')
                self.probe.spin_for(min(0.1, max(0.0, end - time.monotonic())))
        except RunError as exc:
            result.errors.append(str(exc))
        finally:
            self._stop_all()
            (self.out / 'pids.json').unlink(missing_ok=True)
            if self.probe is not None:
                self.probe.close()
            if self.lock is not None:
                self.lock.unlink(missing_ok=True)
        for c in self.children.values():
            result.processes[c.name] = {'pid': c.pid, 'returncode': c.returncode, 'argv': c.argv,
                                        'log': str(c.log_path), 'notes': c.notes}
            if c.crashed():
                result.crashed.append(c.name)
        if (self.bag / 'metadata.yaml').is_file() and not a.no_report:
            self._report(result)
        elif not (self.bag / 'metadata.yaml').is_file():
            result.errors.append(f'no readable bag at {self.bag}')
        (self.out / 'run.json').write_text(json.dumps({
            'scenario': s.__dict__, 'bag': str(self.bag), 'report': str(self.report_dir),
            'ros_domain_id': result.domain_id, 'processes': result.processes,
            'crashed': result.crashed, 'errors': result.errors, 'warnings': result.warnings},
            indent=2, default=str) + '\n')
        return result

    def _start_stack(self, cmds: dict, env: dict) -> None:
        """Start the nodes in an order that lets the bag hold the whole run and the loop close at once.

        The recorder first; the controller before the plant, so it drives the motor from the
        plant's first sample (the sim applies its disturbance from its start); the setpoint
        last, once the controller holds the link and the recorder receives the loop's topics.
        """
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory

        a, probe, timeout = self.args, self.probe, self.args.startup_timeout
        plant = 'bridge' if a.hardware else 'sim'
        probe.watch('/diagnostics', DiagnosticArray)
        self._start('recorder', cmds['recorder'], env)
        typed = [t for t, typ in self.recorded.items() if typ] or ['/diagnostics']
        self._wait('the recorder to subscribe', lambda: 'fjm_recorder' in probe.subscriber_nodes(typed[0]), timeout)
        self._start('controller', cmds['controller'], env)
        self._wait('the controller to subscribe to /joint_states and /fjm/reference',
                   lambda: bool(probe.subscriber_nodes('/joint_states') - {'fjm_recorder'})
                   and bool(probe.subscriber_nodes('/fjm/reference') - {'fjm_recorder'}), timeout)
        probe.watch('/joint_states', JointState)
        probe.watch('/fjm/controller_state', Float64MultiArray)
        if plant in cmds:  # else fjm-composed (in the controller's role) runs it
            self._start(plant, cmds[plant], env)
        self._wait(f'/joint_states from the {plant}', lambda: probe.count.get('/joint_states', 0) > 0, timeout)
        probe.unwatch('/joint_states')
        self._wait('the controller to close the loop (controller_state enabled)',
                   self._controller_enabled, timeout)
        loop_topics = [t for t in ('/joint_states', '/fjm/motor_voltage') if t in self.recorded]
        self._wait(f'the recorder to receive {" and ".join(loop_topics) or "its topics"}',
                   lambda: all(probe.recorder_counts.get(t, 0) > 0 for t in loop_topics)
                   and bool(probe.recorder_counts), timeout)
        probe.watch('/fjm/reference', JointTrajectory)
        # the profile starts once the controller, the recorder and this probe have all matched the
        # setpoint's publisher: a recorder matched after the start lost the move's beginning (its
        # bag began at 0.52 rad, 0.15 s in, through QEMU beside a busy process). Counted from what
        # this run started, not from the graph, which may still list a killed process's reader.
        n_sub = 2 + ('/fjm/reference' in self.recorded)
        self._start('setpoint', cmds['setpoint'] + ['-p', f'min_subscribers:={n_sub}'], env)
        # the setpoint's start-up (imports) may starve the loop for a moment: the controller
        # recovers by itself while the plant still rests, before the first message
        self._wait('the first /fjm/reference message',
                   lambda: self._controller_enabled() and probe.count.get('/fjm/reference', 0) > 0, timeout)
        probe.unwatch('/fjm/controller_state')
        status = controller_status(probe.last['/fjm/controller_state'])
        code = int(status.get('fault', 0) or 0)
        if code and code not in TRANSIENT_CODES:
            raise RunError(f'the controller latched a fault as the run began: {FAULTS.get(code, code)}; '
                           f'see {self.children["controller"].log_path}')

    def _controller_enabled(self) -> bool:
        """True once the controller drives the motor.

        A transient fault while the stack comes up (a start-up stall of a loaded machine can
        starve the controller of /joint_states for its stale timeout) clears by itself: the
        controller recovers once samples flow again. A latched fault ends the start.
        """
        msg = self.probe.last.get('/fjm/controller_state')
        if msg is None:
            return False
        st = controller_status(msg)
        fault = int(st.get('fault', 0) or 0)
        if not fault and st.get('enabled', 1):
            return True
        if fault and fault not in TRANSIENT_CODES:
            raise RunError(f'the controller latched a fault before the run: {FAULTS.get(fault, fault)}; '
                           f'see {self.children["controller"].log_path}')
        return False  # not yet autostarted, or recovering

    def _stop_all(self) -> None:
        """Setpoint, controller and plant first, then the recorder, so the bag holds their last words.

        The report cuts the bag to the run's window; the recorder drains its queues before it
        closes the bag.
        """
        timeout = self.args.stop_timeout
        nodes = [c for name, c in self.children.items() if name != 'recorder']
        for c in reversed(nodes):  # setpoint, plant, controller: all at once
            c.send(signal.SIGINT)
        for c in reversed(nodes):
            c.wait(timeout)
        rec = self.children.get('recorder')
        if rec is not None:
            rec.stop(timeout)
        for c in self.children.values():
            if c.crashed():
                self._say(f'{c.name} (pid {c.pid}) {"crashed" if not c.stopping else "did not stop cleanly"}: '
                          f'exit {c.returncode}{"; " + "; ".join(c.notes) if c.notes else ""}; log {c.log_path}')

    def _report(self, result: RunResult) -> None:
        from fjm_controller.report import make_report
        s = self.scenario
        try:
            rep = make_report(self.bag, self.report_dir, scenario=s.name, tracking=s.tracking,
                              duration=s.duration, segments=s.segments,
                              title=f'{s.name}, {self.args.controller}')
        except Exception as exc:  # the bag is kept; say why there are no numbers
            result.errors.append(f'report failed: {type(exc).__name__}: {exc}')
            return
        result.metrics = rep.metrics
        result.markdown = rep.markdown
        if rep.info.get('missed_start'):
            result.errors.append(rep.info['missed_start'])
        for t, code in rep.info.get('controller_faults', []):
            if code in TRANSIENT_CODES:
                result.warnings.append(f'transient fault at t = {t:.3f} s of the run ({FAULTS.get(code, code)}): '
                                       '0 V until the controller recovered by itself')
            else:
                result.errors.append(f'the controller latched a fault at t = {t:.3f} s of the run '
                                     f'({FAULTS.get(code, code)}; 0 V from then on): the numbers are not the law\'s')


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='fjm-run',
        description='Run an experiment on the fjm ROS 2 stack: sim (or the serial bridge), controller, setpoint '
                    'and recorder as separate processes; then the report on the bag.')
    p.add_argument('--scenario', default='paper-step',
                   help='paper-step (case 1, default) | paper-cosine (case 2) | smooth-steps | a scenario name '
                        'of fjm_controller/scenarios | a scenario YAML file')
    p.add_argument('--duration', type=float, default=None, metavar='S',
                   help='run length after the first reference, s (default: the scenario\'s, 10 s)')
    p.add_argument('--controller', default=None, choices=('synergetic', 'synergetic-nonadaptive', 'pid'),
                   help='control law of the controller node (default: the scenario\'s, else synergetic)')
    p.add_argument('--disturbance', type=float, default=None, metavar='NM',
                   help='constant disturbance torque of the sim, N*m (default: the scenario\'s; 50 in the '
                        'paper\'s cases)')
    p.add_argument('--out', default='out/run', help='output directory: bag/, report/, logs/, run.json')
    p.add_argument('--hardware', default=None, metavar='PORT',
                   help='use the serial bridge on PORT (e.g. /dev/ttyACM0) instead of the sim')
    p.add_argument('--params-file', action='append', default=[], metavar='FILE',
                   help='extra ROS 2 parameter file for every node, after the defaults (repeatable)')
    p.add_argument('--topics', nargs='+', default=None, help='topics to record (default: every contract topic)')
    p.add_argument('--discovery-range', default='LOCALHOST',
                   choices=('LOCALHOST', 'SUBNET', 'SYSTEM_DEFAULT', 'OFF'),
                   help='ROS_AUTOMATIC_DISCOVERY_RANGE of the nodes (default LOCALHOST: DDS stays on loopback; '
                        'SUBNET for a deployment across hosts)')
    p.add_argument('--startup-timeout', type=float, default=60.0, metavar='S',
                   help='time allowed for each start-up stage')
    p.add_argument('--stop-timeout', type=float, default=5.0, metavar='S',
                   help='time a node has to exit after SIGINT before SIGTERM/SIGKILL')
    p.add_argument('--start-delay', type=float, default=3.5, metavar='S',
                   help='the setpoint node waits this long before its first message (DDS discovery)')
    p.add_argument('--tail', type=float, default=0.3, metavar='S',
                   help='recording past the end of the run, s')
    p.add_argument('--composed', action='store_true',
                   help='run the plant (sim or bridge) and the controller as two nodes in one process '
                        '(fjm-composed, one executor; its log is logs/controller.log) for a lower '
                        'sample -> command latency')
    p.add_argument('--no-report', action='store_true', help='record only')
    p.add_argument('-q', '--quiet', action='store_true', help='print the summary only')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``fjm-run``; 0 when every node ran and stopped cleanly and the report was written."""
    args = build_parser().parse_args(argv)
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        print('fjm-run: --duration must be a positive number of seconds', file=sys.stderr)
        return 2
    try:
        runner = Runner(args)
    except RunError as exc:
        print(f'fjm-run: {exc}', file=sys.stderr)
        return 2

    def on_signal(signum, _frame):  # the run loop sees it, then stops the nodes and closes the bag
        runner.interrupted = signal.Signals(signum).name

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = runner.run()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)

    print(f'fjm-run: bag    {result.bag}')
    print(f'fjm-run: report {result.report_dir} (metrics.json, metrics.md, figures)')
    print(f'fjm-run: logs   {runner.logs}')
    if result.markdown:
        print(result.markdown.rstrip())
    for warning in result.warnings:
        print(f'fjm-run: warning: {warning}', file=sys.stderr)
    for err in result.errors:
        print(f'fjm-run: error: {err}', file=sys.stderr)
    if result.crashed:
        print(f'fjm-run: crashed: {", ".join(result.crashed)}', file=sys.stderr)
    if runner.interrupted:
        return 130
    return 0 if result.ok else 1


if __name__ == '__main__':
    sys.exit(main())
