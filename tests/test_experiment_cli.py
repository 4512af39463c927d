"""fjm-experiment: files and layout of a short run, named scenarios, clear errors on bad scenarios."""

import csv
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from fjm_controller import experiment
from fjm_controller.plots import plot_run
from fjm_controller.trajectories import paper_case1, paper_case2

REQUIRED_COLUMNS = ['t', 'x_sp', 'x_ref', 'x1', 'x2', 'x3', 'x4', 'u', 'u_unsat', 'd', 'd_hat']
METRICS_KEYS = ['scenario', 'segments', 'tracking_converged_after_s', 'u_total_variation_V',
                'max_abs_u_V', 'tracking_max_abs_error_rad']
SEGMENT_KEYS = ['t_start', 't_end', 'from', 'to', 'settling_time_s', 'overshoot_pct',
                'steady_state_error_rad', 'iae', 'ise', 'u_rms_V', 'u_total_variation_V']
RESOLUTION = 2 * math.pi / 4000   # link encoder, 1000 P/R in quadrature


def _cli() -> list[str]:
    script = Path(sys.executable).with_name('fjm-experiment')
    exe = str(script) if script.exists() else shutil.which('fjm-experiment')
    return [exe] if exe else [sys.executable, '-m', 'fjm_controller.experiment']


def _write(path: Path, doc) -> Path:
    path.write_text(yaml.safe_dump(doc) if not isinstance(doc, str) else doc)
    return path


SHORT = {
    'name': 'short-step',
    'duration': 1.5,
    'trajectory': {'kind': 'steps', 'steps': [[0.0, 0.5]], 'initial': 0.0},
    'disturbance': {'kind': 'step', 'time': 1.0, 'after': 5.0},
    'initial_state': [0.0, 0.0, 0.0, 0.0],
}


