"""Monte Carlo robustness of the controllers over the rig's uncertainty (no rclpy).

The paper claims robustness to model uncertainty; this measures it. Each trial is the paper's
case 1 (0 -> pi/2 at 0 s, -> -pi/2 at 5 s, 10 s, 12 V, encoders, Kalman observer) on a TRUE
plant that differs from what the controller believes (the config files), drawn by
:func:`draw_trials`:

* m, k, J, I, l, N each off by a factor uniform in ``1 +- spread`` (20 %), independently;
* motor friction: Coulomb uniform in [0, 1] N*m and viscous in [0, 0.2] N*m*s/rad (tanh-smoothed
  over 0.01 rad/s);
* gear backlash: total play uniform in [0, 3] link counts (0-4.7 mrad);
* encoder offsets the controller does not know: uniform in +-2 counts on each encoder;
* d over 0-50 N*m: half the trials constant (uniform), half ``c + a sin(w t + phase)`` with
  c in [0, 50], a up to 10 N*m within [0, 50], w in [0.5, 10] rad/s;
* control-period jitter: each tick instant off by up to +-10 % of T (uniform, per tick);
* a one-sample delay of the command in half the trials.

:func:`sweep_trials` moves one parameter at a time over its error range (everything else
nominal, d = 50 N*m) for the robustness curves. The trials run in :mod:`fjm_controller.batch`
(the live tick's code on arrays); the figures are those of :mod:`fjm_controller.metrics` per
trial (Ts(2 %), P.O., e_ss, TV of u). A trial *settles* when both steps settle (Ts not None).
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from fjm_description.config import PlantConfig

from . import metrics as _metrics
from .batch import BatchResult, Trials, run_distributed, simulate

#: the model parameters whose error the trials draw (PlantConfig fields)
PARAMETERS = ('m', 'k', 'J', 'I', 'l', 'N')
#: RK4 sub-steps of the plant in the Monte Carlo (fjm-experiment uses 10; 2 agree to 2e-9 rad on
#: case 1, measured in docs/robustness.md, at a fifth of the cost)
MC_SUBSTEPS = 2
#: smoothing of the Coulomb friction, rad/s (keeps the friction's stiffness within RK4's reach at 2 sub-steps)
MC_V_EPS = 0.01


def draw_trials(n: int, seed: int = 0, spread: float = 0.2, coulomb_max: float = 1.0, viscous_max: float = 0.2,
                backlash_counts: float = 3.0, offset_counts: float = 2.0, d_max: float = 50.0,
                d_amplitude_max: float = 10.0, jitter: float = 0.2, delay_share: float = 0.5,
                varying_share: float = 0.5, plant: Optional[PlantConfig] = None) -> Trials:
    """``n`` random trials of the rig's uncertainty (module docstring); reproducible from ``seed``.

    ``jitter`` is the full width of the per-tick jitter as a fraction of T (0.2: +-10 %).
    """
    p = plant or PlantConfig()
    rng = np.random.default_rng(seed)
    u = lambda lo, hi: rng.uniform(lo, hi, n)   # noqa: E731
    scales = {f'{name}_scale': u(1.0 - spread, 1.0 + spread) for name in PARAMETERS}
    link_res, motor_res = p.link_encoder.resolution, p.motor_encoder.resolution
    varying = rng.random(n) < varying_share
    d_c = u(0.0, d_max)
    room = np.minimum(d_c, d_max - d_c)
    d_a = np.where(varying, np.minimum(u(0.0, d_amplitude_max), room), 0.0)
    return Trials(n=n, **scales, coulomb=u(0.0, coulomb_max), viscous=u(0.0, viscous_max), v_eps=MC_V_EPS,
                  backlash=u(0.0, backlash_counts) * link_res,
                  link_offset=u(-offset_counts, offset_counts) * link_res,
                  motor_offset=u(-offset_counts, offset_counts) * motor_res,
                  d_const=d_c, d_amplitude=d_a, d_omega=u(0.5, 10.0), d_phase=u(0.0, 2 * math.pi),
                  jitter=np.full(n, jitter), delay=rng.random(n) < delay_share, seed=seed + 1)


def sweep_trials(errors: Sequence[float], parameters: Sequence[str] = PARAMETERS, d: float = 50.0) -> Trials:
    """One trial per (parameter, error): that parameter's true value is ``(1 + error)`` times the believed one.

    Trials are ordered parameter-major: trial ``i * len(errors) + j`` is parameter i at error j.
    """
    errors = np.asarray(errors, float)
    n = len(parameters) * len(errors)
    scales = {f'{name}_scale': np.ones(n) for name in PARAMETERS}
    for i, name in enumerate(parameters):
        scales[f'{name}_scale'][i * len(errors):(i + 1) * len(errors)] = 1.0 + errors
    return Trials(n=n, **scales, d_const=d)


def trial_metrics(res: BatchResult, scenario: str = 'paper-step') -> dict[str, np.ndarray]:
    """Per-trial figures of :func:`fjm_controller.metrics.evaluate`, as arrays over trials.

    Returns
    -------
    dict: ``settled`` (n,) bool; ``ts``, ``po``, ``ess`` (n, segments) in s, %, rad (NaN where
    not defined); ``tv`` (n,) total variation of u over the run, V; ``max_u`` (n,) V;
    ``finite`` (n,) bool (False: the trial diverged to inf/NaN)
    """
    n, nseg = res.x1.shape[1], len(res.segments)
    out = {k: np.full((n, nseg), np.nan) for k in ('ts', 'po', 'ess')}
    out.update(tv=np.full(n, np.nan), max_u=np.full(n, np.nan))
    finite = np.all(np.isfinite(res.x1), axis=0) & np.all(np.isfinite(res.u), axis=0)
    for i in range(n):
        if not finite[i]:
            continue
        t = res.t[:, i] if res.t.shape[1] > 1 else res.t[:, 0]
        m = _metrics.evaluate(t, res.x_sp, res.x1[:, i], res.u[:, i], scenario, segments=res.segments)
        for j, s in enumerate(m['segments']):
            for key, name in (('ts', 'settling_time_s'), ('po', 'overshoot_pct'), ('ess', 'steady_state_error_rad')):
                if s[name] is not None:
                    out[key][i, j] = s[name]
        out['tv'][i] = m['u_total_variation_V']
        out['max_u'][i] = m['max_abs_u_V']
    out['finite'] = finite
    out['settled'] = finite & np.all(np.isfinite(out['ts']), axis=1)
    return out


def _stats(v: np.ndarray) -> dict[str, Optional[float]]:
    v = v[np.isfinite(v)]
    if not v.size:
        return {'n': 0, 'median': None, 'p5': None, 'p95': None, 'max': None}
    p5, med, p95 = np.percentile(v, (5, 50, 95))
    return {'n': int(v.size), 'median': float(med), 'p5': float(p5), 'p95': float(p95), 'max': float(v.max())}


def summarize(m: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Share of trials that settle and the distributions (median, 5/95 %, max) over the settled ones.

    Ts and P.O. per step, |e_ss| per step, TV of u over the run.
    """
    ok = m['settled']
    out: dict[str, Any] = {'trials': int(ok.size), 'settled_share': float(ok.mean()) if ok.size else None,
                           'diverged_share': float((~m['finite']).mean()) if ok.size else None}
    for j in range(m['ts'].shape[1]):
        out[f'step{j + 1}'] = {'ts_s': _stats(m['ts'][ok, j]), 'po_pct': _stats(m['po'][ok, j]),
                               'abs_ess_rad': _stats(np.abs(m['ess'][ok, j]))}
    out['tv_V'] = _stats(m['tv'][ok])
    return out


