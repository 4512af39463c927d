#!/usr/bin/env python3
"""Benchmark of the live stack: sim at 400 Hz + controller. Prints numbers; asserts nothing.

What it measures, over ``--duration`` s after a warm-up, with the link held at a constant
setpoint under d = 50 N*m (so the law works every tick):

* **timer period jitter** of the controller: ``|period - control_period|`` of every tick,
  p50 / p99 / max. ``period`` is the controller's own measured dt of the tick, which it
  reports in ``/fjm/controller_state`` (field ``period``).
* **latency** from the ``/joint_states`` header stamp to the receipt of ``/fjm/motor_voltage``
  by an in-process probe, p50 / p99 / max. The controller echoes the stamp of the sample each
  tick used (``sample_stamp`` in ``/fjm/controller_state``, published right after the voltage
  of the same tick); each voltage message is paired with the next state message. Stamps and
  receipt times are both the system clock of this host.
* **CPU %** of each node process (utime + stime from ``/proc/<pid>/stat`` over the window;
  100 % = one core).
* the **platform floor**: the wake-up jitter of a bare Python loop sleeping to absolute
  2.5 ms deadlines, run at the same time, for comparison (a VM that stalls shows it here too).

DDS stays on loopback (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) in a private
``ROS_DOMAIN_ID`` (``--domain``, default 109). Every process started is stopped by its PID.

Usage: ``python scripts/bench_stack.py [--duration 10] [--executor events|single]
[--realtime-priority 50] [--no-phase-lock]``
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=10.0, help='measured window, s (default 10)')
    ap.add_argument('--warmup', type=float, default=2.0, help='s before the window (default 2)')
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
    from nodeproc import CONFIG, Probe, Processes  # test support: process groups + probe node

    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Float64, Float64MultiArray
    from std_srvs.srv import SetBool
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    common = {'executor': a.executor, 'realtime_priority': a.realtime_priority}
    files = [CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml', CONFIG / 'pid.yaml']
    with Processes(a.logs) as procs:
        sim = procs.start('sim', params={**common, 'disturbance.value': 50.0, 'rate': 400.0},
                          params_files=files[:1])
        extra = {} if a.phase_offset is None else {'phase_offset': a.phase_offset}
        ctl = procs.start('synergetic', params={**common, 'phase_lock': not a.no_phase_lock,
                                                'stale_timeout': 0.5, **extra}, params_files=files)
        with Probe('fjm_bench') as probe:
            u_rec = probe.subscribe('/fjm/motor_voltage', Float64)
            cs_rec = probe.subscribe('/fjm/controller_state', Float64MultiArray)
            dg_rec = probe.subscribe('/diagnostics', DiagnosticArray)
            if not probe.wait_for(lambda: len(cs_rec) > 0 and probe.count_subscribers('/fjm/reference'), 30):
                print('the stack did not come up; logs in', a.logs)
                return 1
            pt = JointTrajectoryPoint(positions=[0.3])
            probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'], points=[pt]))
            time.sleep(a.warmup)
            c0 = {p.name: cpu_seconds(p.pid) for p in (sim, ctl)}
            pc0 = time.process_time()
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
            c1 = {p.name: cpu_seconds(p.pid) for p in (sim, ctl)}
            pc1 = time.process_time()
            floor = json.loads(floor_proc.communicate(timeout=a.duration + 30)[0])
            us = u_rec.since(t0)
            css = cs_rec.since(t0)
            diag = {}
            for m in reversed(dg_rec.messages()):
                if m.status and m.status[0].name == 'synergetic':
                    diag = {kv.key: kv.value for kv in m.status[0].values}
                    break

    us = [it for it in us if it[1] <= t1]
    css = [it for it in css if it[1] <= t1]
    fields = css[0][2].layout.dim[0].label.split(',')
    i_per, i_st, i_en = fields.index('period'), fields.index('sample_stamp'), fields.index('enabled')
    i_age = fields.index('sample_age')
    nominal = 0.0025
    jitter = [abs(m.data[i_per] - nominal) for _, _, m in css]
    # pair each voltage with the state message that followed it from the same tick
    lat = []
    ages = []
    j = 0
    for t_wall, t_mono, _ in us:
        while j < len(css) and css[j][1] < t_mono:
            j += 1
        if j < len(css) and css[j][2].data[i_en] > 0.5:
            lat.append(t_wall - css[j][2].data[i_st])
            ages.append(css[j][2].data[i_age])
    el = t1 - t0
    ms = 1e3
    print(f'fjm bench_stack: sim 400 Hz + controller, {el:.1f} s window, executor {a.executor}, '
          f'realtime_priority {a.realtime_priority}, phase_lock {not a.no_phase_lock}')
    print(f'  controller ticks: {len(css)} ({len(css) / el:.1f} Hz), voltages received {len(us)}, '
          f'enabled ticks {sum(1 for _, _, m in css if m.data[i_en] > 0.5)}, faults re-enabled {refaults}')
    p50, p99, mx = percentiles(jitter)
    print(f'  timer period jitter |period - 2.5 ms|: p50 {p50 * ms:.3f} ms, p99 {p99 * ms:.3f} ms, '
          f'max {mx * ms:.3f} ms   (target p99 <= 0.25 ms)')
    p50, p99, mx = percentiles(lat)
    print(f'  latency /joint_states stamp -> /fjm/motor_voltage receipt: p50 {p50 * ms:.3f} ms, '
          f'p99 {p99 * ms:.3f} ms, max {mx * ms:.3f} ms   (target p99 <= 1 ms; {len(lat)} pairs)')
    p50, p99, mx = percentiles(ages)
    print(f'    of which the sample\'s age at the tick (receipt -> tick): p50 {p50 * ms:.3f} ms, '
          f'p99 {p99 * ms:.3f} ms, max {mx * ms:.3f} ms')
    rest = [a_ - b_ for a_, b_ in zip(lat, ages)]
    p50, p99, mx = percentiles(rest)
    print(f'    and stamp -> controller receipt + tick + delivery to the probe: p50 {p50 * ms:.3f} ms, '
          f'p99 {p99 * ms:.3f} ms, max {mx * ms:.3f} ms')
    if diag:
        keys = ('rephases', 'late_ticks', 'held_ticks', 'predicted_ticks', 'stale_events', 'samples')
        print('  controller diagnostics: ' + ', '.join(f'{k} {diag[k]}' for k in keys if k in diag))
    for name in c0:
        print(f'  CPU {name}: {100 * (c1[name] - c0[name]) / el:.1f} %')
    print(f'  CPU probe (this process, receiving 800 msg/s): {100 * (pc1 - pc0) / el:.1f} %')
    p50, p99, mx = percentiles(floor)
    print(f'  platform floor, bare Python 2.5 ms sleep loop: p50 {p50 * ms:.3f} ms, p99 {p99 * ms:.3f} ms, '
          f'max {mx * ms:.3f} ms')
    late = sum(1 for v in floor if v > 0.00025)
    print(f'  platform floor: {100 * late / max(1, len(floor)):.1f} % of wake-ups off by > 0.25 ms')
    return 0


if __name__ == '__main__':
    sys.exit(main())
