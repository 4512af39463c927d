"""``fjm-emulator --qemu``: the target firmware on QEMU's netduinoplus2 (an emulated Cortex-M4F), behind a pty.

QEMU runs ``firmware/build/target/fjm_rig_qemu.elf`` (the fw/proto sources of the F411 build with
the virtual-rig board: the plant in C on the emulated FPU). Its USART2 is a unix socket; this
process relays it to a pseudo-terminal of its own, which the bridge opens (``--link`` keeps a
symlink to it). A pty of our own, not QEMU's: QEMU's pty drops what it writes while no one has the
other end open and notices a new reader only after a poll of up to 1 s. The relay can corrupt
host -> MCU bytes (``--corrupt-rx P``), and logs what it forwards, as ``fjm-emulator`` does:
``--tx-log`` every STATE the MCU sent, ``--rx-log`` every valid COMMAND the firmware took (from
the firmware's own debug port, USART1, which also gives EVENT and STATS lines on stdout).

QEMU starts halted (``-S``) and is let go over QMP once the relay holds the socket, so the boot
HELLO is not lost. The guest's clock is the host's (SysTick, 168 MHz virtual). With ``--icount``
QEMU runs with ``-icount shift=0``: one guest instruction per virtual ns, so the STATS line's
``*_ns_sum`` are instruction counts; the guest then runs at about half of real time here, so
that mode is for measuring, not for closing the loop.
Stdin commands: ``stats`` (a STATS line), ``reset`` (QMP system_reset), ``quit``.
"""

from __future__ import annotations

import json
import os
import random
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tty
from pathlib import Path

from fjm_bridge import protocol as p

ELF = Path('build') / 'target' / 'fjm_rig_qemu.elf'
CONFIG_ADDR = 0x2002F000          # rig_config_t of board/netduinoplus2_rig/board.c
CONFIG_MAGIC = 0x464A4D31
NO_HOLD, LOG_COMMANDS = 1, 2


def qemu_binary():
    return shutil.which('qemu-system-arm')


def ensure_elf(fw_dir: Path) -> Path:
    """The QEMU image, built with ``make target`` when missing (needs the ARM toolchain)."""
    elf = fw_dir / ELF
    if not elf.exists():
        subprocess.run(['make', '-s', '-C', str(fw_dir), str(ELF)], check=True, stdout=sys.stderr)
    return elf


def qemu_argv(elf: Path, sock: str, qmp: str, disturbance: float, boot_counter: int, flags: int,
              icount: bool = False) -> list:
    words = [CONFIG_MAGIC, int(round(disturbance * 1000)) & 0xFFFFFFFF, (boot_counter - 1) & 0xFFFFFFFF, flags]
    argv = [qemu_binary(), '-M', 'netduinoplus2', '-display', 'none', '-monitor', 'none', '-S',
            '-kernel', str(elf),
            '-chardev', f'socket,id=rig,path={sock},server=on,wait=off',
            '-serial', 'stdio', '-serial', 'chardev:rig',
            '-qmp', f'unix:{qmp},server=on,wait=off']
    if icount:
        argv += ['-icount', 'shift=0']
    for i, w in enumerate(words):
        argv += ['-device', f'loader,addr={CONFIG_ADDR + 4 * i:#x},data={w:#x},data-len=4']
    return argv


def _connect(path: str, timeout: float = 10.0) -> socket.socket:
    end = time.monotonic() + timeout
    while True:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.connect(path)
            return s
        except OSError:
            s.close()
            if time.monotonic() > end:
                raise
            time.sleep(0.02)


class Qmp:
    """The few QMP commands used: cont, system_reset."""

    def __init__(self, path: str):
        self.sock = _connect(path)
        self.file = self.sock.makefile('rw')
        json.loads(self.file.readline())          # greeting
        self.execute('qmp_capabilities')

    def execute(self, command: str):
        self.file.write(json.dumps({'execute': command}) + '\n')
        self.file.flush()
        while True:
            msg = json.loads(self.file.readline())
            if 'return' in msg or 'error' in msg:
                return msg


class Relay:
    """Bytes between QEMU's USART2 socket and our pty; logs and optional corruption host -> MCU."""

    def __init__(self, sock, link, tx_log, corrupt_rx: float, seed: int):
        self.sock = sock
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.link = link
        if link:
            tmp = f'{link}.tmp'
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(self.path, tmp)
            os.replace(tmp, link)
        self.tx_log = open(tx_log, 'w') if tx_log else None
        self.dec = p.Decoder(accept=p.MCU_TO_HOST)
        self.corrupt_rx = corrupt_rx
        self.rng = random.Random(seed)
        self.bytes_to_host = self.bytes_to_mcu = self.corrupted = self.dropped = 0
        self.lock = threading.Lock()
        self.stop = False

    def run(self):
        while not self.stop:
            r, _, _ = select.select([self.sock, self.master], [], [], 0.2)
            if self.sock in r:
                data = self.sock.recv(4096)
                if not data:
                    return
                self._to_host(data)
            if self.master in r:
                try:
                    data = os.read(self.master, 4096)
                except (BlockingIOError, OSError):
                    data = b''
                if data:
                    self._to_mcu(data)

    def _to_host(self, data: bytes):
        try:
            n = os.write(self.master, data)
        except (BlockingIOError, OSError):
            n = 0
        with self.lock:
            self.bytes_to_host += n
            self.dropped += len(data) - n    # nobody reads the pty: the line runs on regardless
        if self.tx_log is not None:
            now = time.time_ns()
            for m in self.dec.feed(data):
                if isinstance(m, p.State):
                    self.tx_log.write(f'{m.boot} {m.seq} {m.t_us} {m.link_counts} {m.motor_counts} '
                                      f'{m.u_mv} {m.flags} {now} 0 0\n')

    def _to_mcu(self, data: bytes):
        if self.corrupt_rx > 0:
            out = bytearray(data)
            for i in range(len(out)):
                if self.rng.random() < self.corrupt_rx:
                    out[i] ^= self.rng.randrange(1, 256)
                    self.corrupted += 1
            data = bytes(out)
        self.sock.sendall(data)
        with self.lock:
            self.bytes_to_mcu += len(data)

    def close(self):
        self.stop = True
        if self.tx_log is not None:
            self.tx_log.close()
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link and os.path.islink(self.link):
            os.unlink(self.link)


