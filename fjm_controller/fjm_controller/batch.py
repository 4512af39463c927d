"""Many closed-loop trials at once, vectorised over trials with the code of the live tick (no rclpy).

One implementation: every equation runs here on NumPy arrays over trials through the same
functions the live tick runs on floats, by the array namespace of :mod:`fjm_description.xp`:

* the plant: :func:`fjm_sim.plant.derivatives`, :func:`~fjm_sim.plant.friction_torque`,
  :func:`~fjm_sim.plant.integrate` (RK4 sub-steps), with per-trial parameters
  (:class:`fjm_sim.plant.PlantArrays`);
* the encoders: :meth:`fjm_sim.encoder.Encoder.measure`;
* the observer: :meth:`fjm_controller.estimator.KalmanObserver.propagate` / ``correct``, its
  matrices broadcast over trials (floats, or per-trial arrays from ``models`` under jitter);
* the law: :meth:`fjm_controller.synergetic.SynergeticLaw.voltage`,
  :meth:`fjm_controller.pid.PidController.voltage`, or any law registered in :data:`CONTROLLERS`.

The objects come from a :class:`fjm_controller.loop.ControlLoop` built as the live node builds it,
so the gains, the model the controller believes and the observer tuning are the node's.
One tick is what :meth:`ControlLoop.step` does: observer update with the previous command,
reference, law over ``min(dt, 4 T)``. tests/test_batch.py shows that a trial equals the scalar
run (plant, encoders, ControlLoop) to 1e-9.

Scope (what the batch does not replicate, on purpose):

* **The reference is the same for every trial** and is computed once by the scalar shaper of
  the loop: for a step scenario with the shaper planning from its previous reference (never
  from the measured state), the shaped reference depends only on the raw setpoint, the tick
  count and the shaper's start (the first measured link angle; trials whose encoder offset
  gives another first count get the reference planned from theirs). A trial whose shaper would
  re-plan from its own state (the stall rejoin of ``ControlLoop`` after a period longer than
  ``ACTUATOR_TIMEOUT``, or a shaper mode that plans from the measured state or from d_hat) is
  out of scope: periods here stay within +-50 % of the nominal one.
* Under period jitter, the reference of tick k is the nominal one of tick k: the trial's own
  clock (the sum of its measured periods) differs from k T by the jitter of one tick at most
  (bounded, it does not accumulate), which moves the reference by at most velocity x jitter.
* A time-varying disturbance is held over each control period (a sample-and-hold of d(t)
  at the tick); the scalar :class:`fjm_sim.plant.Plant` evaluates d at each RK4 stage. Equal
  for a constant d.
* Only the Kalman observer ('kalman', the default) is vectorised. Faults, the joint limits of
  the loop and the plant's end stops are not: a trial that diverges turns NaN (or runs past
  the stops) and is counted as not settled. As in :class:`fjm_sim.plant.Plant`, d acts only
  while the drive outputs a voltage.

Sweeps larger than one process run their chunks on dask.distributed (:func:`run_distributed`):
a ``LocalCluster`` by default, ``scheduler='tcp://host:8786'`` for a real cluster.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from fjm_description.config import PidConfig, PlantConfig, SynergeticConfig
from fjm_description.xp import NUMPY
from fjm_sim.encoder import Encoder
from fjm_sim.plant import PlantArrays, derivatives, friction_torque, integrate

from .trajectories import ReferenceSample

#: RK4 sub-steps per control period of fjm-experiment (the scalar reference runs)
SUBSTEPS = 10


# --- controllers -------------------------------------------------------------------------

def _law_of(loop) -> Any:
    """Return the law object the ControlLoop runs for its controller (it has ``voltage(x, ref, dt, state, xp)``)."""
    own = getattr(loop, loop.controller.replace('-', '_'), None)   # e.g. loop.lqr, loop.pid
    if own is not None and hasattr(own, 'voltage'):
        return own
    return loop.law


def _loop_factory(controller: str, **gain_changes) -> Callable:
    def make(plant: PlantConfig, gains: SynergeticConfig, pid: PidConfig):
        from .loop import ControlLoop
        g = dataclasses.replace(gains, **gain_changes) if gain_changes else gains
        return ControlLoop(plant, g, controller=controller, pid=pid)
    return make


#: Controllers of the batch: name -> factory ``(plant, gains, pid) -> ControlLoop``. The loop's
#: active law must have ``voltage(x, ref, dt, state, xp) -> (u, u_unsat, ..., state)`` with the
#: law's integrator state last (d_hat, the PID's or the LQR's integral; 0 at the start). The
#: other ControlLoop controllers whose law has it ('lqr') are added by :func:`available_controllers`.
CONTROLLERS: dict[str, Callable] = {
    'synergetic': _loop_factory('synergetic'),
    'synergetic-nonadaptive': _loop_factory('synergetic-nonadaptive'),
    'synergetic-printed': _loop_factory('synergetic', adaptation='printed'),
    'pid': _loop_factory('pid'),
}


def register_controller(name: str, factory: Optional[Callable] = None, **gain_changes) -> None:
    """Add a controller: a ControlLoop controller name (default factory) or ``factory(plant, gains, pid)``."""
    CONTROLLERS[name] = factory or _loop_factory(name, **gain_changes)


def available_controllers() -> list[str]:
    """List the registered controllers, plus the ControlLoop ones whose law can run on arrays (e.g. 'lqr')."""
    from . import loop as _loop
    for name in getattr(_loop, 'CONTROLLERS', ()):
        if name not in CONTROLLERS:
            try:
                ctl = _loop_factory(name)(PlantConfig(), SynergeticConfig(), PidConfig())
            except Exception:   # a controller that cannot be built with defaults: not batchable
                continue
            if _law_of(ctl) is not ctl.law or name.startswith('synergetic'):
                register_controller(name)
    return list(CONTROLLERS)


# --- trials ------------------------------------------------------------------------------

@dataclass
class Trials:
    """What differs from trial to trial; each field is a scalar (all trials) or an array of length ``n``.

    The controller believes the nominal model; the trials' TRUE plant is the nominal one with
    each parameter multiplied by its ``*_scale``. Units: SI (N*m, N*m*s/rad, rad, s).

    Attributes
    ----------
    n : number of trials
    m_scale, k_scale, J_scale, I_scale, l_scale, N_scale : true / believed
    coulomb, viscous : motor friction (N*m, N*m*s/rad), smoothed over ``v_eps`` rad/s
    backlash : rad, total play of the gear (a dead band of +-backlash/2 in the spring)
    link_offset, motor_offset : rad, encoder offsets the controller does not know (reads x - offset)
    d_const, d_amplitude, d_omega, d_phase : ``d(t) = d_const + d_amplitude sin(d_omega t + d_phase)``
        (N*m, N*m, rad/s, rad), held over each period
    jitter : tick instants ``t_k = k T + e_k``, ``e_k`` uniform in ``+-jitter T / 2`` (fraction of T)
    delay : True: the command of tick k is applied from tick k + 1 (one sample of delay)
    seed : seed of the jitter draws
    """

    n: int
    m_scale: Any = 1.0
    k_scale: Any = 1.0
    J_scale: Any = 1.0
    I_scale: Any = 1.0
    l_scale: Any = 1.0
    N_scale: Any = 1.0
    coulomb: Any = 0.0
    viscous: Any = 0.0
    v_eps: float = 1e-3
    backlash: Any = 0.0
    link_offset: Any = 0.0
    motor_offset: Any = 0.0
    d_const: Any = 50.0
    d_amplitude: Any = 0.0
    d_omega: Any = 0.0
    d_phase: Any = 0.0
    jitter: Any = 0.0
    delay: Any = False
    seed: int = 0

    def column(self, name: str) -> np.ndarray:
        """Field ``name`` as an array of length n."""
        return np.broadcast_to(np.asarray(getattr(self, name), dtype=bool if name == 'delay' else float),
                               (self.n,)).copy()

    def subset(self, idx) -> 'Trials':
        """Return the trials at ``idx`` (an index array or slice)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = np.asarray(v)[idx] if np.ndim(v) else v
        out['n'] = len(np.arange(self.n)[idx])
        return Trials(**out)

    def true_plant(self, believed: PlantConfig) -> PlantArrays:
        """Per-trial parameters of the true plant for :func:`fjm_sim.plant.derivatives`."""
        c = self.column
        m, length = believed.m * c('m_scale'), believed.l * c('l_scale')
        return PlantArrays(k=believed.k * c('k_scale'), mgl=m * believed.g * length,
                           I=believed.I * c('I_scale'), J=believed.J * c('J_scale'), N=believed.N * c('N_scale'))


