"""``serial_bridge`` against the device emulator (pty) over DDS on loopback: contract, safety, faults.

One rig for the module — the emulator (the firmware's C sources + the Python
plant), the bridge node, and an in-test probe that plays the controller — and
the faults one after the other, each test starting from a healthy link:
commands clamped or refused, the host and MCU watchdogs, an MCU reset, a
stalled MCU, unplug/replug, corrupt bytes, shutdown. Every process is reaped
even when a test fails (nodeproc.Processes, EmulatorProcess.stop).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field

import pytest

pytest.importorskip('rclpy')
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nodeproc import BIN, CONFIG, Probe, Processes, session_env  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from fjm_bridge.testing import EmulatorProcess, judged_window, parse_kv  # noqa: E402
from fjm_description.config import load_plant_config  # noqa: E402
from fjm_sim.encoder import Encoder  # noqa: E402

PLANT = load_plant_config()
LINK_ENC = Encoder.from_config(PLANT.link_encoder)
MOTOR_ENC = Encoder.from_config(PLANT.motor_encoder)


@dataclass
class Controller:
    """The probe publishing /fjm/motor_voltage at 400 Hz while ``active``."""

    volts: float = 0.0
    active: bool = False
    sent: int = 0
    pub: object = None

    def tick(self):
        if self.active:
            self.pub.publish(Float64(data=self.volts))
            self.sent += 1


@dataclass
class Rig:
    emu: EmulatorProcess
    bridge: object
    probe: Probe
    js: object
    diag: object
    ctl: Controller
    procs: Processes
    notes: list = field(default_factory=list)

    def status(self):
        """Latest serial_bridge status: (level, message, values)."""
        for _, _, msg in reversed(self.diag.snapshot()):
            for st in msg.status:
                if st.name == 'serial_bridge':
                    return int.from_bytes(st.level, 'little') if isinstance(st.level, bytes) else int(st.level), \
                        st.message, {kv.key: kv.value for kv in st.values}
        return None, '', {}

    def wait_status(self, cond, timeout=5.0) -> bool:
        return self.probe.wait_for(lambda: self.status()[0] is not None and cond(*self.status()), timeout)

    def wait_healthy(self, timeout=10.0):
        """States flowing, the bridge's report says healthy."""
        n = len(self.js)
        assert self.probe.wait_for(lambda: len(self.js) > n + 40, timeout), 'no /joint_states'
        assert self.wait_status(lambda lv, m, v: v.get('healthy') == 'True', timeout), self.status()


@pytest.fixture(scope='module')
def rig(tmp_path_factory):
    wd = tmp_path_factory.mktemp('bridge')
    # motor friction keeps the free plant's speeds those of a rig (12 V -> 18 rad/s at most)
    emu = EmulatorProcess(wd, ['--seed', '7', '--friction-viscous', '20'])
    procs = Processes(wd / 'logs')
    probe = None
    try:
        emu.start()
        bridge = procs.start('serial_bridge', params={'port': emu.link},
                             params_files=[CONFIG / 'plant.yaml'])
        probe = Probe('bridge_test_probe')
        js = probe.subscribe('/joint_states', JointState)
        diag = probe.subscribe('/diagnostics', DiagnosticArray)
        ctl = Controller(pub=probe.publisher('/fjm/motor_voltage', Float64))
        probe.timer(0.0025, ctl.tick)
        r = Rig(emu, bridge, probe, js, diag, ctl, procs)
        r.wait_healthy(timeout=30.0)
        yield r
    finally:
        if probe is not None:
            probe.close()
        procs.stop_all()
        procs.dump_logs()
        emu.stop()


def _positions_sent(emu):
    emu.flush_logs()
    return {(LINK_ENC.angle(s['link']), MOTOR_ENC.angle(s['motor'])) for s in emu.tx_states()}


def test_joint_states_follow_the_contract_and_carry_the_encoder_angles(rig):
    rig.wait_healthy()
    rig.ctl.volts, rig.ctl.active = 1.5, True
    time.sleep(0.3)

    def window():
        t0 = time.monotonic()
        time.sleep(1.0)
        return [m for _, _, m in rig.js.since(t0)], time.time()

    def stamps_of(msgs):
        return [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs]

    def at_400_hz(result):
        msgs = result[0]
        # 400 Hz, none lost: counted on the stamps (the MCU's sample times), not on the arrival in
        # this process, which a busy machine bunches (443 arrived in one second beside two busy processes)
        stamps = stamps_of(msgs)
        return len(stamps) > 1 and stamps[-1] - stamps[0] >= 0.5 and \
            abs((len(stamps) - 1) / (stamps[-1] - stamps[0]) - 400.0) <= 20.0

    # the emulated MCU runs on this VM's clock (seen: 261 Hz in a spell of 24-32 % steal): a window
    # that the hypervisor spoiled is measured again
    (msgs, end), notes = judged_window(window, at_400_hz)
    rig.ctl.active = False
    assert all(list(m.name) == ['link_joint', 'motor_joint'] for m in msgs)
    stamps = stamps_of(msgs)
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    span = stamps[-1] - stamps[0] if len(stamps) > 1 else 0.0
    assert at_400_hz((msgs, end)), f'{len(msgs)} /joint_states over {span:.3f} s of stamps; {notes}'
    assert abs(stamps[-1] - end) < 2.0, (stamps[-1] - end, notes)      # stamped on the wall clock
    sent = _positions_sent(rig.emu)
    pos = [(m.position[0], m.position[1]) for m in msgs]
    assert len(set(pos)) > 50, 'the plant did not move under 1.5 V'
    assert all(p in sent for p in pos), 'a published angle is not Encoder.angle of counts the MCU sent'
    assert all(math.isfinite(v) for m in msgs for v in m.velocity)
    level, _, values = rig.status()
    for key in ('crc_errors', 'seq_gaps', 'resets', 'reconnects', 'frames_in', 'frames_out'):
        assert key in values


