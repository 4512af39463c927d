"""Step-response and tracking metrics of a run (no rclpy), as in the paper's Table 1.

All inputs are sampled series on one time base ``t`` (s): the link angle
``x1`` (rad, the TRUE angle in offline runs), the setpoint ``x_sp`` (rad) and
the applied voltage ``u`` (V). A *segment* is one step of the setpoint,
``(t_start, t_end, from, to)``: the setpoint jumps from ``from`` to ``to`` at
``t_start`` and holds until ``t_end``.

The paper defines none of these figures beyond naming them (Table 1: Ts, P.O., e_ss; case 2: "tracks
after 0.52 s"): the 2 % band, the last-entry rule, the 1 s window for e_ss and u RMS and the 0.02 rad
tracking band are this project's choices, stated here so that runs compare.

Definitions (per segment, Δ = |to − from|, e = to − x1):

settling time Ts (s)
    The band is ``band · Δ`` (2 % by default) on either side of ``to``. Ts is
    the time from ``t_start`` after which x1 stays inside the band until the
    segment ends: the last entry into the band, located between the two
    samples around it by linear interpolation. 0 if x1 never leaves the band,
    None if the last sample of the segment is outside (never settles).
percent overshoot P.O. (%)
    The largest excursion of x1 beyond ``to`` in the direction of the step, as
    a percentage of Δ; 0 if x1 never passes ``to``.
steady-state error e_ss (rad)
    Mean of ``e = to − x1`` over the last ``rest_window`` (1 s) of the
    segment. Sign convention: positive when the link stays on the ``from``
    side of an upward step (x1 below ``to``), i.e. setpoint minus angle. Note
    that ``LoopOutput.error`` is the opposite sign (x̂1 − x_sp).
IAE, ISE (rad·s, rad²·s)
    ∫|e| dt and ∫e² dt over ``[t_start, t_end]`` (trapezoidal rule).
u RMS (V)
    RMS of u about its mean over the last ``rest_window`` of the segment: the
    chattering at rest, not the holding voltage.
u total variation (V)
    Σ|Δu| over the segment's samples, counting the jump into its first sample
    (so the kick of the step belongs to the step).

Samples of x1 belong to the closed interval ``[t_start, t_end]``: the angle at
``t_end`` is still the answer to this segment's setpoint. Samples of u belong
to ``[t_start, t_end)``: u at ``t_end`` already answers the next setpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Optional, Sequence

import numpy as np

#: The paper's Table 1 (simulation, case 1) and its case-2 figure.
PAPER_TABLE1 = (
    {'t_start': 0.0, 't_end': 5.0, 'settling_time_s': 0.495, 'overshoot_pct': 0.0,
     'steady_state_error_rad': 0.0},
    {'t_start': 5.0, 't_end': 10.0, 'settling_time_s': 0.509, 'overshoot_pct': 0.8,
     'steady_state_error_rad': 0.0},
)
PAPER_TRACKING_CONVERGED_AFTER_S = 0.52

# relative slack on segment boundaries, so t = k*dt lands on the intended side
_EPS = 1e-9


def _clean(v: Any) -> Optional[float]:
    """Plain float for JSON, None for None/NaN/inf."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _trapezoid(y: np.ndarray, x: np.ndarray) -> float:
    if y.size < 2:
        return 0.0
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))


def _arrays(**series: Any) -> dict[str, np.ndarray]:
    out = {k: np.asarray(v, dtype=float).ravel() for k, v in series.items()}
    n = {k: v.size for k, v in out.items()}
    if len(set(n.values())) != 1:
        raise ValueError(f'series of different lengths: {n}')
    t = out['t']
    if t.size and np.any(np.diff(t) < 0):
        raise ValueError('t must be non-decreasing')
    return out


