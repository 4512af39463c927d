"""``fjm-compare``: the controllers side by side on one report page (markdown + PNG), no rclpy.

One command writes ``OUT/compare.md``, ``OUT/compare.json`` and the figures:

* **Table 1 per controller and per shaper mode**: the paper's case 1 run by
  :func:`fjm_controller.experiment.run_experiment` (the scalar code of the live tick: plant,
  encoders, ControlLoop), with the paper's row and the **physical limit** of case 1 as rows
  (minimum-time optimal control with |u| <= 12 V and d = 50 N*m known: 0.270 / 0.324 s into
  the 2 % band, 0.351 / 0.414 s exactly at rest; shared/paper-notes.md);
* **Monte Carlo** (:mod:`fjm_controller.montecarlo`, the batch engine): share of trials that
  settle and the distributions of Ts, P.O., e_ss and TV of u, as a table and box plots;
* **robustness curves**: each controller's settling time against the error of each model
  parameter (m, k, J, I, l, N from -20 % to +20 %, one at a time, d = 50 N*m);
* **the cost of robustness**: TV of u against the share of trials that settle.

Controllers: those the batch engine knows (:func:`fjm_controller.batch.available_controllers`:
synergetic, synergetic-nonadaptive, synergetic-printed, pid and lqr).
Shaper modes: 'fixed', and 'min-time' when the configuration has ``shaper.mode``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from fjm_description.config import default_parameters

from . import montecarlo
from .batch import available_controllers, simulate
from .loop import NO_FEEDFORWARD
from .metrics import table1_markdown

#: Physical limit of case 1 (paper-notes.md): s into the 2 % band and staying there, s exactly at rest.
PHYSICAL_LIMIT = {'band_s': (0.270, 0.324), 'rest_s': (0.351, 0.414)}
#: errors of the robustness curves, fraction of the believed value
SWEEP_ERRORS = tuple(np.round(np.linspace(-0.2, 0.2, 9), 3))


def shaper_modes() -> list[str]:
    """List the shaper modes: 'fixed', plus 'min-time' when the configuration has ``shaper.mode``."""
    return ['fixed', 'min-time'] if 'shaper.mode' in default_parameters() else ['fixed']


def _experiment_args(controller: str, mode: str) -> dict:
    from .experiment import CONTROLLERS as RUNNABLE
    params: dict[str, Any] = {}
    if 'shaper.mode' in default_parameters():
        params['shaper.mode'] = mode
    if controller == 'synergetic-printed':
        return {'controller': 'synergetic', 'parameters': {**params, 'synergetic.adaptation': 'printed'}}
    if controller not in RUNNABLE:
        raise ValueError(f'{controller} does not run in fjm-experiment')
    return {'controller': controller, 'parameters': params}


def table1_runs(controllers: Sequence[str], modes: Sequence[str]) -> list[tuple[str, dict]]:
    """``[(label, metrics)]`` of case 1 for each controller and shaper mode (scalar runs)."""
    from .experiment import run_experiment
    out = []
    for mode in modes:
        for name in controllers:
            if mode == 'min-time' and name in NO_FEEDFORWARD:
                continue        # planned as fixed: the row would repeat the fixed one
            try:
                kw = _experiment_args(name, mode)
            except ValueError:
                continue
            res = run_experiment('paper-step', **kw)
            out.append((f'{name}, shaper {mode}', res.metrics))
    return out


def table1_with_limit(runs: Sequence[tuple[str, dict]]) -> str:
    """Table 1 (paper's layout) with the physical limit as the row after the paper's."""
    text = table1_markdown([m for _, m in runs], paper=True, labels=[label for label, _ in runs])
    lines = text.split('\n')
    b, r = PHYSICAL_LIMIT['band_s'], PHYSICAL_LIMIT['rest_s']
    limit = (f'| physical limit: into the band (exactly at rest) | {b[0]:.3f} ({r[0]:.3f}) | — | — '
             f'| {b[1]:.3f} ({r[1]:.3f}) | — | — |')
    at = 3 if len(lines) > 2 and lines[2].startswith('| paper') else 2
    lines.insert(at, limit)
    return '\n'.join(lines)


def cost_table(runs: Sequence[tuple[str, dict]]) -> str:
    """Total variation and peak of u of each Table 1 run, and Ts over the physical limit."""
    b = PHYSICAL_LIMIT['band_s']
    lines = ['| run | TV of u (V) | max abs u (V) | Ts / limit, step 1 | Ts / limit, step 2 |',
             '| --- | --- | --- | --- | --- |']
    for label, m in runs:
        ratios = []
        for s, lim in zip(m['segments'], b):
            ts = s['settling_time_s']
            ratios.append('not settled' if ts is None else f'{ts / lim:.2f}')
        lines.append(f'| {label} | {m["u_total_variation_V"]:.0f} | {m["max_abs_u_V"]:.2f} | '
                     + ' | '.join(ratios) + ' |')
    return '\n'.join(lines)


def sweep(controllers: Sequence[str], errors: Sequence[float] = SWEEP_ERRORS,
          substeps: int = montecarlo.MC_SUBSTEPS, duration: Optional[float] = None) -> dict[str, dict]:
    """Robustness curves: ``{controller: {parameter: {'ts': (errors, steps), 'tv': (errors,)}}}``."""
    trials = montecarlo.sweep_trials(errors)
    out = {}
    ne = len(errors)
    for name in controllers:
        m = montecarlo.trial_metrics(simulate(name, trials, substeps=substeps, duration=duration))
        out[name] = {p: {'ts': m['ts'][i * ne:(i + 1) * ne], 'tv': m['tv'][i * ne:(i + 1) * ne],
                         'settled': m['settled'][i * ne:(i + 1) * ne]}
                     for i, p in enumerate(montecarlo.PARAMETERS)}
    return out


# --- figures -------------------------------------------------------------------------------

def _figure(rows: int, cols: int, size: tuple):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=size, dpi=100, layout='constrained')
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False)


def plot_montecarlo(results: Mapping[str, Mapping], path: Path) -> Path:
    """Box plots over the settled trials: Ts, P.O., abs e_ss per step, TV of u."""
    names = list(results)
    fig, ax = _figure(2, 2, (11.0, 7.0))
    labels = [f'{n}\n{100 * results[n]["summary"]["settled_share"]:.0f} % settled' for n in names]
    panels = [('ts', 'settling time Ts(2 %) (s)', 1.0), ('po', 'overshoot P.O. (%)', 1.0),
              ('ess', 'abs steady-state error (mrad)', 1e3)]
    for a, (key, title, scale) in zip(ax.flat, panels):
        data, pos = [], []
        for i, n in enumerate(names):
            m = results[n]['metrics']
            ok = m['settled']
            for j in range(m[key].shape[1]):
                data.append(np.abs(m[key][ok, j]) * scale if key == 'ess' else m[key][ok, j] * scale)
                pos.append(3 * i + j)
        a.boxplot([d if d.size else [np.nan] for d in data], positions=pos, widths=0.8, showfliers=True,
                  flierprops={'markersize': 2})
        a.set_xticks([3 * i + 0.5 for i in range(len(names))], labels, fontsize=7)
        a.set_title(f'{title}, step 1 | step 2', fontsize=9)
        a.grid(True, axis='y', alpha=0.3)
    for j, lim in enumerate(PHYSICAL_LIMIT['band_s']):
        ax[0, 0].axhline(lim, color='tab:red', lw=0.8, ls='--' if j else '-',
                         label=f'physical limit step {j + 1}: {lim:.3f} s')
    ax[0, 0].legend(fontsize=7, loc='upper right')
    a = ax[1, 1]
    a.boxplot([results[n]['metrics']['tv'][results[n]['metrics']['settled']] for n in names],
              positions=range(len(names)), widths=0.6, flierprops={'markersize': 2})
    a.set_xticks(range(len(names)), labels, fontsize=7)
    a.set_title('total variation of u over the run (V)', fontsize=9)
    a.grid(True, axis='y', alpha=0.3)
    n_trials = next(iter(results.values()))['summary']['trials']
    fig.suptitle(f'Monte Carlo, case 1: {n_trials} trials with model errors up to 20 %, friction, backlash, '
                 'encoder offsets, d 0-50 N*m, jitter, delay', fontsize=10)
    fig.savefig(path)
    return path


def plot_robustness(curves: Mapping[str, Mapping], errors: Sequence[float], path: Path) -> Path:
    """Ts (the slower of the two steps; a gap where a trial does not settle) against each parameter's error."""
    fig, ax = _figure(2, 3, (12.0, 6.5))
    pct = 100 * np.asarray(errors)
    for a, p in zip(ax.flat, montecarlo.PARAMETERS):
        for name, c in curves.items():
            # the slower step; only where both settle (a NaN Ts is a step that does not)
            ts = np.where(c[p]['settled'], np.max(np.nan_to_num(c[p]['ts'], nan=np.inf), axis=1), np.nan)
            line, = a.plot(pct, ts, marker='o', ms=3, label=name)
            bad = ~c[p]['settled']
            if bad.any():
                a.plot(pct[bad], np.full(bad.sum(), 1.0), 'x', color=line.get_color(), ms=6)
        a.axhline(PHYSICAL_LIMIT['band_s'][1], color='tab:red', lw=0.8, ls='--')
        a.set_title(f'true {p} = (1 + error) x believed', fontsize=9)
        a.set_xlabel('error (%)')
        a.set_ylabel('max Ts of the two steps (s)')
        a.set_ylim(0.0, 1.05)
        a.grid(True, alpha=0.3)
    ax[0, 0].legend(fontsize=7, title='x at 1 s: does not settle', title_fontsize=7, loc='upper right')
    fig.suptitle('Robustness curves, case 1, d = 50 N*m: one parameter wrong at a time '
                 '(red: physical limit of step 2)', fontsize=10)
    fig.savefig(path)
    return path


def plot_cost(results: Mapping[str, Mapping], path: Path) -> Path:
    """Plot the cost of robustness: median TV of u (5-95 % bar) against the share of trials that settle."""
    fig, ax = _figure(1, 1, (6.5, 4.5))
    a = ax[0, 0]
    for name, r in results.items():
        s = r['summary']
        tv = s['tv_V']
        if tv['median'] is None:
            continue
        a.errorbar(tv['median'], 100 * s['settled_share'], xerr=[[tv['median'] - tv['p5']], [tv['p95'] - tv['median']]],
                   fmt='o', capsize=3, label=name)
    a.set_xlabel('total variation of u over the run (V), median and 5-95 %')
    a.set_ylabel('trials that settle (%)')
    a.set_title('The cost of robustness (Monte Carlo, case 1)', fontsize=10)
    a.grid(True, alpha=0.3)
    a.legend(fontsize=8)
    fig.savefig(path)
    return path


# --- the page ------------------------------------------------------------------------------

def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.floating, float)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, (np.integer, np.bool_)):
        return v.item()
    return v


