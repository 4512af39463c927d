"""End to end on the hardware path: emulator (firmware C sources + Python plant) <-pty-> serial_bridge
<-DDS-> synergetic, run by ``fjm-run --hardware PORT`` exactly as the sim stack is run by ``fjm-run``.

0 -> pi/2 with d = 50 N*m over 3 s, judged with the floors of the sim stack's end-to-end test
(tests/test_e2e_runner.py): Ts <= 0.75 s, overshoot <= 1.5 %, |e_ss| <= 2.36 mrad. A second run
corrupts 1e-3 of the bytes in both directions: the loop must still settle, and no /joint_states
value may be one the MCU did not send.

One deviation from the sim stack's run, measured and explained in fjm_bridge/README.md: a run
that failed while the machine disturbed it (:func:`_disturbed`: a freeze of the whole machine
> 20 ms, seen by fjm_bridge.testing.FreezeMonitor, a SCHED_FIFO 90 loop; a controller tick 10 ms
late or on a 10-ms-old sample in the move; the MCU's watchdog tripping while the reference ran) is
run again, up to 3 runs; the failure message lists them. A run without such a disturbance must
meet the floors the first time, and the third run must meet them whatever happened to it.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

pytest.importorskip('rclpy')
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from fjm_bridge.testing import STEAL_DISTURBS, EmulatorProcess, FreezeMonitor  # noqa: E402
from nodeproc import run_to_end  # noqa: E402
from fjm_description.config import load_plant_config  # noqa: E402
from fjm_sim.encoder import Encoder  # noqa: E402

RUN = Path(sys.executable).parent / 'fjm-run'
DURATION = 3.0
D = 50.0
COUNT = 2 * math.pi / 4000
TS_MAX = 1.5 * 0.50
PO_MAX = 1.5 * 1.0
ESS_MAX = 1.5 * COUNT
FREEZE = 0.020          # s: a freeze of the whole machine this long (FreezeMonitor) disturbs the loop
PLANT = load_plant_config()
LINK = Encoder.from_config(PLANT.link_encoder)
MOTOR = Encoder.from_config(PLANT.motor_encoder)


def _run(workdir: Path, emu_args, rx_log: bool = True) -> dict:
    """One fjm-run against a fresh emulator; returns metrics, bag messages, emulator logs."""
    workdir.mkdir(parents=True, exist_ok=True)
    out = workdir / 'run'
    with EmulatorProcess(workdir, ['--disturbance', str(D)] + list(emu_args), rx_log=rx_log) as emu, \
            FreezeMonitor(0.02) as monitor, FreezeMonitor(0.05, realtime=False) as normal:
        cmd = [str(RUN), '--hardware', emu.link, '--scenario', 'paper-step', '--duration', str(DURATION),
               '--out', str(out)]
        proc, stdout, _ = run_to_end(cmd, 150)
        emu.flush_logs()
        tx = emu.tx_states()
        stats = emu.stats()
        events = [line for line in emu.lines if line.startswith('EVENT')]
    res = {'rc': proc.returncode, 'stdout': stdout, 'tx': tx, 'emu': stats, 'out': out, 'events': events}
    metrics = out / 'report' / 'metrics.json'
    # no segment when the run ended before its first move was over (e.g. a fault at the start)
    segments = json.loads(metrics.read_text())['segments'] if metrics.is_file() else []
    res['seg'] = segments[0] if segments else None
    msgs: dict = {}
    if (out / 'bag' / 'metadata.yaml').is_file():
        with AnyReader([out / 'bag'], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            for conn, t, raw in reader.messages():
                if conn.topic in ('/joint_states', '/fjm/controller_state', '/fjm/reference'):
                    msgs.setdefault(conn.topic, []).append((t * 1e-9, reader.deserialize(raw, conn.msgtype)))
    res['msgs'] = msgs
    res['freeze'] = monitor.longest()
    res['starved'] = normal.longest()       # the normal-priority processes got no CPU this long
    res['steal'] = monitor.steal
    res['controller_period'] = _longest_state(msgs)
    return res


def _longest_state(msgs, field: str = 'period', within: float = DURATION) -> float:
    """Largest ``field`` of /fjm/controller_state over the first ``within`` s of the run (s):
    ``period``, a freeze of the machine when >> 2.5 ms; ``sample_age``, how long a tick had to
    use an old sample."""
    cs, ref = msgs.get('/fjm/controller_state'), msgs.get('/fjm/reference')
    if not cs or not ref:
        return 0.0
    t0 = ref[0][0]
    k = cs[0][1].layout.dim[0].label.split(',').index(field)
    return max((m.data[k] for t, m in cs if t0 <= t <= t0 + within), default=0.0)


def _within_floors(seg) -> bool:
    # (the encoder reads the peak to a count: 15 counts over 1000 is 1.5 %, which came out 6e-15 over)
    return (seg is not None and seg['settling_time_s'] is not None and seg['settling_time_s'] <= TS_MAX
            and seg['overshoot_pct'] <= PO_MAX + 1e-9 and abs(seg['steady_state_error_rad']) <= ESS_MAX + 1e-12)


def _frozen(res) -> str:
    """Why the machine disturbed the run ('' if it did not): a freeze of the whole machine, or a
    hypervisor that took 5 % of the CPU time or more (``STEAL_DISTURBS``)."""
    why = []
    if res['freeze'] >= FREEZE:
        why.append(f"a {res['freeze'] * 1e3:.0f} ms freeze of the whole machine")
    if res.get('steal', 0.0) >= STEAL_DISTURBS:
        why.append(f"{res['steal']:.1%} of the CPU time stolen by the hypervisor")
    return '; '.join(why)


HICCUP = 0.010          # s: a tick period or a sample age this long (4 periods) is the loop held up
MOVE = 1.0              # s after the reference: the move, where a hiccup costs overshoot


def _watchdog_trips_in_run(res) -> list:
    """The MCU's watchdog trips while the reference ran, as s after it (the emulator's EVENT lines).

    A trip there means no command reached the MCU for its watchdog time (50 ms): the output was
    off mid-move. The trips before the reference (start-up) and after the run (the stack stops)
    are the design's.
    """
    ref, tx = res['msgs'].get('/fjm/reference'), res['tx']
    if not ref or not tx:
        return []
    t0, out = ref[0][0], []
    t_us = [x['t_us'] for x in tx]
    for line in res.get('events', []):
        if not line.startswith('EVENT watchdog'):
            continue
        t = int(line.split('t_us=', 1)[1].split()[0])
        x = tx[min(range(len(tx)), key=lambda i: abs(t_us[i] - t))]     # MCU time -> wall clock
        at = x['write_ns'] * 1e-9 - (x['t_us'] - t) * 1e-6 - t0
        if 0.0 <= at <= DURATION:
            out.append(at)
    return out


def _disturbed(res) -> str:
    """Why the machine, not the stack's logic, may have decided this run ('' if nothing did).

    Besides a freeze of the whole machine: the loop held up in the move (a controller tick 10 ms
    late or on a 10-ms-old sample; seen in CI, never in a run of its own, quiet or beside a busy
    process: 14 of 14 runs 0.4 %), or the MCU's watchdog tripping while the reference ran (no
    command reached the MCU for 50 ms: its output was off mid-move). The two CI runs that failed
    here (P.O. 2.2 % and 3.8 %, ticks 11 and 15 ms long) counted 3 trips; a run needs 1 to 3 (at
    start-up, and when the stack stops), so whether one was mid-run is not known: their logs are gone.
    """
    why = [_frozen(res)]
    period = _longest_state(res['msgs'], 'period', MOVE)
    age = _longest_state(res['msgs'], 'sample_age', MOVE)
    if max(period, age) >= HICCUP:
        why.append(f'the loop was held up in the move (tick period {period * 1e3:.0f} ms, '
                   f'sample age {age * 1e3:.0f} ms)')
    trips = _watchdog_trips_in_run(res)
    if trips:
        why.append('the MCU watchdog tripped at ' + ', '.join(f'{t:.3f}' for t in trips) + ' s')
    return '; '.join(w for w in why if w)


def _judged_run(tmp_path, name, emu_args, ok=_within_floors, attempts=3, rx_log=True, disturbed=_disturbed):
    """Run; run again (up to ``attempts``) only while a failed run was disturbed by the machine.

    ``disturbed(res)`` says how ('' if not); each result gets it as ``res['disturbed']``.
    """
    earlier = []
    for i in range(attempts):
        res = _run(tmp_path / f'{name}-{i + 1}', emu_args, rx_log)
        res['disturbed'] = disturbed(res)
        if (res['rc'] == 0 and ok(res['seg'])) or not res['disturbed'] or i == attempts - 1:
            return res, earlier
        earlier.append(res)


def _controller_faults(res) -> str:
    """The controller's fault lines of the run (its log is gone with the CI machine: the message keeps them)."""
    try:
        lines = (Path(res['out']) / 'logs' / 'controller.log').read_text(errors='replace').splitlines()
    except OSError:
        return ''
    return '\n'.join(line[:400] for line in lines if 'fault' in line)[-2000:]


