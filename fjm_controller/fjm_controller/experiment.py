"""Offline experiments: ``fjm-experiment`` (no rclpy).

Runs a scenario in closed loop exactly as docs/architecture.md describes it:
the plant :class:`fjm_sim.plant.Plant` (RK4, 10 sub-steps per control
period), the encoders :class:`fjm_sim.encoder.Encoder` (``--measurement
encoder``) or the true angles and state (``--measurement exact``, estimator
'exact'), and :class:`fjm_controller.loop.ControlLoop`, the code the
controller node runs. It writes ``DIR/run.csv``, ``DIR/metrics.json`` and the
figures, and prints the Table 1 line(s).

A scenario is a YAML file (``fjm_controller/scenarios/*.yaml``; the named
scenarios ``paper-step``, ``paper-cosine``, ... are those files)::

    name: paper-step                 # default: the file name
    description: free text
    duration: 10                     # s (numbers may be written pi/2, 4*pi)
    trajectory: {kind: steps, steps: [[0, pi/2], [5, -pi/2]], initial: 0}
                                     # fjm_controller.trajectories.trajectory_from_spec
    disturbance: 50                  # N*m, or {kind: step, time: 3, after: 50}
                                     # (fjm_sim.disturbance.from_spec)
    friction: {coulomb: 0.5, viscous: 0.1}   # N*m, N*m*s/rad on the motor (optional)
    initial_state: [0, 0, 0, 0]      # rad, rad/s, rad, rad/s
    controller: synergetic           # synergetic | synergetic-nonadaptive | pid | lqr
    measurement: encoder             # encoder | exact
    tracking: false                  # judge by tracking error (default: no steps in the trajectory)
    parameters:                      # dotted overrides of fjm_description/config/*.yaml
      synergetic.manifold: tracking
      shaper.enabled: false

Command-line options override the file.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import difflib
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import yaml

from fjm_description.config import (ConfigError, config_path, default_parameters, lqr_from_parameters,
                                    pid_from_parameters, plant_from_parameters, read_parameters,
                                    synergetic_from_parameters)
from fjm_description.limits import load_limits
from fjm_sim.disturbance import from_spec
from fjm_sim.encoder import Encoder
from fjm_sim.plant import EndStops, Friction, Plant

from . import metrics as _metrics
from .trajectories import parse_number, segments_of, trajectory_from_spec

PACKAGE = 'fjm_controller'
CONTROLLERS = ('synergetic', 'synergetic-nonadaptive', 'pid', 'lqr')
MEASUREMENTS = ('encoder', 'exact')
ESTIMATORS = ('kalman', 'levant', 'difference')
MANIFOLDS = ('printed', 'tracking')
SHAPER_MODES = ('fixed', 'min-time')
SUBSTEPS = 10   # RK4 sub-steps per control period (docs/architecture.md)

SCENARIO_KEYS = ('name', 'description', 'duration', 'trajectory', 'disturbance', 'friction',
                 'initial_state', 'controller', 'measurement', 'tracking', 'parameters')

#: Columns of run.csv. x1..x4 are the TRUE plant states; y1, y3 what the controller measured;
#: x_sp the raw setpoint, x_ref (and its velocity v_ref) the shaped reference the law used.
CSV_COLUMNS = ('t', 'x_sp', 'x_ref', 'v_ref', 'x1', 'x2', 'x3', 'x4', 'y1', 'y3',
               'x1_hat', 'x2_hat', 'x3_hat', 'x4_hat', 'u', 'u_unsat', 'saturated', 'd', 'd_hat',
               'psi1', 'psi2', 'psi3')


class ScenarioError(ValueError):
    """A scenario (file, name or option) is invalid; the message names the key."""


# --- scenarios -----------------------------------------------------------------------------

def scenarios_dir() -> Path:
    """Folder of the scenario files: the installed share (ament index), else the source tree's."""
    try:
        from ament_index_python.packages import get_package_share_directory
        share = Path(get_package_share_directory(PACKAGE)) / 'scenarios'
        if share.is_dir():
            return share
    except Exception:  # not installed with colcon, or ament_index not importable
        pass
    return Path(__file__).resolve().parent.parent / 'scenarios'


def scenario_names() -> list[str]:
    """Names of the scenarios shipped with the package (``paper-step``, ``paper-cosine``, ...)."""
    return sorted(p.stem for p in scenarios_dir().glob('*.yaml'))


