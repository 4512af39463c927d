#!/usr/bin/env python3
"""Benchmark of the live stack: sim at 400 Hz + controller, separate processes and composed. Prints numbers.

Two layouts in one run, one after the other (``--rounds`` alternates them): ``separate``
(``sim`` and ``synergetic`` processes, as ``fjm-run``) and ``composed`` (``fjm-composed``: both
nodes in one process under one executor, ``fjm-run --composed``); ``composed-dds`` is the same
process with the intra-process hand-over off. Asserts nothing.

What it measures, over ``--duration`` s after a warm-up, with the link held at a constant
setpoint under d = 50 N*m (so the law works every tick):

* **timer period jitter** of the controller: ``|period - control_period|`` of every tick,
  p50 / p99 / max. ``period`` is the controller's own measured dt of the tick, which it
  reports in ``/fjm/controller_state`` (field ``period``).
* **latency** from the ``/joint_states`` header stamp to the receipt of ``/fjm/motor_voltage``
  where the plant gets it. Separate: by a probe in this (another) process, p50 / p99 / max, as
  the sim process receives it. Composed: by the sim node itself in the composed process
  (``fjm-composed --latency-log``); the probe's figure, one DDS hop further, is printed too.
  The controller echoes the stamp of the sample each tick used (``sample_stamp`` in
  ``/fjm/controller_state``, published right after the voltage of the same tick); each voltage
  message is paired with the next state message. Stamps and receipt times are both the system
  clock of this host.
* **CPU %** of each node process (utime + stime from ``/proc/<pid>/stat`` over the window;
  100 % = one core).
* the **platform floor**: the wake-up jitter of a bare Python loop sleeping to absolute
  2.5 ms deadlines, run at the same time, for comparison (a VM that stalls shows it here too).

DDS stays on loopback (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) in a private
``ROS_DOMAIN_ID`` (``--domain``, default 109). Every process started is stopped by its PID.

Usage: ``python scripts/bench_stack.py [--duration 10] [--layouts separate composed] [--rounds 1]
[--executor events|single] [--realtime-priority 50] [--no-phase-lock]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def percentiles(values, qs=(50, 99)):
    v = sorted(values)
    if not v:
        return [float('nan')] * (len(qs) + 1)
    return [v[min(len(v) - 1, int(round(q / 100 * (len(v) - 1))))] for q in qs] + [v[-1]]


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (s)."""
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


FLOOR = """
import json, sys, time
period, duration = 0.0025, float(sys.argv[1])
t = prev = time.monotonic(); end = t + duration; out = []
while t < end:
    t += period
    d = t - time.monotonic()
    if d > 0:
        time.sleep(d)
    now = time.monotonic()
    out.append(abs((now - prev) - period))
    prev = now
print(json.dumps(out))
"""


def floor_loop(duration: float):
    """A bare Python loop sleeping to absolute 2.5 ms deadlines in its own process: the
    platform's own wake-up jitter. Returns the Popen; its stdout is a JSON list (s)."""
    import subprocess
    return subprocess.Popen([sys.executable, '-c', FLOOR, str(duration)], stdout=subprocess.PIPE, text=True)


def shell_args(params: dict) -> str:
    """``--ros-args -p k:=v ...`` as one string, for fjm-composed's per-node arguments."""
    import shlex
    from nodeproc import node_command
    return shlex.join(node_command(['x'], params=params)[1:])


