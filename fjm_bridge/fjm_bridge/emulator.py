"""`fjm-emulator`: the STM32 firmware on this host, on a pseudo-terminal, driving the Python plant (no rclpy).

The emulator is the C host build of the MCU sources (``firmware/build/fjm_emulator``:
``src/fjm_fw.c`` + ``src/fjm_proto.c`` + a POSIX HAL with fault injection).
This script starts it and serves it the plant over a pipe: at each state tick
and before each change of the output voltage the C side sends ``(u [V], dt [s])``
and gets back the encoder counts of :class:`fjm_sim.plant.Plant` read through
:class:`fjm_sim.encoder.Encoder` (one plant implementation for the sim and
the emulator).

It prints ``PTY <path>`` (and ``LINK <path>`` with ``--link``) on stdout,
then events; commands typed on stdin go to the emulator (``reset``,
``stall S``, ``disconnect S``, ``corrupt P``, ``drop P``, ``delay MS``,
``fault 0|1``, ``stats``, ``quit``; see ``fjm_emulator --help``).

Example::

    fjm-emulator --link /tmp/fjm-tty --disturbance 50
    serial_bridge --ros-args -p port:=/tmp/fjm-tty
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
from pathlib import Path

REQUEST = struct.Struct('=dd')   # u (V), dt (s)
REPLY = struct.Struct('=ii')     # link counts, motor counts
#: Largest RK4 step of the plant, s (the sim uses 10 sub-steps per 2.5 ms).
MAX_STEP = 0.00025


def firmware_dir() -> Path:
    """Return the firmware source folder.

    FJM_FIRMWARE_DIR, else the source tree next to this package, else the installed
    share/fjm_bridge/firmware.
    """
    env = os.environ.get('FJM_FIRMWARE_DIR')
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent.parent / 'firmware'
    if (here / 'Makefile').exists():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory('fjm_bridge')) / 'firmware'
    except Exception:  # not installed with colcon
        return here


def binary_path(name: str = 'fjm_emulator') -> Path:
    return firmware_dir() / 'build' / name


def ensure_binary(name: str = 'fjm_emulator') -> Path:
    """Path of a host binary of the firmware build; runs ``make`` when it is missing or older than a source."""
    path = binary_path(name)
    fw = firmware_dir()
    sources = [f for d in ('src', 'include', 'host') for f in (fw / d).glob('*.[ch]')]
    built = path.stat().st_mtime if path.exists() else None
    if built is None or any(f.stat().st_mtime > built for f in sources):
        make = shutil.which('make')
        if make is None:
            raise RuntimeError(f'{path} is missing or out of date, and make is not installed')
        subprocess.run([make, '-s', '-C', str(fw), f'build/{name}'], check=True,
                       stdout=sys.stderr)
    return path


class PlantServer:
    """Answers the emulator's plant requests with :class:`fjm_sim.plant.Plant` and two encoders."""

    def __init__(self, plant_cfg, disturbance=0.0, x0=(0.0, 0.0, 0.0, 0.0), hold=True,
                 state_log=None, coulomb=0.0, viscous=0.0):
        from fjm_sim.disturbance import from_spec
        from fjm_sim.encoder import Encoder
        from fjm_sim.plant import Friction, Plant
        self.cfg = plant_cfg
        friction = Friction(coulomb, viscous) if coulomb > 0 or viscous > 0 else None
        self.plant = Plant(plant_cfg, x0=x0, disturbance=from_spec(disturbance), friction=friction,
                           substeps=1)
        self.link = Encoder.from_config(plant_cfg.link_encoder)
        self.motor = Encoder.from_config(plant_cfg.motor_encoder)
        self.hold = hold            # frozen at x0 until the output is first nonzero
        self.log = state_log
        self.steps = 0

    def step(self, u: float, dt: float) -> tuple:
        if self.hold and u != 0.0:
            self.hold = False
        if dt > 0.0 and math.isfinite(dt) and not self.hold:
            dt = min(dt, 0.1)
            self.plant.substeps = max(1, math.ceil(dt / MAX_STEP - 1e-9))
            self.plant.step(u, dt)
            self.steps += 1
            if self.log is not None:
                x = self.plant.x
                self.log.write(f'{self.plant.t:.6f} {x[0]:.9f} {x[1]:.9f} {x[2]:.9f} {x[3]:.9f} '
                               f'{self.plant.applied_voltage:.4f}\n')
        x = self.plant.x
        return self.link.counts(x[0]), self.motor.counts(x[2])

    def serve(self, rd: int, wr: int) -> None:
        """Answer requests until the emulator closes the pipe."""
        while True:
            data = _read_exact(rd, REQUEST.size)
            if data is None:
                return
            u, dt = REQUEST.unpack(data)
            os.write(wr, REPLY.pack(*self.step(u, dt)))