@dataclass
class Scenario:
    """A validated scenario (see the module docstring for the file format)."""

    name: str
    source: str
    duration: float                 # s
    trajectory_spec: dict
    trajectory: Any
    disturbance_spec: Any
    disturbance: Any
    friction_spec: Optional[dict]
    friction: Optional[Friction]
    initial_state: tuple            # (rad, rad/s, rad, rad/s)
    parameters: dict                # dotted overrides
    controller: Optional[str] = None
    measurement: Optional[str] = None
    tracking: Optional[bool] = None
    description: str = ''


def _flatten(tree: Mapping, prefix: str, out: dict) -> None:
    for k, v in tree.items():
        if isinstance(v, Mapping):
            _flatten(v, f'{prefix}{k}.', out)
        else:
            out[f'{prefix}{k}'] = v


def _choice(value: Any, key: str, choices: Sequence[str], source: str) -> Optional[str]:
    if value is None:
        return None
    if value not in choices:
        raise ScenarioError(f'{source}: {key} = {value!r} is not one of {", ".join(choices)}')
    return value


def scenario_from_dict(doc: Any, source: str = 'scenario', default_name: str = 'scenario') -> Scenario:
    """Validate a scenario mapping; every error names the key (:class:`ScenarioError`)."""
    if not isinstance(doc, Mapping):
        raise ScenarioError(f'{source}: a scenario is a mapping of {", ".join(SCENARIO_KEYS)}')
    for key in doc:
        if key not in SCENARIO_KEYS:
            near = difflib.get_close_matches(str(key), SCENARIO_KEYS, n=1)
            hint = f' (did you mean {near[0]!r}?)' if near else ''
            raise ScenarioError(f'{source}: {key}: unknown key{hint}; allowed: {", ".join(SCENARIO_KEYS)}')
    if 'trajectory' not in doc:
        raise ScenarioError(f'{source}: trajectory: missing (e.g. {{kind: steps, steps: [[0, pi/2]]}})')
    try:
        traj = trajectory_from_spec(doc['trajectory'])
    except ValueError as exc:
        raise ScenarioError(f'{source}: {exc}') from None

    if 'duration' in doc:
        try:
            duration = parse_number(doc['duration'], 'duration')
        except ValueError as exc:
            raise ScenarioError(f'{source}: {exc}') from None
    elif math.isfinite(getattr(traj, 'duration', math.inf)) and traj.duration > 0:
        duration = float(traj.duration)
    else:
        raise ScenarioError(f'{source}: duration: missing (s; the trajectory never ends)')
    if not 0.0 < duration <= 3600.0:
        raise ScenarioError(f'{source}: duration = {duration} s must be in (0, 3600]')

    dist_spec = doc.get('disturbance', 0.0)
    try:
        if isinstance(dist_spec, str):
            dist_spec = parse_number(dist_spec, 'disturbance')
        disturbance = from_spec(dist_spec)
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        raise ScenarioError(f'{source}: {msg if msg.startswith("disturbance") else "disturbance: " + msg}') \
            from None

    fr_spec = doc.get('friction')
    friction = None
    if fr_spec is not None:
        if not isinstance(fr_spec, Mapping):
            raise ScenarioError(f'{source}: friction: expected {{coulomb: N*m, viscous: N*m*s/rad}}')
        args = {}
        for k, v in fr_spec.items():
            if k not in ('coulomb', 'viscous', 'v_eps'):
                raise ScenarioError(f'{source}: friction.{k}: unknown key (allowed: coulomb, viscous, v_eps)')
            try:
                args[k] = parse_number(v, f'friction.{k}')
            except ValueError as exc:
                raise ScenarioError(f'{source}: {exc}') from None
        try:
            friction = Friction(**args)
        except ValueError as exc:
            raise ScenarioError(f'{source}: {exc}') from None

    x0 = doc.get('initial_state', (0.0, 0.0, 0.0, 0.0))
    if not isinstance(x0, (list, tuple)) or len(x0) != 4:
        raise ScenarioError(f'{source}: initial_state: expected [x1, x2, x3, x4] (rad, rad/s, rad, rad/s)')
    try:
        x0 = tuple(parse_number(v, f'initial_state[{i}]') for i, v in enumerate(x0))
    except ValueError as exc:
        raise ScenarioError(f'{source}: {exc}') from None

    params = doc.get('parameters') or {}
    if not isinstance(params, Mapping):
        raise ScenarioError(f'{source}: parameters: expected a mapping of dotted parameter names')
    flat: dict = {}
    _flatten(params, '', flat)
    known = default_parameters()
    for k in flat:
        if k not in known:
            near = difflib.get_close_matches(k, known, n=1)
            hint = f' (did you mean {near[0]!r}?)' if near else ''
            raise ScenarioError(f'{source}: parameters.{k}: unknown parameter{hint}')

    tracking = doc.get('tracking')
    if tracking is not None and not isinstance(tracking, bool):
        raise ScenarioError(f'{source}: tracking = {tracking!r} must be true or false')
    name = doc.get('name', default_name)
    if not isinstance(name, str) or not name or '/' in name:
        raise ScenarioError(f'{source}: name = {name!r} must be a non-empty string without "/"')
    return Scenario(
        name=name, source=source, duration=duration,
        trajectory_spec=dict(doc['trajectory']), trajectory=traj,
        disturbance_spec=dist_spec, disturbance=disturbance,
        friction_spec=dict(fr_spec) if fr_spec else None, friction=friction,
        initial_state=x0, parameters=flat,
        controller=_choice(doc.get('controller'), 'controller', CONTROLLERS, source),
        measurement=_choice(doc.get('measurement'), 'measurement', MEASUREMENTS, source),
        tracking=tracking, description=str(doc.get('description', '')))