def measure(layout: str, a, files) -> dict:
    """One window of one layout: 'separate' (sim and controller processes) or 'composed' (one process)."""
    from nodeproc import Probe, Processes  # test support: process groups + probe node

    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Float64, Float64MultiArray
    from std_srvs.srv import SetBool
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    common = {'executor': a.executor, 'realtime_priority': a.realtime_priority}
    sim_params = {**common, 'disturbance.value': 50.0, 'rate': 400.0}
    extra = {} if a.phase_offset is None else {'phase_offset': a.phase_offset}
    ctl_params = {**common, 'phase_lock': not a.no_phase_lock, 'stale_timeout': 0.5, **extra}
    log_file = Path(a.logs) / f'latency-{layout}.json'
    log_file.unlink(missing_ok=True)
    with Processes(Path(a.logs) / layout) as procs:
        if layout == 'separate':
            nodes = [procs.start('sim', params=sim_params, params_files=files[:1]),
                     procs.start('synergetic', params=ctl_params, params_files=files)]
        else:
            args = [f'--plant-args={shell_args(sim_params)}', f'--controller-args={shell_args(ctl_params)}',
                    f'--latency-log={log_file}'] + (['--no-intra-process'] if layout == 'composed-dds' else [])
            nodes = [procs.start('fjm-composed', args=args, params_files=files, name=layout)]
        with Probe('fjm_bench') as probe:
            u_rec = probe.subscribe('/fjm/motor_voltage', Float64)
            cs_rec = probe.subscribe('/fjm/controller_state', Float64MultiArray)
            dg_rec = probe.subscribe('/diagnostics', DiagnosticArray)
            if not probe.wait_for(lambda: len(cs_rec) > 0 and probe.count_subscribers('/fjm/reference'), 60):
                raise RuntimeError(f'{layout}: the stack did not come up; logs in {a.logs}')
            pt = JointTrajectoryPoint(positions=[0.3])
            probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'], points=[pt]))
            time.sleep(a.warmup)
            c0 = {p.name: cpu_seconds(p.pid) for p in nodes}
            t0 = time.monotonic()
            floor_proc = floor_loop(a.duration)
            refaults = 0
            while time.monotonic() - t0 < a.duration:
                time.sleep(0.1)
                last = cs_rec.last()
                if last is not None and last.data[17] != 0.0:
                    # a latched fault (the loop refuses periods > 50 ms: a stalled machine); re-enable
                    refaults += 1
                    probe.call(SetBool, '/synergetic/enable', SetBool.Request(data=True))
            t1 = time.monotonic()
            c1 = {p.name: cpu_seconds(p.pid) for p in nodes}
            floor = json.loads(floor_proc.communicate(timeout=a.duration + 30)[0])
            us = u_rec.since(t0)
            css = cs_rec.since(t0)
            diag = {}
            for m in reversed(dg_rec.messages()):
                if m.status and m.status[0].name == 'synergetic':
                    diag = {kv.key: kv.value for kv in m.status[0].values}
                    break
    t0_wall = time.time() - (time.monotonic() - t0)
    us = [it for it in us if it[1] <= t1]
    css = [it for it in css if it[1] <= t1]
    fields = css[0][2].layout.dim[0].label.split(',')
    i_per, i_st, i_en = fields.index('period'), fields.index('sample_stamp'), fields.index('enabled')
    i_age = fields.index('sample_age')
    nominal = 0.0025
    jitter = [abs(m.data[i_per] - nominal) for _, _, m in css]
    # pair each voltage with the state message that followed it from the same tick
    lat, ages = [], []
    j = 0
    for t_wall, t_mono, _ in us:
        while j < len(css) and css[j][1] < t_mono:
            j += 1
        if j < len(css) and css[j][2].data[i_en] > 0.5:
            lat.append(t_wall - css[j][2].data[i_st])
            ages.append(css[j][2].data[i_age])
    res = {'layout': layout, 'window': t1 - t0, 'ticks': len(css), 'voltages': len(us), 'refaults': refaults,
           'jitter': jitter, 'probe_latency': lat, 'age': ages, 'diag': diag, 'floor': floor,
           'cpu': {n: 100 * (c1[n] - c0[n]) / (t1 - t0) for n in c0}}
    if log_file.is_file():   # the plant's own receipt of each voltage, in the composed process
        d = json.loads(log_file.read_text())
        t1_wall = t0_wall + (t1 - t0)
        res['plant_latency'] = [d['latency'][k] for k in range(len(d['t']))
                                if d['enabled'][k] > 0.5 and t0_wall <= d['t'][k] <= t1_wall]
    return res


