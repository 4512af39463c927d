"""Reproduction of the paper (section 3.1, Table 1) and confirmation of shared/paper-notes.md.

Every run goes through fjm_controller.experiment.run_experiment, the same code
as `fjm-experiment`: the plant of fjm_sim (RK4, 10 sub-steps per 2.5 ms),
quantised encoders (4000 counts/rev on the link), the Kalman observer and the
law, |u| <= 12 V, d = 50 N*m unless a test says otherwise; the paper's model, without the URDF's
end stops and soft limits (``limits=False``), so a diverging run shows how far it runs away.
"""

import dataclasses
import math
import numpy as np
import pytest

from fjm_controller import synergetic
from fjm_controller.experiment import load_scenario, run_experiment

COUNT = 2 * math.pi / 4000  # one link-encoder count, rad (1.57 mrad)


_RUNS = {}


def run(scenario='paper-step', **options):
    """run_experiment, each distinct run once per test session."""
    key = repr((scenario, sorted(options.items())))
    if key not in _RUNS:
        _RUNS[key] = run_experiment(scenario, plots=False, limits=False, **options)
    return _RUNS[key]


def smooth_steps(move_duration):
    return {'name': f'smooth-{move_duration}', 'duration': 10.0, 'disturbance': 50.0,
            'trajectory': {'kind': 'smooth-steps', 'steps': [[0, math.pi / 2], [5, -math.pi / 2]],
                           'move_duration': move_duration}}


def rest(res, t_end, window=1.0):
    d = res.data
    m = (d['t'] > t_end - window) & (d['t'] < t_end)
    return d, m


# --- Table 1, case 1 -------------------------------------------------------------------------

@pytest.mark.parametrize('segment', [0, 1])
def test_case1_with_encoders_meets_table1_and_our_targets(segment):
    """Ts(2 %) <= 0.45 s (paper 0.495/0.509), overshoot <= 0.5 % (paper 0/0.8), |e_ss| <= 1 count."""
    seg = run('paper-step', measurement='encoder').metrics['segments'][segment]
    assert seg['settling_time_s'] is not None and seg['settling_time_s'] <= 0.45
    assert seg['overshoot_pct'] <= 0.5
    assert abs(seg['steady_state_error_rad']) <= COUNT
    assert seg['u_rms_V'] <= 0.3  # at rest, about its mean, over the last second


def test_case1_voltage_does_not_chatter_on_encoders():
    """Total variation of u over the 10 s run <= 200 V (plain differencing: thousands, see below)."""
    res = run('paper-step', measurement='encoder')
    assert res.metrics['u_total_variation_V'] <= 200.0
    assert np.nanmax(np.abs(res.data['u'])) <= 12.0


def test_plain_differencing_chatters_as_the_notes_say():
    """paper-notes: both angles at 4000 counts/rev, velocities by finite differences at 400 Hz,
    the 0.5 s reference: settling still holds, but u chatters, RMS about 4.7 V at rest and a
    total variation of about 26 000 V (we measure 4.8 / 4.7 V and 25 600 V)."""
    res = run(smooth_steps(0.5), measurement='encoder', estimator='difference', shaper=False,
              parameters={'motor_encoder.counts_per_rev': 4000})
    assert len(res.metrics['segments']) == 2
    for seg in res.metrics['segments']:
        assert seg['settling_time_s'] is not None and seg['settling_time_s'] <= 0.45
        assert 3.5 < seg['u_rms_V'] < 6.0
    assert 20_000 < res.metrics['u_total_variation_V'] < 32_000


def test_plain_differencing_chatters_on_this_rig_too():
    """With the default motor encoder (16 896 counts/rev at the gear output) differencing still
    chatters by volts (2.1 V, 11 900 V measured); the Kalman observer: 0.015 V, 88 V."""
    diff = run('paper-step', measurement='encoder', estimator='difference')
    kalman = run('paper-step', measurement='encoder')
    assert diff.metrics['segments'][0]['u_rms_V'] > 1.0
    assert diff.metrics['u_total_variation_V'] > 20 * kalman.metrics['u_total_variation_V']


def test_case1_exact_states_smooth_reference_as_the_notes():
    """paper-notes: 0.5 s septic reference, exact states: Ts = 0.42 s, overshoot <= 0.2 %,
    |e_ss| <= 0.5 mrad, |u| <= 10.2 V, total variation of u about 72 V. We measure the same but
    for e_ss on the first step, 0.55 mrad (held against 0.6)."""
    res = run(smooth_steps(0.5), measurement='exact', shaper=False)
    assert len(res.metrics['segments']) == 2
    for seg in res.metrics['segments']:
        assert 0.40 <= seg['settling_time_s'] <= 0.44
        assert seg['overshoot_pct'] <= 0.2
        assert abs(seg['steady_state_error_rad']) <= 0.6e-3
    assert np.nanmax(np.abs(res.data['u'])) <= 10.3
    assert 65.0 < res.metrics['u_total_variation_V'] < 80.0