def test_commands_are_clamped_and_non_finite_ones_disable(rig):
    rig.wait_healthy()
    rig.ctl.volts, rig.ctl.active = 20.0, True
    time.sleep(0.3)
    rig.ctl.volts = float('nan')
    time.sleep(0.3)
    rig.ctl.volts = -0.5
    time.sleep(0.2)
    rig.ctl.active = False
    rig.emu.flush_logs()
    cmds = rig.emu.rx_commands()
    values = [(c['u_mv'], c['flags']) for c in cmds]
    assert (12000, 1) in values and (20000, 1) not in values      # clamped to u_max = 12 V
    i_nan = max(i for i, c in enumerate(cmds) if c['u_mv'] == 12000)
    after = values[i_nan + 1:]
    assert (0, 0) in after                                          # NaN: 0 V, disabled
    assert (-500, 1) in after
    _, _, diag = rig.status()
    assert rig.wait_status(lambda lv, m, v: int(v['commands_nonfinite']) > 0 and int(v['commands_clamped']) > 0)


def test_a_stalled_controller_is_disabled_by_the_host_within_50_ms(rig):
    rig.wait_healthy()
    rig.ctl.volts, rig.ctl.active = 2.0, True
    time.sleep(0.4)
    rig.ctl.active = False              # the controller stops publishing
    time.sleep(0.3)
    rig.emu.flush_logs()
    cmds = rig.emu.rx_commands()
    last_on = max(c['t_us'] for c in cmds if c['flags'] == 1 and c['u_mv'] == 2000)
    first_off = min(c['t_us'] for c in cmds if c['t_us'] > last_on)
    assert [c['flags'] for c in cmds if c['t_us'] > last_on] and \
        all(c['flags'] == 0 and c['u_mv'] == 0 for c in cmds if c['t_us'] > last_on)
    assert (first_off - last_on) / 1e3 <= 50.0
    late = [s for s in rig.emu.tx_states() if s['t_us'] > first_off + 3000]
    assert late and all(s['u_mv'] == 0 and not s['flags'] & 1 for s in late)


def test_corrupt_bytes_never_publish_a_wrong_value(rig):
    # before the reset test: until then every angle is Encoder.angle of the counts as sent
    rig.wait_healthy()
    errors = int(rig.status()[2]['crc_errors']) + int(rig.status()[2]['framing_errors'])
    rig.emu.send('corrupt 0.01')
    rig.ctl.volts, rig.ctl.active = -1.0, True
    t0 = time.monotonic()
    time.sleep(2.0)
    rig.emu.send('corrupt 0')
    rig.ctl.active = False
    time.sleep(0.2)
    pos = [(m.position[0], m.position[1]) for _, _, m in rig.js.since(t0)]
    sent = _positions_sent(rig.emu)
    assert len(pos) > 500
    wrong = [p for p in pos if p not in sent]
    assert wrong == []
    assert rig.wait_status(lambda lv, m, v: int(v['crc_errors']) + int(v['framing_errors']) > errors + 20, 3.0)


def test_an_mcu_reset_is_detected_reported_and_the_angles_carried_over(rig):
    rig.wait_healthy()
    resets = int(rig.status()[2]['resets'])
    rig.emu.send('reset')
    rig.emu.wait_for('EVENT reset')
    t_reset = time.monotonic()
    assert rig.wait_status(lambda lv, m, v: int(v['resets']) == resets + 1 and lv == 1 and 'reset' in m, 4.0), \
        rig.status()
    _, message, values = rig.status()
    assert values['mcu_boot_counter'] == '2' and 'carried over' in message
    time.sleep(0.3)
    after = [(m.position[0], m.position[1]) for _, _, m in rig.js.since(t_reset + 0.1)]
    rig.emu.flush_logs()                                    # after: every published frame is in the log
    tx = rig.emu.tx_states()
    last_old = [x for x in tx if x['boot'] == 1][-1]       # the last frame of the old boot on the line
    new = [x for x in tx if x['boot'] == 2]
    assert new[0]['seq'] == 0
    # on_reset = continue: the new counters (0 at the reset) are added to the last counts before it
    expected = {(LINK_ENC.angle(last_old['link'] + x['link']), MOTOR_ENC.angle(last_old['motor'] + x['motor']))
                for x in new}
    assert len(after) > 50 and all(p in expected for p in after)


