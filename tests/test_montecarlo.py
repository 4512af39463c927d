"""Monte Carlo robustness: the draws cover what the issue asks, and the figures mean what they say."""

import math

import numpy as np
import pytest

from fjm_description.config import PlantConfig
from fjm_controller import montecarlo as mc
from fjm_controller.batch import Trials, simulate

P = PlantConfig()
LINK_COUNT = 2 * math.pi / 4000


def test_draws_stay_within_the_uncertainty_the_issue_names():
    tr = mc.draw_trials(2000, seed=3)
    for p in mc.PARAMETERS:
        s = tr.column(f'{p}_scale')
        assert s.min() >= 0.8 and s.max() <= 1.2
        assert s.min() < 0.82 and s.max() > 1.18            # and use the whole +-20 %
    d_lo = tr.column('d_const') - tr.column('d_amplitude')
    d_hi = tr.column('d_const') + tr.column('d_amplitude')
    assert d_lo.min() >= 0.0 and d_hi.max() <= 50.0
    varying = tr.column('d_amplitude') > 0
    assert 0.4 < varying.mean() < 0.6 and 0.4 < tr.column('delay').mean() < 0.6
    assert np.abs(tr.column('link_offset')).max() <= 2 * LINK_COUNT
    assert 0.0 <= tr.column('backlash').min() and tr.column('backlash').max() <= 3 * LINK_COUNT
    assert tr.column('coulomb').max() <= 1.0 and tr.column('viscous').max() <= 0.2
    # the true plant of a trial is the believed one times its factors
    tp = tr.true_plant(P)
    np.testing.assert_allclose(tp.mgl, P.m * P.g * P.l * tr.column('m_scale') * tr.column('l_scale'))
    np.testing.assert_allclose(tp.N, P.N * tr.column('N_scale'))


def test_sweep_moves_one_parameter_at_a_time():
    errors = (-0.2, 0.0, 0.1)
    tr = mc.sweep_trials(errors)
    assert tr.n == len(mc.PARAMETERS) * len(errors)
    for i, p in enumerate(mc.PARAMETERS):
        for j, e in enumerate(errors):
            k = i * len(errors) + j
            for q in mc.PARAMETERS:
                assert tr.column(f'{q}_scale')[k] == pytest.approx(1.0 + e if q == p else 1.0)


def test_an_unknown_link_encoder_offset_moves_the_rest_angle_with_its_sign():
    """An offset the controller does not know moves where the link rests, by the order of the offset and
    opposite for opposite offsets (not simply by -offset: the observer also reads the 4x finer motor
    encoder through the spring model; docs/robustness.md). Without it the rest error is below a count."""
    offsets = np.array([3.0, -3.0, 0.0]) * LINK_COUNT
    res = simulate('synergetic', Trials(n=3, link_offset=offsets), duration=5.5, substeps=2)
    m = mc.trial_metrics(res)
    assert m['settled'].all()
    ess = m['ess'][:, 0]
    assert abs(ess[2]) < LINK_COUNT
    shift = ess[:2] - ess[2]
    assert np.sign(shift[0]) == -np.sign(shift[1])
    assert np.all(np.abs(shift) > 0.5 * abs(offsets[0])) and np.all(np.abs(shift) < 3 * abs(offsets[0]))


def test_nominal_trials_settle_between_the_physical_limit_and_the_paper():
    """The model right and d = 50 N*m: both steps settle no faster than the minimum-time limit
    (0.270 / 0.324 s, paper-notes.md) and faster than the paper's 0.495 / 0.509 s."""
    res = simulate('synergetic', Trials(n=1), substeps=2)
    s = mc.summarize(mc.trial_metrics(res))
    assert s['settled_share'] == 1.0
    assert 0.270 < s['step1']['ts_s']['median'] < 0.495
    assert 0.324 < s['step2']['ts_s']['median'] < 0.509


def test_summary_counts_only_trials_where_both_steps_settle():
    m = {'ts': np.array([[0.4, 0.5], [0.6, np.nan], [0.8, 0.7]]), 'po': np.zeros((3, 2)),
         'ess': np.array([[1e-3, -2e-3], [0.0, 0.0], [-3e-3, 4e-3]]), 'tv': np.array([100.0, 5.0, 300.0]),
         'finite': np.array([True, True, True])}
    m['settled'] = np.all(np.isfinite(m['ts']), axis=1)
    s = mc.summarize(m)
    assert s['settled_share'] == pytest.approx(2 / 3)
    assert s['step1']['ts_s']['median'] == pytest.approx(0.6)        # of 0.4 and 0.8
    assert s['step2']['abs_ess_rad']['max'] == pytest.approx(4e-3)
    assert s['tv_V']['median'] == pytest.approx(200.0)
    assert '66.7 %' in mc.summary_markdown({'x': {'summary': s}})
