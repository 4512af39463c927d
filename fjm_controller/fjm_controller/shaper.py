"""Reference shaper: turns any setpoint into a feasible smooth reference (no rclpy).

Why: with |u| <= 12 V the paper's gains diverge on a raw step (the first
sample of the pi step asks for about 880 V; docs/paper-departures.md). The
same gains are well behaved when the reference is a smooth rest-to-rest
move of about 0.5 s with its derivatives fed forward.

How: the shaper outputs ``raw(t) + c(t)``. Whenever the raw reference jumps
(in position or in any derivative up to the jerk), the correction ``c`` is
re-planned so that the output continues exactly where it was, and ``c``
then decays to zero along a 9th-order polynomial that matches position,
velocity, acceleration, jerk and snap at both ends. For a step this is a
rest-to-rest move to the new setpoint; for a moving reference (cos t started
from rest at 0, a stream that starts late) it is a smooth merge onto it. The
duration of the merge is the longest of ``min_duration`` and what the
velocity and acceleration limits need for the size of the jump, lengthened
when a merge that starts in the middle of a move would exceed them.

What it does not do: it does not slow down a raw reference that is itself
smooth but infeasible (e.g. cos(10 t) with 1 rad amplitude); such a
reference goes through as it is.
"""

from __future__ import annotations

import math

from fjm_description.config import ShaperConfig

from .trajectories import (NONIC_PEAK_ACCELERATION, NONIC_PEAK_VELOCITY, Polynomial,
                           ReferenceSample, nonic)

# Jumps smaller than these pass straight through (rad, rad/s, rad/s^2, rad/s^3):
# a smooth reference sampled at any rate stays below them.
_TOLERANCE = (1e-6, 1e-4, 1e-2, 10.0)


class ReferenceShaper:
    """Make a raw link-angle reference continuous up to the snap, within velocity/acceleration limits.

    Parameters
    ----------
    cfg : limits: ``min_duration`` (s), ``max_velocity`` (rad/s),
        ``max_acceleration`` (rad/s^2) of a planned merge; ``enabled=False``
        passes the raw reference through.
    """

    def __init__(self, cfg: ShaperConfig):
        self.cfg = cfg
        self.reset(0.0)

    def reset(self, position: float) -> None:
        """Start at rest at ``position`` (rad): the first reference merges from here."""
        self.restart(ReferenceSample(float(position)))
        self._t = 0.0

    def restart(self, start: ReferenceSample) -> None:
        """Merge from ``start`` (rad, rad/s, ...) at the next update, e.g. the link's estimated state."""
        self._start = ReferenceSample(*start)
        self._last_raw: ReferenceSample | None = None
        self._plan: Polynomial | None = None
        self._plan_t0 = 0.0
        #: the last shaped sample (None before the first update after a (re)start)
        self.last: ReferenceSample | None = None

    def duration_for(self, jump: float) -> float:
        """Merge duration (s) for a position jump of ``jump`` rad, eq.-free: the limits of the config."""
        c = self.cfg
        j = abs(jump)
        return max(c.min_duration,
                   NONIC_PEAK_VELOCITY * j / c.max_velocity,
                   math.sqrt(NONIC_PEAK_ACCELERATION * j / c.max_acceleration), 1e-3)

    @property
    def active(self) -> bool:
        """True while a merge is in progress."""
        return self._plan is not None

    def update(self, raw: ReferenceSample, t: float) -> ReferenceSample:
        """Shaped reference at time ``t`` (s) for the raw reference sample ``raw`` at that time."""
        if not self.cfg.enabled:
            self.last = raw
            return raw
        c = self._correction(t)
        if self._last_raw is None:
            c0 = [s0 - r for s0, r in zip(self._start, raw)]
        else:
            # a jump is a raw sample that its own previous sample does not predict;
            # the planned correction is smooth by construction and is not checked
            pred = _taylor(self._last_raw, t - self._t)
            if any(abs(r - q) > tol for r, q, tol in zip(raw, pred, _TOLERANCE)):
                c0 = [q + ci - r for q, ci, r in zip(pred, c, raw)]
            else:
                c0 = None
        if c0 is not None:
            self._plan = self._plan_within_limits(c0)
            self._plan_t0 = t
            c = c0
        self._last_raw, self._t = raw, t
        self.last = ReferenceSample(raw[0] + c[0], raw[1] + c[1], raw[2] + c[2], raw[3] + c[3], raw[4] + c[4])
        return self.last

    def _plan_within_limits(self, c0) -> Polynomial:
        """The merge from ``c0`` to 0, long enough that its velocity and acceleration stay in the limits.

        :meth:`duration_for` is exact for a merge that starts at rest. A re-plan in the middle of
        a move starts with the velocity, acceleration and jerk of the move, and the same duration
        can then ask for more (measured: 181 rad/s^2 against 120 for a new setpoint 0.2 s into a
        2 rad move), so the duration grows until a check on 65 points of the merge passes, or
        until growing it no longer helps: the part of a peak that the move's own jerk causes
        right after the re-plan cannot be undone by a slower merge (a limit below what the
        merge starts with is raised to that, for the same reason).
        """
        cfg = self.cfg
        duration = self.duration_for(c0[0])
        if not any(c0[1:]):
            return nonic(c0, (0.0,), duration)     # from rest: the duration is exact
        v_lim = max(cfg.max_velocity, abs(c0[1]))
        a_lim = max(cfg.max_acceleration, abs(c0[2]))
        best, best_excess = None, math.inf
        for _ in range(8):
            plan = nonic(c0, (0.0,), duration)
            v_peak = a_peak = 0.0
            for i in range(65):
                _, v, a, _, _ = plan.sample(duration * i / 64)
                v_peak, a_peak = max(v_peak, abs(v)), max(a_peak, abs(a))
            excess = max(v_peak / v_lim, a_peak / a_lim)
            if excess > 0.98 * best_excess:
                break                       # longer no longer helps: keep the shorter one
            best, best_excess = plan, excess
            if excess <= 1.0:
                break
            duration *= min(2.0, max(1.1, v_peak / v_lim, math.sqrt(a_peak / a_lim)))
        return best

    def _correction(self, t: float) -> tuple:
        plan = self._plan
        if plan is None:
            return (0.0, 0.0, 0.0, 0.0, 0.0)
        tau = t - self._plan_t0
        if tau >= plan.duration:
            self._plan = None
            return (0.0, 0.0, 0.0, 0.0, 0.0)
        return plan.sample(tau)


def _taylor(s: ReferenceSample, h: float) -> ReferenceSample:
    """Sample ``s`` carried forward by ``h`` seconds with its own derivatives."""
    p, v, a, j, n = s
    return ReferenceSample(p + h * (v + h * (a / 2 + h * (j / 6 + h * n / 24))),
                           v + h * (a + h * (j / 2 + h * n / 6)),
                           a + h * (j + h * n / 2),
                           j + h * n,
                           n)