def write_report(out: Path, runs, mc: Mapping, curves: Mapping, errors, options: Mapping) -> list[Path]:
    """Write compare.md, compare.json and the three PNGs into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    files = [plot_montecarlo(mc, out / 'montecarlo_box.png'), plot_robustness(curves, errors, out / 'robustness.png'),
             plot_cost(mc, out / 'cost_of_robustness.png')]
    cmd = options.get('command', 'fjm-compare')
    rob_lines = ['| controller | ' + ' | '.join(f'{p} settles for' for p in montecarlo.PARAMETERS) + ' |',
                 '| --- ' * (len(montecarlo.PARAMETERS) + 1) + '|']
    for name, c in curves.items():
        cells = []
        for p in montecarlo.PARAMETERS:
            ok = np.asarray(errors)[c[p]['settled']]
            cells.append(f'{100 * ok.min():+.0f} … {100 * ok.max():+.0f} %' if ok.size == len(errors)
                         else f'{ok.size}/{len(errors)} errors' if ok.size else 'none')
        rob_lines.append(f'| {name} | ' + ' | '.join(cells) + ' |')
    md = ['# fjm-compare: controllers side by side on case 1',
          '',
          f'Written by `{cmd}` in {options.get("wall_s", 0):.0f} s. Case 1: 0 → π/2 at 0 s, → −π/2 at 5 s, '
          'd = 50 N·m, 12 V, 2.5 ms, encoders, Kalman observer.',
          '',
          '## Table 1 per controller and shaper mode (scalar runs, fjm-experiment)',
          '',
          table1_with_limit(runs),
          '',
          'The physical limit: minimum-time optimal control of eq. (7) with |u| ≤ 12 V and d known '
          '(bang-bang, 3 switches; shared/paper-notes.md). No controller with feedback margin reaches it. '
          f'{", ".join(NO_FEEDFORWARD)}: no reference feed-forward, so min-time mode plans its merges as fixed '
          '(a min-time plan leaves it behind and it diverged).',
          '',
          cost_table(runs),
          '',
          f'## Monte Carlo ({options["trials"]} trials, seed {options["seed"]}, batch engine, '
          f'{options["substeps"]} RK4 sub-steps)',
          '',
          'Each trial: m, k, J, I, l, N off by up to ±20 % from what the controller believes; Coulomb '
          '(0–1 N·m) and viscous (0–0.2 N·m·s/rad) motor friction; gear backlash 0–3 link counts; unknown '
          'encoder offsets ±2 counts; d constant in 0–50 N·m or 0–50 N·m with a sinusoid; period jitter ±10 %; '
          'a one-sample delay in half the trials. Median [5 %, 95 %] over the trials that settle (both steps).',
          '',
          montecarlo.summary_markdown(mc),
          '',
          '![Monte Carlo](montecarlo_box.png)',
          '',
          '## Robustness curves (one parameter wrong at a time, d = 50 N·m)',
          '',
          rob_lines and '\n'.join(rob_lines),
          '',
          '![robustness](robustness.png)',
          '',
          '## The cost of robustness',
          '',
          '![cost](cost_of_robustness.png)',
          '']
    (out / 'compare.md').write_text('\n'.join(md))
    doc = {'options': dict(options), 'physical_limit': PHYSICAL_LIMIT,
           'table1': [{'label': label, 'metrics': m} for label, m in runs],
           'montecarlo': {n: r['summary'] for n, r in mc.items()},
           'robustness': {'errors': list(errors), 'curves': curves}}
    (out / 'compare.json').write_text(json.dumps(_jsonable(doc), indent=1) + '\n')
    return [out / 'compare.md', out / 'compare.json', *files]


def build_parser() -> argparse.ArgumentParser:
    """Command-line options of ``fjm-compare``."""
    p = argparse.ArgumentParser(prog='fjm-compare', description='Controllers side by side on case 1: Table 1 per '
                                'controller and shaper mode, Monte Carlo robustness, robustness curves, the cost '
                                'of robustness; one markdown page with PNG figures.')
    p.add_argument('--out', default='out/compare', help='output folder (default out/compare)')
    p.add_argument('--trials', type=int, default=1000, help='Monte Carlo trials per controller (default 1000)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--controllers', nargs='+', default=None, help='default: every batch controller')
    p.add_argument('--shaper-modes', nargs='+', default=None, help='default: fixed (and min-time if configured)')
    p.add_argument('--sweep-points', type=int, default=len(SWEEP_ERRORS), help='errors from -20 %% to +20 %%')
    p.add_argument('--substeps', type=int, default=montecarlo.MC_SUBSTEPS, help='plant RK4 sub-steps in the batch')
    p.add_argument('--duration', type=float, default=None, help='s of each batch trial (default the scenario\'s 10 s)')
    p.add_argument('--distributed', action='store_true', help='run the Monte Carlo chunks on a dask LocalCluster')
    p.add_argument('--workers', type=int, default=2, help='LocalCluster workers (default 2)')
    p.add_argument('--scheduler', default=None, metavar='ADDR', help='dask scheduler address of a real cluster')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``fjm-compare``."""
    args = build_parser().parse_args(argv)
    known = available_controllers()
    controllers = args.controllers or known
    bad = [c for c in controllers if c not in known]
    if bad:
        print(f'fjm-compare: error: unknown controller(s) {", ".join(bad)}; known: {", ".join(known)}',
              file=sys.stderr)
        return 2
    modes = args.shaper_modes or shaper_modes()
    t0 = time.perf_counter()
    runs = table1_runs(controllers, modes)
    print(table1_with_limit(runs))
    mc = montecarlo.run(controllers, args.trials, args.seed, distributed=args.distributed, scheduler=args.scheduler,
                        workers=args.workers, substeps=args.substeps, duration=args.duration)
    print(montecarlo.summary_markdown(mc))
    errors = tuple(np.round(np.linspace(-0.2, 0.2, max(2, args.sweep_points)), 3))
    curves = sweep(controllers, errors, args.substeps, args.duration)
    options = {'command': 'fjm-compare ' + ' '.join(argv if argv is not None else sys.argv[1:]),
               'trials': args.trials, 'seed': args.seed, 'substeps': args.substeps, 'controllers': controllers,
               'shaper_modes': modes, 'wall_s': time.perf_counter() - t0}
    files = write_report(Path(args.out), runs, mc, curves, errors, options)
    print(f'wrote {", ".join(str(f) for f in files)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
