"""How fast the joints would still get if the drive turned off now, and the drive's over-speed cut-out (no rclpy).

A loop that trips its over-speed fault only once a speed is over the limit trips too late: the
motor side of the FJM holds most of the energy (J = 1 kg*m^2 against the link's I = 0.2), and at
0 V the spring hands it to the link. Measured in the sim (drive off at the trip, case 1 held up):
the estimated motor speed tripped the fault at 32.2 rad/s and the link then swung to 31.3 rad/s,
over the URDF's 30 rad/s, with no drive at all. :class:`DriveOffEnvelope` bounds, from a state
estimate, the highest link and motor speeds of the coasting plant, so the loop can stop while
stopping is still safe (the controller's ``limit`` fault, :class:`fjm_controller.loop.ControlLoop`).
A host that does not run cannot stop anything, and at 12 V the motor gains 20 rad/s in the
50 ms before the actuator's timeout: so the drive itself (the sim's, :class:`OverspeedCutout`)
turns off on the true state, between two of the controller's ticks.

The model is the drive-off plant of :class:`fjm_sim.plant.Plant` (eq. (6) with u = 0 and no
input disturbance, the shorted motor braking the motor side with ``damping``), linear in the
deflection ``q = x1 - x3`` and the two speeds, with gravity ``-m g l sin(x1)`` taken as an
unknown torque bounded by ``m g l``. Departure from the paper: its model has no drive-off state.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
from scipy.linalg import expm

from fjm_description.config import PlantConfig


class DriveOffEnvelope:
    """Highest speeds of the coasting plant from a state, rad/s (eq. (6) with the drive off).

    Parameters
    ----------
    plant : the model (k, I, J, m g l)
    damping : brake of the unpowered motor at the output, N*m*s/rad (the sim's ``drive_off_damping``)
    horizon : s the response is followed for (it has decayed long before)
    step : s between the instants checked; the bound adds the most a speed can change in
        half a step, so it holds between them too
    """

    def __init__(self, plant: PlantConfig, damping: float, horizon: float = 3.0, step: float = 0.002):
        if not damping >= 0:
            raise ValueError(f'damping = {damping} must be >= 0 (N*m*s/rad)')
        k, inertia_link, inertia_motor = plant.k, plant.I, plant.J
        # z = (q, x2, x4): q' = x2 - x4, I x2' = -k q + tau_g, J x4' = k q - b x4
        a = np.array([[0.0, 1.0, -1.0],
                      [-k / inertia_link, 0.0, 0.0],
                      [k / inertia_motor, 0.0, -damping / inertia_motor]])
        n = int(math.ceil(horizon / step)) + 1
        phi_step = expm(a * step)
        phi = np.empty((n, 3, 3))      # phi[i] = phi_step ** i, by doubling (a parameter change rebuilds it)
        phi[0] = np.eye(3)
        filled = 1
        while filled < n:
            count = min(filled, n - filled)
            phi[filled:filled + count] = phi[:count] @ (phi[filled - 1] @ phi_step)
            filled += count
        # the link and motor speeds at every instant, and their rates, as matrices on z0
        self._speeds = np.concatenate([phi[:, 1, :], phi[:, 2, :]])              # (2n, 3)
        self._rates = np.concatenate([(a @ phi)[:, 1, :], (a @ phi)[:, 2, :]])              # (2n, 3)
        self._n = n
        #: s: the most either joint travels, per rad/s of a common speed of both (q = 0), once the
        #: drive is off (the position analogue of :meth:`peak_speeds`, gravity left out: its
        #: m g l moves the link by about m g l / k, 0.04 rad here)
        moving = np.array([0.0, 1.0, 1.0])
        self.travel_per_speed = float(max(np.cumsum(phi[:, 1, :] @ moving).max(),
                                          np.cumsum(phi[:, 2, :] @ moving).max()) * step)
        # gravity: a torque of at most m g l on the link, of any shape in time, moves a speed at
        # time t by at most m g l times the integral over [0, t] of |the response to a unit
        # impulse on the link| (input e2 / I)
        impulse = np.abs(np.concatenate([phi[:, 1, 1], phi[:, 2, 1]])) / inertia_link
        self._gravity = plant.mgl * step * np.concatenate([np.cumsum(impulse[:n]), np.cumsum(impulse[n:])])
        self._half_step = 0.5 * step
        self._torque_rate = plant.mgl / inertia_link
        self._k, self._inertia_link, self._inertia_motor, self._mgl = k, inertia_link, inertia_motor, plant.mgl

    def peak_speeds(self, x: Sequence[float]) -> tuple[float, float]:
        """Bound on max |x2| and max |x4| (rad/s) from now on if the drive turns off now.

        Parameters
        ----------
        x : state (x1 rad, x2 rad/s, x3 rad, x4 rad/s), e.g. the observer's estimate
        """
        z = np.array([x[0] - x[2], x[1], x[3]])
        n = self._n
        bound = np.abs(self._speeds @ z) + self._gravity
        # between two instants a speed moves by at most half a step times its largest rate
        rates = np.abs(self._rates @ z)
        link = bound[:n].max() + self._half_step * (rates[:n].max() + self._torque_rate)
        motor = bound[n:].max() + self._half_step * rates[n:].max()
        return float(link), float(motor)

    def exceeds(self, x: Sequence[float], link_limit: float, motor_limit: float) -> Optional[tuple[float, float]]:
        """The coasting peaks from ``x`` (:meth:`peak_speeds`) if one passes its limit (rad/s), else None.

        A cheap check first: with the drive off the plant's energy (kinetic, spring, and the
        gravity's range 2 m g l) can only fall, so a speed never exceeds sqrt(2 E / inertia);
        only a state that this does not clear is followed in time.
        """
        q = x[0] - x[2]
        energy = (0.5 * self._inertia_link * x[1] ** 2 + 0.5 * self._inertia_motor * x[3] ** 2
                  + 0.5 * self._k * q * q + 2.0 * self._mgl)
        if (2.0 * energy <= self._inertia_link * link_limit ** 2
                and 2.0 * energy <= self._inertia_motor * motor_limit ** 2):
            return None
        peaks = self.peak_speeds(x)
        return peaks if peaks[0] > link_limit or peaks[1] > motor_limit else None

    def violation(self, x: Sequence[float], link_limit: float, motor_limit: float) -> str:
        """Why the coasting plant from ``x`` could pass a speed limit (rad/s), or '' when it cannot."""
        peaks = self.exceeds(x, link_limit, motor_limit)
        if peaks is None:
            return ''
        if peaks[0] > link_limit:
            return f'link would reach {peaks[0]:.3g} rad/s with the drive off (limit {link_limit:g} rad/s)'
        return f'motor would reach {peaks[1]:.3g} rad/s with the drive off (limit {motor_limit:g} rad/s)'


class OverspeedCutout:
    """The drive's over-speed protection: off while the coasting plant could pass a velocity limit.

    Checked on the true state before every integration sub-step of :class:`fjm_sim.plant.Plant`
    (0.25 ms at 400 Hz): the drive turns off (0 V, and so no input disturbance) once the coasting
    peaks (:class:`DriveOffEnvelope`) come within :attr:`MARGIN` of a limit, and on again once
    they are below ``rearm`` times the limits. Real drives latch an over-speed fault in the same
    way, in the firmware that reads the encoders, whatever the host does. Not in the paper.

    Parameters
    ----------
    envelope : the coasting model
    link_limit, motor_limit : rad/s (the URDF's velocity limits)
    rearm : share of the limits below which the drive may drive again
    """

    #: rad/s of headroom for what the state does within one sub-step (at 12 V and d = 50 N*m the
    #: motor gains 0.1 rad/s in 0.25 ms)
    MARGIN = 1.0

    def __init__(self, envelope: DriveOffEnvelope, link_limit: float, motor_limit: float, rearm: float = 0.8):
        if not (0.0 < rearm < 1.0) or link_limit <= self.MARGIN or motor_limit <= self.MARGIN:
            raise ValueError(f'over-speed cut-out: limits {link_limit}, {motor_limit} rad/s, rearm {rearm}')
        self.envelope = envelope
        self.link_limit, self.motor_limit = link_limit, motor_limit
        self.rearm = rearm
        self.tripped = False
        self.trips = 0

    @classmethod
    def from_limits(cls, plant: PlantConfig, limits, damping: float, rearm: float = 0.8) -> 'OverspeedCutout':
        """At the URDF's velocity limits (:class:`fjm_description.limits.JointLimits`)."""
        return cls(DriveOffEnvelope(plant, damping), limits.link.velocity, limits.motor.velocity, rearm)

    def blocks(self, x: Sequence[float]) -> bool:
        """Whether the drive must be off in state ``x`` (rad, rad/s); follows the trip and the re-arm."""
        if self.tripped:
            if self.envelope.exceeds(x, self.rearm * self.link_limit, self.rearm * self.motor_limit) is None:
                self.tripped = False
        elif self.envelope.exceeds(x, self.link_limit - self.MARGIN, self.motor_limit - self.MARGIN) is not None:
            self.tripped = True
            self.trips += 1
        return self.tripped