@dataclass
class BatchResult:
    """Recorded series, shape (ticks + 1, n): one row per control tick as in fjm-experiment's run.csv.

    ``x1`` is the TRUE link angle (rad), ``u`` the command (V), ``t`` the tick instants (s, one
    column per trial under jitter, else shape (ticks + 1, 1)).
    """

    controller: str
    t: np.ndarray
    x1: np.ndarray
    u: np.ndarray
    segments: list
    x_sp: np.ndarray
    trials: Trials
    extra: dict = field(default_factory=dict)


# --- the run -----------------------------------------------------------------------------

def shaped_references(loop, trajectory, ticks: int, dt: float, starts: Sequence[float]) -> np.ndarray:
    """Compute the loop's reference for each start angle: array (len(starts), ticks + 1, 5).

    Runs a copy of the loop's scalar shaper exactly as :meth:`ControlLoop.step` does (the raw
    sample at ``k dt``, the loop's clock summed from the periods), from each start.
    """
    out = np.empty((len(starts), ticks + 1, 5))
    for i, start in enumerate(starts):
        shaper = copy.deepcopy(loop.shaper)
        shaper.reset(float(start))
        t = 0.0
        for k in range(ticks + 1):
            t += dt
            raw = trajectory.sample(k * dt)
            out[i, k] = shaper.update(raw if isinstance(raw, ReferenceSample) else ReferenceSample(*raw), t)
    return out