def load_scenario(scenario: str | Path | Mapping) -> Scenario:
    """A scenario by name (``paper-step``), by YAML path, or from a mapping."""
    if isinstance(scenario, Mapping):
        return scenario_from_dict(scenario)
    path = Path(scenario)
    if not path.is_file():
        named = scenarios_dir() / f'{scenario}.yaml'
        if '/' in str(scenario) or not named.is_file():
            raise ScenarioError(f'{scenario}: no such scenario file or name '
                                f'(named scenarios: {", ".join(scenario_names())})')
        path = named
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ScenarioError(f'{path}: cannot read: {exc}') from None
    return scenario_from_dict(doc, str(path), path.stem)


# --- the run -------------------------------------------------------------------------------

@dataclass
class RunResult:
    """What :func:`run_experiment` produced.

    Attributes
    ----------
    scenario : the validated scenario
    options : controller, measurement, estimator, manifold, shaper, duration actually used
    data : arrays keyed as :data:`CSV_COLUMNS` (SI units) plus ``u_max`` (scalar)
    metrics : :func:`fjm_controller.metrics.evaluate` result (the metrics.json content)
    files : paths written (empty without ``out_dir``)
    faults : number of ticks with ``LoopOutput.fault`` set
    tick_seconds : wall time of each ``ControlLoop.step`` (s) when ``profile_ticks``
    """

    scenario: Scenario
    options: dict
    data: dict
    metrics: dict
    files: list = field(default_factory=list)
    faults: int = 0
    tick_seconds: Optional[np.ndarray] = None


def _configs(params: Mapping[str, Any], source: str):
    merged: dict = {}
    for name in ('plant.yaml', 'synergetic.yaml', 'pid.yaml', 'lqr.yaml'):
        merged.update(read_parameters(config_path(name)))
    merged.update(params)
    try:
        return (plant_from_parameters(merged, source), synergetic_from_parameters(merged, source),
                pid_from_parameters(merged, source), lqr_from_parameters(merged, source))
    except ConfigError as exc:
        raise ScenarioError(str(exc)) from None


