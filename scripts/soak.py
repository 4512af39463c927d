#!/usr/bin/env python3
"""Soak run: the closed loop through ``fjm-run`` for minutes while the machine is churned. Prints numbers.

Not part of CI (it takes the machine for ``--duration`` s). What it does:

1. Writes ``OUT/soak-case1.yaml``: the paper's case 1 repeated (setpoint pi/2 and -pi/2, a raw
   step every 5 s, d = 50 N*m) for ``--duration`` s, and runs
   ``python -m fjm_controller.runner --scenario OUT/soak-case1.yaml --duration S --out OUT --no-report``
   as a child in its own process group, with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a
   ``ROS_DOMAIN_ID`` claimed with :func:`fjm_controller.runner.claim_domain_id` (the churn
   processes use the same one).
2. Once ``fjm-run`` says the run began (the stack is up, the first reference was sent), churns
   the machine on a fixed schedule (:func:`churn_schedule`): every 5 s it starts a subscriber
   of ``/joint_states`` (this script with ``--subscriber``: a real rclpy node in a new process,
   as ``ros2 topic echo`` is) and stops it 4 s later once it has received for 1 s
   (:func:`subscriber_due`; on a loaded machine its start-up alone can take longer); for 2 s of
   every 10 s it runs a CPU hog (a busy Python loop per ``--hogs``), its phase moving 1 s each
   cycle so it meets moves and rests alike; once, in the middle of a rest, it freezes the sim for 300 ms (SIGSTOP, then
   SIGCONT).
3. Samples ``VmRSS`` of each node (``OUT/pids.json``: sim, controller, setpoint, recorder) from
   ``/proc/PID/status``: first when the run begins, then every ``--rss-period`` s.
4. After the run reads the bag (``OUT/bag``, MCAP, in one streaming pass: a 10-min bag holds
   about 1.2 million messages) and prints: faults, recoveries, transients, held and predicted
   ticks (the controller's last ``/diagnostics``; a key the controller does not publish shows
   as ``n/a``), the fault codes seen on ``/fjm/controller_state``, lost ``/joint_states``
   (samples absent from the bag's stamp sequence, against the sim's own count of skipped
   ones), the max ``|x1 - x_sp|`` at rest (from ``--settle`` s after each step to the next
   one; true state of the sim), the RSS growth of each node, and the bag's message counts
   against the topics' rates over the run. ``OUT/soak.json`` holds all of it.

Exit status: 0 when every node ran and stopped cleanly and the controller drives the motor at
the end; 1 when a node crashed (or ``fjm-run`` failed) or the controller ended in a fault; 130
when interrupted. Every process it starts is stopped and reaped by its PID (process group),
also on an error or Ctrl-C.

Usage::

    .venv/bin/python scripts/soak.py                   # 10 min (600 s)
    .venv/bin/python scripts/soak.py --duration 60     # a short end-to-end check
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

from fjm_controller.supervisor import FAULT_CODES, OTHER_FAULT

REPO = Path(__file__).resolve().parent.parent

#: Nominal rates (Hz) of the recorded topics: sim and controller at 400 Hz (control_period
#: 2.5 ms), the setpoint node's stream rate (its ``rate`` default), /diagnostics 1 Hz per node.
RATES = {'/joint_states': 400.0, '/fjm/sim/true_state': 400.0, '/fjm/motor_voltage': 400.0,
         '/fjm/controller_state': 400.0, '/fjm/disturbance_estimate': 400.0, '/fjm/reference': 100.0}
DIAGNOSTICS_RATE = 1.0
RSS_TARGET_MB = 5.0  # growth of a node's RSS over 10 min (issue 7)
CONVERGED_AFTER = 10.0  # s: rests after the first case-1 cycle (d_hat has converged)
SAMPLE_PERIOD = 0.0025  # s, the sim's /joint_states period
NODES = ('sim', 'controller', 'setpoint', 'recorder')
#: /diagnostics status names of the nodes (node names; the recorder's fixed name).
STATUS_NAMES = {'sim': 'sim', 'controller': 'synergetic', 'setpoint': 'setpoint', 'recorder': 'fjm_recorder'}
#: Names of the controller_state ``fault`` codes.
FAULT_NAMES = {code: name for name, code in FAULT_CODES.items() if code} | {OTHER_FAULT: 'other'}
#: Counters of the controller's /diagnostics the soak prints (missing ones print as n/a).
CONTROLLER_KEYS = ('state', 'fault', 'fault_policy', 'faults', 'transients', 'recoveries', 'latched_faults',
                   'held_ticks', 'predicted_ticks', 'stale_events', 'late_ticks', 'ticks', 'samples',
                   'implausible_samples', 'reference_clamps')


# -- the scenario and the churn schedule (pure) -----------------------------------------------

def case1_repeated(duration: float, half_period: float = 5.0, disturbance: float = 50.0) -> dict:
    """The paper's case 1 repeated for ``duration`` s: raw steps to pi/2 and -pi/2, one every ``half_period`` s.

    A scenario mapping of :mod:`fjm_controller.experiment` (from rest at 0; the first step is
    the paper's 0 -> pi/2, then each one is a pi rad move between pi/2 and -pi/2).
    """
    n = max(1, int(math.ceil(duration / half_period - 1e-9)))
    steps = [[round(k * half_period, 9), 'pi/2' if k % 2 == 0 else '-pi/2'] for k in range(n)]
    return {'name': 'soak-case1', 'description': f'case 1 repeated for {duration:g} s (soak run)',
            'duration': float(duration), 'disturbance': float(disturbance),
            'initial_state': [0.0, 0.0, 0.0, 0.0],
            'trajectory': {'kind': 'steps', 'steps': steps, 'initial': 0.0}}


def churn_schedule(duration: float, sub_every: float = 5.0, hog_every: float = 10.0, hog_on: float = 2.0,
                   hog_shift: float = 1.0, freeze_at: float | None = None) -> list[tuple[float, str]]:
    """Events ``(t, action)`` in run time (s from the start), sorted, all inside ``[0, duration)``.

    Actions: ``sub_start`` every ``sub_every`` s (each subscriber is stopped by
    :func:`subscriber_due`), ``hog_start`` / ``hog_stop`` (on for ``hog_on`` s of every
    ``hog_every`` s, its start moved by ``hog_shift`` s each cycle, modulo the free part of the
    cycle, so it meets every phase of the steps), ``freeze`` once at ``freeze_at`` (none when
    None). A hog that would not end before ``duration`` is not scheduled.
    """
    events = [(k * sub_every, 'sub_start') for k in range(int(math.ceil(duration / sub_every - 1e-9)))]
    free = hog_every - hog_on
    k = 0
    while True:
        start = k * hog_every + ((k * hog_shift) % free if free > 0 else 0.0)
        if start + hog_on >= duration:
            break
        events += [(start, 'hog_start'), (start + hog_on, 'hog_stop')]
        k += 1
    if freeze_at is not None and 0.0 <= freeze_at < duration:
        events.append((freeze_at, 'freeze'))
    order = {'hog_stop': 0, 'sub_start': 1, 'hog_start': 1, 'freeze': 2}
    return sorted(events, key=lambda e: (e[0], order[e[1]]))


def subscriber_due(now: float, started: float, receiving_since: float | None, life: float = 4.0,
                   hold: float = 1.0, max_life: float = 30.0) -> bool:
    """Whether a churn subscriber is to be stopped now (times in s, one clock).

    ``life`` s after its start once it has received for at least ``hold`` s, so that every
    subscriber joins the graph, takes samples and leaves it, even when a loaded machine makes
    its start-up (Python, rclpy, DDS discovery) take longer than ``life``; one that never
    receives is stopped after ``max_life`` s.
    """
    if now >= started + max_life:
        return True
    return receiving_since is not None and now >= max(started + life, receiving_since + hold)


def default_freeze_at(duration: float, half_period: float = 5.0) -> float:
    """The middle of a rest in the middle of the run: half a step period after a step."""
    k = max(0, int(duration / (2 * half_period)))
    return min(k * half_period + 0.5 * half_period, max(0.0, duration - half_period))


# -- resident memory (pure + /proc) -----------------------------------------------------------

def vmrss_kib(status_text: str) -> int | None:
    """``VmRSS`` in KiB from the text of ``/proc/PID/status`` (None when absent: a zombie)."""
    for line in status_text.splitlines():
        if line.startswith('VmRSS:'):
            parts = line.split()
            if len(parts) >= 2 and parts[1].isdigit():
                return int(parts[1])
    return None


def read_rss_kib(pid: int, proc: str = '/proc') -> int | None:
    """Resident set size of process ``pid`` in KiB, None when it has gone."""
    try:
        return vmrss_kib(Path(proc, str(pid), 'status').read_text())
    except (OSError, ValueError):
        return None


def process_start_time(pid: int, proc: str = '/proc') -> int | None:
    """Start time of ``pid`` (clock ticks since boot, field 22 of ``/proc/PID/stat``): tells a reused PID."""
    try:
        text = Path(proc, str(pid), 'stat').read_text()
    except OSError:
        return None
    fields = text.rsplit(')', 1)[-1].split()
    try:
        return int(fields[19])
    except (IndexError, ValueError):
        return None


@dataclass
class RssTrack:
    """RSS samples of one process: ``(t, KiB)``."""

    pid: int
    samples: list = field(default_factory=list)

    def add(self, t: float, kib: int | None) -> None:
        if kib is not None:
            self.samples.append((t, kib))

    def summary(self) -> dict:
        """first, last, max (MiB), growth = last - first (MiB), over how many s and samples."""
        if not self.samples:
            return {'pid': self.pid, 'samples': 0}
        first, last = self.samples[0], self.samples[-1]
        mib = 1.0 / 1024.0
        return {'pid': self.pid, 'samples': len(self.samples), 'span_s': last[0] - first[0],
                'first_MiB': first[1] * mib, 'last_MiB': last[1] * mib,
                'max_MiB': max(k for _, k in self.samples) * mib, 'growth_MiB': (last[1] - first[1]) * mib}


# -- what the bag says (pure) -----------------------------------------------------------------

def missing_samples(stamps_ns: Sequence[int], period_s: float = SAMPLE_PERIOD) -> int:
    """Samples absent from a periodic stamp sequence: sum of ``round(gap / period) - 1`` over the gaps.

    Duplicate stamps count nothing; the stamps are sorted first.
    """
    s = sorted(int(v) for v in stamps_ns)
    period_ns = period_s * 1e9
    return sum(max(0, int(round((b - a) / period_ns)) - 1) for a, b in zip(s, s[1:]))


def step_runs(times: Sequence[float], values: Sequence[float]) -> list[tuple[float, float, float]]:
    """``(first, last, value)``: the first and last time of each run of one value of a piecewise-constant signal."""
    out: list[list[float]] = []
    for t, v in zip(times, values):
        if out and v == out[-1][2]:
            out[-1][1] = float(t)
        else:
            out.append([float(t), float(t), float(v)])
    return [tuple(r) for r in out]


def rest_windows(runs: Sequence[tuple[float, float, float]], settle: float = 1.5) -> list[tuple[float, float, float]]:
    """``(start, stop, setpoint)``: from ``settle`` s after each step to the last sample before the next one.

    From the runs of :func:`step_runs` of the recorded setpoint: a bag that lost messages around a
    step moves the first and last recorded sample of a value inwards, never outwards, so a window
    never takes in a move.
    """
    return [(a + settle, b, v) for a, b, v in runs if a + settle < b]


def max_error_at_rest(t: Sequence[float], x: Sequence[float], windows: Sequence[tuple[float, float, float]],
                      exclude: Iterable[float] = (), margin: float = 1.5) -> dict:
    """The largest ``|x - setpoint|`` (rad) inside the rest windows.

    Parameters
    ----------
    t, x : sequences
        Times (s, sorted) and link angles (rad).
    windows : sequence
        ``(start, stop, setpoint)`` from :func:`rest_windows`.
    exclude : iterable of float
        Times (s) of known disturbances (the sim's freeze): the windows holding one, or starting
        less than ``margin`` s after one, are left out of ``max_excluding``.

    Returns
    -------
    dict
        ``max`` and ``t_max`` (s) over every window, ``max_excluding`` over those without an
        excluded time, ``windows`` (how many held samples), ``per_window`` (their maxima, rad).
    """
    import numpy as np
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    exclude = list(exclude)
    worst, t_worst, worst_ex, per = math.nan, math.nan, math.nan, []
    for a, b, sp in windows:
        sel = (t >= a) & (t < b) & np.isfinite(x)
        if not sel.any():
            continue
        err = np.abs(x[sel] - sp)
        i = int(np.argmax(err))
        m = float(err[i])
        per.append(m)
        if not m <= worst:  # also replaces NaN
            worst, t_worst = m, float(t[sel][i])
        if not any(a - margin <= e < b for e in exclude) and not m <= worst_ex:
            worst_ex = m
    return {'max': worst, 't_max': t_worst, 'max_excluding': worst_ex, 'windows': len(per), 'per_window': per}


def rate_table(counts: dict, window_s: float, rates: dict) -> list[dict]:
    """Message counts in the run window against ``rate * window`` (and the ratio), one row per topic."""
    rows = []
    for topic, rate in rates.items():
        n = int(counts.get(topic, 0))
        expected = rate * window_s
        rows.append({'topic': topic, 'count': n, 'rate_Hz': rate, 'expected': expected,
                     'ratio': n / expected if expected > 0 else math.nan})
    return rows


def number(text):
    """A diagnostic value as int or float where it is one, else the text."""
    try:
        return int(text)
    except (TypeError, ValueError):
        pass
    try:
        return float(text)
    except (TypeError, ValueError):
        return text


# -- reading the bag (one streaming pass) -----------------------------------------------------

def cdr_header_stamp(raw: bytes) -> int | None:
    """Header stamp (ns) of a serialised message that begins with std_msgs/Header; None unless little-endian CDR.

    The first field after the 4-byte encapsulation header is ``stamp`` (int32 sec, uint32 nanosec).
    """
    if len(raw) < 12 or raw[1] != 1:  # encapsulation CDR_LE is 0x00 0x01
        return None
    sec, nsec = struct.unpack_from('<iI', raw, 4)
    return sec * 1_000_000_000 + nsec


def cdr_float64_tail(raw: bytes, n: int) -> tuple | None:
    """The ``data`` of a serialised Float64MultiArray holding ``n`` values; None when it holds another number.

    ``data`` is the message's last field: a uint32 count, padding to 8 bytes (relative to the
    end of the encapsulation header), the float64 values. Reading it from the end skips the
    layout, which is what makes the 400 Hz topics of a 10-min bag cheap to read.
    """
    p = len(raw) - 8 * n
    if n <= 0 or p < 8 or raw[1] != 1 or (p - 4) % 8:
        return None
    for c in (p - 4, p - 8):  # the count right before the values, or before 4 bytes of padding
        if struct.unpack_from('<I', raw, c)[0] == n:
            return struct.unpack_from(f'<{n}d', raw, p)
    return None


def scan_bag(path: str | Path) -> dict:
    """What the soak needs of a bag, in one pass, without keeping the messages.

    The 400 Hz topics are read where their fields sit (:func:`cdr_header_stamp`,
    :func:`cdr_float64_tail`; the first message of each is deserialised for its labels, and any
    message that does not fit is deserialised); a streamed reference is deserialised only when
    its bytes after the stamp change; the rest through rosbags.

    Returns
    -------
    dict
        ``counts`` (all messages by topic), ``t`` / data arrays per topic as lists:
        ``js_stamp``, ``js_rx`` (ns), ``js_x1`` (NaN when the bag has the true state);
        ``ts_rx``, ``ts_t`` (sim time, s), ``ts_x1``, ``ts_d`` (true state); ``ref_rx``,
        ``ref_stamp``, ``ref_x`` (one-point references); ``cs_rx``, ``cs_fault``, ``cs_enabled``;
        ``diag``: status name -> list of ``(rx_ns, stamp_ns, level, message, values dict)``;
        ``rx``: topic -> receive times (ns) of the topics without data columns.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from fjm_controller.report import multiarray_labels

    out: dict = {'counts': {}, 'js_stamp': [], 'js_rx': [], 'js_x1': [], 'ts_rx': [], 'ts_t': [], 'ts_x1': [],
                 'ts_d': [], 'ref_rx': [], 'ref_stamp': [], 'ref_x': [], 'cs_rx': [], 'cs_fault': [], 'cs_enabled': [],
                 'diag': {}, 'rx': {}}
    # Float64MultiArray topic -> (its labels, the columns wanted, their defaults)
    arrays = {'/fjm/sim/true_state': (('ts_t', 't', math.nan), ('ts_x1', 'x1', math.nan),
                                      ('ts_d', 'd', math.nan)),
              '/fjm/controller_state': (('cs_fault', 'fault', 0.0), ('cs_enabled', 'enabled', 1.0))}
    labels: dict[str, list] = {}
    ref_tail, ref_x = None, None
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn in reader.connections:
            out['counts'][conn.topic] = out['counts'].get(conn.topic, 0) + conn.msgcount
        need_js_x1 = not any(c.topic == '/fjm/sim/true_state' for c in reader.connections)
        for conn, t_ns, raw in reader.messages():
            topic = conn.topic
            if topic == '/joint_states':
                stamp = cdr_header_stamp(raw)
                x1 = math.nan
                if stamp is None or need_js_x1:
                    msg = reader.deserialize(raw, conn.msgtype)
                    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                    names = list(msg.name)
                    x1 = float(msg.position[names.index('link_joint')]) if 'link_joint' in names else math.nan
                out['js_stamp'].append(stamp)
                out['js_rx'].append(t_ns)
                out['js_x1'].append(x1)
            elif topic in arrays:
                lab = labels.get(topic)
                data = cdr_float64_tail(raw, len(lab)) if lab else None
                if data is None:
                    msg = reader.deserialize(raw, conn.msgtype)
                    data = list(msg.data)
                    lab = labels[topic] = multiarray_labels(msg)
                row = dict(zip(lab, data))
                out['ts_rx' if topic == '/fjm/sim/true_state' else 'cs_rx'].append(t_ns)
                for column, name, default in arrays[topic]:
                    out[column].append(float(row.get(name, default)))
            elif topic == '/fjm/reference':
                if raw[12:] != ref_tail:  # the same bytes after the stamp: the same sample
                    ref_tail, ref_x = raw[12:], None
                    msg = reader.deserialize(raw, conn.msgtype)
                    if len(msg.points) == 1 and len(msg.points[0].positions):
                        names = list(msg.joint_names)
                        j = names.index('link_joint') if 'link_joint' in names else 0
                        ref_x = float(msg.points[0].positions[j])
                if ref_x is not None:
                    out['ref_rx'].append(t_ns)
                    out['ref_stamp'].append(cdr_header_stamp(raw) or t_ns)  # the sample's instant
                    out['ref_x'].append(ref_x)
            elif topic == '/diagnostics':
                msg = reader.deserialize(raw, conn.msgtype)
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                for st in msg.status:
                    out['diag'].setdefault(st.name, []).append(
                        (t_ns, stamp, int(st.level[0] if isinstance(st.level, (bytes, bytearray)) else st.level),
                         st.message, {kv.key: kv.value for kv in st.values}))
            else:  # counted only
                out['rx'].setdefault(topic, []).append(t_ns)
    return out


def fault_episodes(rx_ns: Sequence[int], codes: Sequence[float], t0_ns: int = 0) -> list[tuple[float, float, int]]:
    """``(start, length, code)`` (s from ``t0_ns``, s, code) of each run of non-zero fault codes."""
    out = []
    start = code = None
    last = None
    for t, c in zip(rx_ns, codes):
        c = int(c) if c == c else 0
        if c and start is None:
            start, code = t, c
        elif not c and start is not None:
            out.append(((start - t0_ns) * 1e-9, (t - start) * 1e-9, code))
            start = None
        last = t
    if start is not None:
        out.append(((start - t0_ns) * 1e-9, (last - start) * 1e-9, code))
    return out


def sim_clock_offsets(entries: list, window: int = 5) -> tuple | None:
    """How to put the sim's time on the wall clock, from its /diagnostics: ``(sim_time s, offset ns)`` arrays.

    Each status says the sim time of its newest sample (``sim_time``) and is stamped (wall
    clock) a little after that sample was published, later on a busy machine, never earlier.
    The offset ``stamp - sim_time`` is taken as the smallest one among ``window`` neighbouring
    statuses; it changes only where the sim did not integrate a gap (a stall of more than 1 s).
    Statuses from before the sim started (sim_time 0) are left out. None without ``sim_time``.
    """
    import numpy as np
    tau, off = [], []
    for _, stamp, _, _, values in entries:
        try:
            t = float(values['sim_time'])
        except (KeyError, ValueError):
            continue
        if t > 0.0:
            tau.append(t)
            off.append(stamp - int(round(t * 1e9)))
    if not tau:
        return None
    off = np.asarray(off, dtype=np.int64)
    half = window // 2
    smooth = np.array([off[max(0, i - half):i + half + 1].min() for i in range(off.size)], dtype=np.int64)
    return np.asarray(tau), smooth


def sim_to_wall(sim_t, offsets: tuple):
    """Wall times (ns, float) of sim times (s) with the offset of the nearest /diagnostics status."""
    import numpy as np
    tau, off = offsets
    sim_t = np.asarray(sim_t, dtype=float)
    i = np.clip(np.searchsorted(tau, sim_t), 0, tau.size - 1)
    j = np.clip(i - 1, 0, tau.size - 1)
    nearest = np.where(np.abs(tau[j] - sim_t) < np.abs(tau[i] - sim_t), j, i)
    return sim_t * 1e9 + off[nearest]


def _counter_rate(entries: list, key: str) -> float | None:
    """Growth per second of a /diagnostics counter between a node's first and last status (stamps)."""
    if len(entries) < 2:
        return None
    (_, s0, _, _, v0), (_, s1, _, _, v1) = entries[0], entries[-1]
    try:
        return (int(v1[key]) - int(v0[key])) / ((s1 - s0) * 1e-9) if s1 > s0 else None
    except (KeyError, ValueError):
        return None


def analyse(scan: dict, settle: float, freeze_wall: Sequence[float] = ()) -> dict:
    """The soak's numbers from :func:`scan_bag` output (times in the result: s from the first reference)."""
    import numpy as np
    res: dict = {'counts': scan['counts']}
    if not scan['ref_rx']:
        res['error'] = 'no /fjm/reference in the bag: the run did not start'
        return res
    t0, t_end = scan['ref_rx'][0], scan['ref_rx'][-1]
    window = (t_end - t0) * 1e-9
    res['window_s'] = window

    def in_window(ts):
        a = np.asarray(ts, dtype=np.int64)
        return int(((a >= t0) & (a <= t_end)).sum())

    # message counts in the run window against the rates
    counts = {'/joint_states': in_window(scan['js_rx']), '/fjm/sim/true_state': in_window(scan['ts_rx']),
              '/fjm/controller_state': in_window(scan['cs_rx']), '/fjm/reference': in_window(scan['ref_rx'])}
    for topic, ts in scan['rx'].items():
        counts[topic] = in_window(ts)
    res['rates'] = rate_table(counts, window, RATES)
    diag_rows = {}
    for role, name in STATUS_NAMES.items():
        entries = scan['diag'].get(name, [])
        diag_rows[role] = in_window([e[0] for e in entries])
    res['diagnostics_counts'] = rate_table(diag_rows, window, {r: DIAGNOSTICS_RATE for r in STATUS_NAMES})

    # the controller's last word
    ctl = scan['diag'].get(STATUS_NAMES['controller'], [])
    last = ctl[-1][4] if ctl else {}
    res['controller'] = {k: number(last[k]) if k in last else 'n/a' for k in CONTROLLER_KEYS}
    res['controller_status'] = (ctl[-1][2], ctl[-1][3]) if ctl else (None, 'no /diagnostics of the controller')
    eps = fault_episodes(scan['cs_rx'], scan['cs_fault'], t0)
    res['fault_episodes'] = [(round(a, 3), round(b, 3), FAULT_NAMES.get(c, str(c))) for a, b, c in eps
                             if a >= -1e-9]
    by_code: dict[str, int] = {}
    for _, _, name in res['fault_episodes']:
        by_code[name] = by_code.get(name, 0) + 1
    res['fault_codes'] = by_code
    res['ended_in_fault'] = bool(scan['cs_fault'] and scan['cs_fault'][-1])

    # lost /joint_states: samples absent from the stamp sequence, against the sim's own skips
    sim = scan['diag'].get(STATUS_NAMES['sim'], [])
    stamps = np.asarray(scan['js_stamp'], dtype=np.int64)
    lost = {'bag_count': int(stamps.size), 'absent_in_stamps': missing_samples(stamps)}
    if len(sim) >= 2:
        (_, s0, _, _, v0), (_, s1, _, _, v1) = sim[0], sim[-1]
        try:
            published = int(v1['samples']) - int(v0['samples'])
            skipped = int(v1.get('missed_samples', 0)) - int(v0.get('missed_samples', 0))
        except (KeyError, ValueError):
            published = skipped = None
        if published is not None:
            sel = stamps[(stamps > s0) & (stamps <= s1)]
            absent = missing_samples(sel)
            # the sim skips samples only after a stall > 0.25 s (never published): those are not lost
            lost.update(sim_published=published, sim_skipped=skipped, bag_between=int(sel.size),
                        absent_between=absent, lost=absent - skipped,
                        counter_difference=published - int(sel.size))
        ctl_rate = _counter_rate(ctl, 'samples')
        sim_rate = _counter_rate(sim, 'samples')
        if ctl_rate and sim_rate:
            lost['controller_took'] = ctl_rate / sim_rate
    res['joint_states'] = lost

    # max |e| at rest between moves, on publication times (a recorder that lags on a loaded machine
    # receives a step late, and the link would seem to leave its rest before the step): steps at the
    # references' stamps, the sim's true link angle at its sim time on the stamps' clock, else the
    # encoder's angle at the /joint_states stamps
    t0s = scan['ref_stamp'][0]
    changes = step_runs([(t - t0s) * 1e-9 for t in scan['ref_stamp']], scan['ref_x'])
    windows = rest_windows(changes, settle)
    offsets = sim_clock_offsets(sim)
    if scan['ts_rx'] and offsets is not None:
        t_rel = (sim_to_wall(scan['ts_t'], offsets) - t0s) * 1e-9
        x, src = scan['ts_x1'], '/fjm/sim/true_state'
    else:
        t_rel = (np.asarray(scan['js_stamp'], dtype=np.int64) - t0s) * 1e-9
        x, src = scan['js_x1'], '/joint_states'
    freeze_rel = [w - t0s * 1e-9 for w in freeze_wall]
    # the sim switches d on at the first reference it receives: a step of d in a rest is no soak effect
    d = np.asarray(scan['ts_d'], dtype=float)
    on = np.flatnonzero(np.abs(np.nan_to_num(d)) > 0)
    res['d_on_at_s'] = float(t_rel[on[0]]) if on.size and src == '/fjm/sim/true_state' else None
    events = freeze_rel + ([res['d_on_at_s']] if res['d_on_at_s'] is not None else [])
    res['rest'] = max_error_at_rest(t_rel, x, windows, exclude=events, margin=settle)
    # d_hat converges with a time constant of about 2.5 s: the rests of the first case-1 cycle show it
    later = [w for w in windows if w[0] >= CONVERGED_AFTER]
    res['rest']['after_first_cycle'] = max_error_at_rest(t_rel, x, later, exclude=events, margin=settle)
    res['rest']['source'] = src
    res['rest']['settle_s'] = settle
    res['rest']['steps'] = len(changes)
    res['freeze_at_s'] = freeze_rel
    return res


# -- the churn processes ----------------------------------------------------------------------

def subscriber_main(topic: str) -> int:
    """``--subscriber``: an rclpy node that takes ``topic`` until SIGINT/SIGTERM, then prints its count."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from sensor_msgs.msg import JointState

    rclpy.init()
    node = rclpy.create_node(f'soak_subscriber_{os.getpid()}')
    got = [0]

    def take(_msg):
        if not got[0]:
            print('receiving', flush=True)  # the soak stops it only after this
        got[0] += 1
    node.create_subscription(JointState, topic, take, 10)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        print(json.dumps({'pid': os.getpid(), 'received': got[0]}), flush=True)
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


#: A CPU hog: busy for argv[1] s (one core), then exits.
HOG = 'import sys, time\nend = time.monotonic() + float(sys.argv[1])\nwhile time.monotonic() < end:\n    pass\n'


class Group:
    """A process this script started, leading its own process group; stopped and reaped by PID."""

    def __init__(self, argv: list, env: dict, stdout=subprocess.DEVNULL):
        self.proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stdout=stdout,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        self.returncode: int | None = None
        self.log: Path | None = None

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def stop(self, timeout: float = 5.0) -> int:
        """SIGINT, then SIGTERM, then SIGKILL after ``timeout`` s each; returns the exit status."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            self.signal(sig)
            try:
                self.returncode = self.proc.wait(timeout)
                return self.returncode
            except subprocess.TimeoutExpired:
                continue
        self.returncode = self.proc.wait()
        return self.returncode


@dataclass
class Churn:
    """The churn processes and what happened to them.

    Stops run in threads (a subscriber may take a while to exit on a loaded machine), so the
    schedule keeps its time; :meth:`close` waits for all of them.
    """

    env: dict
    out: Path
    hogs: int = 1
    hog_seconds: float = 2.0
    freeze_for: float = 0.3
    sub_life: float = 4.0
    subs: list = field(default_factory=list)
    hog_procs: list = field(default_factory=list)
    stopping: list = field(default_factory=list)
    stats: dict = field(default_factory=lambda: {'subscribers_started': 0, 'subscribers': [], 'hog_runs': 0,
                                                 'freezes': []})

    def _stop_later(self, groups: list, done=None) -> None:
        def work():
            for g in groups:
                g.stop(5.0)
            if done is not None:
                done()
        th = threading.Thread(target=work, daemon=True)
        th.start()
        self.stopping.append(th)

    def sub_start(self, _pids: dict) -> None:
        path = self.out / 'churn' / f'subscriber-{self.stats["subscribers_started"]:04d}.log'
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open('wb') as log:
            g = Group([sys.executable, str(Path(__file__).resolve()), '--subscriber', '/joint_states'],
                      self.env, stdout=log)
        g.log = path
        self.subs.append({'group': g, 'started': time.monotonic(), 'receiving': None})
        self.stats['subscribers_started'] += 1

    def poll(self, force: bool = False) -> None:
        """Stop the subscribers that are due (:func:`subscriber_due`), all of them with ``force``."""
        now = time.monotonic()
        for sub in list(self.subs):
            if sub['receiving'] is None:
                try:
                    if b'receiving' in sub['group'].log.read_bytes():
                        sub['receiving'] = now
                except OSError:
                    pass
            if force or subscriber_due(now, sub['started'], sub['receiving'], self.sub_life):
                self.subs.remove(sub)
                self._stop_sub(sub, now)

    def _stop_sub(self, sub: dict, now: float) -> None:
        rec = {'ready_after_s': None if sub['receiving'] is None else sub['receiving'] - sub['started'],
               'life_s': now - sub['started'], 'received': None}
        self.stats['subscribers'].append(rec)
        g = sub['group']

        def count():
            try:
                lines = [ln for ln in g.log.read_text().splitlines() if ln.startswith('{')]
                rec['received'] = json.loads(lines[-1])['received'] if lines else None
            except (OSError, ValueError, KeyError):
                pass
        self._stop_later([g], count)

    def hog_start(self, pids: dict) -> None:
        self.hog_stop(pids)
        # each busy loop also ends on its own (1 s after it should have been stopped)
        self.hog_procs = [Group([sys.executable, '-c', HOG, str(self.hog_seconds + 1.0)], self.env)
                          for _ in range(self.hogs)]
        self.stats['hog_runs'] += 1

    def hog_stop(self, _pids: dict) -> None:
        if self.hog_procs:
            self._stop_later(self.hog_procs)
        self.hog_procs = []

    def freeze(self, pids: dict) -> None:
        """SIGSTOP the sim's process for ``freeze_for`` s, then SIGCONT (also if interrupted meanwhile)."""
        pid = pids.get('sim')
        if pid is None:
            return
        t_wall, t0 = time.time(), time.monotonic()
        try:
            os.kill(pid, signal.SIGSTOP)
        except ProcessLookupError:
            return
        try:
            time.sleep(self.freeze_for)
        finally:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        self.stats['freezes'].append({'wall': t_wall, 'length_s': time.monotonic() - t0})

    def close(self) -> None:
        """No subscriber, no hog: every process stopped and reaped."""
        self.poll(force=True)
        self.hog_stop({})
        for th in self.stopping:
            th.join()
        self.stopping = []


# -- the run ----------------------------------------------------------------------------------

def _pids(out: Path) -> dict:
    try:
        return {k: int(v) for k, v in json.loads((out / 'pids.json').read_text()).items() if v}
    except (OSError, ValueError):
        return {}


def _reader(stream, lines: queue.Queue, log_path: Path) -> None:
    with log_path.open('w') as log:
        for line in iter(stream.readline, ''):
            log.write(line)
            log.flush()
            print(line, end='', flush=True)
            lines.put(line)


def run_soak(args: argparse.Namespace) -> tuple[int, dict]:
    """Run fjm-run with the churn; returns the exit status and what was measured (before the bag)."""
    import yaml

    from fjm_controller.runner import claim_domain_id

    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    scenario = out / 'soak-case1.yaml'
    scenario.write_text(yaml.safe_dump(case1_repeated(args.duration), sort_keys=False))
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_STATIC_PEERS', None)
    lock = None
    if not env.get('ROS_DOMAIN_ID', '').strip():
        domain, lock = claim_domain_id()
        env['ROS_DOMAIN_ID'] = str(domain)
    env['PYTHONUNBUFFERED'] = '1'
    cmd = [sys.executable, '-m', 'fjm_controller.runner', '--scenario', str(scenario),
           '--duration', f'{args.duration:g}', '--out', str(out), '--no-report']
    print(f'soak: ROS_DOMAIN_ID={env["ROS_DOMAIN_ID"]} {" ".join(cmd)}', flush=True)
    freeze_at = default_freeze_at(args.duration) if args.freeze_at is None else args.freeze_at
    events = churn_schedule(args.duration, freeze_at=None if freeze_at < 0 else freeze_at)
    churn = Churn(env, out, hogs=args.hogs, freeze_for=args.freeze_for, sub_life=args.sub_life)
    rss: dict[str, RssTrack] = {}
    starts: dict[int, int | None] = {}
    info: dict = {'command': cmd, 'ros_domain_id': env['ROS_DOMAIN_ID'], 'freeze_at_s': freeze_at,
                  'hogs': args.hogs, 'load_before': os.getloadavg()}
    interrupted: list[str] = []

    def on_signal(signum, _frame):
        interrupted.append(signal.Signals(signum).name)

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    runner = None
    info['failed_starts'] = []
    try:
        for attempt in range(args.start_retries + 1):
            runner = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True, start_new_session=True)
            lines: queue.Queue = queue.Queue()
            threading.Thread(target=_reader, args=(runner.stdout, lines, out / 'fjm-run.log'), daemon=True).start()
            t_start = None
            next_rss = 0.0
            pending = list(events)
            while runner.poll() is None and not interrupted:
                try:
                    line = lines.get(timeout=0.02)
                except queue.Empty:
                    line = ''
                pids = _pids(out)
                for pid in pids.values():
                    if pid not in starts:
                        starts[pid] = process_start_time(pid)
                if t_start is None:
                    if line.startswith('fjm-run: running'):
                        t_start = time.monotonic()
                        info['run_started_wall'] = time.time()
                    continue
                now = time.monotonic() - t_start
                while pending and pending[0][0] <= now:
                    _, action = pending.pop(0)
                    getattr(churn, action)(pids)
                churn.poll()
                if now >= next_rss and now <= args.duration:
                    for name in NODES:
                        pid = pids.get(name)
                        if pid is not None:
                            rss.setdefault(name, RssTrack(pid)).add(now, read_rss_kib(pid))
                    next_rss = now + args.rss_period if now + args.rss_period < args.duration - 0.5 \
                        else args.duration - 0.3  # the last sample just before fjm-run stops the nodes
            if t_start is not None or interrupted:
                break
            # the stack did not come up (a loaded machine): keep what fjm-run said, and try again
            runner.wait()
            _reap_nodes(out, starts)
            kept = out / f'failed-start-{attempt + 1}'
            kept.mkdir(exist_ok=True)
            for name in ('logs', 'bag', 'run.json', 'fjm-run.log'):
                if (out / name).exists():
                    os.replace(out / name, kept / name)
            errors = [ln.strip() for ln in (kept / 'fjm-run.log').read_text().splitlines() if 'error' in ln] \
                if (kept / 'fjm-run.log').exists() else []
            info['failed_starts'].append({'exit': runner.returncode, 'errors': errors, 'kept': str(kept)})
            print(f'soak: the stack did not come up (attempt {attempt + 1}): {"; ".join(errors)}', flush=True)
    finally:
        churn.close()
        if runner is not None:
            if runner.poll() is None:
                runner.send_signal(signal.SIGINT)  # fjm-run stops its nodes and closes the bag
                try:
                    runner.wait(60.0)
                except subprocess.TimeoutExpired:
                    os.killpg(runner.pid, signal.SIGKILL)
                    runner.wait()
            _reap_nodes(out, starts)
        for sig, handler in old.items():
            signal.signal(sig, handler)
        if lock is not None:
            lock.unlink(missing_ok=True)
    info['runner_exit'] = runner.returncode if runner is not None else None
    info['load_after'] = os.getloadavg()
    info['interrupted'] = interrupted
    info['rss'] = {name: track.summary() for name, track in rss.items()}
    info['churn'] = churn.stats
    try:
        run = json.loads((out / 'run.json').read_text())
        info['crashed'] = run.get('crashed', [])
        info['runner_errors'] = run.get('errors', [])
    except (OSError, ValueError):
        info['crashed'], info['runner_errors'] = None, ['no run.json']
    return (130 if interrupted else 0), info


