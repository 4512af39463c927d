"""Metrics against analytic responses: second- and first-order steps, exponentials, sines."""

import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from fjm_controller.metrics import (SegmentMetrics, evaluate, segment_metrics, step_segments, table1_markdown,
                                    tracking_converged_after)

DT = 1e-3
SEGMENT_KEYS = ['t_start', 't_end', 'from', 'to', 'settling_time_s', 'overshoot_pct',
                'steady_state_error_rad', 'iae', 'ise', 'u_rms_V', 'u_total_variation_V']


def second_order(t, zeta, wn):
    """Unit step response of wn^2/(s^2 + 2 zeta wn s + wn^2), 0 < zeta < 1."""
    wd = wn * math.sqrt(1 - zeta ** 2)
    return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2) * np.sin(wd * t))


def last_band_crossing(f, tol, t_max):
    """Last t with |f(t)| = tol, found on a fine grid then refined by brentq (independent of the metrics)."""
    grid = np.linspace(0.0, t_max, 200001)
    out = np.flatnonzero(np.abs(f(grid)) > tol)
    k = out[-1]
    g = lambda s: abs(f(s)) - tol  # noqa: E731
    return brentq(g, grid[k], grid[k + 1], xtol=1e-12)


@pytest.mark.parametrize('zeta', [0.2, 0.45, 0.7])
@pytest.mark.parametrize('frm, to', [(0.0, math.pi / 2), (math.pi / 2, -math.pi / 2)])
def test_second_order_step(zeta, frm, to):
    wn, t0, t1 = 12.0, 1.0, 6.0
    t = np.arange(0.0, 7.0 + DT / 2, DT)
    x1 = np.where(t < t0, frm, frm + (to - frm) * second_order(np.maximum(t - t0, 0.0), zeta, wn))
    u = np.zeros_like(t)
    m = segment_metrics(t, x1, u, t0, t1, frm, to)
    po = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta ** 2))
    np.testing.assert_allclose(m.overshoot_pct, po, rtol=2e-4)
    ts = last_band_crossing(lambda s: 1 - second_order(s, zeta, wn), 0.02, 5.0)
    # the settling time lies within the envelope bound -ln(0.02 sqrt(1-zeta^2))/(zeta wn)
    assert ts <= -math.log(0.02 * math.sqrt(1 - zeta ** 2)) / (zeta * wn)
    np.testing.assert_allclose(m.settling_time_s, ts, atol=2e-5)
    # at rest (the last second, 4-5 s after the step) |e| is below the envelope
    envelope = abs(to - frm) * math.exp(-zeta * wn * (t1 - t0 - 1.0)) / math.sqrt(1 - zeta ** 2)
    assert abs(m.steady_state_error_rad) <= envelope


@pytest.mark.parametrize('tau', [0.05, 0.1, 0.3])
@pytest.mark.parametrize('frm, to', [(0.0, 1.0), (1.5, -0.5)])
def test_first_order_step(tau, frm, to):
    T = 3.0
    t = np.arange(0.0, T + DT / 2, DT)
    delta = to - frm
    x1 = to - delta * np.exp(-t / tau)
    m = segment_metrics(t, x1, np.zeros_like(t), 0.0, T, frm, to)
    # linear interpolation between samples: error below DT^2/tau
    np.testing.assert_allclose(m.settling_time_s, tau * math.log(50), atol=DT ** 2 / tau)
    assert m.overshoot_pct == 0.0
    # IAE of an exponential = |Δ| τ (1 − e^{−T/τ}); ISE = Δ² τ/2 (1 − e^{−2T/τ});
    # the trapezoidal rule is off by DT²/(12 τ²) and DT²/(3 τ²) relative
    np.testing.assert_allclose(m.iae, abs(delta) * tau * (1 - math.exp(-T / tau)), rtol=DT ** 2 / tau ** 2)
    np.testing.assert_allclose(m.ise, delta ** 2 * tau / 2 * (1 - math.exp(-2 * T / tau)),
                               rtol=DT ** 2 / tau ** 2)
    # e_ss: mean of Δ e^{−t/τ} over the last second, sign of the step (x1 still short of `to`);
    # a mean of samples differs from the integral mean by at most ~DT/τ relative
    want = delta * tau * (math.exp(-(T - 1) / tau) - math.exp(-T / tau))
    np.testing.assert_allclose(m.steady_state_error_rad, want, rtol=DT / tau, atol=1e-15)  # float resolution


