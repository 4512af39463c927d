"""The MCU side: the C unit tests pass, and the device emulator (the same C sources) behaves like the rig.

The emulator is driven over its pseudo-terminal with pyserial and the Python
codec, no ROS: what a host sees of the firmware — HELLO, STATE at the rate,
the watchdog, resets, unplugging, stalls, a driver fault, corrupt bytes.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
import serial

from fjm_bridge import protocol as p
from fjm_bridge.emulator import firmware_dir
from fjm_bridge.testing import EmulatorProcess, FreezeMonitor, judged_window, parse_kv
from fjm_description.config import load_plant_config

FIRMWARE = firmware_dir()


def test_c_unit_tests_pass_and_check_the_shared_vectors():
    res = subprocess.run(['make', '-s', '-C', str(FIRMWARE)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert ' 0 failed' in res.stdout
    counts = dict(tok.split()[::-1] for tok in res.stdout.split('vectors:')[1].splitlines()[0].split(','))
    assert int(counts['FRAME']) >= 10 and int(counts['BAD']) >= 5


class Host:
    """The host end of the emulator's port: decode what arrives, send commands."""

    def __init__(self, port: str):
        self.ser = serial.Serial(port, p.DEFAULT_BAUD, timeout=0.01)
        self.ser.reset_input_buffer()
        self.dec = p.Decoder()
        self.seq = 0

    def read_for(self, seconds: float, volts=None) -> list:
        """Messages received during ``seconds``; with ``volts``, a command after every STATE."""
        out = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for m in self.dec.feed(self.ser.read(self.ser.in_waiting or 1)):
                out.append(m)
                if volts is not None and isinstance(m, p.State):
                    self.command(volts)
        return out

    def command(self, volts, enable=True):
        self.seq += 1
        self.ser.write(p.encode(p.Command.from_volts(self.seq, volts, enable, 12.0)))

    def hello(self) -> p.Hello:
        self.ser.write(p.encode(p.HelloRequest()))
        hellos = [m for m in self.read_for(0.2) if isinstance(m, p.Hello)]
        assert hellos, 'no HELLO in answer to HELLO_REQUEST'
        return hellos[-1]

    def close(self):
        self.ser.close()


def states(msgs):
    return [m for m in msgs if isinstance(m, p.State)]


@pytest.fixture
def emulator(tmp_path):
    emus = []

    def start(*args):
        emu = EmulatorProcess(tmp_path, args, name=f'emu{len(emus)}')
        emus.append(emu)
        return emu.start()

    yield start
    for emu in emus:
        emu.stop()


def test_emulator_starts_as_one_command_and_announces_the_rig(emulator):
    emu = emulator()
    assert any(line.startswith('PTY /dev/pts/') for line in emu.lines)
    assert Path(emu.link).is_symlink()
    host = Host(emu.link)
    h = host.hello()
    cfg = load_plant_config()
    expected = (p.PROTOCOL_VERSION, cfg.link_encoder.counts_per_rev, cfg.motor_encoder.counts_per_rev)
    assert (h.version, h.link_cpr, h.motor_cpr) == expected
    assert (h.state_period_us, h.watchdog_ms, h.u_max_mv) == (2500, 50, 12000)
    host.close()


@pytest.mark.parametrize('rate', [400, 1000])
def test_state_frames_come_at_the_plant_rate(emulator, rate):
    emu = emulator('--rate', str(rate))
    host = Host(emu.link)

    def window():
        host.read_for(0.2)       # what queued up before it
        return states(host.read_for(1.0))

    # the emulated MCU runs on this VM's clock: a window that the hypervisor spoiled is measured again
    s, notes = judged_window(window, lambda s: abs(len(s) - rate) <= 0.05 * rate)
    assert abs(len(s) - rate) <= 0.05 * rate, (len(s), notes)
    seqs = [x.seq for x in s]
    assert all((b - a) & 0xFFFF == 1 for a, b in zip(seqs, seqs[1:])), 'frames lost on a clean line'
    dts = [(b.t_us - a.t_us) & 0xFFFFFFFF for a, b in zip(s, s[1:])]
    assert sum(dts) / len(dts) == pytest.approx(1e6 / rate, rel=0.02)
    host.close()


def test_the_plant_is_held_at_rest_and_moves_under_a_command(emulator):
    emu = emulator()
    host = Host(emu.link)
    rest = states(host.read_for(0.2))
    assert {(x.link_counts, x.motor_counts) for x in rest} == {(0, 0)}   # held at rest at 0 V
    moving = states(host.read_for(0.4, volts=3.0))
    assert moving[-1].enabled and moving[-1].u_mv == 3000
    assert moving[-1].motor_counts > 200 and moving[-1].link_counts > 0   # +3 V turns both joints positive
    host.close()


def test_watchdog_stops_the_motor_within_50_ms_of_the_last_command(emulator):
    # 50 ms on the MCU's clock, which in the emulator is this host's: a freeze of the whole
    # machine (a VM; FreezeMonitor, SCHED_FIFO) inside the window lengthens it. Such an attempt
    # is run again, up to 3; an attempt without a freeze must meet the bound.
    tries = []
    for _ in range(3):
        emu = emulator()
        host = Host(emu.link)
        with FreezeMonitor(0.003) as monitor:
            host.read_for(0.3, volts=6.0)
            ev = parse_kv(emu.wait_for('EVENT watchdog', timeout=2.0))   # commands stopped: the MCU cuts the output
        tries.append((ev, monitor.longest()))
        if 0.0 < ev['off_after_ms'] - ev['tick_late_ms'] <= 50.0 or monitor.longest() < 0.003:
            break
        host.close()
        emu.stop()
    assert 0.0 < ev['off_after_ms'] - ev['tick_late_ms'] <= 50.0, tries
    msgs = host.read_for(0.1)
    after = [x for x in states(msgs) if x.t_us >= ev['t_us']]   # older frames were still in the pty buffer
    assert after and all(x.watchdog and not x.enabled and x.u_mv == 0 for x in after)
    errs = [m for m in msgs if isinstance(m, p.ErrorReport)]
    assert [(e.name, e.count) for e in errs] == [('watchdog', 1)]
    host.close()
    assert emu.stats()['out_enable'] == 0