def _last_entry(t: np.ndarray, e: np.ndarray, tol: float) -> Optional[float]:
    """Time after which ``|e| <= tol`` holds to the last sample (interpolated); None if it never does.

    ``t[0]`` if it holds throughout.
    """
    outside = np.abs(e) > tol
    if not outside.any():
        return float(t[0])
    k = int(np.flatnonzero(outside)[-1])
    if k == e.size - 1:
        return None
    # the crossing is at the band edge on the side e[k] was on
    edge = math.copysign(tol, e[k])
    denom = e[k] - e[k + 1]
    frac = (e[k] - edge) / denom if denom != 0 else 1.0
    frac = min(max(frac, 0.0), 1.0)
    return float(t[k] + frac * (t[k + 1] - t[k]))


@dataclass
class SegmentMetrics:
    """Metrics of one setpoint step (see the module docstring for the definitions).

    Attributes
    ----------
    t_start, t_end : s
    from_, to : rad, setpoint before and after the step
    settling_time_s : s from t_start, None if it never settles (or Δ = 0)
    overshoot_pct : %, None if Δ = 0
    steady_state_error_rad : rad, mean of to − x1 over the last rest window
    iae : rad·s
    ise : rad²·s
    u_rms_V : V, RMS of u about its mean over the last rest window
    u_total_variation_V : V, Σ|Δu| over the segment
    """

    t_start: float
    t_end: float
    from_: float
    to: float
    settling_time_s: Optional[float]
    overshoot_pct: Optional[float]
    steady_state_error_rad: Optional[float]
    iae: Optional[float]
    ise: Optional[float]
    u_rms_V: Optional[float]
    u_total_variation_V: Optional[float]

    def to_dict(self) -> dict[str, Optional[float]]:
        """The metrics.json form: keys as in the issue, NaN/inf -> None."""
        return {
            't_start': _clean(self.t_start), 't_end': _clean(self.t_end),
            'from': _clean(self.from_), 'to': _clean(self.to),
            'settling_time_s': _clean(self.settling_time_s),
            'overshoot_pct': _clean(self.overshoot_pct),
            'steady_state_error_rad': _clean(self.steady_state_error_rad),
            'iae': _clean(self.iae), 'ise': _clean(self.ise),
            'u_rms_V': _clean(self.u_rms_V),
            'u_total_variation_V': _clean(self.u_total_variation_V),
        }


def segment_metrics(t: Sequence[float], x1: Sequence[float], u: Sequence[float],
                    t_start: float, t_end: float, from_: float, to: float,
                    band: float = 0.02, rest_window: float = 1.0) -> SegmentMetrics:
    """Ts, P.O., e_ss, IAE, ISE, u RMS and u total variation of one step.

    Parameters
    ----------
    t : s, sample times (non-decreasing)
    x1 : rad, link angle at ``t``
    u : V, applied voltage at ``t`` (held until the next sample)
    t_start, t_end : s, the segment; data ending before ``t_end`` is used as far as it goes
    from_, to : rad, setpoint before and after the step
    band : settling band as a fraction of the step size |to − from| (0.02 = 2 %)
    rest_window : s, the "at rest" window at the end of the segment for e_ss and u RMS
        (the whole segment if shorter)

    Returns
    -------
    SegmentMetrics ; a figure that cannot be computed (no samples, Δ = 0) is None.
    """
    a = _arrays(t=t, x1=x1, u=u)
    t, x1, u = a['t'], a['x1'], a['u']
    eps = _EPS * max(1.0, abs(t_start), abs(t_end) if math.isfinite(t_end) else 1.0)
    xm = (t >= t_start - eps) & (t <= t_end + eps)
    um = (t >= t_start - eps) & (t < t_end - eps)
    none = SegmentMetrics(t_start, t_end, from_, to, *([None] * 7))
    if xm.sum() < 2:
        return none
    tt, e = t[xm], to - x1[xm]
    size = abs(to - from_)
    t_hi = min(t_end, float(tt[-1]))     # end of the data of this segment
    rest_x = tt >= t_hi - rest_window - eps

    settling = overshoot = None
    if size > 0.0:
        entry = _last_entry(tt, e, band * size)
        settling = None if entry is None else entry - t_start
        direction = math.copysign(1.0, to - from_)
        # beyond `to` in the direction of the step: direction*(x1 - to) = -direction*e
        overshoot = 100.0 * max(0.0, float(np.max(-direction * e))) / size

    u_rms = u_tv = None
    if um.any():
        tu, uu = t[um], u[um]
        # [t_hi - rest_window, t_hi): the same last second as for x1, without u(t_end)
        w = uu[tu >= t_hi - rest_window - eps]
        u_rms = float(np.sqrt(np.mean((w - w.mean()) ** 2)))
        idx = np.flatnonzero(um)
        lo = max(int(idx[0]) - 1, 0)   # include the kick into the first sample
        u_tv = float(np.sum(np.abs(np.diff(u[lo:int(idx[-1]) + 1]))))

    return SegmentMetrics(
        t_start=float(t_start), t_end=float(t_end), from_=float(from_), to=float(to),
        settling_time_s=settling, overshoot_pct=overshoot,
        steady_state_error_rad=float(np.mean(e[rest_x])),
        iae=_trapezoid(np.abs(e), tt), ise=_trapezoid(e * e, tt),
        u_rms_V=u_rms, u_total_variation_V=u_tv)