@pytest.mark.parametrize('frm, to, offset, want', [
    (0.0, 1.0, -0.01, 0.01),     # upward step, link stops short: positive
    (0.0, 1.0, +0.01, -0.01),    # upward step, link stops beyond: negative
    (1.0, 0.0, +0.01, -0.01),    # downward step, link stops short (above): negative (to − x1)
])
def test_steady_state_error_sign_is_setpoint_minus_angle(frm, to, offset, want):
    t = np.arange(0.0, 3.0 + DT / 2, DT)
    x1 = np.full_like(t, to + offset)
    m = segment_metrics(t, x1, np.zeros_like(t), 0.0, 3.0, frm, to)
    np.testing.assert_allclose(m.steady_state_error_rad, want, rtol=1e-12)


def test_never_settles_and_zero_size():
    t = np.arange(0.0, 2.0 + DT / 2, DT)
    x1 = 0.5 * (1 - np.exp(-t / 0.1))      # stops at half the step
    m = segment_metrics(t, x1, np.zeros_like(t), 0.0, 2.0, 0.0, 1.0)
    assert m.settling_time_s is None
    assert m.to_dict()['settling_time_s'] is None
    m0 = segment_metrics(t, np.zeros_like(t), np.zeros_like(t), 0.0, 2.0, 0.3, 0.3)
    assert m0.settling_time_s is None and m0.overshoot_pct is None


def test_late_excursion_resets_settling():
    """A response that leaves the band again is only settled after its last entry."""
    t = np.arange(0.0, 4.0 + DT / 2, DT)
    x1 = 1 - np.exp(-t / 0.1) + 0.1 * np.exp(-((t - 2.0) / 0.05) ** 2)   # a bump at 2 s
    m = segment_metrics(t, x1, np.zeros_like(t), 0.0, 4.0, 0.0, 1.0)
    # the bump leaves the band where 0.1 exp(-((t-2)/0.05)^2) = 0.02 on its way down
    t_exit = 2.0 + 0.05 * math.sqrt(math.log(5))
    np.testing.assert_allclose(m.settling_time_s, t_exit, atol=1e-4)


def test_sine_voltage_rms_and_total_variation():
    """u = 3 + A sin(2π f t): RMS about the mean A/√2, total variation 4 A per period."""
    A, f = 2.0, 2.0
    t = np.arange(0.0, 6.0 + DT / 2, DT)
    u = 3.0 + A * np.sin(2 * math.pi * f * t)
    x1 = np.ones_like(t)
    m = segment_metrics(t, x1, u, 0.0, 5.0, 0.0, 1.0)
    np.testing.assert_allclose(m.u_rms_V, A / math.sqrt(2), rtol=1e-9)
    np.testing.assert_allclose(m.u_total_variation_V, 4 * A * f * 5.0, rtol=1e-3)
    # the whole run (6 s, 12 periods)
    res = evaluate(t, np.ones_like(t), x1, u, 'sine', segments=[])
    np.testing.assert_allclose(res['u_total_variation_V'], 4 * A * f * 6.0, rtol=1e-3)
    np.testing.assert_allclose(res['max_abs_u_V'], 3.0 + A, rtol=1e-9)


def test_total_variation_counts_the_kick_of_the_step():
    t = np.arange(0.0, 2.0 + DT / 2, DT)
    u = np.where(t < 1.0, 0.0, 5.0)   # u jumps to 5 V when the segment starts
    m = segment_metrics(t, np.ones_like(t), u, 1.0, 2.0, 0.0, 1.0)
    np.testing.assert_allclose(m.u_total_variation_V, 5.0)
    assert m.u_rms_V == 0.0


@pytest.mark.parametrize('tau', [0.05, 0.2])
def test_tracking_converged_after_exponential(tau):
    t = np.arange(0.0, 5.0 + DT / 2, DT)
    e = 0.5 * np.exp(-t / tau)
    np.testing.assert_allclose(tracking_converged_after(t, e, 0.02), tau * math.log(25), rtol=1e-5)


def test_tracking_converged_after_oscillating_error():
    t = np.arange(0.0, 5.0 + DT / 2, DT)
    f = lambda s: 0.3 * np.exp(-2 * s) * np.cos(5 * s)  # noqa: E731
    want = last_band_crossing(f, 0.02, 5.0)
    np.testing.assert_allclose(tracking_converged_after(t, f(t), 0.02), want, atol=2e-5)


def test_tracking_never_and_always():
    t = np.arange(0.0, 2.0 + DT / 2, DT)
    assert tracking_converged_after(t, 0.03 * np.ones_like(t)) is None
    assert tracking_converged_after(t, np.where(t > 1.99, 0.05, 0.0)) is None   # leaves at the end
    assert tracking_converged_after(t, 0.001 * np.sin(t)) == 0.0