def run_experiment(scenario: str | Path | Mapping | Scenario, *, controller: str | None = None,
                   measurement: str | None = None, estimator: str | None = None,
                   manifold: str | None = None, shaper: bool | None = None,
                   shaper_mode: str | None = None, duration: float | None = None,
                   parameters: Mapping[str, Any] | None = None,
                   out_dir: str | Path | None = None, plots: bool = True,
                   profile_ticks: bool = False, limits: bool = True, command_delay: float = 0.0,
                   delay_compensation: bool = False) -> RunResult:
    """Run a scenario in closed loop and evaluate it; optionally write run.csv, metrics.json, PNGs.

    Parameters
    ----------
    scenario : name (``paper-step``), YAML path, mapping or :class:`Scenario`
    controller : 'synergetic' | 'synergetic-nonadaptive' | 'pid' | 'lqr' (default: scenario, else synergetic)
    measurement : 'encoder' (quantised angles, the rig) | 'exact' (true state, estimator 'exact');
        default: scenario, else encoder
    estimator : 'kalman' | 'levant' | 'difference' (default: config ``estimator.kind``);
        ignored with exact measurement
    manifold : 'printed' | 'tracking' (default: config ``synergetic.manifold``)
    shaper : False turns the reference shaper off (raw setpoint to the law)
    shaper_mode : 'fixed' | 'min-time' (default: config ``shaper.mode``; docs/planner.md)
    duration : s, overrides the scenario's
    parameters : dotted overrides applied after the scenario's
    out_dir : folder for the files; None writes nothing
    plots : write the PNG figures (with ``out_dir``)
    profile_ticks : record the wall time of every ``ControlLoop.step``
    limits : the URDF's end stops in the plant and soft limits in the loop, as the live stack has
        them; False: the paper's model, unbounded
    command_delay : s from a sample to the moment its command reaches the motor (the sample ->
        command latency of a live stack); 0: the command acts at the sample instant, as in the paper
    delay_compensation : tell the loop the delay (``ControlLoop.delay_compensation``): the observer
        then follows the delayed inputs and the law acts on the state predicted for the moment
        the command takes effect

    Raises
    ------
    ScenarioError
        bad scenario, option or parameter (the message names it).
    """
    from .loop import ControlLoop   # imported here so a bad scenario is refused quickly

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    params = dict(sc.parameters)
    for k, v in (parameters or {}).items():
        if k not in default_parameters():
            raise ScenarioError(f'{sc.source}: parameter {k}: unknown parameter')
        params[k] = v
    if estimator is not None:
        params['estimator.kind'] = _choice(estimator, 'estimator', ESTIMATORS, 'option')
    if manifold is not None:
        params['synergetic.manifold'] = _choice(manifold, 'manifold', MANIFOLDS, 'option')
    if shaper is not None:
        params['shaper.enabled'] = bool(shaper)
    if shaper_mode is not None:
        params['shaper.mode'] = _choice(shaper_mode, 'shaper_mode', SHAPER_MODES, 'option')
    plant_cfg, gains, pid_cfg, lqr_cfg = _configs(params, sc.source)
    controller = _choice(controller, 'controller', CONTROLLERS, 'option') or sc.controller or 'synergetic'
    measurement = _choice(measurement, 'measurement', MEASUREMENTS, 'option') or sc.measurement or 'encoder'
    if duration is not None:
        if not (math.isfinite(duration) and duration > 0):
            raise ScenarioError(f'option: duration = {duration} s must be > 0')
        run_duration = float(duration)
    else:
        run_duration = sc.duration
    if measurement == 'encoder' and gains.estimator == 'exact':
        raise ScenarioError(f'{sc.source}: estimator.kind = exact needs measurement = exact')
    est = 'exact' if measurement == 'exact' else gains.estimator

    dt = gains.control_period
    n = int(round(run_duration / dt))
    # the URDF's limits: end stops of the plant, soft limits of the loop, as live; without them the
    # paper's model (a diverging run runs away instead of ending against a stop)
    limits = load_limits() if limits else None
    plant = Plant(plant_cfg, sc.initial_state, disturbance=sc.disturbance, friction=sc.friction,
                  substeps=SUBSTEPS, end_stops=EndStops.from_limits(limits) if limits else None)
    link_enc = Encoder.from_config(plant_cfg.link_encoder)
    motor_enc = Encoder.from_config(plant_cfg.motor_encoder)
    loop = ControlLoop(plant_cfg, gains, controller=controller, pid=pid_cfg, estimator=est, lqr=lqr_cfg,
                       limits=limits)
    if not (math.isfinite(command_delay) and 0.0 <= command_delay <= 0.05):
        raise ScenarioError(f'option: command_delay = {command_delay} s must be in [0, 0.05]')
    if delay_compensation:
        loop.delay_compensation = command_delay
    delayed: list = []          # (time it takes effect, V) of commands not yet on the motor
    u_motor = 0.0
    x0 = plant.x
    if measurement == 'encoder':
        loop.reset(link_angle=link_enc.measure(x0[0]), motor_angle=motor_enc.measure(x0[2]))
    else:
        loop.reset(link_angle=x0[0], motor_angle=x0[2])
    traj = sc.trajectory

    rows = np.full((n + 1, len(CSV_COLUMNS)), np.nan)
    ticks = np.empty(n + 1) if profile_ticks else None
    clock = time.perf_counter
    faults = 0
    exact = measurement == 'exact'
    # One row per control tick k: the true state at t = k dt, what was measured, and the
    # voltage computed from it and held over [t, t + dt). The last row (t = duration) is
    # recorded but not applied, so the final state belongs to the run.
    for k in range(n + 1):
        t = k * dt
        x = plant.x
        if exact:
            y1, y3 = x[0], x[2]
        else:
            y1, y3 = link_enc.measure(x[0]), motor_enc.measure(x[2])
        ref = traj.sample(t)
        if profile_ticks:
            c0 = clock()
            out = loop.step(y1, y3, ref, dt, exact_state=x) if exact else loop.step(y1, y3, ref, dt)
            ticks[k] = clock() - c0
        else:
            out = loop.step(y1, y3, ref, dt, exact_state=x) if exact else loop.step(y1, y3, ref, dt)
        if out.fault:
            faults += 1
        r = out.reference
        xh = out.x_hat
        rows[k] = (t, ref.position, r[0], r[1], x[0], x[1], x[2], x[3], y1, y3,
                   xh[0], xh[1], xh[2], xh[3], out.u, out.u_unsat, float(out.saturated),
                   plant.disturbance_applied(t, out.u), out.d_hat, out.psi1, out.psi2, out.psi3)
        if k < n:
            if not command_delay:
                plant.step(out.u, dt)
                continue
            # the command reaches the motor command_delay after its sample; the one before stays on
            delayed.append((t + command_delay, out.u))
            t_now = t
            while delayed and delayed[0][0] < t + dt:
                t_eff, u_next = delayed.pop(0)
                if t_eff > t_now:
                    plant.step(u_motor, t_eff - t_now)
                    t_now = t_eff
                u_motor = u_next
            plant.step(u_motor, t + dt - t_now)

    data = {c: rows[:, i] for i, c in enumerate(CSV_COLUMNS)}
    data['u_max'] = plant_cfg.u_max
    segments = segments_of(traj, run_duration)
    tracking = sc.tracking if sc.tracking is not None else not segments
    result_metrics = _metrics.evaluate(data['t'], data['x_sp'], data['x1'], data['u'], sc.name,
                                       segments=segments, tracking=tracking)
    options = {'controller': controller, 'measurement': measurement, 'estimator': est,
               'manifold': gains.manifold, 'adaptation': gains.adaptation,
               'shaper': bool(gains.shaper.enabled), 'shaper_mode': gains.shaper.mode,
               'voltage_margin_V': gains.shaper.voltage_margin, 'duration_s': run_duration,
               'control_period_s': dt, 'substeps': SUBSTEPS, 'disturbance': sc.disturbance_spec,
               'friction': sc.friction_spec, 'initial_state': list(sc.initial_state),
               'trajectory': sc.trajectory_spec, 'source': sc.source, 'faults': faults,
               'saturated_ticks': int(np.nansum(data['saturated'])),
               'command_delay_s': command_delay, 'delay_compensation': bool(delay_compensation)}
    result_metrics['run'] = options   # an extra key: how the numbers were obtained

    res = RunResult(sc, options, data, result_metrics, faults=faults, tick_seconds=ticks)
    if out_dir is not None:
        res.files = write_outputs(res, out_dir, plots=plots)
    return res


