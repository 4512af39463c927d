"""``fjm-report BAG --out DIR``: Table 1 metrics and figures from a rosbag2 of the fjm stack.

Reads any rosbag2 this stack produces — ``fjm-record``'s MCAP bags or
``ros2 bag record``'s sqlite3/mcap ones (rosbags reads both) — and writes

- ``DIR/metrics.json``: :func:`fjm_controller.metrics.evaluate` output (the core layout),
- ``DIR/metrics.md``: :func:`fjm_controller.metrics.table1_markdown`,
- ``DIR/*.png``: :func:`fjm_controller.plots.plot_run`,
- ``DIR/signals.csv``: the resampled signals the numbers were computed from.

Which signal comes from where:

========  =====================================================================================
x_sp      ``/fjm/reference``: a one-point message is a streamed sample (``positions`` of
          ``link_joint``, held — extrapolated with its velocity and acceleration where given, as
          the controller reads it); a multi-point message is a trajectory, sampled by
          ``time_from_start`` from its header stamp (or its receipt when the stamp is zero)
x1..x4    ``/fjm/sim/true_state`` when present; else ``/joint_states`` positions (x1 link, x3
          motor) with x2, x4 from the controller's estimates in ``/fjm/controller_state``
u         ``/fjm/motor_voltage``
d_hat     ``/fjm/disturbance_estimate``
d         the ``d`` field of ``/fjm/sim/true_state`` (sim only)
x_ref     the ``x_ref`` field of ``/fjm/controller_state`` (the shaped reference)
========  =====================================================================================

Time base: the samples of the state topic (true state, else joint states); every
other signal is held at its last received value (zero-order hold, what a
causal observer sees). Times are publication stamps where the messages carry
them — header stamps of /joint_states and /fjm/reference; the true state takes
the stamp of the /joint_states sample of its sim tick — else the bag's receive
times (``--time-base receive``: receive times only). ``t = 0`` is the first
reference message: the start of the scenario.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

REFERENCE = '/fjm/reference'
TRUE_STATE = '/fjm/sim/true_state'
JOINT_STATES = '/joint_states'
VOLTAGE = '/fjm/motor_voltage'
D_HAT = '/fjm/disturbance_estimate'
CONTROLLER_STATE = '/fjm/controller_state'
LINK_JOINT = 'link_joint'
MOTOR_JOINT = 'motor_joint'

#: Field names the controller may use for its estimated velocities, first match wins.
_X2_LABELS = ('x_hat2', 'x2_hat', 'xhat2', 'x2')
_X4_LABELS = ('x_hat4', 'x4_hat', 'xhat4', 'x4')


class ReportError(RuntimeError):
    """The bag lacks what a report needs (no state or no voltage topic)."""


def multiarray_labels(msg: Any) -> list[str]:
    """Field names of a labelled ``Float64MultiArray``.

    Accepts the layouts in use: one dimension per field (``dim[i].label``),
    or a single dimension whose label lists the fields separated by commas.
    """
    dims = list(msg.layout.dim)
    n = len(msg.data)
    if len(dims) == 1 and ',' in dims[0].label:
        return [s.strip() for s in dims[0].label.split(',')]
    if len(dims) == n and all(int(d.size) == 1 for d in dims):
        return [d.label for d in dims]
    if len(dims) >= 1 and len(dims) == n:
        return [d.label for d in dims]
    return []


def _stamp_ns(msg: Any) -> int:
    header = getattr(msg, 'header', None)
    if header is None:
        return 0
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


@dataclass
class Series:
    """Time-stamped samples of one topic: ``t`` (ns) and the messages."""

    t: list = field(default_factory=list)
    msgs: list = field(default_factory=list)


def read_bag(path: str | Path, topics: Sequence[str]) -> tuple[dict, dict]:
    """Deserialize ``topics`` of a rosbag2 into :class:`Series` by topic (bag receive times).

    Returns
    -------
    series : dict
        topic -> :class:`Series`, sorted by time.
    info : dict
        ``counts`` (messages by topic, all topics of the bag), ``custom`` (the bag's custom_data),
        ``storage`` (``mcap`` or ``sqlite3``), ``duration_s``.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if not (path / 'metadata.yaml').exists() and path.is_file():
        path = path.parent  # a .mcap/.db3 file given: its bag directory
    series: dict[str, Series] = {t: Series() for t in topics}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        counts: dict[str, int] = {}
        for conn in reader.connections:
            counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
        wanted = [c for c in reader.connections if c.topic in series]
        # an empty connection list would mean "every topic" to rosbags
        for conn, t_ns, raw in reader.messages(connections=wanted) if wanted else ():
            msg = reader.deserialize(raw, conn.msgtype)
            series[conn.topic].t.append(int(t_ns))
            series[conn.topic].msgs.append(msg)
        custom = _custom_data(path)
        storage = 'mcap' if any(path.glob('*.mcap')) else 'sqlite3' if any(path.glob('*.db3')) else ''
        info = {'counts': counts, 'custom': custom, 'storage': storage,
                'duration_s': reader.duration * 1e-9}
    for s in series.values():
        order = sorted(range(len(s.t)), key=s.t.__getitem__)
        s.t = [s.t[i] for i in order]
        s.msgs = [s.msgs[i] for i in order]
    return series, info


def _custom_data(bag: Path) -> dict[str, str]:
    """The ``custom_data`` of a bag's metadata.yaml (where the runner stores the scenario), or {}."""
    import yaml
    try:
        doc = yaml.safe_load((bag / 'metadata.yaml').read_text()) or {}
    except (OSError, yaml.YAMLError):
        return {}
    info = doc.get('rosbag2_bagfile_information', {}) if isinstance(doc, dict) else {}
    custom = info.get('custom_data') or {}
    return {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}


def _use_stamps(series: Series) -> bool:
    """Put ``series`` on its header stamps (publication times) where they are set and on the bag's clock.

    Stamps on another clock (sim time, a far-off host) are left alone: their median distance to
    the receive times is then more than 1 s.
    """
    stamps = [_stamp_ns(m) for m in series.msgs]
    pairs = [(s, t) for s, t in zip(stamps, series.t) if s > 0]
    if not pairs or abs(float(np.median([t - s for s, t in pairs]))) > 1e9:
        return False
    series.t = [s if s > 0 else t for s, t in zip(stamps, series.t)]
    order = sorted(range(len(series.t)), key=series.t.__getitem__)
    series.t = [series.t[i] for i in order]
    series.msgs = [series.msgs[i] for i in order]
    return True


def _pair_true_state(true_state: Series, joint_states: Series, tolerance: float = 5e-3) -> bool:
    """Give each true-state sample the stamp of the /joint_states sample the sim published with it.

    The sim publishes both in one tick, so the k-th messages belong together (up to a shift of a
    sample or two where a recording began). The pairing is taken only if the encoder angle and
    the true angle agree within ``tolerance`` rad at every pair — a shifted pairing fails that
    as soon as the link moves.
    """
    if not true_state.msgs or not joint_states.msgs:
        return False
    labels = multiarray_labels(true_state.msgs[-1])
    if 'x1' not in labels:
        return False
    i = labels.index('x1')
    x_true = np.array([m.data[i] if len(m.data) > i else np.nan for m in true_state.msgs])
    x_enc = _joint_columns(joint_states)['x1']
    best = None
    for shift in range(-2, 3):  # true_state[k] <-> joint_states[k + shift]
        lo, hi = max(0, -shift), min(len(x_true), len(x_enc) - shift)
        if hi - lo < 0.9 * len(x_true):
            continue
        err = float(np.nanmax(np.abs(x_true[lo:hi] - x_enc[lo + shift:hi + shift])))
        if err <= tolerance and (best is None or err < best[0]):
            best = (err, shift, lo, hi)
    if best is None:
        return False
    _, shift, lo, hi = best
    true_state.t = [joint_states.t[k + shift] for k in range(lo, hi)]
    true_state.msgs = true_state.msgs[lo:hi]
    return True


def _hold(t_src: np.ndarray, v_src: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Zero-order hold of samples ``(t_src, v_src)`` at ``t_dst``; NaN before the first sample."""
    out = np.full(t_dst.shape, np.nan)
    if len(t_src) == 0:
        return out
    idx = np.searchsorted(t_src, t_dst, side='right') - 1
    ok = idx >= 0
    out[ok] = np.asarray(v_src, dtype=float)[idx[ok]]
    return out


def _reference_on(series: Series, t_grid_ns: np.ndarray) -> np.ndarray:
    """x_sp at the grid times from ``/fjm/reference`` messages (streamed samples or trajectories).

    A one-point message (a streamed sample) holds until the next one, extrapolated with its
    velocity and acceleration where given (``p + v tau + a tau^2/2``, as the controller does). A
    multi-point message is sampled with
    :class:`fjm_controller.trajectories.PointTrajectory` from its header stamp (its receipt when
    the stamp is zero), as the controller does; a message it refuses gives NaN (not evaluated).
    """
    out = np.full(t_grid_ns.shape, np.nan)
    if not series.t:
        return out
    t_msg = np.asarray(series.t, dtype=np.int64)
    idx = np.searchsorted(t_msg, t_grid_ns, side='right') - 1
    value = np.full(len(series.msgs), np.nan)
    vel = np.zeros(len(series.msgs))
    acc = np.zeros(len(series.msgs))
    multi = []
    for k, msg in enumerate(series.msgs):
        names = list(msg.joint_names)
        j = names.index(LINK_JOINT) if LINK_JOINT in names else 0
        if len(msg.points) == 1:
            pt = msg.points[0]
            value[k] = pt.positions[j] if len(pt.positions) > j else np.nan
            vel[k] = pt.velocities[j] if len(pt.velocities) > j else 0.0
            acc[k] = pt.accelerations[j] if len(pt.accelerations) > j else 0.0
        elif len(msg.points) > 1:
            multi.append((k, j))
    ok = idx >= 0
    # a streamed sample holds as p + v tau + a tau^2/2 until the next, as the controller reads it
    # (a raw step has v = a = 0 and holds flat)
    tau = np.where(ok, (t_grid_ns - t_msg[np.maximum(idx, 0)]) * 1e-9, 0.0)
    k_ok = idx[ok]
    out[ok] = value[k_ok] + vel[k_ok] * tau[ok] + 0.5 * acc[k_ok] * tau[ok] ** 2
    if multi:
        from fjm_controller.trajectories import PointTrajectory
    for k, j in multi:
        sel = idx == k
        if not sel.any():
            continue
        pts = series.msgs[k].points
        vel = [p.velocities[j] for p in pts] if all(len(p.velocities) > j for p in pts) else None
        acc = [p.accelerations[j] for p in pts] \
            if vel is not None and all(len(p.accelerations) > j for p in pts) else None
        try:
            traj = PointTrajectory([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in pts],
                                   [p.positions[j] if len(p.positions) > j else math.nan for p in pts],
                                   vel, acc)
        except ValueError:
            continue
        start = _stamp_ns(series.msgs[k]) or int(t_msg[k])
        out[sel] = [traj.sample((tg - start) * 1e-9).position for tg in t_grid_ns[sel]]
    return out


def _multiarray_columns(series: Series) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Times (ns) and one array per label of a labelled Float64MultiArray topic."""
    if not series.msgs:
        return np.zeros(0, dtype=np.int64), {}
    labels = multiarray_labels(series.msgs[-1])
    cols: dict[str, list] = {name: [] for name in labels}
    for msg in series.msgs:
        data = list(msg.data)
        for i, name in enumerate(labels):
            cols[name].append(data[i] if i < len(data) else math.nan)
    return np.asarray(series.t, dtype=np.int64), {k: np.asarray(v, dtype=float) for k, v in cols.items()}


def _joint_columns(series: Series) -> dict[str, np.ndarray]:
    x1, x3 = [], []
    for msg in series.msgs:
        names = list(msg.name)
        pos = list(msg.position)
        x1.append(pos[names.index(LINK_JOINT)] if LINK_JOINT in names else (pos[0] if pos else math.nan))
        x3.append(pos[names.index(MOTOR_JOINT)] if MOTOR_JOINT in names
                  else (pos[1] if len(pos) > 1 else math.nan))
    return {'x1': np.asarray(x1, dtype=float), 'x3': np.asarray(x3, dtype=float)}


def _first(cols: dict[str, np.ndarray], names: Sequence[str]):
    for n in names:
        if n in cols:
            return cols[n]
    return None


def signals_from_bag(path: str | Path, time_base: str = 'stamp',
                     start: float | None = None, duration: float | None = None) -> tuple[dict, dict]:
    """The run's signals on one time base, as :func:`fjm_controller.plots.plot_run` takes them.

    Parameters
    ----------
    path : path
        rosbag2 directory (or its storage file).
    time_base : {'stamp', 'receive'}
        ``stamp`` (default): publication times where the messages carry them — header stamps of
        /joint_states and /fjm/reference, and for /fjm/sim/true_state the stamp of the
        /joint_states sample of the same sim tick — else receive times. Immune to a recorder
        that lags on a loaded machine. ``receive``: the bag's receive times for everything.
    start : float, optional
        Start of the run, s after the first message of the bag; default: the first reference message.
    duration : float, optional
        Keep ``0 <= t <= duration`` (s) only.

    Returns
    -------
    data : dict
        numpy arrays ``t`` (s from the start), ``x_sp``, ``x1``, ``u`` and, when in the bag,
        ``x_ref``, ``x2``, ``x3``, ``x4``, ``d_hat``, ``d``.
    info : dict
        As :func:`read_bag`, plus ``state_source`` and ``t0_ns``.

    Raises
    ------
    ReportError
        No state topic, no voltage, or nothing left in the window.
    """
    topics = [REFERENCE, TRUE_STATE, JOINT_STATES, VOLTAGE, D_HAT, CONTROLLER_STATE]
    series, info = read_bag(path, topics)
    info['time_base'] = {}
    if time_base == 'stamp':
        for topic in (JOINT_STATES, REFERENCE):
            if _use_stamps(series[topic]):
                info['time_base'][topic] = 'header stamp'
        if info['time_base'].get(JOINT_STATES) and _pair_true_state(series[TRUE_STATE], series[JOINT_STATES]):
            info['time_base'][TRUE_STATE] = 'stamp of the /joint_states sample of the same sim tick'
    ts_t, ts_cols = _multiarray_columns(series[TRUE_STATE])
    cs_t, cs_cols = _multiarray_columns(series[CONTROLLER_STATE])
    if len(ts_t) and 'x1' in ts_cols:
        info['state_source'] = TRUE_STATE
        base = ts_t
        states = {k: ts_cols[k] for k in ('x1', 'x2', 'x3', 'x4', 'd') if k in ts_cols}
    elif series[JOINT_STATES].t:
        info['state_source'] = JOINT_STATES
        base = np.asarray(series[JOINT_STATES].t, dtype=np.int64)
        states = _joint_columns(series[JOINT_STATES])
        for name, labels in (('x2', _X2_LABELS), ('x4', _X4_LABELS)):
            col = _first(cs_cols, labels)
            if col is not None:
                states[name] = _hold(cs_t, col, base)
    else:
        raise ReportError(f'{path}: neither {TRUE_STATE} nor {JOINT_STATES} holds messages')
    if not series[VOLTAGE].t:
        raise ReportError(f'{path}: no {VOLTAGE} messages')

    all_t = [s.t[0] for s in series.values() if s.t]
    if start is not None:
        t0 = min(all_t) + int(start * 1e9)
    elif series[REFERENCE].t:
        t0 = series[REFERENCE].t[0]
    else:
        t0 = int(base[0])
    info['t0_ns'] = int(t0)

    data: dict[str, np.ndarray] = {'x_sp': _reference_on(series[REFERENCE], base)}
    data.update(states)
    u = series[VOLTAGE]
    data['u'] = _hold(np.asarray(u.t, dtype=np.int64), [m.data for m in u.msgs], base)
    if series[D_HAT].t:
        dh = series[D_HAT]
        data['d_hat'] = _hold(np.asarray(dh.t, dtype=np.int64), [m.data for m in dh.msgs], base)
    if 'x_ref' in cs_cols:
        data['x_ref'] = _hold(cs_t, cs_cols['x_ref'], base)

    # when the streamed setpoint changed, s from t0: a step starts when its message arrived,
    # not at the next state sample
    changes = []
    ref = series[REFERENCE]
    prev = None
    for t_ns, msg in zip(ref.t, ref.msgs):
        value = msg.points[0].positions[0] if len(msg.points) == 1 and len(msg.points[0].positions) else None
        if value is not None and value != prev:
            changes.append((t_ns - t0) * 1e-9)
        prev = value
    info['reference_changes_s'] = changes
    # the setpoint before the first step: what the controller holds until a reference arrives,
    # the measured (quantised) link angle just before t0 — not the true angle
    info['initial_setpoint'] = None
    js = series[JOINT_STATES]
    k = int(np.searchsorted(np.asarray(js.t, dtype=np.int64), t0, side='left')) - 1
    if k >= 0:
        info['initial_setpoint'] = float(_joint_columns(Series([js.t[k]], [js.msgs[k]]))['x1'][0])

    # A bag whose first reference is not the run's first (the recorder matched the setpoint late)
    # shows as a controller already moving to a setpoint before it.
    info['missed_start'] = ''
    if 'x_ref' in cs_cols and series[REFERENCE].t and start is None:
        before = (cs_t >= t0 - 1_000_000_000) & (cs_t < t0)
        if before.any():
            moved = float(np.ptp(cs_cols['x_ref'][before]))
            if moved > 1e-3:
                info['missed_start'] = (f'the controller\'s reference moved {moved:.3g} rad in the second before the '
                                        f'first recorded {REFERENCE} message: the bag lacks the start of the run')

    # controller faults inside the run (a latched fault means 0 V: the numbers are not the law's)
    info['controller_faults'] = []
    if 'fault' in cs_cols:
        tc = (cs_t - t0) * 1e-9
        inside = (tc >= 0.0) & ((tc <= duration + 1e-9) if duration is not None else True)
        code = np.nan_to_num(cs_cols['fault'])
        rising = np.flatnonzero(inside & (code != 0) & (np.concatenate(([0.0], code[:-1])) == 0))
        info['controller_faults'] = [(float(tc[i]), int(code[i])) for i in rising]

    t = (base - t0) * 1e-9
    keep = t >= 0.0
    if duration is not None:
        keep &= t <= duration + 1e-9
    # The metrics need the setpoint, the link angle and the voltage at every sample.
    keep &= np.isfinite(data['x_sp']) & np.isfinite(data['x1']) & np.isfinite(data['u'])
    if not keep.any():
        raise ReportError(f'{path}: no sample with setpoint, link angle and voltage in the window')
    out = {'t': t[keep]}
    out.update({k: v[keep] for k, v in data.items()})
    return out, info


@dataclass
class Report:
    """What :func:`make_report` wrote."""

    metrics: dict
    markdown: str
    out_dir: Path
    figures: list
    info: dict


def _is_tracking(x_sp: np.ndarray) -> bool:
    """A setpoint that changes at most samples (a streamed moving target) is a tracking task.

    Steps change a handful of times; a streamed cosine changes at every sample.
    """
    if x_sp.size < 3:
        return False
    changes = int(np.count_nonzero(np.abs(np.diff(x_sp)) > 1e-9))
    return changes > 0.5 * (x_sp.size - 1)


def _detected_steps(data: dict, changes: Sequence[float], duration: float | None,
                    initial: float | None = None) -> list:
    """Raw setpoint steps of the recorded run, each starting when its reference message arrived.

    :func:`fjm_controller.metrics.step_segments` finds the jumps on the state samples; the jump's
    own message time (at most one sample earlier) is its start, so Ts is not short by up to a period.
    ``initial`` is the setpoint before the first message (default: the first link angle).
    """
    from fjm_controller import metrics
    t = data['t']
    end = float(t[-1]) if duration is None else min(float(duration), float(t[-1]))
    initial = float(data['x1'][0]) if initial is None or not math.isfinite(initial) else initial
    segs = metrics.step_segments(t, data['x_sp'], duration=end, initial=initial)
    out = []
    for t_start, t_end, a, b in segs:
        earlier = [c for c in changes if t_start - 0.05 <= c <= t_start + 1e-9]
        if earlier:
            t_start = max(0.0, earlier[-1])
        out.append((t_start, t_end, a, b))
    for i in range(len(out) - 1):  # each segment ends where the next begins
        out[i] = (out[i][0], out[i + 1][0], out[i][2], out[i][3])
    return out


def _as_bool(text: Any) -> bool | None:
    if isinstance(text, bool) or text is None:
        return text
    return str(text).strip().lower() in ('1', 'true', 'yes', 'on')


def make_report(bag: str | Path, out_dir: str | Path, scenario: str | None = None,
                tracking: bool | None = None, time_base: str = 'stamp',
                start: float | None = None, duration: float | None = None,
                segments: Sequence[Sequence[float]] | None = None, title: str | None = None) -> Report:
    """Compute the Table 1 metrics of a bag and write metrics.json, metrics.md, signals.csv and figures.

    ``scenario``, ``tracking``, ``duration`` and ``segments`` (``(t_start, t_end, from, to)`` steps,
    s from the start and rad) default to what the runner stored in the bag's custom_data
    (``fjm.scenario``, ``fjm.tracking``, ``fjm.duration``, ``fjm.segments``); else the scenario is the
    bag's name, steps are found in the setpoint by :func:`fjm_controller.metrics.step_segments`, and
    a setpoint that changes at most samples counts as a tracking task.
    """
    from fjm_controller import metrics, plots

    bag = Path(bag)
    out_dir = Path(out_dir)
    _, meta = read_bag(bag, [])
    custom = meta['custom']
    if duration is None and custom.get('fjm.duration'):
        duration = float(custom['fjm.duration'])
    data, info = signals_from_bag(bag, time_base=time_base, start=start, duration=duration)
    scenario = scenario or custom.get('fjm.scenario') or bag.name
    if tracking is None:
        tracking = _as_bool(custom.get('fjm.tracking'))
    if segments is None and custom.get('fjm.segments'):
        segments = json.loads(custom['fjm.segments'])
    if tracking is None:
        tracking = _is_tracking(data['x_sp'])
    if segments is None and not tracking:
        segments = _detected_steps(data, info['reference_changes_s'], duration, info['initial_setpoint'])
    if segments is not None:
        # a segment that starts after the data ends has no samples to judge
        segments = [tuple(float(v) for v in seg) for seg in segments if float(seg[0]) < data['t'][-1]]
        segments = [(a, min(b, float(data['t'][-1])), f, g) for a, b, f, g in segments]
    result = metrics.evaluate(data['t'], data['x_sp'], data['x1'], data['u'], scenario,
                              segments=segments, tracking=tracking)
    markdown = metrics.table1_markdown(result)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / 'metrics.json').write_text(json.dumps(result, indent=2, default=_json_default) + '\n')
    (out_dir / 'metrics.md').write_text(markdown if markdown.endswith('\n') else markdown + '\n')
    with (out_dir / 'signals.csv').open('w', newline='') as f:
        cols = list(data)
        w = csv.writer(f)
        w.writerow(cols)
        for row in zip(*(data[c] for c in cols)):
            w.writerow([f'{v:.9g}' for v in row])
    figures = plots.plot_run(data, out_dir, title or f'{scenario} ({bag.name})')
    info['counts'] = meta['counts']
    return Report(result, markdown, out_dir, list(figures), info)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f'{type(obj).__name__} is not JSON serialisable')


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='fjm-report',
        description='Table 1 metrics (metrics.json, metrics.md) and PNG figures from a rosbag2 of the fjm stack '
                    '(fjm-record or ros2 bag record; sqlite3 or mcap).')
    p.add_argument('bag', help='rosbag2 directory')
    p.add_argument('--out', required=True, help='directory for metrics.json, metrics.md, signals.csv, figures')
    p.add_argument('--scenario', default=None, help='scenario name in the metrics (default: from the bag)')
    g = p.add_mutually_exclusive_group()
    g.add_argument('--tracking', dest='tracking', action='store_true', default=None,
                   help='evaluate as a tracking task (case 2)')
    g.add_argument('--steps', dest='tracking', action='store_false', help='evaluate per setpoint step (case 1)')
    p.add_argument('--time-base', choices=('stamp', 'receive'), default='stamp',
                   help='stamp (default): publication stamps where the messages carry them, else receive '
                        'times; receive: the bag receive times only')
    p.add_argument('--start', type=float, default=None, metavar='S',
                   help='start of the run, s after the bag starts (default: first /fjm/reference message)')
    p.add_argument('--duration', type=float, default=None, metavar='S', help='evaluate S seconds from the start')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``fjm-report``."""
    args = build_parser().parse_args(argv)
    try:
        rep = make_report(args.bag, args.out, scenario=args.scenario, tracking=args.tracking,
                          time_base=args.time_base, start=args.start, duration=args.duration)
    except (ReportError, FileNotFoundError) as exc:
        print(f'fjm-report: {exc}', file=sys.stderr)
        return 1
    except Exception as exc:
        if type(exc).__name__ in ('AnyReaderError', 'ReaderError'):
            print(f'fjm-report: cannot read {args.bag}: {exc}', file=sys.stderr)
            return 1
        raise
    print(rep.markdown.rstrip())
    if rep.info.get('missed_start'):
        print(f'fjm-report: warning: {rep.info["missed_start"]}', file=sys.stderr)
    for t, code in rep.info.get('controller_faults', []):
        print(f'fjm-report: warning: the controller latched fault {code} at t = {t:.3f} s (0 V from then on)',
              file=sys.stderr)
    print(f'fjm-report: wrote {rep.out_dir}/metrics.json, metrics.md, signals.csv and '
          f'{len(rep.figures)} figures (state from {rep.info["state_source"]})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
