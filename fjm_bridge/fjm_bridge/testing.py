"""Test helpers: run ``fjm-emulator`` as a reaped process group and talk to it (no rclpy).

Used by tests/test_bridge_*.py and scripts/bench_bridge.py::

    with EmulatorProcess(tmp_path, ['--disturbance', '50']) as emu:
        port = emu.link          # stable symlink to the pty
        emu.send('reset')
        emu.wait_for('EVENT reset')
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from fjm_bridge.emulator import ensure_binary

EMULATOR = Path(sys.executable).parent / 'fjm-emulator'


class EmulatorProcess:
    """``fjm-emulator`` in its own process group; stdout lines collected, stdin for commands.

    The process group is killed (SIGTERM, then SIGKILL) by :meth:`stop`, which
    the context manager calls even when the test fails.
    """

    def __init__(self, workdir: Path, args=(), name: str = 'emu', rx_log: bool = True):
        self.workdir = Path(workdir)
        self.link = str(self.workdir / f'{name}-tty')
        self.tx_log = self.workdir / f'{name}-tx.log'
        # --rx-log makes the QEMU firmware print a debug line per COMMAND: that costs QEMU CPU
        self.rx_log = self.workdir / f'{name}-rx.log' if rx_log else None
        self.args = list(args)
        self.lines: list = []
        self._q: queue.Queue = queue.Queue()
        self.proc = None

    def start(self, timeout: float = 20.0) -> 'EmulatorProcess':
        ensure_binary()
        cmd = [str(EMULATOR) if EMULATOR.exists() else sys.executable]
        if not EMULATOR.exists():
            cmd += ['-m', 'fjm_bridge.emulator']
        cmd += ['--link', self.link, '--tx-log', str(self.tx_log)]
        cmd += (['--rx-log', str(self.rx_log)] if self.rx_log else []) + self.args
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, bufsize=1, start_new_session=True)
        threading.Thread(target=self._reader, daemon=True).start()
        self.wait_for('EVENT boot', timeout)
        return self

    def _reader(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip('\n')
            self.lines.append(line)
            self._q.put(line)

    def wait_for(self, prefix: str, timeout: float = 5.0) -> str:
        """The next stdout line starting with ``prefix`` (earlier other lines are skipped)."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f'emulator: no "{prefix}" within {timeout} s; output:\n'
                                   + '\n'.join(self.lines[-30:]))
            try:
                line = self._q.get(timeout=left)
            except queue.Empty:
                continue
            if line.startswith(prefix):
                return line

    def drain(self) -> None:
        """Forget the lines not yet waited for: the next :meth:`wait_for` sees only later ones.

        Call it before causing an event that an earlier test may also have caused on the same
        emulator (a watchdog trip while a test stalled the MCU), so that wait_for cannot return
        the old one.
        """
        while True:
            try:
                self._q.get_nowait()
            except queue.Empty:
                return

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + '\n')
        self.proc.stdin.flush()

    def stats(self, timeout: float = 5.0) -> dict:
        self.send('stats')
        line = self.wait_for('STATS', timeout)
        return parse_kv(line)

    def tx_states(self) -> list:
        """Return the STATE frames the MCU sent.

        Dicts of boot, seq, t_us, link, motor, u_mv, flags, write_ns, corrupted, lost (values
        before fault injection).
        """
        keys = ('boot', 'seq', 't_us', 'link', 'motor', 'u_mv', 'flags', 'write_ns', 'corrupted', 'lost')
        out = []
        try:
            text = self.tx_log.read_text()
        except OSError:
            return out
        for line in text.splitlines():
            parts = line.split()
            if len(parts) == len(keys):
                out.append(dict(zip(keys, map(int, parts))))
        return out

    def rx_commands(self) -> list:
        """The valid COMMAND frames the firmware received: dicts of t_us, seq, u_mv, flags, real_ns."""
        keys = ('t_us', 'seq', 'u_mv', 'flags', 'real_ns')
        try:
            text = self.rx_log.read_text()
        except (OSError, AttributeError):
            return []
        return [dict(zip(keys, map(int, line.split()))) for line in text.splitlines()
                if len(line.split()) == len(keys)]

    def flush_logs(self) -> None:
        """Make the emulator write its logs out (answers with a STATS line)."""
        self.stats()

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        else:
            try:  # the wrapper is gone; make sure its C child is too
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.proc.stdin:
            try:
                self.proc.stdin.close()
            except OSError:
                pass

    def __enter__(self) -> 'EmulatorProcess':
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def parse_kv(line: str) -> dict:
    """``'EVENT x a=1 b=2.5 c=/dev/pts/3'`` -> ``{'a': 1, 'b': 2.5, 'c': '/dev/pts/3'}``."""
    out = {}
    for tok in line.split():
        if '=' in tok:
            k, v = tok.split('=', 1)
            for conv in (int, float):
                try:
                    out[k] = conv(v)
                    break
                except ValueError:
                    continue
            else:
                out[k] = v
    return out