def _explain(res, earlier=()) -> str:
    text = (f"segment {res['seg']}; longest freeze of the machine {res['freeze'] * 1e3:.0f} ms, "
            f"longest controller period {res['controller_period'] * 1e3:.0f} ms; "
            f"disturbed: {res.get('disturbed') or 'no'}; emulator {res['emu']}\n{res['stdout'][-1500:]}\n"
            f"controller faults:\n{_controller_faults(res) or '(none)'}")
    for k, e in enumerate(earlier):
        text = f"attempt {k + 1} failed (rc {e['rc']}, {e['seg']}); disturbed: {e['disturbed']}\n" + text
    return text


@pytest.fixture(scope='module')
def clean(tmp_path_factory):
    return _judged_run(tmp_path_factory.mktemp('e2e-bridge'), 'clean', [])


def test_hardware_path_reaches_the_setpoint_within_the_sim_floors(clean):
    res, first = clean
    assert res['rc'] == 0, _explain(res, first)
    seg = res['seg']
    assert seg is not None, _explain(res, first)
    assert seg['from'] == pytest.approx(0.0, abs=1e-9) and seg['to'] == pytest.approx(math.pi / 2)
    assert seg['settling_time_s'] is not None and seg['settling_time_s'] <= TS_MAX, _explain(res, first)
    assert seg['overshoot_pct'] <= PO_MAX + 1e-9, _explain(res, first)      # (rounding, as above)
    assert abs(seg['steady_state_error_rad']) <= ESS_MAX + 1e-12, _explain(res, first)


