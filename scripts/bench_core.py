#!/usr/bin/env python3
"""Benchmark of the core: µs per control tick and the wall time of one ``fjm-experiment paper-step``.

A control tick is one ``ControlLoop.step`` (estimator + reference shaper + law),
timed with ``time.perf_counter`` around each call over the 4001 ticks of a
realistic run (the paper's case 1 with d = 50 N*m, plant and encoders in the
loop, see fjm_controller.experiment). The budget is 2500 µs per period; the
issue's target is 50 µs in CPython. Prints numbers, asserts nothing.

Usage: ``python scripts/bench_core.py [--repeat N] [--quick]``
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fjm_controller.experiment import run_experiment

CONFIGS = [
    # label, run_experiment keyword arguments
    ('synergetic, encoder, kalman (default)', dict(measurement='encoder', estimator='kalman')),
    ('synergetic, encoder, levant', dict(measurement='encoder', estimator='levant')),
    ('synergetic, encoder, difference', dict(measurement='encoder', estimator='difference')),
    ('synergetic, exact state', dict(measurement='exact')),
    ('synergetic tracking manifold, encoder, kalman', dict(measurement='encoder', manifold='tracking')),
    ('synergetic-nonadaptive, encoder, kalman', dict(measurement='encoder', controller='synergetic-nonadaptive')),
    ('pid, encoder, kalman', dict(measurement='encoder', controller='pid')),
]


def tick_stats(repeat: int, configs) -> None:
    print(f'ControlLoop.step over paper-step (10 s, 4001 ticks) x {repeat}, µs per tick:')
    print(f'  {"configuration":48s} {"mean":>7s} {"p50":>7s} {"p99":>7s} {"max":>8s}   run wall (s)')
    for label, kw in configs:
        ticks, walls = [], []
        for _ in range(repeat):
            t0 = time.perf_counter()
            res = run_experiment('paper-step', profile_ticks=True, **kw)
            walls.append(time.perf_counter() - t0)
            ticks.append(res.tick_seconds[1:])    # the first tick pays one-off costs
        us = np.concatenate(ticks) * 1e6
        print(f'  {label:48s} {us.mean():7.1f} {np.percentile(us, 50):7.1f} {np.percentile(us, 99):7.1f} '
              f'{us.max():8.1f}   {min(walls):.2f}')


def plan_tick_stats(repeat: int) -> None:
    """µs of the tick that plans a merge for a new setpoint from rest, per shaper mode.

    To 1.57 rad (the paper's step, far from the limits) and to 10 rad (clamped to the soft
    limit, 5.9 rad: the merge is lengthened for the stop bounds, fjm_controller.shaper.StopBounds).
    """
    import dataclasses

    from fjm_controller.loop import ControlLoop
    from fjm_controller.trajectories import ReferenceSample
    from fjm_description.config import PlantConfig, SynergeticConfig
    from fjm_description.limits import load_limits

    print(f'the tick that plans a merge from rest at 0.5 rad x {20 * repeat}, µs:')
    limits, plant = load_limits(), PlantConfig()
    for mode in ('fixed', 'min-time'):
        base = SynergeticConfig()
        gains = dataclasses.replace(base, shaper=dataclasses.replace(base.shaper, mode=mode))
        for target in (1.57, 10.0):
            us = []
            for _ in range(20 * repeat):
                loop = ControlLoop(plant, gains, limits=limits)
                loop.reset(0.5, 0.5)
                loop.step(0.5, 0.5, ReferenceSample(0.5), gains.control_period)
                t0 = time.perf_counter()
                loop.step(0.5, 0.5, ReferenceSample(target), gains.control_period)
                us.append((time.perf_counter() - t0) * 1e6)
            print(f'  {mode:8s} to {target:5.2f} rad: p50 {np.percentile(us, 50):7.0f}  max {max(us):7.0f}   '
                  f'(merge {loop.shaper.last_plan.duration:.3f} s)')


def cli_wall(repeat: int) -> None:
    exe = Path(sys.executable).with_name('fjm-experiment')
    cmd = [str(exe)] if exe.exists() else [shutil.which('fjm-experiment') or 'fjm-experiment']
    out = Path(tempfile.mkdtemp(prefix='fjm-bench-'))
    try:
        for extra, label in (([], 'with figures'), (['--no-plots'], 'without figures')):
            walls = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                subprocess.run(cmd + ['paper-step', '--out', str(out)] + extra, check=True,
                               stdout=subprocess.DEVNULL, env=dict(os.environ, MPLBACKEND='Agg'))
                walls.append(time.perf_counter() - t0)
            print(f'fjm-experiment paper-step ({label}): wall {min(walls):.2f} s best, '
                  f'{np.mean(walls):.2f} s mean of {repeat} (process start, 10 s simulated, files)')
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--repeat', type=int, default=3, help='runs per configuration (default 3)')
    p.add_argument('--quick', action='store_true', help='default configuration only, one run each')
    args = p.parse_args()
    repeat = 1 if args.quick else max(1, args.repeat)
    print(f'python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs')
    tick_stats(repeat, CONFIGS[:1] if args.quick else CONFIGS)
    plan_tick_stats(repeat)
    cli_wall(repeat)
    return 0


if __name__ == '__main__':
    sys.exit(main())
