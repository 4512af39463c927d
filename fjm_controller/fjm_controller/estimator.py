"""State estimation from quantised encoder angles (no rclpy).

The law needs the full state ``(x1, x2, x3, x4)`` but the rig measures only
the angles x1 (link, 4000 counts/rev) and x3 (motor side, gear output). A
velocity of one count per 2.5 ms period is 0.63 rad/s, so plain differencing
makes the voltage chatter (4.7 V RMS at rest with both angles at 4000
counts/rev, paper-notes.md; 2.1 V with this rig's 16 896-count motor angle). Three
estimators share one interface; docs/estimator.md compares them on the
paper's case 1 and explains the default:

* :class:`KalmanObserver` (default): steady-state Kalman filter of the plant
  model eq. (7) (motor line with J) driven by the applied voltage, with the
  input disturbance as an extra random-walk state, so d = 50 N*m does not
  bias the velocities.
* :class:`LevantDifferentiator`: Levant's robust exact differentiator (2nd
  order sliding modes) on each angle; model-free.
* :class:`FiniteDifference`: backward differences; the baseline.

Interface: ``reset(y1, y3, v1=0.0, v3=0.0)`` (measured angles, rad, and velocities, rad/s);
``update(y1, y3, u, dt) -> (x1, x2, x3, x4)`` where ``y1, y3`` are the angles
measured now (rad), ``u`` the voltage applied since the previous update (V)
and ``dt`` the time since then (s).

The Kalman observer's equations are written once, against an array namespace
(:mod:`fjm_description.xp`): :meth:`KalmanObserver.propagate` and
:meth:`KalmanObserver.correct` take the state as five components, floats for
the live tick, arrays over trials for :mod:`fjm_controller.batch` (and the
matrices broadcast over trials: floats, or arrays from
:meth:`KalmanObserver.models` when each trial has its own period).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import scipy.linalg

from fjm_description.config import ObserverConfig, PlantConfig
from fjm_description.xp import SCALAR


class FiniteDifference:
    """Backward differences of the measured angles: ``x2 = (y1[n] - y1[n-1]) / dt``."""

    def __init__(self, plant: PlantConfig | None = None, period: float = 0.0025):
        self.period = period
        self.reset(0.0, 0.0)

    def reset(self, y1: float, y3: float, v1: float = 0.0, v3: float = 0.0) -> None:
        """Start at the measured angles (rad) moving at ``v1``, ``v3`` (rad/s; default at rest)."""
        # the previous sample that the first difference sees: where the motion was a period ago
        self._y1, self._y3 = y1 - v1 * self.period, y3 - v3 * self.period

    def update(self, y1: float, y3: float, u: float, dt: float) -> tuple:
        """Angles as measured, velocities by backward difference (rad, rad/s)."""
        x2 = (y1 - self._y1) / dt
        x4 = (y3 - self._y3) / dt
        self._y1, self._y3 = y1, y3
        return (y1, x2, y3, x4)


class LevantDifferentiator:
    """Levant's second-order robust exact differentiator on each angle.

    ``z0' = -l2 L^(1/3) |z0 - y|^(2/3) sgn(z0 - y) + z1``,
    ``z1' = -l1 L^(1/2) |z1 - z0'|^(1/2) sgn(z1 - z0') + z2``,
    ``z2' = -l0 L sgn(z2 - z1')`` with ``(l0, l1, l2) = (1.1, 1.5, 2)``
    (Levant 2003), Euler steps of ``dt``. ``L`` bounds the third derivative
    of the angle (rad/s^3).
    """

    def __init__(self, plant: PlantConfig | None = None, period: float = 0.0025,
                 lipschitz: tuple[float, float] = (2000.0, 20000.0)):
        self.lipschitz = lipschitz
        self.reset(0.0, 0.0)

    def reset(self, y1: float, y3: float, v1: float = 0.0, v3: float = 0.0) -> None:
        """Start at the measured angles (rad) moving at ``v1``, ``v3`` (rad/s; default at rest)."""
        self._z = [[y1, v1, 0.0], [y3, v3, 0.0]]

    @staticmethod
    def _step(z: list, y: float, L: float, dt: float) -> None:
        e = z[0] - y
        v0 = -2.0 * L ** (1 / 3) * abs(e) ** (2 / 3) * math.copysign(1.0, e) + z[1]
        e1 = z[1] - v0
        v1 = -1.5 * L ** 0.5 * abs(e1) ** 0.5 * math.copysign(1.0, e1) + z[2]
        v2 = -1.1 * L * math.copysign(1.0, z[2] - v1) if z[2] != v1 else 0.0
        z[0] += dt * v0
        z[1] += dt * v1
        z[2] += dt * v2

    def update(self, y1: float, y3: float, u: float, dt: float) -> tuple:
        """Differentiated angles (rad, rad/s)."""
        a, b = self._z
        self._step(a, y1, self.lipschitz[0], dt)
        self._step(b, y3, self.lipschitz[1], dt)
        return (a[0], a[1], b[0], b[1])


class KalmanObserver:
    """Steady-state Kalman filter of eq. (7) with an input-disturbance state.

    Model, state ``z = (x1, x2, x3, x4, d)``::

        x1' = x2
        x2' = (k (x3 - x1) - mgl sin x1) / I
        x3' = x4
        x4' = (k (x1 - x3) + N u + d) / J         (J, as derived from eq. (6))
        d'  = w                                    (random walk)

    The linear part is discretised exactly (zero-order hold on u and on the
    gravity torque over each period); the gravity term uses the current
    estimate of x1. The gain is the steady-state Kalman gain of the linear
    part for quantisation noise (variance resolution^2/12 on each angle) and
    process noise on the two accelerations and on d.

    Parameters
    ----------
    plant : model parameters and encoder resolutions
    period : nominal sample time, s (other dt are discretised on demand and cached)
    accel_noise : std. dev. of unmodelled link and motor accelerations, rad/s^2 per sqrt(s)
    disturbance_noise : std. dev. of the disturbance random walk, N*m per sqrt(s)
    """

    def __init__(self, plant: PlantConfig, period: float = 0.0025,
                 accel_noise: tuple[float, float] = (0.01, 0.01), disturbance_noise: float = 0.3,
                 deadzone: tuple[float, float] = (0.3, 0.5)):
        self.plant = plant
        self._dz = (deadzone[0] * plant.link_encoder.resolution, deadzone[1] * plant.motor_encoder.resolution)
        self.period = period
        p = plant
        a, kJ = p.k / p.I, p.k / p.J
        self._A = np.array([[0, 1, 0, 0, 0],
                            [-a, 0, a, 0, 0],
                            [0, 0, 0, 1, 0],
                            [kJ, 0, -kJ, 0, 1.0 / p.J],
                            [0, 0, 0, 0, 0]], float)
        # inputs: voltage u (V) and gravity torque -mgl sin x1 (N*m) on the link
        self._B = np.array([[0, 0], [0, 1.0 / p.I], [0, 0], [p.N / p.J, 0], [0, 0]], float)
        self._C = np.array([[1, 0, 0, 0, 0], [0, 0, 1, 0, 0]], float)
        q = np.diag([0.0, accel_noise[0] ** 2, 0.0, accel_noise[1] ** 2, disturbance_noise ** 2])
        r = np.diag([p.link_encoder.resolution ** 2 / 12.0, p.motor_encoder.resolution ** 2 / 12.0])
        Phi, Gam = self._discretise(period)
        # process noise integrated over one period (first order), then the DARE
        Qd = q * period
        P = scipy.linalg.solve_discrete_are(Phi.T, self._C.T, Qd, r)
        S = self._C @ P @ self._C.T + r
        self._L = P @ self._C.T @ np.linalg.inv(S)
        self._cache: dict[int, tuple] = {}
        self._L_rows = self._L.tolist()
        self.reset(0.0, 0.0)

    @classmethod
    def from_config(cls, plant: PlantConfig, period: float, cfg: ObserverConfig) -> 'KalmanObserver':
        """Observer tuned by the ``estimator.*`` parameters."""
        return cls(plant, period, (cfg.accel_noise_link, cfg.accel_noise_motor), cfg.disturbance_noise,
                   (cfg.deadzone_link, cfg.deadzone_motor))

    def _discretise(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        n, m = self._B.shape
        M = np.zeros((n + m, n + m))
        M[:n, :n] = self._A
        M[:n, n:] = self._B
        E = scipy.linalg.expm(M * dt)
        return E[:n, :n], E[:n, n:]

    def _model(self, dt: float) -> tuple:
        key = int(round(dt * 1e5))  # 10 us buckets
        model = self._cache.get(key)
        if model is None:
            Phi, Gam = self._discretise(key * 1e-5 if key > 0 else dt)
            model = (Phi.tolist(), Gam.tolist())
            if len(self._cache) < 256:
                self._cache[key] = model
        return model

    @property
    def disturbance(self) -> float:
        """The observer's own estimate of the input disturbance, N*m (not the law's d_hat)."""
        return self._z[4]

    def models(self, dt) -> tuple:
        """``(Phi, Gam)`` of :meth:`_model` for an array of per-trial periods (s), each > 10 us.

        Returns arrays of shape (5, 5, n) and (5, 2, n), so that ``Phi[i][j]`` is the
        array over trials that :meth:`propagate` multiplies with. The matrices of each 10 us
        bucket are computed once into a table that grows with the range of periods seen.
        """
        import numpy as np
        keys = np.rint(np.asarray(dt, float) * 1e5).astype(np.int64)
        lo, hi = int(keys.min()), int(keys.max())
        if lo < 1:
            raise ValueError(f'KalmanObserver.models: a period of {keys.min() * 1e-5} s is below 10 us')
        tab = getattr(self, '_table', None)
        if tab is None or lo < tab[0] or hi > tab[1]:
            known = self.__dict__.setdefault('_table_models', {})
            lo, hi = (lo, hi) if tab is None else (min(lo, tab[0]), max(hi, tab[1]))
            for key in range(lo, hi + 1):
                if key not in known:
                    known[key] = self._discretise(key * 1e-5)
            mats = [known[key] for key in range(lo, hi + 1)]
            tab = self._table = (lo, hi, np.array([m[0] for m in mats]), np.array([m[1] for m in mats]))
        idx = keys - tab[0]
        return (np.ascontiguousarray(np.moveaxis(tab[2][idx], 0, -1)),
                np.ascontiguousarray(np.moveaxis(tab[3][idx], 0, -1)))

    def reset(self, y1: float, y3: float, v1: float = 0.0, v3: float = 0.0, disturbance: float = 0.0) -> None:
        """Start at the measured angles (rad) moving at ``v1``, ``v3`` (rad/s; default at rest).

        ``disturbance``: the observer's initial estimate of d, N*m (0: none yet).
        """
        self._z = [y1, v1, y3, v3, disturbance]

    def propagate(self, z, u, Phi, Gam, xp=SCALAR) -> list:
        """Propagate the observer model over one period: ``z+ = Phi z + Gam (u, -mgl sin z1)``.

        ``z`` is the five components (x1, x2, x3, x4, d) and ``u`` the applied voltage (V):
        floats, or arrays over trials; ``Phi, Gam`` from :meth:`_model` (floats) or
        :meth:`models` (arrays over trials). Returns the new five components.
        """
        grav = -self.plant.mgl * xp.sin(z[0])
        return [Phi[i][0] * z[0] + Phi[i][1] * z[1] + Phi[i][2] * z[2] + Phi[i][3] * z[3]
                + Phi[i][4] * z[4] + Gam[i][0] * u + Gam[i][1] * grav for i in range(5)]

    def correct(self, zp, y1, y3, xp=SCALAR) -> list:
        """Correct the predicted components ``zp`` with the measured angles (rad) by the Kalman gain.

        Innovations within the dead zone (a fraction of a count) are quantisation, not
        information, and are dropped; floats or arrays over trials.
        """
        e1, e3 = y1 - zp[0], y3 - zp[2]
        dz1, dz3 = self._dz
        if dz1:
            e1 = e1 - xp.clip(e1, -dz1, dz1)
        if dz3:
            e3 = e3 - xp.clip(e3, -dz3, dz3)
        L = self._L_rows
        return [zp[i] + L[i][0] * e1 + L[i][1] * e3 for i in range(5)]

    def predict(self, u: float, dt: float) -> tuple:
        """Propagate the estimate over ``dt`` s with ``u`` V applied, without a measurement.

        Returns the predicted ``(x1, x2, x3, x4)`` (rad, rad/s).
        """
        Phi, Gam = self._model(dt)
        self._z = z = self.propagate(self._z, u, Phi, Gam)
        return (z[0], z[1], z[2], z[3])

    def update(self, y1: float, y3: float, u: float, dt: float) -> tuple:
        """Predict over ``dt`` with the applied ``u`` (V), correct with the angles (rad)."""
        Phi, Gam = self._model(dt)
        self._z = z = self.correct(self.propagate(self._z, u, Phi, Gam), y1, y3)
        return (z[0], z[1], z[2], z[3])

    def forecast(self, inputs) -> tuple:
        """The state after each ``(u, dt)`` of ``inputs`` in turn (V held for s), with no measurement.

        The estimate itself stays as it is (``predict`` moves it). Returns ``(x1, x2, x3, x4)``
        (rad, rad/s).
        """
        z = self._z
        for u, dt in inputs:
            Phi, Gam = self._model(dt)
            z = self.propagate(z, u, Phi, Gam)
        return (z[0], z[1], z[2], z[3])


class ExactState:
    """Pass-through for simulations with exact states (``update`` takes the state itself)."""

    def __init__(self, plant: PlantConfig | None = None, period: float = 0.0025):
        self.state = (0.0, 0.0, 0.0, 0.0)

    def reset(self, y1: float, y3: float, v1: float = 0.0, v3: float = 0.0) -> None:
        self.state = (y1, v1, y3, v3)

    def update_exact(self, state: Sequence[float]) -> tuple:
        self.state = tuple(state)
        return self.state

    def update(self, y1: float, y3: float, u: float, dt: float) -> tuple:
        return self.state


ESTIMATORS = {'kalman': KalmanObserver, 'levant': LevantDifferentiator,
              'difference': FiniteDifference, 'exact': ExactState}


def make_estimator(kind: str, plant: PlantConfig, period: float = 0.0025,
                   observer: ObserverConfig | None = None):
    """Estimator by name: 'kalman' | 'levant' | 'difference' | 'exact' (observer: Kalman tuning)."""
    if kind not in ESTIMATORS:
        raise ValueError(f'estimator.kind = {kind!r} is not one of {", ".join(ESTIMATORS)}')
    if kind == 'kalman':
        return KalmanObserver.from_config(plant, period, observer or ObserverConfig())
    return ESTIMATORS[kind](plant, period)