_FREEZE_MONITOR = r"""
import os, signal, sys, time
# SIGINT ends the loop even when it was ignored where the tests were started (a shell's background
# job inherits SIG_IGN, and Python then installs no KeyboardInterrupt): else each stop waited 5 s
signal.signal(signal.SIGINT, signal.default_int_handler)
if sys.argv[2] == '1':
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
    except (OSError, AttributeError):
        pass
threshold = int(float(sys.argv[1]) * 1e9)
prev = time.time_ns()
try:
    while True:
        time.sleep(float(sys.argv[3]))
        now = time.time_ns()
        if now - prev > threshold:
            # one write per line: a SIGINT in the middle of print() left half a line
            sys.stdout.write(f'{prev} {now}\n')
            sys.stdout.flush()
        prev = now
except (KeyboardInterrupt, BrokenPipeError):
    pass
"""


# the share of CPU time stolen by the hypervisor (FreezeMonitor.steal) from which a run that missed
# its floors is put down to the machine and run again. Measured here over 5-s windows: 0.3-0.5 %
# idle, about 2 % beside two busy processes; 15-40 % in the spells in which whole runs failed
STEAL_DISTURBS = 0.05


def _cpu_times() -> list:
    """The first eight fields of ``/proc/stat``'s ``cpu`` line (jiffies), or [] where there is none."""
    try:
        with open('/proc/stat') as f:
            fields = f.readline().split()
    except OSError:
        return []
    return [int(x) for x in fields[1:9]] if fields and fields[0] == 'cpu' and len(fields) >= 9 else []


def steal_share(cpu0: list, cpu1: list) -> float:
    """The share of all CPUs' time the hypervisor took between two :func:`_cpu_times` readings.

    0.0 where the kernel does not count steal (an empty reading, or no time between them).
    """
    if not cpu0 or not cpu1:
        return 0.0
    d = [b - a for a, b in zip(cpu0, cpu1)]
    # user nice system idle iowait irq softirq steal (guest time is inside user already)
    return d[7] / sum(d) if sum(d) > 0 else 0.0