def simulate(controller: str, trials: Trials, *, scenario: str | Any = 'paper-step',
             plant: Optional[PlantConfig] = None, gains: Optional[SynergeticConfig] = None,
             pid: Optional[PidConfig] = None, duration: Optional[float] = None,
             substeps: int = SUBSTEPS, record: Sequence[str] = ()) -> BatchResult:
    """Run ``trials.n`` closed-loop trials of ``scenario`` at once; see the module docstring.

    Parameters
    ----------
    controller : a name of :data:`CONTROLLERS`
    trials : what differs per trial (:class:`Trials`)
    scenario : a named scenario or :class:`fjm_controller.experiment.Scenario` (its trajectory,
        duration and initial state; its disturbance is replaced by the trials')
    plant, gains, pid : the model the controller believes and its gains (default: the config files,
        with the scenario's parameter overrides)
    duration : s, default the scenario's
    substeps : RK4 sub-steps of the plant per control period
    record : extra series to keep: any of 'x2', 'x3', 'x4', 'y1', 'd_hat', 'u_applied'

    Returns
    -------
    BatchResult
    """
    from .experiment import _configs, load_scenario, Scenario
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if plant is None or gains is None or pid is None:
        p0, g0, pid0, _ = _configs(sc.parameters, sc.source)
        plant, gains, pid = plant or p0, gains or g0, pid or pid0
    if gains.estimator != 'kalman':
        raise ValueError(f'batch: estimator.kind = {gains.estimator!r}; only kalman is vectorised')
    if controller not in CONTROLLERS:
        available_controllers()
    if controller not in CONTROLLERS:
        raise ValueError(f'batch: controller = {controller!r} is not one of {", ".join(CONTROLLERS)}')
    loop = CONTROLLERS[controller](plant, gains, pid)
    law, obs = _law_of(loop), loop.estimator
    n, T = trials.n, gains.control_period
    run_duration = sc.duration if duration is None else float(duration)
    ticks = int(round(run_duration / T))
    col = trials.column
    xp = NUMPY

    # true plant, friction, backlash, encoders
    P = trials.true_plant(plant)
    u_max = plant.u_max
    coulomb, viscous = col('coulomb'), col('viscous')
    has_friction = bool(np.any(coulomb) or np.any(viscous))
    play = 0.5 * col('backlash') if np.any(col('backlash')) else None
    link_enc = Encoder.from_config(plant.link_encoder)
    motor_enc = Encoder.from_config(plant.motor_encoder)
    off1, off3 = col('link_offset'), col('motor_offset')
    d0, d_amp, d_om, d_ph = col('d_const'), col('d_amplitude'), col('d_omega'), col('d_phase')
    varying_d = bool(np.any(d_amp))
    delay = col('delay')
    any_delay = bool(delay.any())

    # tick instants: nominal k T, or k T + e_k with a bounded per-tick jitter e_k (e_0 = 0)
    jit = col('jitter') * T
    jittered = bool(np.any(jit))
    rng = np.random.default_rng(trials.seed)

    x = tuple(np.full(n, float(v)) for v in sc.initial_state)
    y1 = link_enc.measure(x[0] - off1, xp)
    y3 = motor_enc.measure(x[2] - off3, xp)
    # the reference: once per distinct first link reading (the shaper starts from it)
    starts, start_idx = np.unique(y1, return_inverse=True)
    refs = shaped_references(loop, sc.trajectory, ticks, T, starts)
    one_ref = len(starts) == 1
    ref_rows = refs[0].tolist() if one_ref else None     # floats: cheaper than NumPy scalars
    # observer and law state as ControlLoop.reset leaves them
    z = [y1, np.zeros(n), y3, np.zeros(n), np.zeros(n)]
    state = np.zeros(n)
    u_prev = np.zeros(n)        # the previous command: what the observer is told was applied
    dt_int_max = 4.0 * T
    Phi, Gam = obs._model(T)
    t_k, dt = (np.zeros(n), np.full(n, T)) if jittered else (0.0, T)

    keep = {name: np.empty((ticks + 1, n)) for name in ('x1', 'u', *record)}
    t_rec = np.empty((ticks + 1, n if jittered else 1))
    with np.errstate(all='ignore'):     # a diverging trial turns inf/NaN: it is judged, not raised
        for k in range(ticks + 1):
            if k:
                y1 = link_enc.measure(x[0] - off1, xp)
                y3 = motor_enc.measure(x[2] - off3, xp)
            if jittered:
                Phi, Gam = obs.models(dt)
            # ControlLoop.step: observer with the previous command, reference, law over min(dt, 4 T)
            z = obs.correct(obs.propagate(z, u_prev, Phi, Gam, xp), y1, y3, xp)
            ref = ref_rows[k] if one_ref else refs[start_idx, k].T
            out = law.voltage((z[0], z[1], z[2], z[3]), ref, xp.minimum(dt, dt_int_max), state, xp)
            u, state = out[0], out[-1]
            # the plant over [t_k, t_k+1): this command (or, with a delay, the previous one), clamped
            ua = xp.clip(xp.where(delay, u_prev, u), -u_max, u_max) if any_delay else xp.clip(u, -u_max, u_max)
            keep['x1'][k] = x[0]
            keep['u'][k] = u
            for name in record:
                keep[name][k] = {'x2': x[1], 'x3': x[2], 'x4': x[3], 'y1': y1, 'state': state,
                                 'u_applied': ua}[name]
            t_rec[k] = t_k
            u_prev = u
            if k == ticks:
                break
            if jittered:
                t_next = (k + 1) * T + (rng.random(n) - 0.5) * jit
                dt = t_next - t_k
            else:
                t_next = (k + 1) * T
            d = d0 + d_amp * xp.sin(d_om * t_k + d_ph) if varying_d else d0
            # as fjm_sim.plant.Plant (drive_gates_disturbance): no d while the drive outputs 0 V
            d = xp.where(ua == 0.0, 0.0, d)

            def rhs(_t, s, ua=ua, d=d):
                tau = friction_torque(xp, s[3], coulomb, viscous, trials.v_eps) if has_friction else 0.0
                return derivatives(xp, s, ua, d, P, tau, play)

            x = integrate(rhs, t_k, x, dt, substeps)
            t_k = t_next
    from .trajectories import segments_of
    segments = segments_of(sc.trajectory, run_duration)
    x_sp = np.array([sc.trajectory.sample(k * T).position for k in range(ticks + 1)])
    extra = {name: keep[name] for name in record}
    return BatchResult(controller, t_rec, keep['x1'], keep['u'], segments, x_sp, trials, extra)