def test_reset_restarts_the_sequence_and_moves_the_boot_counter(emulator):
    emu = emulator()
    host = Host(emu.link)
    before = host.hello()
    host.read_for(0.1)
    emu.send('reset')
    emu.wait_for('EVENT reset')
    msgs = host.read_for(0.3)
    hellos = [m for m in msgs if isinstance(m, p.Hello)]
    assert hellos and hellos[0].boot_counter == before.boot_counter + 1   # the boot HELLO survives the cut frame
    new = [x for x in states(msgs) if x.boot == hellos[0].boot_counter & 0xFF]
    assert new[0].seq == 0 and new[0].t_us < 10_000
    assert host.dec.stats.crc_errors + host.dec.stats.framing_errors <= 1   # only the frame cut by the reset
    host.close()


def test_unplug_and_replug_gives_a_new_pty_behind_the_same_link(emulator):
    emu = emulator()
    host = Host(emu.link)
    host.read_for(0.1)
    emu.send('disconnect 0.3')
    emu.wait_for('EVENT disconnect')
    with pytest.raises(serial.SerialException):
        for _ in range(50):
            host.ser.read(100)
            time.sleep(0.005)
    host.ser.close()
    emu.wait_for('EVENT reconnect', timeout=2.0)
    host = Host(emu.link)
    assert len(states(host.read_for(0.3))) > 80
    host.close()


def test_stall_silences_the_mcu_and_then_the_watchdog_trips(emulator):
    emu = emulator()
    host = Host(emu.link)
    host.read_for(0.2, volts=2.0)
    emu.send('stall 0.3')
    emu.wait_for('EVENT stall')
    t0 = time.monotonic()
    gap_msgs = host.read_for(0.2)
    later = states(host.read_for(0.4))
    assert later and time.monotonic() - t0 > 0.3
    assert parse_kv(emu.wait_for('EVENT watchdog', 2.0))['off_after_ms'] > 50   # a hung MCU cannot cut early
    # the MCU sent nothing for the stall, and what the host read in the gap had been sent before it
    # (counted on the MCU's own log: how many were still on the line is the host's timing; seen: 4)
    emu.flush_logs()
    tx = emu.tx_states()
    silence, last_before = max(((b['write_ns'] - a['write_ns']) * 1e-9, a['seq']) for a, b in zip(tx, tx[1:]))
    assert silence >= 0.29, silence
    assert all(f.seq <= last_before for f in states(gap_msgs)), (last_before, [f.seq for f in states(gap_msgs)])
    host.close()


def test_driver_fault_forces_the_output_off(emulator):
    emu = emulator()
    host = Host(emu.link)
    host.read_for(0.2, volts=2.0)
    emu.send('fault 1')
    s = states(host.read_for(0.2, volts=2.0))
    assert s[-1].driver_fault and not s[-1].enabled and s[-1].u_mv == 0
    emu.send('fault 0')
    s = states(host.read_for(0.2, volts=2.0))
    assert s[-1].enabled and s[-1].u_mv == 2000
    host.close()


def test_corrupted_bytes_never_give_a_state_the_mcu_did_not_send(emulator):
    emu = emulator('--corrupt', '0.01', '--drop', '0.002')
    host = Host(emu.link)
    got = states(host.read_for(1.0, volts=1.0))
    host.close()
    emu.send('stats')
    emu.wait_for('STATS')
    time.sleep(0.1)
    sent = {(x['boot'], x['seq'], x['t_us'], x['link'], x['motor'], x['u_mv'], x['flags'])
            for x in emu.tx_states()}
    assert host.dec.stats.errors > 10                # the corruption happened
    assert len(got) > 200
    for s in got:
        assert (s.boot, s.seq, s.t_us, s.link_counts, s.motor_counts, s.u_mv, s.flags) in sent


def test_a_window_is_measured_again_only_while_the_machine_spoiled_it(monkeypatch):
    import fjm_bridge.testing as testing
    verdicts = []

    class Monitor:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            pass

        def disturbed(self):
            return verdicts.pop(0)

    monkeypatch.setattr(testing, 'FreezeMonitor', Monitor)
    counts = iter([300, 390, 420])
    verdicts[:] = ['8.0% of the CPU time stolen by the hypervisor', '', '']
    assert judged_window(lambda: next(counts), lambda n: n >= 380)[0] == 390     # spoiled, then good
    counts = iter([300, 390])
    verdicts[:] = ['']
    result, notes = judged_window(lambda: next(counts), lambda n: n >= 380)
    assert (result, notes) == (300, [])                 # a miss on a quiet machine stands
    counts = iter([100, 200, 300, 400])
    verdicts[:] = ['a 40 ms freeze of the whole machine'] * 3
    result, notes = judged_window(lambda: next(counts), lambda n: n >= 380)
    assert result == 300 and len(notes) == 3             # three windows at most