def tracking_converged_after(t: Sequence[float], e: Sequence[float], tol: float = 0.02) -> Optional[float]:
    """Time (s, on the clock of ``t``) after which |e| stays < ``tol`` (rad) to the end.

    The last entry into the band, linearly interpolated between the samples
    around it; ``t[0]`` if |e| is inside throughout, None if the last sample is
    outside. For the paper's case 2 ("the link tracks the desired trajectory
    after 0.52 s"); the paper gives no band, ``tol = 0.02`` rad is our choice.
    """
    a = _arrays(t=t, e=e)
    if a['t'].size == 0:
        return None
    return _last_entry(a['t'], a['e'], tol)


def step_segments(t: Sequence[float], x_sp: Sequence[float], duration: float | None = None,
                  initial: float | None = None, min_jump: float = 1e-9) -> list[tuple[float, float, float, float]]:
    """Raw setpoint jumps of a sampled setpoint series, as ``(t_start, t_end, from, to)``.

    A raw jump is a change of more than ``min_jump`` rad between two
    consecutive samples with the setpoint held on both sides (the sample
    before it equals the one before that, the sample after it equals it, up
    to ``min_jump``; the ends of the series count as held). A smooth setpoint
    (cosine, a septic move) changes at every sample and so has no raw jumps;
    use :func:`fjm_controller.trajectories.segments_of` on the trajectory for
    smoothed steps. Each jump opens a segment that ends at the next jump, or
    at ``duration`` (s; default the last sample time).

    ``initial`` is the value before ``t[0]`` (e.g. the link's initial angle):
    if it differs from ``x_sp[0]`` by more than ``min_jump``, the first sample
    opens a segment from ``initial``.
    """
    a = _arrays(t=t, x_sp=x_sp)
    t, x = a['t'], a['x_sp']
    if t.size == 0:
        return []
    end = float(t[-1]) if duration is None else float(duration)
    held = np.ones(x.size, dtype=bool)          # held[k]: x[k] == x[k-1]
    held[1:] = np.abs(np.diff(x)) <= min_jump
    starts = []   # (index, from)
    if initial is not None and abs(x[0] - initial) > min_jump and (x.size < 2 or held[1]):
        starts.append((0, float(initial)))
    for k in np.flatnonzero(~held):
        before = k < 2 or held[k - 1]
        after = k + 1 >= x.size or held[k + 1]
        if before and after:
            starts.append((int(k), float(x[k - 1])))
    out = []
    for i, (k, frm) in enumerate(starts):
        t_end = float(t[starts[i + 1][0]]) if i + 1 < len(starts) else end
        if t[k] < end:
            out.append((float(t[k]), t_end, frm, float(x[k])))
    return out


