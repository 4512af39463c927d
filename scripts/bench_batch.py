#!/usr/bin/env python3
"""Benchmark of the batch engine: wall time of 1000 trials of case 1 (10 s each, 4000 ticks).

Runs :func:`fjm_controller.batch.simulate` (the live tick's code on arrays over trials) in this
process, and :func:`fjm_controller.batch.run_distributed` on a dask LocalCluster of 2 worker
processes (2 chunks of 500). Two kinds of trials: nominal (the model the controller believes,
d = 50 N*m) and the Monte Carlo draws of :mod:`fjm_controller.montecarlo` (model errors,
friction, backlash, offsets, varying d, jitter, delay). Prints numbers, asserts nothing; the
machine's load average is printed with them, since other jobs share its 2 cores.

Usage: ``python scripts/bench_batch.py [--trials N] [--substeps S ...] [--no-dask] [--quick]``
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from fjm_controller import montecarlo
from fjm_controller.batch import Trials, run_distributed, simulate


def _load() -> str:
    try:
        return ', '.join(f'{v:.1f}' for v in os.getloadavg())
    except OSError:
        return 'n/a'


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--trials', type=int, default=1000)
    p.add_argument('--substeps', type=int, nargs='+', default=[montecarlo.MC_SUBSTEPS, 10],
                   help='RK4 sub-steps of the plant per period (default: 2 (Monte Carlo) and 10 (fjm-experiment))')
    p.add_argument('--controller', default='synergetic')
    p.add_argument('--no-dask', action='store_true', help='skip the LocalCluster runs')
    p.add_argument('--quick', action='store_true', help='Monte Carlo trials, 2 sub-steps, in-process only')
    args = p.parse_args()
    n, sim_s = args.trials, 10.0
    print(f'python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs, load {_load()}')
    kinds = [('Monte Carlo draws', montecarlo.draw_trials(n, seed=0))]
    if not args.quick:
        kinds.insert(0, ('nominal', Trials(n=n)))
    substeps = [montecarlo.MC_SUBSTEPS] if args.quick else args.substeps
    print(f'{n} trials of paper-step ({sim_s:g} s, 4000 ticks each), controller {args.controller}:')
    for label, trials in kinds:
        for ss in substeps:
            t0 = time.perf_counter()
            simulate(args.controller, trials, substeps=ss)
            wall = time.perf_counter() - t0
            print(f'  {label:18s} substeps {ss:2d}  in-process      {wall:6.2f} s wall  '
                  f'{n * sim_s / wall:7.0f} x real time   (load {_load()})')
            if args.no_dask or args.quick:
                continue
            t0 = time.perf_counter()
            run_distributed(args.controller, trials, chunk_size=(n + 1) // 2, workers=2, substeps=ss)
            wall = time.perf_counter() - t0
            print(f'  {label:18s} substeps {ss:2d}  dask 2 workers  {wall:6.2f} s wall  '
                  f'{n * sim_s / wall:7.0f} x real time   (cluster start included; load {_load()})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
