"""Fault policy of the controller: transient faults recover by themselves, real ones latch (no rclpy).

What a user of a real control stack expects (ros2_controllers' joint_trajectory_controller holds
and carries on after a tolerance violation; an industrial drive latches only real faults and needs a
fault reset for them):

* **Transient** (:data:`TRANSIENT_FAULTS`: no fresh sample for ``stale_timeout``, a stalled tick):
  0 V while it lasts, then automatic recovery once fresh samples have flowed again for
  ``recovery_time``. The estimator restarts from the measured angles and their measured motion
  (:class:`MotionFit`), the shaper merges back onto the reference from there, d_hat is kept.
* **Latched** until ``~/enable true``: NaN or implausible samples, a joint-limit or over-speed
  violation, any other fault, and transients that repeat more than ``max_transients`` times
  within ``transient_window`` (``repeated_transients``).

``policy='latch'`` latches every fault, transients included (the behaviour before recovery existed).
"""

from __future__ import annotations

import collections
import math
from typing import Optional

import numpy as np

#: Faults that end by themselves: the loop recovers once fresh samples flow again.
TRANSIENT_FAULTS = frozenset({'stale_joint_states', 'bad_dt'})

#: Fault reasons and their code in the ``fault`` field of /fjm/controller_state (6: any other).
FAULT_CODES = {'': 0, 'stale_joint_states': 1, 'nan_measurement': 2, 'nan_reference': 3,
               'nan_output': 4, 'bad_dt': 5, 'limit': 7, 'repeated_transients': 8,
               'implausible_measurement': 9}
OTHER_FAULT = 6

POLICIES = ('recover', 'latch')


class FaultPolicy:
    """Decides whether a fault recovers by itself or latches, and counts both.

    Parameters
    ----------
    policy : 'recover' (transients recover) or 'latch' (every fault latches)
    max_transients : transients allowed within ``transient_window``; one more latches
    transient_window : s
    """

    def __init__(self, policy: str = 'recover', max_transients: int = 5, transient_window: float = 10.0):
        self.configure(policy, max_transients, transient_window)
        self._times: collections.deque = collections.deque()
        self.fault = ''          # the fault in force ('' none)
        self.latched = False     # True: only clear() ends it
        self.transients = 0      # transient faults seen
        self.recoveries = 0      # automatic recoveries
        self.latches = 0         # faults that latched

    def configure(self, policy: str, max_transients: int, transient_window: float) -> None:
        """New settings; the history of transients is kept."""
        if policy not in POLICIES:
            raise ValueError(f'fault_policy = {policy!r} is not one of {", ".join(POLICIES)}')
        self.policy = policy
        self.max_transients = int(max_transients)
        self.transient_window = float(transient_window)

    @property
    def recovering(self) -> bool:
        """A transient fault is in force and will clear by itself."""
        return bool(self.fault) and not self.latched

    def report(self, reason: str, t: float) -> bool:
        """A fault ``reason`` at time ``t`` (s, monotonic); True when it latched.

        A report while a fault is already in force changes nothing (the first reason stands),
        except that a latching fault replaces a transient one.
        """
        if self.latched:
            return True
        transient = reason in TRANSIENT_FAULTS and self.policy == 'recover'
        if self.fault and transient:
            return False                      # the same outage goes on
        if transient:
            self.transients += 1
            times = self._times
            times.append(t)
            while times and t - times[0] > self.transient_window:
                times.popleft()
            if len(times) > self.max_transients:
                reason, transient = 'repeated_transients', False
        self.fault = reason
        if not transient:
            self.latched = True
            self.latches += 1
        return self.latched

    def recovered(self) -> None:
        """The loop runs again after a transient fault."""
        if self.recovering:
            self.fault = ''
            self.recoveries += 1

    def clear(self) -> None:
        """Fault reset (``~/enable true``): any fault ends; the transient history is forgotten."""
        self.fault = ''
        self.latched = False
        self._times.clear()

    @property
    def code(self) -> float:
        """The fault's code for /fjm/controller_state (0 none)."""
        return float(FAULT_CODES.get(self.fault, OTHER_FAULT)) if self.fault else 0.0