def test_a_silent_mcu_is_an_error_and_commands_are_blocked(rig):
    rig.wait_healthy()
    blocked = int(rig.status()[2]['commands_blocked'])
    rig.ctl.volts, rig.ctl.active = 0.5, True
    rig.emu.send('stall 1.6')
    rig.emu.wait_for('EVENT stall')
    assert rig.wait_status(lambda lv, m, v: lv == 2 and 'no valid state frame' in m, 3.0), rig.status()
    assert rig.wait_status(lambda lv, m, v: int(v['commands_blocked']) > blocked, 3.0)
    # silent for more than silence_reopen (1 s): the bridge closes and reopens the port
    assert rig.wait_status(lambda lv, m, v: int(v['silent_reopens']) >= 1, 3.0), rig.status()
    rig.ctl.active = False
    rig.wait_healthy()


def test_delayed_state_frames_are_stale_an_error_and_block_commands(rig):
    rig.wait_healthy()
    late, blocked = (int(rig.status()[2][k]) for k in ('late_frames', 'commands_blocked'))
    rig.ctl.volts, rig.ctl.active = 0.5, True
    rig.emu.send('delay 120')               # every frame now reaches the host 120 ms late
    assert rig.wait_status(lambda lv, m, v: lv == 2 and 'no valid state frame' in m, 3.0), rig.status()
    assert rig.wait_status(lambda lv, m, v: int(v['late_frames']) > late + 50
                           and int(v['commands_blocked']) > blocked, 3.0), rig.status()
    n = len(rig.js)
    time.sleep(0.3)
    assert len(rig.js) == n, 'stale frames were published'
    rig.emu.send('delay 0')
    rig.ctl.active = False
    rig.wait_healthy()


def test_unplug_and_replug_reconnects_without_a_crash(rig):
    rig.wait_healthy()
    reconnects = int(rig.status()[2]['reconnects'])
    rig.emu.send('disconnect 1.5')
    rig.emu.wait_for('EVENT disconnect')
    assert rig.wait_status(lambda lv, m, v: lv == 2, 3.0), rig.status()
    rig.emu.wait_for('EVENT reconnect', 5.0)
    rig.wait_healthy(timeout=10.0)
    assert rig.wait_status(lambda lv, m, v: int(v['reconnects']) == reconnects + 1, 3.0)
    assert rig.bridge.alive()


def test_a_frozen_host_is_stopped_by_the_mcu_watchdog_within_50_ms(rig):
    rig.wait_healthy()
    rig.ctl.volts, rig.ctl.active = 3.0, True
    time.sleep(0.3)
    # the MCU's watchdog may have tripped in earlier tests of this rig (a stalled MCU, late
    # frames): such EVENT lines would still be queued, and none of them is this freeze's
    rig.emu.drain()
    os.kill(rig.bridge.pid, signal.SIGSTOP)      # the bridge freezes: nothing reaches the MCU
    try:
        ev = parse_kv(rig.emu.wait_for('EVENT watchdog', 3.0))
        time.sleep(0.2)                          # frozen a little longer: the output must stay off
    finally:
        os.kill(rig.bridge.pid, signal.SIGCONT)
    rig.ctl.active = False
    # 50 ms on the MCU's clock; a freeze of this machine can only make the emulator's tick late
    assert 0 < ev['off_after_ms'] - ev['tick_late_ms'] <= 50.0, ev
    time.sleep(0.1)
    rig.emu.flush_logs()
    tx = rig.emu.tx_states()
    boot = tx[-1]['boot']
    off = [s for s in tx if s['boot'] == boot and ev['t_us'] <= s['t_us'] <= ev['t_us'] + 150_000]
    assert len(off) >= 50
    assert off and all(s['u_mv'] == 0 and s['flags'] & 2 for s in off)   # WATCHDOG flag, 0 V
    rig.wait_healthy()


def test_shutdown_sends_disable_and_exits_cleanly(rig):
    rig.wait_healthy()
    rig.ctl.volts, rig.ctl.active = 4.0, True
    time.sleep(0.3)
    rig.bridge.signal_group(signal.SIGINT)
    rc = rig.bridge.proc.wait(timeout=10)
    rig.ctl.active = False
    assert rc == 0, rig.bridge.log()[-2000:]
    rig.emu.flush_logs()
    last = rig.emu.rx_commands()[-1]
    assert (last['u_mv'], last['flags']) == (0, 0)


def test_a_bad_parameter_is_refused_with_its_range(tmp_path):
    argv = [str(BIN / 'serial_bridge'), '--ros-args', '-p', 'baud:=5']
    res = subprocess.run(argv, capture_output=True, text=True, timeout=30, env=session_env())
    assert res.returncode == 2
    assert 'baud' in res.stderr and '9600' in res.stderr