# --- chunks on dask.distributed ----------------------------------------------------------

def _simulate_chunk(trials: Trials, controller: str, options: Mapping[str, Any]) -> BatchResult:
    return simulate(controller, trials, **options)


def concatenate(results: Sequence[BatchResult]) -> BatchResult:
    """One :class:`BatchResult` of the chunks' trials, in order."""
    first = results[0]
    if len(results) == 1:
        return first
    wide = any(r.t.shape[1] > 1 for r in results)
    t = np.concatenate([np.broadcast_to(r.t, (r.t.shape[0], r.x1.shape[1])) if wide else r.t[:, :1]
                        for r in results], axis=1) if wide else first.t
    trials = _concat_trials([r.trials for r in results])
    extra = {k: np.concatenate([r.extra[k] for r in results], axis=1) for k in first.extra}
    return BatchResult(first.controller, t, np.concatenate([r.x1 for r in results], axis=1),
                       np.concatenate([r.u for r in results], axis=1), first.segments, first.x_sp, trials, extra)


def _concat_trials(parts: Sequence[Trials]) -> Trials:
    out = {}
    for f in dataclasses.fields(Trials):
        vals = [getattr(p, f.name) for p in parts]
        if f.name == 'n':
            out['n'] = sum(vals)
        elif f.name in ('v_eps', 'seed'):
            out[f.name] = vals[0]
        elif any(np.ndim(v) for v in vals) or len({repr(v) for v in vals}) > 1:
            out[f.name] = np.concatenate([p.column(f.name) for p in parts])
        else:
            out[f.name] = vals[0]
    return Trials(**out)