def test_hardware_path_loses_nothing_between_the_mcu_and_the_controller(clean):
    res, _ = clean
    t0 = res['msgs']['/fjm/reference'][0][0]
    t1 = t0 + DURATION
    sent = sum(1 for x in res['tx'] if t0 <= x['write_ns'] * 1e-9 < t1 and not x['lost'])
    got = sum(1 for t, _ in res['msgs']['/joint_states'] if t0 <= t < t1)
    # the MCU's rate (400 Hz) is what the machine lets the emulator keep; every frame of it arrives
    assert sent > 0.8 * 400 * DURATION, f'the emulator sent {sent} frames in {DURATION} s'
    assert got >= 0.97 * sent, f'{got} /joint_states recorded for {sent} STATE frames sent'
    assert res['emu']['rx_frames'] > 0.8 * 400 * DURATION   # and the controller's commands reached the MCU
    assert res['emu']['cmd_seq_gaps'] == 0


def _settles(seg) -> bool:
    return (seg is not None and seg['settling_time_s'] is not None and seg['settling_time_s'] <= TS_MAX
            and abs(seg['steady_state_error_rad']) <= ESS_MAX)


def test_at_1e3_byte_corruption_the_loop_settles_and_no_wrong_value_is_published(tmp_path):
    res, first = _judged_run(tmp_path, 'corrupt', ['--corrupt', '0.001', '--seed', '3'], ok=_settles)
    assert res['rc'] == 0, _explain(res, first)
    sent = {(LINK.angle(x['link']), MOTOR.angle(x['motor'])) for x in res['tx']}
    js = [m for _, m in res['msgs']['/joint_states']]
    wrong = [(m.position[0], m.position[1]) for m in js if (m.position[0], m.position[1]) not in sent]
    assert len(js) > 1000 and wrong == [], f'{len(wrong)} of {len(js)} published values were never sent'
    assert sum(x['corrupted'] for x in res['tx']) > 20, 'the corruption did not happen'
    assert _settles(res['seg']), _explain(res, first)