def test_evaluate_tracking_layout_and_steady_state_error():
    t = np.arange(0.0, 8.0 + DT / 2, DT)
    x_sp = np.cos(t)
    f = lambda s: 0.5 * np.exp(-s / 0.1) + 1e-3 * np.sin(3 * s)  # noqa: E731
    e = f(t)
    res = evaluate(t, x_sp, x_sp - e, np.sin(t), 'cosine', tracking=True)
    assert res['segments'] == []
    conv = res['tracking_converged_after_s']
    np.testing.assert_allclose(conv, last_band_crossing(f, 0.02, 8.0), atol=2e-5)
    # steady state: only the 1 mrad ripple is left
    np.testing.assert_allclose(res['tracking_max_abs_error_rad'], 1e-3, rtol=1e-3)
    json.dumps(res)   # the metrics.json content is plain JSON


def test_evaluate_steps_layout():
    t = np.arange(0.0, 10.0 + DT / 2, DT)
    x_sp = np.where(t < 5, math.pi / 2, -math.pi / 2)
    x1 = np.where(t < 5, math.pi / 2 * (1 - np.exp(-t / 0.1)),
                  -math.pi / 2 + math.pi * np.exp(-(t - 5) / 0.1))
    res = evaluate(t, x_sp, x1, np.zeros_like(t), 'paper-step')
    for key in ('scenario', 'segments', 'tracking_converged_after_s', 'u_total_variation_V',
                'max_abs_u_V', 'tracking_max_abs_error_rad'):
        assert key in res
    assert res['scenario'] == 'paper-step'
    assert res['tracking_converged_after_s'] is None and res['tracking_max_abs_error_rad'] is None
    segs = res['segments']
    assert [list(s) for s in segs] == [SEGMENT_KEYS, SEGMENT_KEYS]
    np.testing.assert_allclose([[s['t_start'], s['t_end'], s['from'], s['to']] for s in segs],
                               [[0, 10 / 2, 0, math.pi / 2], [5, 10, math.pi / 2, -math.pi / 2]], atol=1e-12)
    np.testing.assert_allclose([s['settling_time_s'] for s in segs], 0.1 * math.log(50), rtol=1e-4)
    json.dumps(res)


def test_step_segments_finds_raw_jumps_only():
    t = np.arange(0.0, 10.0 + DT / 2, DT)
    x_sp = np.where(t < 5, math.pi / 2, -math.pi / 2)
    assert step_segments(t, x_sp) == [(5.0, 10.0, math.pi / 2, -math.pi / 2)]
    got = step_segments(t, x_sp, initial=0.0)
    np.testing.assert_allclose(got, [(0, 5, 0, math.pi / 2), (5, 10, math.pi / 2, -math.pi / 2)])
    assert step_segments(t, np.cos(t)) == []    # smooth: no raw jumps
    ramp = np.clip(t - 1.0, 0.0, 1.0)           # a ramp starts and ends, never jumps
    assert step_segments(t, ramp) == []


def test_segment_metrics_dict_keys_and_none():
    m = SegmentMetrics(0, 1, 0, 1, None, float('nan'), 0.0, 0.0, 0.0, None, 1.0)
    d = m.to_dict()
    assert list(d) == SEGMENT_KEYS
    assert d['settling_time_s'] is None and d['overshoot_pct'] is None


def test_table1_markdown_beside_the_paper():
    t = np.arange(0.0, 10.0 + DT / 2, DT)
    x_sp = np.where(t < 5, math.pi / 2, -math.pi / 2)
    x1 = np.where(t < 5, math.pi / 2 * (1 - np.exp(-t / 0.1)), -math.pi / 2 + math.pi * np.exp(-(t - 5) / 0.1))
    ours = evaluate(t, x_sp, x1, np.zeros_like(t), 'exact')
    stuck = evaluate(t, x_sp, 0.5 * x1, np.zeros_like(t), 'encoder')
    md = table1_markdown([ours, stuck])
    lines = md.splitlines()
    assert len(lines) == 5                                   # header, rule, paper, two runs
    assert all(line.count('|') == 8 for line in lines)       # x1 label + 2 segments x 3 figures
    paper = lines[2]
    for v in ('0.495', '0.509', '0.8'):
        assert v in paper
    assert '0.391' in lines[3]                               # 0.1 ln 50 = 0.391 s
    assert 'not settled' in lines[4]
    assert '0.495' not in table1_markdown(ours, paper=False)
    # a tracking result gets its own table with the paper's 0.52 s
    tr = evaluate(t, np.cos(t), np.cos(t) - 0.5 * np.exp(-t / 0.1), np.zeros_like(t), 'cos', tracking=True)
    md2 = table1_markdown(tr)
    assert '0.52' in md2 and '0.322' in md2                  # 0.1 ln 25 = 0.322 s