def report(res: dict) -> None:
    ms = 1e3
    layout, el = res['layout'], res['window']
    print(f'[{layout}] {el:.1f} s window: controller ticks {res["ticks"]} ({res["ticks"] / el:.1f} Hz), '
          f'voltages received {res["voltages"]}, faults re-enabled {res["refaults"]}')
    p50, p99, mx = percentiles(res['jitter'])
    print(f'  timer period jitter |period - 2.5 ms|: p50 {p50 * ms:.3f} ms, p99 {p99 * ms:.3f} ms, '
          f'max {mx * ms:.3f} ms   (target p99 <= 0.25 ms)')
    if 'plant_latency' in res:
        p50, p99, mx = percentiles(res['plant_latency'])
        print(f'  latency /joint_states stamp -> voltage received by the sim (same process): p50 {p50 * ms:.3f} ms, '
              f'p99 {p99 * ms:.3f} ms, max {mx * ms:.3f} ms   (target p99 <= 1 ms; {len(res["plant_latency"])})')
    p50, p99, mx = percentiles(res['probe_latency'])
    where = 'as the sim receives it' if layout == 'separate' else 'one more DDS hop than the sim'
    print(f'  latency /joint_states stamp -> voltage received by a probe process ({where}): '
          f'p50 {p50 * ms:.3f} ms, p99 {p99 * ms:.3f} ms, max {mx * ms:.3f} ms   ({len(res["probe_latency"])} pairs)')
    p50, p99, mx = percentiles(res['age'])
    print(f'    sample\'s age at the tick (receipt -> tick): p50 {p50 * ms:.3f} ms, '
          f'p99 {p99 * ms:.3f} ms, max {mx * ms:.3f} ms')
    diag = res['diag']
    if diag:
        keys = ('rephases', 'late_ticks', 'held_ticks', 'predicted_ticks', 'stale_events', 'samples')
        print('  controller diagnostics: ' + ', '.join(f'{k} {diag[k]}' for k in keys if k in diag))
    print('  CPU: ' + ', '.join(f'{n} {c:.1f} %' for n, c in res['cpu'].items()))
    p50, p99, mx = percentiles(res['floor'])
    print(f'  platform floor, bare Python 2.5 ms sleep loop: p50 {p50 * ms:.3f} ms, p99 {p99 * ms:.3f} ms, '
          f'max {mx * ms:.3f} ms')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=10.0, help='measured window per layout, s (default 10)')
    ap.add_argument('--warmup', type=float, default=2.0, help='s before the window (default 2)')
    ap.add_argument('--layouts', nargs='+', default=['separate', 'composed'],
                    choices=('separate', 'composed', 'composed-dds'),
                    help='separate processes, composed (one process, intra-process hand-over), composed-dds '
                         '(one process, DDS between the nodes); default: separate composed')
    ap.add_argument('--rounds', type=int, default=1, help='alternate the layouts this many times')
    ap.add_argument('--executor', default='events', choices=('events', 'single'))
    ap.add_argument('--realtime-priority', type=int, default=50, help='SCHED_FIFO of the nodes, 0 = off')
    ap.add_argument('--no-phase-lock', action='store_true', help='controller timer free-running')
    ap.add_argument('--phase-offset', type=float, default=None, metavar='S',
                    help='controller phase_offset, s (default: the node\'s)')
    ap.add_argument('--domain', default=os.environ.get('FJM_BENCH_DOMAIN_ID', '109'))
    ap.add_argument('--logs', default='/tmp/fjm-bench-stack', help='node logs folder')
    a = ap.parse_args()

    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.pop('ROS_STATIC_PEERS', None)
    os.environ['ROS_DOMAIN_ID'] = str(a.domain)
    sys.path.insert(0, str(REPO / 'tests'))
    from nodeproc import CONFIG

    files = [CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml', CONFIG / 'pid.yaml']
    Path(a.logs).mkdir(parents=True, exist_ok=True)
    print(f'fjm bench_stack: sim 400 Hz + controller, layouts {" / ".join(a.layouts)}, executor {a.executor}, '
          f'realtime_priority {a.realtime_priority}, phase_lock {not a.no_phase_lock}')
    results = []
    for _ in range(a.rounds):
        for layout in a.layouts:
            res = measure(layout, a, files)
            report(res)
            results.append(res)
    if len(results) > 1:
        ms = 1e3
        print('\nside by side (p50 / p99, ms):')
        print('| layout | timer jitter | stamp -> voltage at the plant | stamp -> voltage at a probe process | '
              'floor p99 |')
        print('| --- | --- | --- | --- | --- |')
        for r in results:
            j = percentiles(r['jitter'])
            pl = percentiles(r.get('plant_latency') or (r['probe_latency'] if r['layout'] == 'separate' else []))
            pr = percentiles(r['probe_latency'])
            fl = percentiles(r['floor'])
            print(f'| {r["layout"]} | {j[0] * ms:.3f} / {j[1] * ms:.3f} | {pl[0] * ms:.3f} / {pl[1] * ms:.3f} | '
                  f'{pr[0] * ms:.3f} / {pr[1] * ms:.3f} | {fl[1] * ms:.3f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