class MotionFit:
    """Angles and velocities of both joints from the recent samples: a least-squares fit.

    Keeps the samples of the last ``window`` seconds (by their stamps). :meth:`estimate` fits a
    parabola per joint (a line with fewer than 5 samples) and returns angle and velocity at the
    newest sample: the "measured motion" the estimator restarts from after an outage. A fit over
    many quantised samples has far less noise than a difference of two, and a parabola follows a
    link that swings or falls while the drive was off.

    Samples closer than ``min_spacing`` to the one before are merged into it (the newer angles
    win): a publisher that catches up sends bursts whose stamps are microseconds apart, and a fit
    through such a cluster takes one count within it for the velocity (15 rad/s for three samples
    51 us apart after a gap, tests/test_fault_policy.py: a latched over-speed on recovery).

    Parameters
    ----------
    window : s of samples to fit
    min_spacing : s, the smallest stamp spacing kept (1 ms: a 400 Hz or 1 kHz stream is kept whole)
    """

    def __init__(self, window: float = 0.1, min_spacing: float = 0.001):
        self.window = float(window)
        self.min_spacing = float(min_spacing)
        self._t: collections.deque = collections.deque()
        self._y1: collections.deque = collections.deque()
        self._y3: collections.deque = collections.deque()

    def clear(self) -> None:
        """Forget every sample (a gap in the stream: motion before it does not continue after it)."""
        self._t.clear()
        self._y1.clear()
        self._y3.clear()

    def add(self, t: float, y1: float, y3: float) -> None:
        """A sample at ``t`` (s) of the link and motor angles (rad)."""
        ts = self._t
        if ts and t - ts[-1] < self.min_spacing:     # a burst: this sample replaces the one before
            t = max(t, ts[-1])
            ts.pop()
            self._y1.pop()
            self._y3.pop()
        ts.append(t)
        self._y1.append(y1)
        self._y3.append(y3)
        while ts and t - ts[0] > self.window:
            ts.popleft()
            self._y1.popleft()
            self._y3.popleft()

    def __len__(self) -> int:
        return len(self._t)

    @property
    def span(self) -> float:
        """Time between the oldest and the newest sample kept, s."""
        return self._t[-1] - self._t[0] if self._t else 0.0

    def estimate(self) -> Optional[tuple]:
        """``(y1, v1, y3, v3)`` at the newest sample (rad, rad/s), or None without samples."""
        n = len(self._t)
        if n == 0:
            return None
        y1, y3 = self._y1[-1], self._y3[-1]
        if n < 2:
            return (y1, 0.0, y3, 0.0)
        t = np.fromiter(self._t, float, n)
        t -= t[-1]
        deg = 2 if n >= 5 else 1
        v = []
        for ys in (self._y1, self._y3):
            coef = np.polyfit(t, np.fromiter(ys, float, n), deg)
            v.append(float(coef[-2]))        # the derivative at t = 0, the newest sample
        return (y1, v[0], y3, v[1])


#: A step between two samples is implausible beyond this many times the velocity limit: a real
#: over-speed is the ``limit`` fault's; this catches what no joint can do (a glitch, a wrong
#: encoder, a restarted counter), with room for the jitter of the samples' stamps.
JUMP_FACTOR = 2.0


def implausible_jump(dy: float, dt: float, max_velocity: float, resolution: float) -> bool:
    """True when an angle step ``dy`` (rad) in ``dt`` (s) is more than any joint motion allows.

    The bound is :data:`JUMP_FACTOR` times ``max_velocity * dt`` (rad/s times s) plus four counts
    of ``resolution`` (rad) for the quantisation.
    """
    return not math.isfinite(dy) or abs(dy) > JUMP_FACTOR * max_velocity * dt + 4.0 * resolution