class StealMeter:
    """``/proc/stat``'s steal since the meter was made or :meth:`reset` (a share of all CPUs' time)."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self._cpu0 = _cpu_times()

    def share(self) -> float:
        return steal_share(self._cpu0, _cpu_times())


def wait_for_calm(window: float = 5.0, limit: float = 180.0, threshold: float = STEAL_DISTURBS) -> tuple:
    """Wait until the hypervisor took less than ``threshold`` of a ``window``-s stretch, at most ``limit`` s.

    A spell in which it takes 15-40 % of the CPU time lasts minutes here. An idle VM asks for no
    CPU and so has none stolen: each stretch is measured with a busy process on every CPU (our
    own, ended by PID). Returns ``(calm, waited)``: whether the last stretch was calm, and the s
    waited (a multiple of ``window``).
    """
    waited = 0.0
    while True:
        meter = StealMeter()
        busy = [subprocess.Popen([sys.executable, '-c', 'while True: pass'], stdin=subprocess.DEVNULL,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                for _ in range(os.cpu_count() or 1)]
        try:
            time.sleep(window)
            share = meter.share()
        finally:
            for proc in busy:
                proc.kill()
                proc.wait()
        waited += window
        if share < threshold:
            return True, waited
        if waited >= limit:
            return False, waited


def parse_freezes(out: str) -> list:
    """The ``(start, end)`` CLOCK_REALTIME s of the monitor loop's output lines (``start_ns end_ns``).

    A line cut short (the loop stopped, or was killed, while it wrote: no newline yet) is no
    freeze it measured: it is left out, and so is any line that is not two increasing integers.
    """
    freezes = []
    for line in out.split('\n')[:-1]:       # the last piece has no newline: cut short, or ''
        fields = line.split()
        if len(fields) == 2 and all(f.isdigit() for f in fields) and int(fields[0]) < int(fields[1]):
            freezes.append((int(fields[0]) * 1e-9, int(fields[1]) * 1e-9))
    return freezes


class FreezeMonitor:
    """Freezes of the whole machine, seen by a 2 kHz SCHED_FIFO 90 loop in a subprocess.

    Every gap of the loop longer than ``threshold`` s is a freeze of the machine (a VM that
    is descheduled), not of the process under test.

    ``with FreezeMonitor() as fm: ...``, then ``fm.freezes`` is a list of ``(start, end)``
    CLOCK_REALTIME seconds.

    The loop sees its own CPU only. ``fm.steal`` is the share of all CPUs' time that the
    hypervisor took from this VM meanwhile (``/proc/stat``'s steal; 0.0 where it is not counted):
    it also holds up one process of a loop at a time, which no freeze shows (see ``STEAL_DISTURBS``).

    ``realtime=False`` runs the loop at normal priority instead: then a gap is the time the
    machine left the normal processes (a recorder, a probe, a setpoint node) no CPU at all, as
    real-time ones that take both CPUs do.
    """

    def __init__(self, threshold: float = 0.002, realtime: bool = True):
        self.threshold = threshold
        self.realtime = realtime
        self.freezes: list = []
        self.steal = 0.0
        self.proc = None
        self._cpu0 = None

    def __enter__(self) -> 'FreezeMonitor':
        self._cpu0 = _cpu_times()
        self.proc = subprocess.Popen([sys.executable, '-c', _FREEZE_MONITOR, str(self.threshold),
                                      '1' if self.realtime else '0',
                                      # normal priority: 100 Hz, so it takes little of what it measures
                                      '0.0005' if self.realtime else '0.01'], stdout=subprocess.PIPE, text=True)
        return self

    def __exit__(self, *exc) -> None:
        self.steal = steal_share(self._cpu0, _cpu_times())
        self.proc.send_signal(signal.SIGINT)     # our own child, by PID
        try:
            out, _ = self.proc.communicate(timeout=5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        self.freezes.extend(parse_freezes(out))

    def longest(self, t0: float = float('-inf'), t1: float = float('inf')) -> float:
        """Longest freeze overlapping [t0, t1] (realtime s), s."""
        return max((b - a for a, b in self.freezes if a < t1 and b > t0), default=0.0)

    def disturbed(self, freeze: float = 0.02) -> str:
        """Why the machine, not the code under test, may have decided what was measured meanwhile.

        A freeze of the whole machine of ``freeze`` s or more, or a hypervisor that took
        :data:`STEAL_DISTURBS` of the CPU time or more; '' if neither.
        """
        why = []
        if self.longest() >= freeze:
            why.append(f'a {self.longest() * 1e3:.0f} ms freeze of the whole machine')
        if self.steal >= STEAL_DISTURBS:
            why.append(f'{self.steal:.1%} of the CPU time stolen by the hypervisor')
        return '; '.join(why)


def judged_window(measure, ok, attempts: int = 3):
    """Measure ``measure()`` under a :class:`FreezeMonitor`, again only while the machine spoiled it.

    Again (up to ``attempts`` windows) only while a result that fails ``ok`` was disturbed by the
    machine (:meth:`FreezeMonitor.disturbed`). For a real-time count (frames per second of an
    emulated MCU) that a VM whose hypervisor steals its CPU cannot keep: the bound stays, and a
    window the machine spoiled is measured again. Returns ``(result, notes)``: the last result,
    and why each window that missed was measured again.
    """
    notes = []
    for i in range(attempts):
        with FreezeMonitor() as monitor:
            result = measure()
        why = monitor.disturbed()
        if not ok(result) and why:
            notes.append(f'window {i + 1} missed, disturbed by {why}')
        if ok(result) or not why:
            break
    return result, notes