def split(trials: Trials, chunk_size: int) -> list[Trials]:
    """Chunks of at most ``chunk_size`` trials; chunk i draws its jitter from ``seed + i``."""
    chunks = []
    for i, lo in enumerate(range(0, trials.n, max(1, int(chunk_size)))):
        part = trials.subset(slice(lo, lo + chunk_size))
        part.seed = trials.seed + i
        chunks.append(part)
    return chunks


def run_distributed(controller: str, trials: Trials, *, chunk_size: int = 500, scheduler: Optional[str] = None,
                    workers: int = 2, processes: bool = True, client: Any = None,
                    **options) -> BatchResult:
    """:func:`simulate` in chunks of ``chunk_size`` trials on dask.distributed, results in trial order.

    Parameters
    ----------
    controller, trials, options : as for :func:`simulate`
    chunk_size : trials per task (an array of 500-1000 trials keeps NumPy's per-call cost small)
    scheduler : address of a running dask scheduler (a real cluster, e.g. ``tcp://10.0.0.5:8786``);
        None starts a ``LocalCluster`` of ``workers`` workers (one thread each, ``processes`` or threads;
        no dashboard) for this call and closes it after
    client : an open ``dask.distributed.Client`` to use instead (not closed here)
    """
    chunks = split(trials, chunk_size)
    if client is not None:
        return _gather(client, chunks, controller, options)
    from dask.distributed import Client, LocalCluster
    if scheduler is not None:
        with Client(scheduler) as c:
            return _gather(c, chunks, controller, options)
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=processes,
                      dashboard_address=None) as cluster, Client(cluster) as c:
        return _gather(c, chunks, controller, options)


def _gather(client, chunks, controller, options) -> BatchResult:
    futures = client.map(_simulate_chunk, chunks, controller=controller, options=dict(options), pure=False)
    return concatenate(client.gather(futures))