@pytest.mark.parametrize('measurement', ['encoder', 'exact'])
def test_cli_writes_csv_metrics_and_figures(tmp_path, measurement):
    scen = _write(tmp_path / 'short.yaml', SHORT)
    out = tmp_path / 'out'
    proc = subprocess.run(_cli() + ['--scenario', str(scen), '--measurement', measurement, '--out', str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert 'Ts (s)' in proc.stdout                    # the Table 1 line is printed

    with (out / 'run.csv').open() as f:
        rows = list(csv.reader(f))
    header, body = rows[0], np.array(rows[1:], dtype=float)
    assert set(REQUIRED_COLUMNS) <= set(header)
    col = {name: body[:, i] for i, name in enumerate(header)}
    np.testing.assert_allclose(col['t'][[0, -1]], [0.0, 1.5])
    np.testing.assert_allclose(np.diff(col['t']), 0.0025, rtol=1e-9)   # one row per 2.5 ms tick
    assert np.all(np.abs(col['u']) <= 12.0 + 1e-12)
    # the true disturbance steps at 1 s
    np.testing.assert_allclose(col['d'][col['t'] < 1.0], 0.0)
    np.testing.assert_allclose(col['d'][col['t'] >= 1.0], 5.0)
    # the link reaches the setpoint
    assert abs(col['x1'][-1] - 0.5) < 0.01
    if measurement == 'encoder':
        # x1 is the true angle; what the controller saw is on the encoder's grid
        counts = col['y1'] / RESOLUTION
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
        assert np.max(np.abs(col['x1'] / RESOLUTION - np.round(col['x1'] / RESOLUTION))) > 0.1

    m = json.loads((out / 'metrics.json').read_text())
    assert set(METRICS_KEYS) <= set(m)
    assert m['scenario'] == 'short-step'
    assert m['tracking_converged_after_s'] is None and m['tracking_max_abs_error_rad'] is None
    assert len(m['segments']) == 1 and list(m['segments'][0]) == SEGMENT_KEYS
    seg = m['segments'][0]
    assert (seg['t_start'], seg['t_end'], seg['from'], seg['to']) == (0.0, 1.5, 0.0, 0.5)
    assert seg['settling_time_s'] is not None and 0.0 < seg['settling_time_s'] < 1.5

    pngs = sorted(p.name for p in out.glob('*.png'))
    assert {'angles.png', 'velocities.png', 'voltage.png', 'disturbance.png'} <= set(pngs)
    for name in pngs:
        assert (out / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_tracking_scenario_fills_the_tracking_fields(tmp_path):
    doc = {'duration': 2.0, 'trajectory': {'kind': 'cosine'}, 'disturbance': 50.0,
           'parameters': {'synergetic.manifold': 'tracking'}}
    res = experiment.run_experiment(doc, measurement='exact', out_dir=tmp_path, plots=False)
    m = json.loads((tmp_path / 'metrics.json').read_text())
    assert m['segments'] == []
    assert m['tracking_converged_after_s'] is not None and m['tracking_converged_after_s'] < 1.0
    assert m['tracking_max_abs_error_rad'] is not None and m['tracking_max_abs_error_rad'] < 0.02
    assert res.options['manifold'] == 'tracking' and res.options['estimator'] == 'exact'
    assert not list(tmp_path.glob('*.png'))


@pytest.mark.parametrize('trajectory, goal', [
    ({'kind': 'smooth-steps', 'steps': [[0.5, 'pi/4']], 'move_duration': 0.6}, math.pi / 4),
    ({'kind': 'rest-to-rest', 'goal': 1.0, 'duration': 0.6, 't0': 0.3}, 1.0),
])
def test_smooth_setpoint_is_reached(trajectory, goal):
    """A smooth setpoint through the shaper ends where the setpoint ends (not frozen on the way)."""
    res = experiment.run_experiment({'duration': 2.5, 'trajectory': trajectory}, measurement='exact')
    d = res.data
    np.testing.assert_allclose(d['x_sp'][-1], goal, atol=1e-12)
    late = d['t'] > 1.5
    np.testing.assert_allclose(d['x_ref'][late], goal, atol=1e-9)
    np.testing.assert_allclose(d['x1'][-1], goal, atol=1e-3)


@pytest.mark.parametrize('name, trajectory', [('paper-step', paper_case1()), ('paper-cosine', paper_case2())])
def test_named_scenarios_are_the_paper_cases(name, trajectory):
    sc = experiment.load_scenario(name)
    assert name in experiment.scenario_names()
    assert sc.disturbance(3.0) == 50.0
    assert sc.initial_state == (0.0, 0.0, 0.0, 0.0)
    for t in np.linspace(0, 9.9, 37):
        np.testing.assert_allclose(sc.trajectory.sample(t), trajectory.sample(t), atol=1e-15)
    want = 10.0 if name == 'paper-step' else 4 * math.pi
    np.testing.assert_allclose(sc.duration, want)


@pytest.mark.parametrize('name', ['raw-pi-step', 'disturbance-step'])
def test_shipped_scenarios_load(name):
    sc = experiment.load_scenario(name)
    assert sc.duration > 0 and sc.name == name


BAD = [
    ({**SHORT, 'durration': 2.0}, 'durration'),
    ({k: v for k, v in SHORT.items() if k != 'trajectory'}, 'trajectory'),
    ({**SHORT, 'trajectory': {'kind': 'sawtooth'}}, 'trajectory.kind'),
    ({**SHORT, 'trajectory': {'kind': 'cosine', 'amplitud': 1}}, 'trajectory.amplitud'),
    ({**SHORT, 'duration': -1}, 'duration'),
    ({**SHORT, 'duration': 'ten'}, 'duration'),
    ({**SHORT, 'disturbance': {'kind': 'step', 'time': 1, 'aftr': 50}}, 'aftr'),
    ({**SHORT, 'disturbance': {'kind': 'gust'}}, 'disturbance'),
    ({**SHORT, 'friction': {'coulomb': 0.1, 'stiction': 1}}, 'friction.stiction'),
    ({**SHORT, 'initial_state': [0, 0, 0]}, 'initial_state'),
    ({**SHORT, 'controller': 'mpc'}, 'controller'),
    ({**SHORT, 'parameters': {'synergetic.KK': -90}}, 'synergetic.KK'),
    ({**SHORT, 'parameters': {'synergetic.beta': 1.5}}, 'synergetic.beta'),
    ({**SHORT, 'parameters': {'plant.m': -1}}, 'plant.m'),
    ('just a string', 'scenario'),
    ('key: [unclosed', 'cannot read'),
]


@pytest.mark.parametrize('doc, key', BAD)
def test_bad_scenario_exits_2_naming_the_key(tmp_path, capsys, doc, key):
    scen = _write(tmp_path / 'bad.yaml', doc)
    code = experiment.main(['--scenario', str(scen), '--out', str(tmp_path / 'out'), '--no-plots'])
    err = capsys.readouterr().err
    assert code == 2
    assert key in err and str(scen) in err
    assert not (tmp_path / 'out' / 'run.csv').exists()


def test_bad_scenario_exit_code_from_the_console_script(tmp_path):
    scen = _write(tmp_path / 'bad.yaml', {**SHORT, 'parameters': {'synergetic.beta': 1.5}})
    proc = subprocess.run(_cli() + ['--scenario', str(scen), '--out', str(tmp_path / 'out')],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert 'synergetic.beta' in proc.stderr and 'Traceback' not in proc.stderr


@pytest.mark.parametrize('argv, text', [
    (['no-such-scenario'], 'no-such-scenario'),
    (['paper-step', '--controller', 'mpc'], 'mpc'),
    (['paper-step', '--param', 'synergetic.K=5'], 'synergetic.K'),
    ([], 'scenario'),
])
def test_bad_command_line_exits_2(capsys, tmp_path, argv, text):
    try:
        code = experiment.main(argv + ['--out', str(tmp_path / 'out'), '--no-plots'])
    except SystemExit as exc:   # argparse refuses with exit status 2
        code = exc.code
    assert code == 2
    assert text in capsys.readouterr().err


def test_plot_run_draws_what_the_data_has(tmp_path):
    """The report of a bag has no x_ref, no true d: those figures and lines are simply left out."""
    t = np.arange(0.0, 2.0, 0.0025)
    data = {'t': t, 'x_sp': np.where(t < 1, 0.0, 1.0), 'x1': 1 - np.exp(-t), 'u': np.sin(t)}
    names = sorted(p.name for p in plot_run(data, tmp_path / 'figs', 'bag'))
    assert names == ['angles.png', 'error.png', 'voltage.png']
    with pytest.raises(ValueError, match="'t'"):
        plot_run({'x1': t}, tmp_path)


def test_delay_compensation_takes_back_the_effort_a_command_delay_adds():
    """Case 1 with a 3 ms sample -> command delay: u works harder (README: total variation
    87 -> 100 V); the observer predicting to when each command acts takes it back near the
    no-delay run, and the step still meets the floors."""
    def run(**kw):
        m = experiment.run_experiment('paper-step', plots=False, **kw).metrics
        return m['u_total_variation_V'], m['segments']

    tv_0, _ = run()
    tv_late, _ = run(command_delay=0.003)
    tv_comp, segs = run(command_delay=0.003, delay_compensation=True)
    assert tv_late > 1.10 * tv_0, (tv_0, tv_late)
    assert abs(tv_comp - tv_0) < 0.05 * tv_0, (tv_0, tv_comp)
    for seg in segs:
        assert seg['settling_time_s'] <= 0.45 and seg['overshoot_pct'] <= 0.5, seg


def test_a_forecast_leaves_the_observer_where_it_was():
    """``KalmanObserver.forecast`` looks ahead over the commands on their way without moving the
    estimate: the next update is as if it had not been asked."""
    from fjm_controller.estimator import KalmanObserver
    from fjm_description.config import load_plant_config

    plant = load_plant_config()
    asked, plain = KalmanObserver(plant), KalmanObserver(plant)
    for est in (asked, plain):
        est.reset(0.1, 0.1, 0.5, 0.6, disturbance=20.0)
    ahead = asked.forecast([(3.0, 0.001), (5.0, 0.002)])
    assert ahead[1] != pytest.approx(0.5)      # it did look ahead
    assert asked.update(0.101, 0.1012, 2.0, 0.0025) == plain.update(0.101, 0.1012, 2.0, 0.0025)
