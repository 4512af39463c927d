#!/usr/bin/env python3
"""Tune the baseline PID (fjm_controller.pid) on the steps of case 1 with encoder measurement.

Case 1 compressed to 6 s (0 -> pi/2 at 0 s, -> -pi/2 at 3 s, d = 50 N*m). Nelder-Mead on
(kp, kd, kl, ki) minimising the integral of the squared link error, weighted x20 after the
first second of each step. Prints the best gains; copy them into
fjm_description/config/pid.yaml (the shipped ones came from the second start). A few minutes.
"""

import math

import scipy.optimize

from fjm_controller.experiment import run_experiment


SCENARIO = {'name': 'pid-tuning', 'duration': 6.0, 'disturbance': 50.0,
            'trajectory': {'kind': 'steps', 'steps': [[0, math.pi / 2], [3, -math.pi / 2]]}}


def cost(theta):
    kp, kd, kl, ki = theta
    if min(kp, kd, ki) < 0:
        return 1e6
    res = run_experiment(SCENARIO, controller='pid', plots=False,
                         parameters={'pid.kp': kp, 'pid.kd': kd, 'pid.kl': kl, 'pid.ki': ki})
    d = res.data
    if not all(math.isfinite(v) and abs(v) < 20 for v in d['x1']):
        return 1e6
    e = d['x_sp'] - d['x1']
    w = 1.0 + 20.0 * (((d['t'] % 3.0) > 1.0))
    return float((w * e * e).sum() * 0.0025)


def main():
    best = None
    for x0 in [(20, 2, 2, 10), (15, 1.5, 1.5, 5), (30, 2, 4, 10)]:
        r = scipy.optimize.minimize(cost, x0, method='Nelder-Mead',
                                    options=dict(maxiter=120, xatol=0.05, fatol=1e-4))
        print('start', x0, '->', [round(v, 2) for v in r.x], 'cost', round(r.fun, 4), flush=True)
        if best is None or r.fun < best.fun:
            best = r
    print('best kp, kd, kl, ki =', [round(v, 2) for v in best.x])


if __name__ == '__main__':
    main()