def _reap_nodes(out: Path, starts: dict) -> None:
    """Kill the process groups of nodes a killed fjm-run left behind (PIDs checked by start time)."""
    for pid in _pids(out).values():
        if starts.get(pid) is not None and process_start_time(pid) == starts[pid]:
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


def _pct(sorted_values: list, q: float) -> float:
    """Percentile ``q`` of sorted values (nearest rank), NaN when empty."""
    if not sorted_values:
        return math.nan
    return sorted_values[min(len(sorted_values) - 1, int(round(q / 100 * (len(sorted_values) - 1))))]


def _angle(v: float) -> str:
    """An error angle: mrad, or rad once it is a runaway."""
    return f'{v * 1e3:.2f} mrad' if abs(v) < 1.0 else f'{v:.4g} rad'


def _fmt(v, spec='.3g'):
    return format(v, spec) if isinstance(v, float) else str(v)


def print_report(info: dict, res: dict) -> None:
    """The numbers, as plain text."""
    p = print
    p('\n== soak: results ==')
    p(f'run window {res.get("window_s", math.nan):.1f} s; ROS_DOMAIN_ID {info["ros_domain_id"]}; '
      f'fjm-run exit {info["runner_exit"]}; crashed: {info.get("crashed") or "none"}; load average (1/5/15 min) '
      f'before {"/".join(f"{v:.1f}" for v in info.get("load_before", ()))}, '
      f'after {"/".join(f"{v:.1f}" for v in info.get("load_after", ()))}')
    for err in info.get('runner_errors') or ():
        p(f'  fjm-run error: {err}')
    for k, fs in enumerate(info.get('failed_starts') or (), 1):
        p(f'  start {k} failed (fjm-run exit {fs["exit"]}): {"; ".join(fs["errors"]) or "no error line"}; '
          f'its logs: {fs["kept"]}')
    ch = info['churn']
    subs = ch.get('subscribers', [])
    ready = sorted(r['ready_after_s'] for r in subs if r['ready_after_s'] is not None)
    lives = sorted(r['life_s'] for r in subs)
    got = [r['received'] for r in subs if r['received']]
    p(f'churn: {ch["subscribers_started"]} subscribers of /joint_states started (one every 5 s), {len(subs)} '
      f'stopped; {len(ready)} received before they were stopped ({min(got) if got else 0}-{max(got) if got else 0} '
      f'messages); start to first sample p50 {_pct(ready, 50):.1f} s, max {_pct(ready, 100):.1f} s; life p50 '
      f'{_pct(lives, 50):.1f} s, max {_pct(lives, 100):.1f} s; '
      f'{ch["hog_runs"]} CPU hog runs of {info.get("hogs", 1)} process(es); freezes of the sim: '
      + (', '.join(f'{f["length_s"] * 1e3:.0f} ms at t = {t:.1f} s'
                   for f, t in zip(ch['freezes'], res.get('freeze_at_s', []))) or 'none'))
    if 'error' in res:
        p(f'bag: {res["error"]}')
        return
    c = res['controller']
    p('controller (last /diagnostics): ' + ', '.join(f'{k} {_fmt(c[k])}' for k in CONTROLLER_KEYS))
    p(f'  status: {res["controller_status"][1]}')
    p(f'fault episodes on /fjm/controller_state: {len(res["fault_episodes"])} '
      f'({", ".join(f"{k} x{n}" for k, n in res["fault_codes"].items()) or "none"})')
    for a, b, name in res['fault_episodes'][:20]:
        p(f'  t = {a:8.3f} s  {name}  0 V for {b * 1e3:.1f} ms')
    js = res['joint_states']
    p(f'/joint_states: {js["bag_count"]} in the bag, {js["absent_in_stamps"]} absent from its stamp sequence')
    if 'sim_published' in js:
        p(f'  between the sim\'s first and last /diagnostics: {js["absent_between"]} absent from the stamps, '
          f'of which the sim skipped {js["sim_skipped"]} (missed_samples: due while it was stalled > 0.25 s, '
          f'never published) -> lost {js["lost"]}; cross-check: sim counter {js["sim_published"]} published, '
          f'bag {js["bag_between"]} ({js["counter_difference"]:+d}, +-1 at the edges)')
    if 'controller_took' in js:
        p(f'  the controller took {js["controller_took"] * 100:.2f} % of the samples (keep-last 1: a sample '
          f'overtaken by the next before the controller ran is replaced, by design)')
    r, r2 = res['rest'], res['rest']['after_first_cycle']
    p(f'max |x1 - x_sp| at rest ({r["source"]}, from {r["settle_s"]:g} s after each step to the next; '
      f'{r["windows"]} rests): {_angle(r["max"])} at t = {r["t_max"]:.2f} s; '
      f'without the rests of the sim freeze and of d switched on: {_angle(r["max_excluding"])}; after the '
      f'first {CONVERGED_AFTER:g} s (d_hat converged): {_angle(r2["max"])} at t = {r2["t_max"]:.2f} s, '
      f'{_angle(r2["max_excluding"])} without those rests')
    if res.get('d_on_at_s') is not None:
        p(f'  d switched on at t = {res["d_on_at_s"]:.2f} s of the bag (the sim does it at the first '
          f'reference it receives; the setpoint\'s first message is t = 0)')
    p('RSS of the nodes (VmRSS, first sample once the run began):')
    for name, s in info['rss'].items():
        if s.get('samples'):
            mb = s['growth_MiB'] * 1.048576
            p(f'  {name:10s} pid {s["pid"]:>7}  {s["first_MiB"]:7.1f} -> {s["last_MiB"]:7.1f} MiB '
              f'(max {s["max_MiB"]:.1f}) over {s["span_s"]:.0f} s: growth {s["growth_MiB"]:+.2f} MiB = {mb:+.2f} MB '
              f'({s["samples"]} samples; target < {RSS_TARGET_MB:g} MB in 10 min: '
              f'{"met" if mb < RSS_TARGET_MB else "MISSED"})')
        else:
            p(f'  {name:10s} no samples')
    p(f'bag message counts over the run window ({res["window_s"]:.1f} s, first to last /fjm/reference):')
    for row in res['rates'] + res['diagnostics_counts']:
        name = row['topic'] if row['topic'].startswith('/') else f'/diagnostics of {row["topic"]}'
        p(f'  {name:36s} {row["count"]:8d}  expected {row["expected"]:9.0f} at {row["rate_Hz"]:g} Hz  '
          f'({row["ratio"] * 100:6.2f} %)')


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description='Soak run of the fjm stack through fjm-run while the machine is churned.')
    p.add_argument('--duration', type=float, default=600.0, metavar='S', help='run length, s (default 600)')
    p.add_argument('--out', default='out/soak', help='output directory (fjm-run\'s bag, logs; soak.json)')
    p.add_argument('--hogs', type=int, default=1, help='busy processes of each CPU hog run (default 1)')
    p.add_argument('--freeze-at', type=float, default=None, metavar='S',
                   help='run time of the sim freeze, s (default: mid-rest in the middle of the run; < 0: none)')
    p.add_argument('--freeze-for', type=float, default=0.3, metavar='S', help='length of the sim freeze (0.3 s)')
    p.add_argument('--sub-life', type=float, default=4.0, metavar='S',
                   help='each subscriber (one started every 5 s) is stopped this long after its start, once it has '
                        'received /joint_states for 1 s (default 4 s; at most 30 s)')
    p.add_argument('--settle', type=float, default=1.5, metavar='S',
                   help='a rest begins this long after a step (default 1.5 s)')
    p.add_argument('--rss-period', type=float, default=5.0, metavar='S', help='RSS sampling period (5 s)')
    p.add_argument('--start-retries', type=int, default=2, metavar='N',
                   help='run fjm-run again up to N times when the stack does not come up (default 2; each '
                        'failed start is kept in OUT/failed-start-K and printed)')
    p.add_argument('--analyse', metavar='OUT', default=None,
                   help='only read OUT/bag and OUT/soak.json of an earlier soak and print the numbers')
    p.add_argument('--subscriber', metavar='TOPIC', default=None, help=argparse.SUPPRESS)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.subscriber:
        return subscriber_main(args.subscriber)
    if args.analyse:
        out = Path(args.analyse)
        info = json.loads((out / 'soak.json').read_text())['run']
        status = 0
    else:
        if not (args.duration > 10.0 and math.isfinite(args.duration)):
            print('soak: --duration must be more than 10 s', file=sys.stderr)
            return 2
        status, info = run_soak(args)
        out = Path(args.out)
    bag = out / 'bag'
    if (bag / 'metadata.yaml').is_file():
        t = time.monotonic()
        res = analyse(scan_bag(bag), args.settle, [f['wall'] for f in info['churn']['freezes']])
        print(f'soak: read the bag in {time.monotonic() - t:.0f} s')
    else:
        res = {'error': f'no readable bag at {bag}'}
    res.pop('counts', None)
    (out / 'soak.json').write_text(json.dumps({'run': info, 'results': res}, indent=1, default=str) + '\n')
    print_report(info, res)
    failed = []
    if info.get('crashed') is None or info['crashed']:
        failed.append(f'crashed: {info.get("crashed")}')
    if res.get('ended_in_fault') or 'error' in res:
        failed.append('the controller did not drive the motor at the end' if 'error' not in res else res['error'])
    if info.get('runner_exit') not in (0, None) and not failed:
        failed.append(f'fjm-run exited {info["runner_exit"]}')
    print('soak: ' + ('FAILED: ' + '; '.join(failed) if failed else 'every node ran to the end; the loop drives'))
    return status or (1 if failed else 0)


if __name__ == '__main__':
    sys.exit(main())