def run(controllers: Sequence[str], n: int = 1000, seed: int = 0, *, distributed: bool = False,
        scheduler: Optional[str] = None, workers: int = 2, chunk_size: int = 500,
        substeps: int = MC_SUBSTEPS, trials: Optional[Trials] = None, **options) -> dict[str, dict]:
    """Monte Carlo of each controller on the same ``n`` trials; ``{name: {'metrics', 'summary'}}``.

    ``distributed`` (or a ``scheduler`` address) runs the chunks on dask.distributed
    (:func:`fjm_controller.batch.run_distributed`).
    """
    trials = trials or draw_trials(n, seed)
    out = {}
    for name in controllers:
        if distributed or scheduler:
            res = run_distributed(name, trials, chunk_size=chunk_size, scheduler=scheduler, workers=workers,
                                  substeps=substeps, **options)
        else:
            res = simulate(name, trials, substeps=substeps, **options)
        m = trial_metrics(res)
        out[name] = {'metrics': m, 'summary': summarize(m)}
    return out


def summary_markdown(results: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown table: per controller, share settled and median [5 %, 95 %] of Ts, P.O., |e_ss|, TV u."""
    def cell(s, scale=1.0, fmt='.3f'):
        if s['median'] is None:
            return '—'
        return f'{s["median"] * scale:{fmt}} [{s["p5"] * scale:{fmt}}, {s["p95"] * scale:{fmt}}]'

    head = ('| controller | settled | Ts step 1 (s) | Ts step 2 (s) | P.O. step 1 (%) | P.O. step 2 (%) '
            '| abs e_ss step 1 (mrad) | abs e_ss step 2 (mrad) | TV of u (V) |')
    lines = [head, '| --- ' * 9 + '|']
    for name, r in results.items():
        s = r['summary']
        share = s['settled_share']
        lines.append(f'| {name} | {100 * share:.1f} % | {cell(s["step1"]["ts_s"])} | {cell(s["step2"]["ts_s"])} '
                     f'| {cell(s["step1"]["po_pct"], fmt=".2f")} | {cell(s["step2"]["po_pct"], fmt=".2f")} '
                     f'| {cell(s["step1"]["abs_ess_rad"], 1e3, ".2f")} | {cell(s["step2"]["abs_ess_rad"], 1e3, ".2f")} '
                     f'| {cell(s["tv_V"], fmt=".0f")} |')
    return '\n'.join(lines)