def main(args, fw_dir: Path) -> int:
    """Run QEMU and the relay until SIGTERM/SIGINT, ``quit`` or QEMU's end."""
    if qemu_binary() is None:
        print('fjm-emulator --qemu: qemu-system-arm not found (apt-get install qemu-system-arm)', file=sys.stderr)
        return 2
    elf = Path(args.binary) if args.binary else ensure_elf(fw_dir)
    tmp = tempfile.mkdtemp(prefix='fjm-qemu-')
    sock_path, qmp_path = os.path.join(tmp, 'usart2.sock'), os.path.join(tmp, 'qmp.sock')
    flags = (0 if not args.no_hold else NO_HOLD) | (LOG_COMMANDS if args.rx_log else 0)
    argv = qemu_argv(elf, sock_path, qmp_path, args.disturbance, args.boot_counter, flags, args.icount)
    if args.realtime_priority > 0:
        # the relay's threads (created below) inherit it: a rig's UART does not wait for the host's CPU
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.realtime_priority))
        except (OSError, AttributeError):
            pass
    if args.realtime_priority > 0 and shutil.which('chrt'):
        # as fjm-emulator: a real MCU does not wait for the host's CPU (QEMU idles in WFI). At normal
        # priority (nice -10) QEMU, which needs 0.6 of a core, lagged the stack's SCHED_FIFO nodes by
        # 30-66 ms on a quiet machine, and case 1 went unstable in 5 of 5 runs
        argv = ['chrt', '-f', str(args.realtime_priority)] + argv
    qemu = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, bufsize=1)
    relay = None
    rx_log = open(args.rx_log, 'w') if args.rx_log else None
    last_stats = {}
    out_lock = threading.Lock()

    def say(line: str):
        with out_lock:
            print(line, flush=True)

    def stats_line() -> str:
        extra = {}
        if relay is not None:
            with relay.lock:
                extra = {'relay_to_host': relay.bytes_to_host, 'relay_to_mcu': relay.bytes_to_mcu,
                         'relay_corrupted': relay.corrupted, 'relay_dropped': relay.dropped}
        kv = {**last_stats, **extra}
        return 'STATS ' + ' '.join(f'{k}={v}' for k, v in kv.items())

    def pump():   # QEMU's stdout: the firmware's debug port
        for line in qemu.stdout:
            line = line.rstrip('\n')
            if line.startswith('STATS '):
                last_stats.clear()
                last_stats.update(dict(kv.split('=', 1) for kv in line.split()[1:] if '=' in kv))
                if rx_log is not None:
                    rx_log.flush()
                continue
            if line.startswith('CMD '):
                if rx_log is not None:
                    kv = dict(x.split('=', 1) for x in line.split()[1:])
                    rx_log.write(f"{kv['t_us']} {kv['seq']} {kv['u_mv']} {kv['enable']} {time.time_ns()}\n")
                continue
            say(line)

    def stop(signum, frame):
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        sock = _connect(sock_path)
        relay = Relay(sock, args.link, args.tx_log, args.corrupt_rx or 0.0, args.seed)
        threading.Thread(target=relay.run, daemon=True).start()
        threading.Thread(target=pump, daemon=True).start()
        qmp = Qmp(qmp_path)
        say(f'PTY {relay.path}')
        if args.link:
            say(f'LINK {args.link}')
        qmp.execute('cont')
        for line in sys.stdin:
            cmd = line.strip()
            if cmd == 'stats':
                say(stats_line())
            elif cmd == 'reset':
                qmp.execute('system_reset')
                say('EVENT reset')
            elif cmd == 'quit':
                break
            if qemu.poll() is not None:
                break
        else:
            qemu.wait()
        return 0
    finally:
        if relay is not None:
            relay.close()
        if rx_log is not None:
            rx_log.close()
        if qemu.poll() is None:
            qemu.terminate()          # our own child, by PID
            try:
                qemu.wait(timeout=5)
            except subprocess.TimeoutExpired:
                qemu.kill()
                qemu.wait()
        shutil.rmtree(tmp, ignore_errors=True)