def evaluate(t: Sequence[float], x_sp: Sequence[float], x1: Sequence[float], u: Sequence[float],
             scenario: str, segments: Iterable[Sequence[float]] | None = None, tracking: bool = False,
             band: float = 0.02, rest_window: float = 1.0, tracking_tol: float = 0.02,
             steady_margin: float = 1.0) -> dict[str, Any]:
    """All metrics of a run, in the metrics.json layout.

    Parameters
    ----------
    t, x_sp, x1, u : s, rad (raw setpoint), rad (link angle), V (applied voltage)
    scenario : name written into the result
    segments : ``(t_start, t_end, from, to)`` steps; None: the raw jumps found by
        :func:`step_segments`, plus a step at ``t[0]`` from ``x1[0]`` when the
        link starts more than 0.01 rad from the first setpoint (none if ``tracking``)
    tracking : judge the run by its tracking error ``e = x_sp − x1``
    band, rest_window : see :func:`segment_metrics`
    tracking_tol : rad, band of :func:`tracking_converged_after` (paper: 0.02)
    steady_margin : s; ``tracking_max_abs_error_rad`` is the max |e| from
        ``steady_margin`` after convergence to the end (the steady state, not
        the tail of the transient that just entered the band)

    Returns
    -------
    dict with ``scenario``, ``segments`` (list of :meth:`SegmentMetrics.to_dict`),
    ``tracking_converged_after_s`` (s or None), ``u_total_variation_V`` (whole run),
    ``max_abs_u_V``, ``tracking_max_abs_error_rad`` (rad or None), and the extras
    ``duration_s``, ``tracking_tolerance_rad``, ``tracking_steady_from_s``.
    """
    a = _arrays(t=t, x_sp=x_sp, x1=x1, u=u)
    t, x_sp, x1, u = a['t'], a['x_sp'], a['x1'], a['u']
    if segments is None:
        if tracking or t.size == 0:
            segments = []
        else:
            # a link starting more than 0.01 rad away from the first setpoint is a step at t[0]
            initial = float(x1[0]) if abs(float(x_sp[0]) - float(x1[0])) > 0.01 else None
            segments = step_segments(t, x_sp, initial=initial)
    segs = [segment_metrics(t, x1, u, *seg, band=band, rest_window=rest_window).to_dict()
            for seg in segments]
    conv = max_e = steady_from = None
    if tracking and t.size:
        e = x_sp - x1
        conv = tracking_converged_after(t, e, tracking_tol)
        if conv is not None:
            steady_from = conv + steady_margin
            w = t >= steady_from
            if w.any():
                max_e = float(np.max(np.abs(e[w])))
    return {
        'scenario': scenario,
        'segments': segs,
        'tracking_converged_after_s': _clean(conv),
        'u_total_variation_V': _clean(np.sum(np.abs(np.diff(u)))) if u.size else None,
        'max_abs_u_V': _clean(np.max(np.abs(u))) if u.size else None,
        'tracking_max_abs_error_rad': _clean(max_e),
        'duration_s': _clean(t[-1] - t[0]) if t.size else None,
        'tracking_tolerance_rad': tracking_tol if tracking else None,
        'tracking_steady_from_s': _clean(steady_from),
    }


def _fmt(v: Optional[float], kind: str) -> str:
    if v is None:
        return 'not settled' if kind == 'ts' else 'n/a'
    if kind == 'ts':
        return f'{v:.3f}'
    if kind == 'po':
        return f'{v:.2f}' if v else '0'
    if kind == 'rad':
        return '0' if v == 0 else f'{v:.2e}'
    return f'{v:.3g}'