def test_too_fast_a_reference_diverges_under_the_limit():
    """paper-notes: a 0.3 s move for the first step is beyond 12 V and the loop diverges."""
    res = run(smooth_steps(0.3), measurement='exact', shaper=False)
    assert res.metrics['segments'][0]['settling_time_s'] is None
    assert np.nanmax(np.abs(res.data['x1'])) > 2 * math.pi   # the link spins away


def test_a_0p4_s_move_diverges_on_the_pi_second_step():
    """paper-notes: a 0.4 s reference still settles the first step (pi/2) but diverges on the
    second (pi rad) under 12 V; d_hat runs into its bound D_max."""
    res = run(smooth_steps(0.4), measurement='exact', shaper=False)
    first, second = res.metrics['segments']
    assert first['settling_time_s'] is not None and first['settling_time_s'] <= 0.45
    assert second['settling_time_s'] is None and second['overshoot_pct'] > 100.0
    assert np.nanmax(np.abs(res.data['x1'])) > 2 * math.pi


@pytest.mark.parametrize('scenario', ['paper-step', 'raw-pi-step'])
@pytest.mark.parametrize('adaptation', ['derived', 'off'])
@pytest.mark.parametrize('d', [0.0, 50.0])
def test_raw_steps_without_the_shaper_diverge(scenario, adaptation, d):
    """paper-notes: with |u| <= 12 V the printed gains on a raw step diverge in every variant
    (with and without adaptation, d = 0 and 50): no segment settles and the link spins away
    (we measure max |x1| of 66-203 rad)."""
    sc = dataclasses.replace(load_scenario(scenario), disturbance=lambda t: d)
    res = run_experiment(sc, limits=False, measurement='exact', shaper=False, plots=False,
                         parameters={'synergetic.adaptation': adaptation})
    assert len(res.metrics['segments']) == (2 if scenario == 'paper-step' else 1)
    assert all(seg['settling_time_s'] is None for seg in res.metrics['segments'])
    assert np.nanmax(np.abs(res.data['x1'])) > 2 * math.pi


def test_raw_pi_step_is_bounded_and_converges_with_the_shaper():
    """The saturation-safety mechanism: a raw pi step from rest under 12 V settles."""
    res = run('raw-pi-step', measurement='encoder')
    seg = res.metrics['segments'][0]
    assert seg['settling_time_s'] is not None and seg['settling_time_s'] < 0.6
    assert seg['overshoot_pct'] < 1.0
    assert abs(seg['steady_state_error_rad']) <= COUNT
    assert np.nanmax(np.abs(res.data['x1'])) < math.pi * 1.02


# --- case 2 ----------------------------------------------------------------------------------

def test_case2_tracks_cos_t_within_0p02_rad_after_0p55_s():
    """Paper: the link tracks cos t after 0.52 s (d = 50 N*m, 12 V)."""
    res = run('paper-cosine', measurement='encoder')
    assert res.metrics['tracking_converged_after_s'] <= 0.55


def test_case2_works_under_12V_without_the_shaper():
    """paper-notes: the cosine from rest at 0 works under 12 V as is (0.54 s; we measure 0.573 s,
    the paper 0.52 s)."""
    res = run('paper-cosine', measurement='exact', shaper=False)
    assert 0.52 <= res.metrics['tracking_converged_after_s'] <= 0.60


def test_printed_manifold_lags_by_about_xsp_dot_over_K():
    """paper-notes item 6: on psi3 = 0 the link follows x1' = K (x1 - x_sp), a lag of |x_sp'|/|K| (11 mrad)."""
    res = run('paper-cosine', measurement='encoder')
    lag = 1.0 / 90.0
    assert 0.6 * lag < res.metrics['tracking_max_abs_error_rad'] < 1.4 * lag


def test_tracking_error_manifold_removes_the_lag():
    """Target: with the tracking-error manifold the steady-state max |e| <= 2 counts."""
    res = run('paper-cosine', measurement='encoder', manifold='tracking')
    assert res.metrics['tracking_max_abs_error_rad'] <= 2 * COUNT
    assert res.metrics['tracking_converged_after_s'] <= 0.55


