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
          ``link_joint``); a multi-point message is a trajectory, sampled by ``time_from_start``
          from its header stamp (or its receipt when the stamp is zero)
x1..x4    ``/fjm/sim/true_state`` when present; else ``/joint_states`` positions (x1 link, x3
          motor) with x2, x4 from the controller's estimates in ``/fjm/controller_state``
u         ``/fjm/motor_voltage``
d_hat     ``/fjm/disturbance_estimate``
d         the ``d`` field of ``/fjm/sim/true_state`` (sim only)
x_ref     the ``x_ref`` field of ``/fjm/controller_state`` (the shaped reference)
========  =====================================================================================

Time base: the samples of the state topic (true state, else joint states); every
other signal is held at its last received value (zero-order hold, what a
causal observer sees). Times are the bag's receive times, or header stamps
where a message has them (``--time-base stamp``). ``t = 0`` is the first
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


def read_bag(path: str | Path, topics: Sequence[str], time_base: str = 'receive') -> tuple[dict, dict]:
    """Deserialize ``topics`` of a rosbag2 into :class:`Series` by topic.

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
            if time_base == 'stamp':
                s = _stamp_ns(msg)
                t_ns = s if s > 0 else t_ns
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

    Each message holds until the next one. A multi-point message is sampled with
    :class:`fjm_controller.trajectories.PointTrajectory` from its header stamp (its receipt when
    the stamp is zero), as the controller does; a message it refuses gives NaN (not evaluated).
    """
    out = np.full(t_grid_ns.shape, np.nan)
    if not series.t:
        return out
    t_msg = np.asarray(series.t, dtype=np.int64)
    idx = np.searchsorted(t_msg, t_grid_ns, side='right') - 1
    value = np.full(len(series.msgs), np.nan)
    multi = []
    for k, msg in enumerate(series.msgs):
        names = list(msg.joint_names)
        j = names.index(LINK_JOINT) if LINK_JOINT in names else 0
        if len(msg.points) == 1:
            pos = msg.points[0].positions
            value[k] = pos[j] if len(pos) > j else np.nan
        elif len(msg.points) > 1:
            multi.append((k, j))
    ok = idx >= 0
    out[ok] = value[idx[ok]]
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


def signals_from_bag(path: str | Path, time_base: str = 'receive',
                     start: float | None = None, duration: float | None = None) -> tuple[dict, dict]:
    """The run's signals on one time base, as :func:`fjm_controller.plots.plot_run` takes them.

    Parameters
    ----------
    path : path
        rosbag2 directory (or its storage file).
    time_base : {'receive', 'stamp'}
        Receive times of the bag, or header stamps where messages have them.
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
    series, info = read_bag(path, topics, time_base)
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


def _detected_steps(data: dict, changes: Sequence[float], duration: float | None) -> list:
    """Raw setpoint steps of the recorded run, each starting when its reference message arrived.

    :func:`fjm_controller.metrics.step_segments` finds the jumps on the state samples; the jump's
    own message time (at most one sample earlier) is its start, so Ts is not short by up to a period.
    """
    from fjm_controller import metrics
    t = data['t']
    end = float(t[-1]) if duration is None else min(float(duration), float(t[-1]))
    segs = metrics.step_segments(t, data['x_sp'], duration=end, initial=float(data['x1'][0]))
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
                tracking: bool | None = None, time_base: str = 'receive',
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
        segments = _detected_steps(data, info['reference_changes_s'], duration)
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
    p.add_argument('--time-base', choices=('receive', 'stamp'), default='receive',
                   help='bag receive times (default) or header stamps where present')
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
    print(f'fjm-report: wrote {rep.out_dir}/metrics.json, metrics.md, signals.csv and '
          f'{len(rep.figures)} figures (state from {rep.info["state_source"]})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