def _angle(x: float) -> str:
    for num, txt in ((math.pi, 'π'), (math.pi / 2, 'π/2'), (math.pi / 4, 'π/4')):
        if abs(abs(x) - num) < 1e-9:
            return ('−' if x < 0 else '') + txt
    return f'{x:g}'


def table1_markdown(metrics: dict | Sequence[dict], paper: bool = True,
                    labels: Sequence[str] | None = None) -> str:
    """Markdown table in the layout of the paper's Table 1, the paper's row first.

    Parameters
    ----------
    metrics : one :func:`evaluate` result, or several to put side by side (e.g.
        exact states and encoder measurement)
    paper : add the paper's row: 0.495 s / 0 % / 0 and 0.509 s / 0.8 % / 0 beside
        two steps starting at 0 s and 5 s (case 1); 0.52 s in the tracking table
        (case 2, cos t)
    labels : row labels, default the ``scenario`` of each result

    Returns
    -------
    str ; a step table when the results have segments, a tracking table when
    they have a tracking convergence time, both when both apply.
    """
    runs = [metrics] if isinstance(metrics, dict) else list(metrics)
    labels = list(labels) if labels is not None else [str(m.get('scenario', '')) for m in runs]
    out = []
    n_seg = max((len(m.get('segments') or []) for m in runs), default=0)
    if n_seg:
        ref = next(m['segments'] for m in runs if len(m.get('segments') or []) == n_seg)
        head, rule = ['|'], ['|']
        for s in ref:
            span = f'{s["t_start"]:g}–{s["t_end"]:g} s, {_angle(s["from"])} → {_angle(s["to"])}'
            head += [f' {span}: Ts (s) |', ' P.O. (%) |', ' e_ss (rad) |']
            rule += [' --- |'] * 3
        out += ['| x1 ' + ''.join(head), '| --- ' + ''.join(rule)]
        rows = []
        # the paper's row only beside the paper's two steps (0-5 s, 5-10 s)
        same = n_seg == len(PAPER_TABLE1) and all(
            abs(s['t_start'] - p['t_start']) < 0.05 for s, p in zip(ref, PAPER_TABLE1))
        if paper and same:
            cells = []
            for p in PAPER_TABLE1:
                cells += [_fmt(p['settling_time_s'], 'ts'), _fmt(p['overshoot_pct'], 'po'),
                          _fmt(p['steady_state_error_rad'], 'rad')]
            rows.append(('paper (simulation)', cells))
        for label, m in zip(labels, runs):
            segs = m.get('segments') or []
            if not segs:
                continue   # a tracking run: it goes in the tracking table
            cells = []
            for i in range(n_seg):
                s = segs[i] if i < len(segs) else None
                cells += ([_fmt(s['settling_time_s'], 'ts'), _fmt(s['overshoot_pct'], 'po'),
                           _fmt(s['steady_state_error_rad'], 'rad')] if s else ['—'] * 3)
            rows.append((label, cells))
        out += ['| ' + label + ' | ' + ' | '.join(cells) + ' |' for label, cells in rows]
    tracked = [(label, m) for label, m in zip(labels, runs)
               if m.get('tracking_tolerance_rad') is not None or m.get('tracking_converged_after_s') is not None]
    if tracked:
        if out:
            out.append('')
        # no bare '|' inside a cell: it would split the column
        out += ['| x1 | tracking: abs(e) < 0.02 rad after (s) | steady-state max abs(e) (rad) |',
                '| --- | --- | --- |']
        if paper:
            out.append(f'| paper (simulation) | {PAPER_TRACKING_CONVERGED_AFTER_S:.2f} | — |')
        for label, m in tracked:
            conv = m.get('tracking_converged_after_s')
            out.append(f'| {label} | {"never" if conv is None else f"{conv:.3f}"} | '
                       f'{_fmt(m.get("tracking_max_abs_error_rad"), "rad")} |')
    return '\n'.join(out)
