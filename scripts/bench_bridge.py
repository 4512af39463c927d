#!/usr/bin/env python3
"""Benchmarks of the serial bridge against the device emulator (prints numbers, asserts nothing).

1. latency: from the moment the emulator's write() of a STATE frame returned (its last
   byte is in the pty) to
     a. the bridge's header stamp (taken when its read() returned),
     b. the end of the bridge's publish() (a. + the bridge's own rx->publish time, from
        its /diagnostics ``rx_to_publish_p99_us``),
     c. the receipt of /joint_states by a subscriber in another process (b. + DDS);
   p50 / p99 / max over ``--seconds`` s at 400 Hz. Frames are matched by their counts
   (``--plant pattern``: link counts = tick index).
2. rate: the highest STATE rate the link sustains at the default baud (921600, frames
   paced at the UART byte rate by the emulator): every frame sent is published, no
   sequence gap. Swept over ``--rates``.
3. corruption: 1e-3 and 1e-2 of the bytes corrupted (both directions) for ``--seconds``;
   every published angle is checked against the frames the MCU sent: wrong values count.

Run:  .venv/bin/python scripts/bench_bridge.py    (ROS_DOMAIN_ID 125 and loopback DDS unless set)
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault('ROS_DOMAIN_ID', '125')
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / 'tests'))

import numpy as np  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nodeproc import CONFIG, Probe, Processes  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from fjm_bridge import protocol  # noqa: E402
from fjm_bridge.testing import EmulatorProcess, FreezeMonitor  # noqa: E402
from fjm_description.config import load_plant_config  # noqa: E402
from fjm_sim.encoder import Encoder  # noqa: E402

PLANT = load_plant_config()
LINK = Encoder.from_config(PLANT.link_encoder)
MOTOR = Encoder.from_config(PLANT.motor_encoder)


class Session:
    """Emulator + bridge + an in-process subscriber; everything stopped on exit."""

    def __init__(self, workdir: Path, emu_args, bridge_params=None, name='emu'):
        self.emu = EmulatorProcess(workdir, emu_args, name=name)
        self.procs = Processes(workdir / f'{name}-logs')
        self.bridge_params = bridge_params or {}
        self.probe = None

    def __enter__(self):
        self.emu.start()
        self.bridge = self.procs.start('serial_bridge', params={'port': self.emu.link, **self.bridge_params},
                                       params_files=[CONFIG / 'plant.yaml'])
        self.probe = Probe('bench_probe')
        self.js = self.probe.subscribe('/joint_states', JointState, QoSProfile(depth=10000))
        self.diag = self.probe.subscribe('/diagnostics', DiagnosticArray)
        if not self.probe.wait_for(lambda: len(self.js) > 20, 30):
            raise RuntimeError('no /joint_states from the bridge:\n' + self.bridge.log()[-2000:])
        return self

    def __exit__(self, *exc):
        if self.probe is not None:
            self.probe.close()
        self.procs.stop_all()
        self.emu.stop()

    def bridge_values(self) -> dict:
        for _, _, msg in reversed(self.diag.snapshot()):
            for st in msg.status:
                if st.name == 'serial_bridge':
                    return {kv.key: kv.value for kv in st.values}
        return {}

    def wait_diag(self, timeout=2.5):
        n = len(self.diag)
        self.probe.wait_for(lambda: len(self.diag) > n, timeout)


def pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float('nan')


def bench_latency(workdir: Path, seconds: float) -> dict:
    log = workdir / 'bridge-latency.log'
    with Session(workdir, ['--plant', 'pattern', '--rate', '400'], {'latency_log': str(log)}, name='lat') as s:
        time.sleep(0.5)
        # a 2 kHz SCHED_FIFO 90 loop: every gap > 2 ms is a freeze of this machine (the VM), not of the bridge
        with FreezeMonitor(0.002) as monitor:
            t0 = time.monotonic()
            time.sleep(seconds)
            items = s.js.since(t0)
        stalls = [(int(a * 1e9), int(b * 1e9)) for a, b in monitor.freezes]
        s.emu.flush_logs()
        tx = {x['link']: x for x in s.emu.tx_states() if x['boot'] == 1}
        s.procs.stop_all()          # the bridge closes its latency log
    per_frame = {}
    for line in log.read_text().splitlines():
        c, r, d = map(int, line.split())
        per_frame[c] = (r, d)
    read_lat, pub_lat, recv_lat, frozen = [], [], [], []
    for t_wall, _, msg in items:
        counts = round((msg.position[0] - LINK.offset) / (LINK.direction * LINK.resolution))
        x, rd = tx.get(counts), per_frame.get(counts)
        if x is None or rd is None:
            continue
        w = x['write_ns']
        frozen.append(any(a < rd[1] and b > w for a, b in stalls))
        read_lat.append((rd[0] - w) * 1e-6)
        pub_lat.append((rd[1] - w) * 1e-6)
        recv_lat.append(t_wall * 1e3 - w * 1e-6)
    a, b, c, f = (np.array(v) for v in (read_lat, pub_lat, recv_lat, frozen))

    def stats(v, keep):
        v = v[keep]
        return [pct(v, 50), pct(v, 99), float(v.max()) if len(v) else float('nan')]

    everything = np.ones(len(a), dtype=bool)
    res = {'frames': len(a), 'frozen': int(f.sum()), 'stalls': len(stalls),
           'stall_ms': sum(b_ - a_ for a_, b_ in stalls) * 1e-6, 'seconds': seconds}
    for name, keep in (('all', everything), ('clean', ~f)):
        res[name] = {'read': stats(a, keep), 'publish': stats(b, keep), 'internal': stats(b - a, keep),
                     'receipt': stats(c, keep)}
    return res


def bench_rate(workdir: Path, rate: float, seconds: float) -> dict:
    """Compare the frames the MCU wrote in a window (its tx log) with those the bridge published.

    The bridge's latency log lists what it published; a subscriber in another process
    counts what arrived.
    """
    log = workdir / f'rate{int(rate)}-published.log'
    with Session(workdir, ['--plant', 'pattern', '--rate', f'{rate:g}'], {'latency_log': str(log)},
                 name=f'rate{int(rate)}') as s:
        time.sleep(0.5)
        s.wait_diag()
        v0 = s.bridge_values()
        ta = time.time()
        time.sleep(seconds)
        tb = time.time()
        time.sleep(0.3)
        s.wait_diag()
        v1 = s.bridge_values()
        got = {round((m.position[0] - LINK.offset) / (LINK.direction * LINK.resolution))
               for _, _, m in s.js.snapshot()}
        s.emu.flush_logs()
        tx = [x for x in s.emu.tx_states() if ta <= x['write_ns'] * 1e-9 < tb]
        e = s.emu.stats()
        s.procs.stop_all()      # the bridge closes its log
    published = {int(line.split()[0]) for line in log.read_text().splitlines() if line.strip()}

    def d(key):
        return int(v1[key]) - int(v0[key])

    sent = {x['link'] for x in tx}
    return {'rate_hz': rate, 'sent': len(sent), 'achieved_hz': len(sent) / (tb - ta),
            'unpublished': len(sent - published), 'not_received': len(sent - got),
            'late': d('late_frames'), 'seq_gaps': d('seq_gaps'), 'crc_errors': d('crc_errors') + d('framing_errors'),
            'mcu_tx_dropped': e['tx_dropped'], 'pty_lost': sum(x['lost'] for x in tx),
            'line_load_pct': 100.0 * rate * protocol.FRAME_LENGTH[protocol.STATE] * 10 / protocol.DEFAULT_BAUD}


def bench_corruption(workdir: Path, p: float, seconds: float) -> dict:
    with Session(workdir, ['--rate', '400', '--corrupt', f'{p:g}', '--friction-viscous', '20'],
                 name=f'corrupt{p:g}') as s:
        # the plant moves: a voltage that changes sign every 0.5 s
        pub = s.probe.publisher('/fjm/motor_voltage', __import__('std_msgs.msg', fromlist=['Float64']).Float64)
        from std_msgs.msg import Float64
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            pub.publish(Float64(data=3.0 if int((time.monotonic() - t0) * 2) % 2 == 0 else -3.0))
            time.sleep(0.0025)
        time.sleep(0.2)
        items = s.js.since(t0)
        s.wait_diag()
        v = s.bridge_values()
        s.emu.flush_logs()
        sent = {(LINK.angle(x['link']), MOTOR.angle(x['motor'])) for x in s.emu.tx_states()}
        corrupted = sum(x['corrupted'] for x in s.emu.tx_states())
        mcu = s.emu.stats()
    pos = [(m.position[0], m.position[1]) for _, _, m in items]
    wrong = sum(1 for q in pos if q not in sent)
    return {'p': p, 'published': len(pos), 'wrong': wrong, 'frames_corrupted_by_emulator': corrupted,
            'crc_errors': int(v['crc_errors']), 'framing_errors': int(v['framing_errors']),
            'length_errors': int(v['length_errors']), 'seq_gaps': int(v['seq_gaps']),
            'mcu_rx_errors': mcu['rx_errors']}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--seconds', type=float, default=5.0)
    ap.add_argument('--rates', type=float, nargs='+', default=[400, 1000, 2000, 3000, 3600])
    ap.add_argument('--skip', nargs='*', default=[], choices=('latency', 'rate', 'corruption'))
    args = ap.parse_args(argv)
    workdir = Path(tempfile.mkdtemp(prefix='fjm-bench-bridge-'))
    print(f'bench_bridge: ROS_DOMAIN_ID={os.environ["ROS_DOMAIN_ID"]}, work dir {workdir}')
    if 'latency' not in args.skip:
        r = bench_latency(workdir, args.seconds)
        print(f"latency at 400 Hz, ms (p50 / p99 / max); the machine froze {r['stalls']} times for "
              f"{r['stall_ms']:.0f} ms in {r['seconds']:g} s (a 2 kHz SCHED_FIFO 90 probe); "
              f"{r['frozen']} of {r['frames']} frames were in flight during a freeze")
        for part, title in (('clean', 'frames not hit by a machine freeze'), ('all', 'all frames')):
            print(f'  {title}:')
            for key, what in (('read', 'last byte written -> bridge read() returned (kernel tty + wake-up)'),
                              ('internal', 'bridge read() returned -> publish() returned'),
                              ('publish', 'last byte written -> publish() returned   (target p99 <= 0.5)'),
                              ('receipt', 'last byte written -> subscriber receipt (+ DDS, other process)')):
                p50, p99, mx = r[part][key]
                print(f'    {what}: {p50:.3f} / {p99:.3f} / {mx:.3f}')
    if 'rate' not in args.skip:
        print(f'state-frame rate at {protocol.DEFAULT_BAUD} baud, {protocol.FRAME_LENGTH[protocol.STATE]} bytes per '
              f'frame (line limit {protocol.DEFAULT_BAUD / 10 / protocol.FRAME_LENGTH[protocol.STATE]:.0f} Hz), '
              f'{args.seconds:g} s each:')
        best = 0
        for rate in args.rates:
            r = bench_rate(workdir, rate, args.seconds)
            # sustained: nothing lost or damaged on the link, and the bridge published every frame the MCU
            # wrote in the window but those it dropped as stale after a freeze of the machine
            link_ok = r['seq_gaps'] == 0 and r['mcu_tx_dropped'] == 0 and r['pty_lost'] == 0 and r['crc_errors'] == 0
            clean = link_ok and r['unpublished'] == 0
            ok = link_ok and r['unpublished'] <= r['late']
            best = rate if ok else best
            print(f"  {rate:6.0f} Hz: line {r['line_load_pct']:5.1f} %, MCU wrote {r['sent']} "
                  f"({r['achieved_hz']:.0f}/s), not published {r['unpublished']} (stale after a freeze "
                  f"{r['late']}), not received by the subscriber {r['not_received']}, seq gaps {r['seq_gaps']}, "
                  f"crc {r['crc_errors']}, MCU tx dropped {r['mcu_tx_dropped']} -> "
                  f"{'sustained' if clean else 'sustained but for freezes' if ok else 'NOT sustained'}")
        print(f'  max sustained state-frame rate: {best:g} Hz')
    if 'corruption' not in args.skip:
        for p in (1e-3, 1e-2):
            r = bench_corruption(workdir, p, args.seconds)
            print(f"corruption {p:g} of bytes, {args.seconds:g} s: published {r['published']}, WRONG {r['wrong']}; "
                  f"frames hit {r['frames_corrupted_by_emulator']}, crc {r['crc_errors']}, framing "
                  f"{r['framing_errors']}, length {r['length_errors']}, seq gaps {r['seq_gaps']}, "
                  f"MCU rx errors {r['mcu_rx_errors']}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
