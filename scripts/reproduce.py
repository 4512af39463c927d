#!/usr/bin/env python3
"""Print the numbers of docs/paper-departures.md and docs/estimator.md (markdown tables).

Table 1 of the paper beside this project with exact states and with encoder
measurement, the cosine case, and the estimator comparison. Everything runs
through fjm_controller.experiment.run_experiment (about a minute).
"""

import math

from fjm_controller.experiment import run_experiment

PAPER = [(0.495, 0.0, 0.0), (0.509, 0.8, 0.0)]


def fmt(v, scale=1.0, digits=3):
    return '—' if v is None else f'{v * scale:.{digits}f}'


def table1():
    print('| run | Ts 0–5 s (s) | P.O. (%) | e_ss (mrad) | Ts 5–10 s (s) | P.O. (%) | e_ss (mrad) '
          '| u RMS at rest (V) | TV of u (V) | max abs u (V) |')
    print('|---|---|---|---|---|---|---|---|---|---|')
    (a, b, c), (d, e, f) = PAPER
    print(f'| paper (simulation) | {a} | {b} | {c} | {d} | {e} | {f} | — | — | — |')
    for label, opts in [('fjm, exact states', dict(measurement='exact')),
                        ('fjm, encoders + Kalman observer', dict(measurement='encoder')),
                        ('fjm, encoders, tracking manifold', dict(measurement='encoder', manifold='tracking')),
                        ('PID baseline, encoders', dict(measurement='encoder', controller='pid'))]:
        m = run_experiment('paper-step', plots=False, **opts).metrics
        s0, s1 = m['segments']
        print(f"| {label} | {fmt(s0['settling_time_s'])} | {fmt(s0['overshoot_pct'], digits=2)} "
              f"| {fmt(s0['steady_state_error_rad'], 1e3, 2)} | {fmt(s1['settling_time_s'])} "
              f"| {fmt(s1['overshoot_pct'], digits=2)} | {fmt(s1['steady_state_error_rad'], 1e3, 2)} "
              f"| {fmt(s0['u_rms_V'])} / {fmt(s1['u_rms_V'])} | {fmt(m['u_total_variation_V'], digits=0)} "
              f"| {fmt(m['max_abs_u_V'], digits=2)} |")


def cosine():
    print('\n| case 2, cos t | converged (abs e < 0.02 rad) after (s) | steady-state max abs e (mrad) |')
    print('|---|---|---|')
    print('| paper | 0.52 | — |')
    for label, opts in [('fjm, printed manifold, exact', dict(measurement='exact')),
                        ('fjm, printed manifold, encoders', dict(measurement='encoder')),
                        ('fjm, tracking manifold, encoders', dict(measurement='encoder', manifold='tracking')),
                        ('fjm, printed manifold, exact, no shaper', dict(measurement='exact', shaper=False))]:
        m = run_experiment('paper-cosine', plots=False, **opts).metrics
        print(f"| {label} | {fmt(m['tracking_converged_after_s'])} "
              f"| {fmt(m['tracking_max_abs_error_rad'], 1e3, 2)} |")


def estimators():
    print('\n| estimator (case 1, encoders) | Ts (s) | P.O. (%) | e_ss (mrad) | u RMS at rest (V) '
          '| TV of u (V) |')
    print('|---|---|---|---|---|---|')
    for est in ('kalman', 'levant', 'difference'):
        m = run_experiment('paper-step', plots=False, measurement='encoder', estimator=est).metrics
        segs = m['segments']
        print(f"| {est} | " + ' / '.join(fmt(s['settling_time_s']) for s in segs)
              + ' | ' + ' / '.join(fmt(s['overshoot_pct'], digits=2) for s in segs)
              + ' | ' + ' / '.join(fmt(s['steady_state_error_rad'], 1e3, 2) for s in segs)
              + ' | ' + ' / '.join(fmt(s['u_rms_V']) for s in segs)
              + f" | {fmt(m['u_total_variation_V'], digits=0)} |")


if __name__ == '__main__':
    table1()
    cosine()
    estimators()
    print(f'\n(one link count = {2 * math.pi / 4000 * 1e3:.2f} mrad)')
