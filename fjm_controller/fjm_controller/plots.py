"""Paper-like figures of a run (Fig. 3 / Fig. 4 of the paper), matplotlib with the Agg canvas.

No window is ever opened: figures are built on :class:`matplotlib.figure.Figure`
with the Agg canvas directly, never through pyplot, so this works headless,
in threads and under any ``MPLBACKEND``. The input is a plain dict of arrays,
so an offline run (fjm_controller.experiment) and a recorded bag (the report
tool) draw the same figures.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

#: Keys :func:`plot_run` reads (all optional except ``t``), SI units.
KEYS = {
    't': 's', 'x_sp': 'rad, raw setpoint', 'x_ref': 'rad, shaped reference the law used',
    'x1': 'rad, link angle', 'x3': 'rad, motor angle', 'x2': 'rad/s', 'x4': 'rad/s',
    'u': 'V, applied voltage', 'u_unsat': 'V, before saturation', 'u_max': 'V, scalar limit',
    'd': 'N*m, true disturbance', 'd_hat': 'N*m, estimate',
}


def _get(data: Mapping, key: str, n: int) -> Optional[np.ndarray]:
    v = data.get(key)
    if v is None:
        return None
    a = np.asarray(v, dtype=float).ravel()
    if a.size != n or not np.isfinite(a).any():
        return None
    return a


def _new(title: str, ylabel: str) -> tuple[Figure, object]:
    fig = Figure(figsize=(8.0, 3.6), dpi=100, layout='constrained')
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_title(title)
    ax.set_xlabel('t (s)')
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    return fig, ax


def _save(fig: Figure, ax, path: Path, files: list) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc='best', fontsize='small')
    fig.savefig(path)
    files.append(path)


def plot_run(data: Mapping[str, Sequence[float]], out_dir: str | Path, title: str = '',
             u_max: float | None = None) -> list[Path]:
    """Write the figures of a run as PNGs into ``out_dir``; return their paths.

    Parameters
    ----------
    data : dict of equal-length arrays keyed as :data:`KEYS` (``t`` required;
        a figure whose series are all missing is skipped)
    out_dir : folder, created if needed
    title : prefix of every figure title (e.g. the scenario name)
    u_max : V, draws the ±u_max lines on the voltage figure (default ``data['u_max']``,
        else ``plant.u_max`` of the configured plant.yaml)

    Returns
    -------
    list of Path: ``angles.png`` (x1, x3 against x_sp and x_ref, Fig. 3a/4a),
    ``velocities.png`` (x2, x4), ``error.png`` (x_sp − x1), ``voltage.png``
    (u, ±u_max), ``disturbance.png`` (d̂ and the true d), those that apply.
    """
    if 't' not in data:
        raise ValueError("plot_run: data needs a 't' array")
    t = np.asarray(data['t'], dtype=float).ravel()
    n = t.size
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pre = f'{title}: ' if title else ''
    g = {k: _get(data, k, n) for k in KEYS if k not in ('t', 'u_max')}
    if u_max is None and data.get('u_max') is not None:
        u_max = float(np.ravel(data['u_max'])[0])
    if u_max is None and g['u'] is not None:
        try:   # a bag has no u_max: the limit of the configured plant
            from fjm_description.config import load_plant_config
            u_max = load_plant_config().u_max
        except Exception:  # no readable config: draw no limit lines
            u_max = None
    files: list[Path] = []

    if any(g[k] is not None for k in ('x1', 'x3', 'x_sp')):
        fig, ax = _new(pre + 'angles', 'angle (rad)')
        if g['x_sp'] is not None:
            ax.plot(t, g['x_sp'], 'k--', lw=1.0, label='x_sp (setpoint)', drawstyle='steps-post')
        if g['x_ref'] is not None and g['x_sp'] is not None and not np.allclose(g['x_ref'], g['x_sp']):
            ax.plot(t, g['x_ref'], color='0.55', lw=1.0, label='x_ref (shaped reference)')
        if g['x1'] is not None:
            ax.plot(t, g['x1'], 'C0', lw=1.4, label='x1 (link)')
        if g['x3'] is not None:
            ax.plot(t, g['x3'], 'C1', lw=1.0, label='x3 (motor)')
        _save(fig, ax, out / 'angles.png', files)

    if g['x2'] is not None or g['x4'] is not None:
        fig, ax = _new(pre + 'velocities', 'velocity (rad/s)')
        if g['x2'] is not None:
            ax.plot(t, g['x2'], 'C0', lw=1.2, label='x2 (link)')
        if g['x4'] is not None:
            ax.plot(t, g['x4'], 'C1', lw=1.0, label='x4 (motor)')
        _save(fig, ax, out / 'velocities.png', files)

    if g['x_sp'] is not None and g['x1'] is not None:
        fig, ax = _new(pre + 'error x_sp − x1', 'error (rad)')
        e = g['x_sp'] - g['x1']
        ax.plot(t, e, 'C3', lw=1.0, label='x_sp − x1')
        if g['x_ref'] is not None:
            ax.plot(t, g['x_ref'] - g['x1'], 'C2', lw=0.8, label='x_ref − x1')
        # the interesting part is the steady state, not the initial jump of a step
        tail = e[n // 2:] if n > 10 else e
        lim = max(0.05, 3.0 * float(np.nanmax(np.abs(tail)))) if np.isfinite(tail).any() else None
        if lim is not None and lim < np.nanmax(np.abs(e)):
            ax.set_ylim(-lim, lim)
        _save(fig, ax, out / 'error.png', files)

    if g['u'] is not None:
        fig, ax = _new(pre + 'motor voltage', 'u (V)')
        if g['u_unsat'] is not None:
            ax.plot(t, g['u_unsat'], color='0.6', lw=0.6, label='u before saturation')
        ax.plot(t, g['u'], 'C0', lw=1.0, label='u (applied)')
        peak = float(np.nanmax(np.abs(g['u']))) if np.isfinite(g['u']).any() else 1.0
        if u_max is not None and math.isfinite(u_max):
            ax.axhline(u_max, color='C3', ls=':', lw=1.0, label='±u_max')
            ax.axhline(-u_max, color='C3', ls=':', lw=1.0)
            peak = max(peak, u_max)
        ax.set_ylim(-1.15 * peak, 1.15 * peak)   # u before saturation may be hundreds of V
        _save(fig, ax, out / 'voltage.png', files)

    if g['d_hat'] is not None or g['d'] is not None:
        fig, ax = _new(pre + 'input disturbance', 'torque (N·m)')
        if g['d'] is not None:
            ax.plot(t, g['d'], 'k--', lw=1.0, label='d (true)')
        if g['d_hat'] is not None:
            ax.plot(t, g['d_hat'], 'C0', lw=1.2, label='d̂ (estimate)')
        _save(fig, ax, out / 'disturbance.png', files)

    return files
