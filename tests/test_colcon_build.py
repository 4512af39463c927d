"""Packaging: ``colcon build`` of the four ament_python packages gives a tree ``ros2 run`` can use.

The build goes into a temporary directory (build, install and log bases), from
the venv's colcon (colcon-common-extensions + colcon-ros from PyPI), so it
neither needs nor touches a ROS install or the source tree.
"""

from __future__ import annotations

import ast
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).parent / 'colcon'
PACKAGES = ('fjm_description', 'fjm_sim', 'fjm_controller', 'fjm_bridge')
PY = f'python{sys.version_info.major}.{sys.version_info.minor}'

#: What a ROS user runs with ``ros2 run <package> <executable>``; named here, not read from setup.py,
#: so that a dropped entry point fails this test.
EXECUTABLES = {
    'fjm_sim': ['sim'],
    'fjm_controller': ['synergetic', 'setpoint', 'fjm-record', 'fjm-report', 'fjm-run', 'fjm-experiment'],
    'fjm_bridge': ['serial_bridge'],
}
LAUNCH_FILES = ('sim.launch.py', 'hardware.launch.py')


def console_scripts(package: str) -> dict[str, str]:
    """``name -> module:function`` of the console_scripts in ``<package>/setup.py`` (read, not run)."""
    tree = ast.parse((REPO / package / 'setup.py').read_text())
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == 'console_scripts':
                    for elt in value.elts:
                        name, _, target = elt.value.partition('=')
                        out[name.strip()] = target.strip()
    return out


def installed_env(install: Path) -> dict[str, str]:
    """What ``source install/setup.sh`` sets for these packages: AMENT_PREFIX_PATH and PYTHONPATH."""
    env = dict(os.environ)
    prefixes = [install / p for p in PACKAGES]
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(str(p) for p in prefixes)
    env['PYTHONPATH'] = os.pathsep.join(str(p / 'lib' / PY / 'site-packages') for p in prefixes)
    env['PATH'] = os.pathsep.join([str(Path(sys.executable).parent), env.get('PATH', '')])
    return env


@pytest.fixture(scope='module')
def install(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp('colcon')
    cmd = [str(COLCON), '--log-base', str(base / 'log'), 'build',
           '--base-paths', str(REPO), '--build-base', str(base / 'build'),
           '--install-base', str(base / 'install'), '--packages-select', *PACKAGES,
           '--event-handlers', 'console_direct-']
    try:
        res = subprocess.run(cmd, cwd=base, capture_output=True, text=True, timeout=90)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f'colcon build took more than 90 s:\n{exc.stdout}\n{exc.stderr}')
    assert res.returncode == 0, f'colcon build failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}'
    return base / 'install'


def test_install_tree_has_what_ros2_run_and_launch_need(install):
    for pkg in PACKAGES:
        prefix = install / pkg
        assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / pkg).is_file(), pkg
        assert (prefix / 'share' / pkg / 'package.xml').is_file(), pkg
    for pkg, exes in EXECUTABLES.items():
        for exe in exes:
            path = install / pkg / 'lib' / pkg / exe
            assert path.is_file() and os.access(path, os.X_OK), f'{path} missing: ros2 run {pkg} {exe} fails'
    config = install / 'fjm_description' / 'share' / 'fjm_description' / 'config'
    assert sorted(p.name for p in config.glob('*.yaml')) == ['lqr.yaml', 'pid.yaml', 'plant.yaml', 'synergetic.yaml']
    launch = install / 'fjm_controller' / 'share' / 'fjm_controller' / 'launch'
    for name in LAUNCH_FILES:
        assert (launch / name).is_file(), name
    shipped = sorted(p.name for p in (REPO / 'fjm_controller' / 'scenarios').glob('*.yaml'))
    scenarios = install / 'fjm_controller' / 'share' / 'fjm_controller' / 'scenarios'
    assert sorted(p.name for p in scenarios.glob('*.yaml')) == shipped