def _read_exact(fd: int, n: int):
    buf = b''
    while len(buf) < n:
        try:
            chunk = os.read(fd, n - len(buf))
        except InterruptedError:
            continue
        if not chunk:
            return None
        buf += chunk
    return buf


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog='fjm-emulator', description=__doc__.split('\n\n')[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--rate', type=float, default=400.0, help='state frames per second (400; 1000 for 1 kHz)')
    ap.add_argument('--baud', type=int, default=921600, help='UART speed the frames are paced at')
    ap.add_argument('--no-pace', action='store_true', help='write frames at once, not at the UART byte rate')
    ap.add_argument('--link', help='keep this symlink pointing to the current pty (survives replugs)')
    ap.add_argument('--plant', choices=('python', 'pattern'), default='python',
                    help="python: fjm_sim.plant.Plant; pattern: counts = tick index (benchmarks)")
    ap.add_argument('--params-file', help='plant.yaml to load (default: the package one)')
    ap.add_argument('--disturbance', type=float, default=0.0, help='constant input disturbance d, N*m')
    ap.add_argument('--friction-coulomb', type=float, default=0.0, help='motor Coulomb friction, N*m')
    ap.add_argument('--friction-viscous', type=float, default=0.0, help='motor viscous friction, N*m*s/rad')
    ap.add_argument('--x0', type=float, nargs=4, default=(0.0, 0.0, 0.0, 0.0), metavar='X',
                    help='initial plant state (rad, rad/s, rad, rad/s)')
    ap.add_argument('--no-hold', action='store_true',
                    help='integrate from the start (default: the plant is held at x0 until the first nonzero voltage)')
    ap.add_argument('--state-log', help='write "t x1 x2 x3 x4 u" of every plant step to this file')
    ap.add_argument('--watchdog-ms', type=int, default=50)
    ap.add_argument('--hello-ms', type=int, default=1000)
    ap.add_argument('--boot-counter', type=int, default=1)
    ap.add_argument('--boot-ms', type=int, default=20)
    ap.add_argument('--t0-us', type=int, default=0)
    ap.add_argument('--corrupt', type=float, default=0.0, help='byte corruption probability, both directions')
    ap.add_argument('--drop', type=float, default=0.0, help='byte loss probability, both directions')
    ap.add_argument('--corrupt-tx', type=float)
    ap.add_argument('--corrupt-rx', type=float)
    ap.add_argument('--delay-ms', type=float, default=0.0)
    ap.add_argument('--tx-log', help='log every STATE frame the MCU sent (values before fault injection)')
    ap.add_argument('--rx-log', help='log every valid COMMAND the MCU received')
    ap.add_argument('--seed', type=int, default=12345)
    ap.add_argument('--realtime-priority', type=int, default=60,
                    help='SCHED_FIFO priority of the emulator and its plant (0: normal scheduling). Above '
                         "the nodes' 50: a real MCU does not wait for the host's CPU")
    ap.add_argument('--binary', help='emulator binary (default: firmware/build/fjm_emulator, built if missing; '
                                     'with --qemu: firmware/build/target/fjm_rig_qemu.elf)')
    ap.add_argument('--icount', action='store_true',
                    help='with --qemu: -icount shift=0, STATS in guest instructions (the guest runs slower)')
    ap.add_argument('--qemu', action='store_true',
                    help='run the target firmware on QEMU netduinoplus2 (Cortex-M4F) with the plant in C instead '
                         '(fjm_bridge.qemu_rig; honours --link, --tx-log, --rx-log, --disturbance, --no-hold, '
                         '--boot-counter, --corrupt-rx, --seed, --realtime-priority)')
    return ap


def emulator_argv(args, plant_cfg, plant_fds=None) -> list:
    argv = ['--rate', f'{args.rate:g}', '--baud', str(args.baud),
            '--watchdog-ms', str(args.watchdog_ms), '--hello-ms', str(args.hello_ms),
            '--boot-counter', str(args.boot_counter), '--boot-ms', str(args.boot_ms),
            '--t0-us', str(args.t0_us), '--corrupt', f'{args.corrupt:g}', '--drop', f'{args.drop:g}',
            '--delay-ms', f'{args.delay_ms:g}', '--seed', str(args.seed),
            '--realtime-priority', str(args.realtime_priority),
            '--u-max-mv', str(int(round(min(plant_cfg.u_max, 32.767) * 1000))),
            '--link-cpr', str(plant_cfg.link_encoder.counts_per_rev),
            '--motor-cpr', str(plant_cfg.motor_encoder.counts_per_rev)]
    if args.corrupt_tx is not None:
        argv += ['--corrupt-tx', f'{args.corrupt_tx:g}']
    if args.corrupt_rx is not None:
        argv += ['--corrupt-rx', f'{args.corrupt_rx:g}']
    if args.no_pace:
        argv.append('--no-pace')
    if args.link:
        argv += ['--link', args.link]
    if args.tx_log:
        argv += ['--tx-log', args.tx_log]
    if args.rx_log:
        argv += ['--rx-log', args.rx_log]
    argv += ['--plant-fd', f'{plant_fds[0]},{plant_fds[1]}'] if plant_fds else ['--pattern']
    return argv


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.qemu:
        from fjm_bridge import qemu_rig
        return qemu_rig.main(args, firmware_dir())
    from fjm_description.config import ConfigError, load_plant_config
    try:
        plant_cfg = load_plant_config(args.params_file)
    except ConfigError as exc:
        print(f'fjm-emulator: {exc}', file=sys.stderr)
        return 2
    binary = Path(args.binary) if args.binary else ensure_binary()

    child_fds = parent_fds = None
    if args.plant == 'python':
        req_r, req_w = os.pipe()   # emulator -> plant
        rep_r, rep_w = os.pipe()   # plant -> emulator
        child_fds = (rep_r, req_w)
        parent_fds = (req_r, rep_w)
    cmd = [str(binary)] + emulator_argv(args, plant_cfg, child_fds)
    child = subprocess.Popen(cmd, pass_fds=child_fds or ())

    def stop(signum, frame):
        if child.poll() is None:
            child.send_signal(signal.SIGTERM)   # our own child, by PID
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    log = open(args.state_log, 'w') if args.state_log else None
    try:
        if parent_fds is None:
            return child.wait()
        for fd in child_fds:
            os.close(fd)
        if args.realtime_priority > 0:   # the plant answers the MCU's ticks; same priority as it
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.realtime_priority))
            except (OSError, AttributeError):
                pass
        server = PlantServer(plant_cfg, args.disturbance, tuple(args.x0), hold=not args.no_hold,
                             state_log=log, coulomb=args.friction_coulomb, viscous=args.friction_viscous)
        server.serve(*parent_fds)
        return child.wait()
    finally:
        if log is not None:
            log.close()
        for fd in parent_fds or ():
            try:
                os.close(fd)   # the emulator sees EOF on the plant pipe and exits
            except OSError:
                pass
        if child.poll() is None:
            child.send_signal(signal.SIGTERM)
            try:
                child.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()


if __name__ == '__main__':
    sys.exit(main())