def test_reference_derivatives_are_needed_on_a_moving_setpoint():
    """paper-notes item 5: dropping x_sp'', x_sp''' from (17)/(21) leaves a tracking error."""
    class PositionOnly:
        def __init__(self, traj):
            self.traj, self.duration = traj, traj.duration

        def sample(self, t):
            return self.traj.sample(t)._replace(acceleration=0.0, jerk=0.0, snap=0.0)

    sc = load_scenario('paper-cosine')
    full = run_experiment(sc, limits=False, measurement='exact', manifold='tracking', shaper=False,
                          plots=False)
    cut = run_experiment(dataclasses.replace(sc, trajectory=PositionOnly(sc.trajectory)), limits=False,
                         measurement='exact', manifold='tracking', shaper=False, plots=False)
    e_full = full.metrics['tracking_max_abs_error_rad']
    e_cut = cut.metrics['tracking_max_abs_error_rad']
    assert e_cut > 5 * e_full


# --- adaptation ------------------------------------------------------------------------------

def test_derived_adaptation_converges_to_d():
    """d_hat -> d = 50 N*m (Lyapunov-derived rate 1/(gamma J)); e_ss within 1 mrad."""
    res = run(smooth_steps(0.5), measurement='exact', shaper=False)
    d, m = rest(res, 10.0)
    np.testing.assert_allclose(d['d_hat'][-1], 50.0, rtol=0.05)
    assert abs(np.mean(d['x1'][m]) + math.pi / 2) < 1e-3


def test_constant_disturbance_is_identified_exactly_given_time():
    """Adaptation: d_hat -> d for a constant d (holding a setpoint for 30 s)."""
    sc = {'name': 'hold', 'duration': 30.0, 'disturbance': 20.0,
          'trajectory': {'kind': 'constant', 'value': 0.5}, 'initial_state': [0.5, 0, 0.5 + 0.0429 * math.sin(0.5), 0]}
    res = run_experiment(sc, limits=False, measurement='exact', plots=False)
    np.testing.assert_allclose(res.data['d_hat'][-1], 20.0, rtol=0.01)


def test_printed_adaptation_law_barely_moves():
    """paper-notes item 3: d_hat' = gamma psi1 reaches about 0.03 N*m of 50 after 10 s; e_ss ~ 3.4 mrad."""
    res = run_experiment(smooth_steps(0.5), limits=False, measurement='exact', shaper=False, plots=False,
                         parameters={'synergetic.adaptation': 'printed'})
    d, m = rest(res, 10.0)
    assert 0.01 < d['d_hat'][-1] < 0.05      # it moves, but only by hundredths (we measure 0.021)
    assert 2.5e-3 < abs(np.mean(d['x1'][m]) + math.pi / 2) < 4.5e-3


def test_printed_gravity_term_settles_half_a_radian_away(monkeypatch):
    """paper-notes item 2: (mgl/I) sin x1 in eq. (18) makes the link settle about 0.5 rad off."""
    original = synergetic.SynergeticLaw.set_gains

    def printed(self, gains, plant=None):
        original(self, gains, plant)
        self.phi2_gravity_gain = self.plant.mgl / self.plant.I

    monkeypatch.setattr(synergetic.SynergeticLaw, 'set_gains', printed)
    res = run_experiment(smooth_steps(0.5), limits=False, measurement='exact', shaper=False, plots=False,
                         duration=5.0)
    d, m = rest(res, 5.0)
    offset = abs(np.mean(d['x1'][m]) - math.pi / 2)
    assert 0.3 < offset < 0.7


def test_nonadaptive_law_keeps_a_steady_state_error():
    """Law (12) without d_hat cannot cancel d = 50 N*m: a visible steady-state error remains."""
    res = run('paper-step', controller='synergetic-nonadaptive', measurement='exact')
    adaptive = run('paper-step', measurement='exact')
    e_na = abs(res.metrics['segments'][0]['steady_state_error_rad'])
    e_ad = abs(adaptive.metrics['segments'][0]['steady_state_error_rad'])
    assert e_na > 5 * e_ad


def test_pid_baseline_settles_with_more_overshoot_and_error():
    """The PID baseline closes the loop on the same interface; the synergetic law overshoots less
    and holds the setpoint closer."""
    pid = run('paper-step', controller='pid', measurement='encoder').metrics['segments']
    syn = run('paper-step', measurement='encoder').metrics['segments']
    assert len(pid) == len(syn) == 2
    for p, s in zip(pid, syn):
        assert p['settling_time_s'] is not None and p['settling_time_s'] < 1.0
        assert abs(p['steady_state_error_rad']) < 5e-3
        assert s['overshoot_pct'] < p['overshoot_pct']
        assert abs(s['steady_state_error_rad']) < abs(p['steady_state_error_rad'])