def write_outputs(res: RunResult, out_dir: str | Path, plots: bool = True) -> list[Path]:
    """Write ``run.csv``, ``metrics.json`` and (``plots``) the PNG figures of a run into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / 'run.csv'
    cols = [res.data[c] for c in CSV_COLUMNS]
    with csv_path.open('w', newline='') as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for row in zip(*cols):
            w.writerow([f'{v:.10g}' for v in row])
    json_path = out / 'metrics.json'
    json_path.write_text(json.dumps(res.metrics, indent=2, default=_json_default) + '\n')
    files = [csv_path, json_path]
    if plots:
        from .plots import plot_run   # matplotlib only when figures are wanted
        o = res.options
        title = f'{res.scenario.name} ({o["controller"]}, {o["measurement"]})'
        files += plot_run(res.data, out, title, u_max=res.data['u_max'])
    return files


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (np.floating, np.integer)):
        v = obj.item()
        return v if not isinstance(v, float) or math.isfinite(v) else None
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    return str(obj)


# --- command line --------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='fjm-experiment',
        description='Run an offline closed-loop experiment of the FJM (plant + encoders + ControlLoop) and '
                    'write run.csv, metrics.json and the figures.')
    p.add_argument('name', nargs='?', help=f'named scenario ({", ".join(scenario_names()) or "none found"})')
    p.add_argument('--scenario', metavar='PATH', help='scenario YAML file (instead of a name)')
    p.add_argument('--controller', choices=CONTROLLERS, help='default: the scenario\'s, else synergetic')
    p.add_argument('--measurement', choices=MEASUREMENTS,
                   help='encoder: quantised angles as on the rig (default); exact: true state')
    p.add_argument('--estimator', choices=ESTIMATORS, help='default: estimator.kind of the config')
    p.add_argument('--manifold', choices=MANIFOLDS, help='default: synergetic.manifold of the config')
    p.add_argument('--no-shaper', action='store_true', help='feed the raw setpoint to the law')
    p.add_argument('--shaper-mode', choices=SHAPER_MODES,
                   help='fixed: merge duration from the limits; min-time: shortest move within the voltage '
                        '(default: shaper.mode of the config)')
    p.add_argument('--duration', type=float, metavar='S', help='s, overrides the scenario\'s')
    p.add_argument('--param', action='append', default=[], metavar='KEY=VALUE',
                   help='dotted parameter override, e.g. synergetic.K=-60 (repeatable)')
    p.add_argument('--out', metavar='DIR', help='output folder (default out/<scenario>)')
    p.add_argument('--no-plots', action='store_true', help='skip the PNG figures')
    p.add_argument('--delay', type=float, default=0.0, metavar='MS',
                   help='sample -> command delay injected before the motor, ms (0-50; default 0)')
    p.add_argument('--compensate', action='store_true',
                   help='compensate the --delay in the observer (predict to when the command acts)')
    p.add_argument('--list', action='store_true', help='list the named scenarios and exit')
    return p


def _parse_params(items: Sequence[str]) -> dict:
    out = {}
    for item in items:
        if '=' not in item:
            raise ScenarioError(f'--param {item!r}: expected KEY=VALUE')
        k, v = item.split('=', 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point; returns the exit status (2 on a bad scenario or option)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list:
        for name in scenario_names():
            print(name)
        return 0
    if args.name and args.scenario:
        parser.error('give a scenario name or --scenario PATH, not both')
    which = args.scenario or args.name
    if not which:
        parser.error(f'give a scenario name ({", ".join(scenario_names())}) or --scenario PATH')
    if args.estimator and args.measurement == 'exact':
        print('fjm-experiment: note: --estimator is ignored with --measurement exact (true state)',
              file=sys.stderr)
    try:
        sc = load_scenario(which)
        out_dir = Path(args.out) if args.out else Path('out') / sc.name
        t0 = time.perf_counter()
        res = run_experiment(sc, controller=args.controller, measurement=args.measurement,
                             estimator=args.estimator, manifold=args.manifold,
                             shaper=False if args.no_shaper else None, shaper_mode=args.shaper_mode,
                             duration=args.duration,
                             parameters=_parse_params(args.param), out_dir=out_dir,
                             plots=not args.no_plots, command_delay=args.delay * 1e-3,
                             delay_compensation=args.compensate)
        wall = time.perf_counter() - t0
    except ScenarioError as exc:
        print(f'fjm-experiment: error: {exc}', file=sys.stderr)
        return 2
    o = res.options
    print(f'{sc.name}: {o["controller"]}, measurement {o["measurement"]} (estimator {o["estimator"]}), '
          f'manifold {o["manifold"]}, shaper {o["shaper_mode"] if o["shaper"] else "off"}, {o["duration_s"]:g} s '
          f'in {wall:.2f} s wall')
    # the paper's numbers only beside the paper's cases
    print(_metrics.table1_markdown(res.metrics, paper=sc.name.startswith('paper-')))
    m = res.metrics
    print(f'max |u| = {m["max_abs_u_V"]:.2f} V, total variation of u = {m["u_total_variation_V"]:.1f} V'
          + ''.join(f', u RMS at rest (segment {i + 1}) = {s["u_rms_V"]:.3f} V'
                    for i, s in enumerate(m['segments']) if s['u_rms_V'] is not None))
    if res.faults:
        print(f'warning: {res.faults} control ticks reported a fault (u = 0 V)', file=sys.stderr)
    print(f'wrote {", ".join(str(p) for p in res.files)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