def test_installed_code_finds_the_installed_share_through_ament_index(install):
    code = ('import fjm_description.config as c, fjm_controller.experiment as e; '
            'print(c.config_dir()); print(c.__file__); print(e.scenarios_dir())')
    res = subprocess.run([sys.executable, '-c', code], env=installed_env(install),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    config_dir, module, scenarios = res.stdout.split()
    assert Path(config_dir) == install / 'fjm_description' / 'share' / 'fjm_description' / 'config'
    assert Path(module).is_relative_to(install), 'the installed copy must shadow the source tree'
    assert Path(scenarios) == install / 'fjm_controller' / 'share' / 'fjm_controller' / 'scenarios'


def test_installed_tool_runs(install):
    exe = install / 'fjm_controller' / 'lib' / 'fjm_controller' / 'fjm-report'
    res = subprocess.run([str(exe), '--help'], env=installed_env(install), capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert 'metrics' in res.stdout


def test_installed_sim_node_starts_and_publishes(install):
    """``install/fjm_sim/lib/fjm_sim/sim`` with the installed params file publishes /joint_states."""
    rclpy = pytest.importorskip('rclpy')
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    exe = install / 'fjm_sim' / 'lib' / 'fjm_sim' / 'sim'
    plant = install / 'fjm_description' / 'share' / 'fjm_description' / 'config' / 'plant.yaml'
    proc = subprocess.Popen([str(exe), '--ros-args', '--params-file', str(plant)], env=installed_env(install),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    context = rclpy.context.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('colcon_test_probe', context=context)
    got = []
    try:
        node.create_subscription(JointState, '/joint_states', got.append,
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        # 0 V commands, as a controller sends while it waits: the sim publishes from the first one on
        zero = node.create_publisher(Float64, '/fjm/motor_voltage', 10)
        node.create_timer(0.01, lambda: zero.publish(Float64(data=0.0)))
        ex = rclpy.executors.SingleThreadedExecutor(context=context)
        ex.add_node(node)
        end = time.monotonic() + 30
        while len(got) < 20 and time.monotonic() < end and proc.poll() is None:
            ex.spin_once(timeout_sec=0.05)
        assert proc.poll() is None, proc.stdout.read().decode(errors='replace')
        assert len(got) >= 20, 'the installed sim did not publish /joint_states'
        assert sorted(got[-1].name) == ['link_joint', 'motor_joint']
        proc.send_signal(signal.SIGINT)
        assert proc.wait(15) == 0, proc.stdout.read().decode(errors='replace')
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        node.destroy_node()
        rclpy.shutdown(context=context)


def _launch_nodes(path: Path) -> list[dict]:
    """The keyword arguments (constants only) of every ``Node(...)`` call in a launch file."""
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == 'Node':
            out.append({kw.arg: kw.value.value for kw in node.keywords if isinstance(kw.value, ast.Constant)})
    return out


@pytest.mark.parametrize('name, plant', [('sim.launch.py', 'sim'), ('hardware.launch.py', 'serial_bridge')])
def test_launch_files_compile_and_name_existing_executables(name, plant):
    path = REPO / 'fjm_controller' / 'launch' / name
    compile(path.read_text(), str(path), 'exec')  # launch itself is not installed here
    nodes = _launch_nodes(path)
    named = {(n['package'], n['executable']) for n in nodes}
    for pkg, exe in named:
        assert exe in console_scripts(pkg), f'{name}: {pkg}/{exe} is no console script of {pkg}/setup.py'
    exes = {exe for _, exe in named}
    assert {plant, 'synergetic', 'setpoint', 'fjm-record'} <= exes
    assert ({'sim', 'serial_bridge'} - {plant}).isdisjoint(exes), 'sim and bridge would both drive the motor'
    text = path.read_text()
    for cfg in ('plant.yaml', 'synergetic.yaml', 'pid.yaml'):
        assert cfg in text and (REPO / 'fjm_description' / 'config' / cfg).is_file()
