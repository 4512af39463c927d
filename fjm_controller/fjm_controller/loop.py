"""One control tick: estimator + reference shaper + law (no rclpy).

:class:`ControlLoop` is what the controller node and every offline run call,
so the node and the offline reproduction run the very same code.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

from fjm_description.config import LqrConfig, PidConfig, PlantConfig, SynergeticConfig
from fjm_description.limits import JointLimits
from fjm_sim.coasting import DriveOffEnvelope
from fjm_sim.plant import DRIVE_OFF_DAMPING

from .estimator import ExactState, KalmanObserver, make_estimator
from .lqr import LqrController
from .pid import PidController
from .shaper import ReferenceShaper, StopBounds
from .synergetic import SynergeticLaw
from .trajectories import ReferenceSample

CONTROLLERS = ('synergetic', 'synergetic-nonadaptive', 'pid', 'lqr')
#: laws without the reference's acceleration and jerk in their feed-forward: min-time mode
#: plans their merges as ``fixed`` (:attr:`ReferenceShaper.min_time_capable`)
NO_FEEDFORWARD = ('pid',)


class LoopOutput(NamedTuple):
    """Result of :meth:`ControlLoop.step` (V, rad, rad/s, N*m)."""

    u: float                  # command, clamped to +-u_max; 0 V on fault
    u_unsat: float            # law output before saturation
    saturated: bool
    psi1: float
    psi2: float
    psi3: float
    phi1: float
    phi2: float
    d_hat: float              # N*m
    error: float              # x1_hat - x_ref, rad
    x_hat: tuple              # estimated (x1, x2, x3, x4)
    reference: ReferenceSample  # the shaped reference the law used
    fault: str                # '' when OK


_ZERO_REF = ReferenceSample(0.0)


class ControlLoop:
    """Estimator, reference shaper and control law, run once per control period.

    Parameters
    ----------
    plant : model used by the estimator and the law
    gains : synergetic gains and options (also the shaper and estimator settings)
    controller : 'synergetic' (eq. (21) with adaptation), 'synergetic-nonadaptive'
        (eq. (12)), 'pid' or 'lqr' (baselines)
    pid : PID gains for ``controller='pid'``
    lqr : LQR weights for ``controller='lqr'`` (baseline, fjm_controller.lqr)
    estimator : overrides ``gains.estimator`` ('kalman' | 'levant' | 'difference' | 'exact')
    limits : joint limits (:func:`fjm_description.limits.load_limits`); None: none. References, and
        the shaped reference the law follows, are clamped to the soft range (:attr:`reference_clamps`
        counts the ticks); measured angles
        beyond it by more than ``limit_margin`` (rad), estimated speeds over the velocity limit,
        or an estimated state from which the coasting plant would pass it
        (:class:`fjm_sim.coasting.DriveOffEnvelope`), are a ``limit`` fault
    limit_margin : rad
    drive_off_damping : N*m*s/rad, the brake of the unpowered motor that the envelope assumes
        (the sim's, :data:`fjm_sim.plant.DRIVE_OFF_DAMPING`)
    """

    def __init__(self, plant: PlantConfig, gains: SynergeticConfig, controller: str = 'synergetic',
                 pid: Optional[PidConfig] = None, estimator: Optional[str] = None,
                 lqr: Optional[LqrConfig] = None, limits: Optional[JointLimits] = None,
                 limit_margin: float = 0.2, drive_off_damping: float = DRIVE_OFF_DAMPING):
        self._limits = limits
        self.drive_off_damping = drive_off_damping
        self.reference_clamps = 0
        self.limit_violation = ''
        self.plant = plant
        self.stopping = DriveOffEnvelope(plant, drive_off_damping)
        self.gains = gains
        self.pid_config = pid or PidConfig(control_period=gains.control_period)
        self.estimator_kind = estimator or gains.estimator
        self.estimator = make_estimator(self.estimator_kind, plant, gains.control_period, gains.observer)
        self.shaper = ReferenceShaper(gains.shaper, plant, disturbance=self._disturbance_estimate)
        self.limit_margin = limit_margin        # (sets the shaper's stop bounds)
        self.law = SynergeticLaw(plant, gains)
        self.pid = PidController(plant, self.pid_config)
        self.lqr = LqrController(plant, lqr or LqrConfig(), gains.control_period)
        self.set_controller(controller)
        #: s from a sample to the moment its command reaches the motor, compensated if > 0 (see
        #: :meth:`_delayed_estimate`); 0: the command acts at the sample instant (the paper's loop)
        self.delay_compensation = 0.0
        self.reset(0.0, 0.0)

    #: s: the sim and the MCU cut the motor to 0 V this long after the last command
    ACTUATOR_TIMEOUT = 0.05
    #: s: a longer period is a fault (the loop stalled for good; the sim catches up at most 0.25 s)
    MAX_DT = 0.25
    #: rad: after a stall, a link this far off the reference merges back through the shaper
    REJOIN_ERROR = 0.05

    @property
    def limits(self) -> Optional[JointLimits]:
        """The joint limits in force (None: none)."""
        return self._limits

    @limits.setter
    def limits(self, limits: Optional[JointLimits]) -> None:
        self._limits = limits
        self._set_stop_bounds()

    @property
    def limit_margin(self) -> float:
        """rad: how far past the soft range a measured angle is a ``limit`` fault."""
        return self._limit_margin

    @limit_margin.setter
    def limit_margin(self, margin: float) -> None:
        self._limit_margin = margin
        self._set_stop_bounds()

    def _set_stop_bounds(self) -> None:
        """Merges keep the link able to stop within half the margin past the soft range if the host stalls.

        :class:`fjm_controller.shaper.StopBounds`: the actuator holds the last command for
        :attr:`ACTUATOR_TIMEOUT`, then the plant coasts (:attr:`stopping`). Half the margin: the
        other half is for the spring's deflection, gravity and the encoders.
        """
        lim = self.limits
        if lim is None:
            self.shaper.stop_bounds = None
            return
        half = 0.5 * self._limit_margin
        self.shaper.stop_bounds = StopBounds(lim.link.soft_lower - half, lim.link.soft_upper + half,
                                             self.ACTUATOR_TIMEOUT, self.stopping.travel_per_speed)

    # -- configuration, applied between ticks ---------------------------------------------
    def set_controller(self, name: str) -> None:
        """Select 'synergetic', 'synergetic-nonadaptive', 'pid' or 'lqr'."""
        if name not in CONTROLLERS:
            raise ValueError(f'controller = {name!r} is not one of {", ".join(CONTROLLERS)}')
        self.controller = name
        self.shaper.min_time_capable = name not in NO_FEEDFORWARD
        if name == 'lqr':
            self.lqr.gain       # designed now (python-control), not in the first tick
        self._apply_law_gains()

    def set_gains(self, gains: SynergeticConfig, plant: Optional[PlantConfig] = None) -> None:
        """New gains/options (and model); d_hat and the estimator state are kept."""
        if plant is not None:
            if plant != self.plant:     # a gain change (any live tuning) keeps the envelope: 5-15 ms to build
                self.stopping = DriveOffEnvelope(plant, self.drive_off_damping)
                self._set_stop_bounds()
            self.plant = plant
        rebuild_estimator = (plant is not None or gains.estimator != self.gains.estimator
                             or gains.observer != self.gains.observer
                             or gains.control_period != self.gains.control_period)
        self.gains = gains
        self.shaper.cfg = gains.shaper
        self.shaper.plant = self.plant
        self._apply_law_gains()
        if rebuild_estimator:
            self.estimator_kind = gains.estimator
            x = self._x_hat
            self.estimator = make_estimator(self.estimator_kind, self.plant, gains.control_period,
                                            gains.observer)
            self.estimator.reset(x[0], x[2])
        if plant is not None:
            self.pid = PidController(self.plant, self.pid_config)
        if plant is not None or gains.control_period != self.lqr.period:
            self.lqr.set_gains(self.lqr.cfg, gains.control_period, self.plant)

    def set_pid(self, pid: PidConfig) -> None:
        """New PID gains; the integrator is kept."""
        self.pid_config = pid
        self.pid.set_gains(pid)

    def set_lqr(self, lqr: LqrConfig) -> None:
        """New LQR weights (the gain is designed again); the integrator is kept."""
        if lqr != self.lqr.cfg:
            self.lqr.set_gains(lqr)

    def _apply_law_gains(self) -> None:
        g = self.gains
        if self.controller == 'synergetic-nonadaptive':
            from dataclasses import replace
            g = replace(g, adaptation='off')
        self.law.set_gains(g, self.plant)
        if self.controller == 'synergetic-nonadaptive':
            self.law.d_hat = 0.0

    # -- state ----------------------------------------------------------------------------
    def reset(self, link_angle: float, motor_angle: float) -> None:
        """Restart at rest at the measured angles (rad): estimator, shaper, d_hat, PID integrator."""
        self.estimator.reset(link_angle, motor_angle)
        self.shaper.reset(link_angle)
        self.law.reset()
        self.pid.reset()
        self.lqr.reset()
        self._u_prev = 0.0
        self._t = 0.0               # s, of the samples' clock (estimator, law)
        self._t_ref = 0.0           # s, of the reference's clock (shaper)
        self._stalled = False
        self._x_hat = (link_angle, 0.0, motor_angle, 0.0)
        self._commands = []         # (loop time it takes effect, V), with delay_compensation

    def recover(self, link_angle: float, motor_angle: float, link_velocity: float,
                motor_velocity: float) -> None:
        """Restart after an outage at the measured angles (rad) and their measured motion (rad/s).

        The estimator restarts from that state (the observer keeps its disturbance estimate), the
        shaper merges back onto the reference from the link's state within its limits, and
        d_hat and the PID integrator are kept: the disturbance did not change while the loop was
        out. Compare :meth:`reset`, which starts at rest and forgets d_hat.
        """
        est = self.estimator
        if isinstance(est, KalmanObserver):
            est.reset(link_angle, motor_angle, link_velocity, motor_velocity, est.disturbance)
        else:
            est.reset(link_angle, motor_angle, link_velocity, motor_velocity)
        p = self.plant
        accel = (p.k * (motor_angle - link_angle) - p.mgl * math.sin(link_angle)) / p.I   # eq. (7), link line
        self.shaper.restart(ReferenceSample(link_angle, link_velocity, accel))
        self._u_prev = 0.0
        self._commands = []
        self._stalled = False
        self._x_hat = (link_angle, link_velocity, motor_angle, motor_velocity)

    def reset_adaptation(self) -> None:
        """Forget the disturbance estimate (d_hat = 0)."""
        self.law.reset()

    def _disturbance_estimate(self) -> float:
        """N*m, for the min-time shaper's feed-forward: the law's d_hat, else the observer's estimate."""
        if self.controller.startswith('synergetic'):
            return self.law.d_hat
        return float(getattr(self.estimator, 'disturbance', 0.0))

    @property
    def d_hat(self) -> float:
        """Current disturbance estimate, N*m."""
        return self.law.d_hat

    # -- the tick -------------------------------------------------------------------------
    def step(self, link_angle: float, motor_angle: float, reference: Sequence[float], dt: float,
             exact_state: Optional[Sequence[float]] = None, fresh: bool = True,
             ref_dt: Optional[float] = None) -> LoopOutput:
        """Run one control period: estimate, shape the reference, evaluate the law.

        Never raises. A non-finite angle, reference or dt gives 0 V and ``fault``
        set; the estimator then assumes 0 V was applied.

        Parameters
        ----------
        link_angle, motor_angle : measured angles, rad (encoder readings)
        reference : raw setpoint sample (x_sp and up to four derivatives)
        dt : s since the previous step (the measured period). Longer than
            :attr:`ACTUATOR_TIMEOUT` is a stall the loop rides through; longer than
            :attr:`MAX_DT` is a fault
        exact_state : true state, used only with the 'exact' estimator
        fresh : False when no new sample arrived since the previous step (a live publisher
            was a little late): the angles are the previous ones, taken a period ago, so an
            estimator that can predict does so instead of correcting with them (measured on
            the live stack: a 2.4 V one-tick spike in the middle of a move otherwise)
        ref_dt : s the reference's clock moved since the previous step, if not ``dt``: a live
            node reads the reference on the samples' clock slewed towards the wall clock
            (:attr:`fjm_controller.sample_clock.SampleClock.ref_time`); the shaper follows it
        """
        try:
            return self._step(link_angle, motor_angle, reference, dt, exact_state, fresh, ref_dt)
        except Exception as exc:  # a bug or a bad type must never reach the motor
            return self._fault(f'error: {type(exc).__name__}')

    def _step(self, y1, y3, reference, dt, exact_state, fresh=True, ref_dt=None) -> LoopOutput:
        if not (math.isfinite(y1) and math.isfinite(y3)):
            return self._fault('nan_measurement')
        if not (math.isfinite(dt) and 0.0 < dt <= self.MAX_DT):
            return self._fault('bad_dt')
        if ref_dt is None or not (math.isfinite(ref_dt) and 0.0 <= ref_dt <= self.MAX_DT):
            ref_dt = dt
        ref = reference if isinstance(reference, ReferenceSample) else ReferenceSample(*reference)
        if not ref.is_finite():
            return self._fault('nan_reference')
        lim = self.limits
        clamped = False
        if lim is not None:
            held = lim.link.clamp(ref[0])
            if held != ref[0]:             # a setpoint beyond the soft limits: hold at the limit
                clamped = True
                ref = ReferenceSample(held)
        if isinstance(self.estimator, ExactState) and exact_state is not None:
            if not all(math.isfinite(v) for v in exact_state):
                return self._fault('nan_measurement')
            x = self.estimator.update_exact(exact_state)
        elif dt > self.ACTUATOR_TIMEOUT and hasattr(self.estimator, 'predict'):
            # the loop stalled (a loaded machine): the actuator applied the last command until
            # its timeout, then 0 V; the estimate follows what the motor really got
            x = self.estimator.predict(self._u_prev, self.ACTUATOR_TIMEOUT)
            off = dt - self.ACTUATOR_TIMEOUT
            period = self.gains.control_period
            while off > 1.5 * period:     # in periods: the brake goes with the speed
                x = self.estimator.predict(self._drive_off_input(x[3]), period)
                off -= period
            x = self.estimator.update(y1, y3, self._drive_off_input(x[3]), off)
            self._stalled = True
        elif not fresh and hasattr(self.estimator, 'predict'):
            x = self.estimator.predict(self._u_prev, dt)
        elif self.delay_compensation and hasattr(self.estimator, 'predict'):
            x = self._delayed_estimate(y1, y3, dt)
        else:
            x = self.estimator.update(y1, y3, self._u_prev, dt)
        self._x_hat = x
        if lim is not None:
            m = self.limit_margin
            link, motor = lim.link.violation(y1, x[1], m), lim.motor.violation(y3, x[3], m)
            why = (f'link {link}' if link else '') or (f'motor {motor}' if motor else '') \
                or self.stopping.violation(x, lim.link.velocity, lim.motor.velocity)
            if why:          # which joint: the message says
                self.limit_violation = why
                return self._fault('limit', x)
        self._t += dt
        self._t_ref += ref_dt
        if self._stalled:
            self._stalled = False
            self._rejoin(x)
        shaped = self.shaper.update(ref, self._t_ref)
        if lim is not None and lim.link.clamp(shaped[0]) != shaped[0]:
            # a merge from a link moving towards a limit overshoots the (clamped) setpoint on its
            # way (0.17 rad past 5.9 rad from 2 rad/s, 0.1 rad short): the law is held at the limit
            clamped = True
            shaped = ReferenceSample(lim.link.clamp(shaped[0]))
        self.reference_clamps += clamped
        # integrators (d_hat, the PID's) advance by at most 4 periods after a stall: the law's
        # state was not in the loop meanwhile
        dt_int = min(dt, 4.0 * self.gains.control_period)
        if self.controller == 'pid':
            out = self.pid.update(x, shaped, dt_int)
        elif self.controller == 'lqr':
            out = self.lqr.update(x, shaped, dt_int)
        else:
            out = self.law.update(x, shaped, dt_int)
        if out.fault:
            return self._fault(out.fault, x, shaped)
        self._u_prev = out.u
        if self.delay_compensation:
            self._commands.append((self._t + self.delay_compensation, out.u))
        return LoopOutput(out.u, out.u_unsat, out.saturated, out.psi1, out.psi2, out.psi3,
                          out.phi1, out.phi2, out.d_hat, x[0] - shaped[0], x, shaped, '')

    def _delayed_estimate(self, y1: float, y3: float, dt: float) -> tuple:
        """The state when this tick's command will reach the motor, ``delay_compensation`` s from now.

        With a sample -> command delay the motor gets each command late, so over the last period
        it still ran on earlier ones: the observer follows those inputs piece by piece (predicting
        up to each change, correcting with the angles at the end), and then predicts the state
        over the delay with the commands already on their way (eq. (7) with the observer's d).
        The law acts on that predicted state. The observer itself keeps the estimate at the
        sample instant. Departure: the paper's loop has no delay.
        """
        est = self.estimator
        t0, t1 = self._t, self._t + dt
        cmds = self._commands
        u, t = 0.0, t0
        while cmds and cmds[0][0] <= t0:            # what was on the motor at the last sample
            u = cmds.pop(0)[1]
        u_at_start = u
        pending = [c for c in cmds if c[0] < t1]
        for t_eff, u_next in pending:
            est.predict(u, t_eff - t)
            t, u = t_eff, u_next
        est.update(y1, y3, u, t1 - t)
        ahead, t = [], t1                           # the commands on their way, then the rest of the delay
        for t_eff, u_next in (c for c in cmds if c[0] >= t1):
            ahead.append((u, t_eff - t))
            t, u = t_eff, u_next
        if t1 + self.delay_compensation > t:
            ahead.append((u, t1 + self.delay_compensation - t))
        x = est.forecast(ahead)
        cmds.insert(0, (t0, u_at_start))            # still on at the next sample, if nothing came
        return x

    def _drive_off_input(self, motor_speed: float) -> float:
        """The voltage that tells the observer the drive is off, V, at ``motor_speed`` rad/s.

        An unpowered motor gives neither ``N u`` nor the input disturbance d, and its shorted
        winding brakes it with ``drive_off_damping`` (:class:`fjm_sim.plant.Plant`); the
        observer's model (eq. (7), motor line with J) adds its estimate of d to ``N u``, so
        ``u = -(d_obs + b x4) / N`` leaves the brake alone. Without the brake the estimate ran
        on at the speed of the stall (measured: the motor 0.34 rad ahead after a 200 ms stall at
        5.5 rad/s, then 12 V into the end stop).
        """
        d_obs = getattr(self.estimator, 'disturbance', 0.0)
        return -(d_obs + self.drive_off_damping * motor_speed) / self.plant.N

    def _rejoin(self, x: tuple) -> None:
        """After a stall, merge back from the link's state if it drifted far off the reference.

        Asking the law for a large error at once saturates it (the reason for the shaper); a
        small one is left to the law, since replanning in the middle of a move changes the
        reference's acceleration under the law's feet (measured: worse).
        """
        p = self.plant
        last = self.shaper.last
        if last is None or abs(x[0] - last[0]) < self.REJOIN_ERROR:
            return
        accel = (p.k * (x[2] - x[0]) - p.mgl * math.sin(x[0])) / p.I   # eq. (7), link line
        self.shaper.restart(ReferenceSample(x[0], x[1], accel))

    def _fault(self, why: str, x: Optional[tuple] = None, ref: ReferenceSample = _ZERO_REF) -> LoopOutput:
        self._u_prev = 0.0
        x = x if x is not None else self._x_hat
        return LoopOutput(0.0, 0.0, False, 0.0, 0.0, 0.0, 0.0, 0.0, self.law.d_hat, 0.0, x, ref, why)
