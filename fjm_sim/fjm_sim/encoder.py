"""Incremental encoder model: counts/rev, direction, offset, quantisation (no rclpy).

The sim uses :meth:`Encoder.counts` to turn a true angle into what the
counter reads; the bridge uses :meth:`Encoder.angle` to turn the MCU's
counts back into radians. Both publish ``angle(counts)``, so the controller
sees the same quantised signal from either.
"""

from __future__ import annotations

import math

from fjm_description.config import EncoderConfig
from fjm_description.xp import SCALAR


class Encoder:
    """``angle = direction * counts * 2*pi/counts_per_rev + offset`` (rad).

    Parameters
    ----------
    counts_per_rev : counts per revolution of the measured joint (quadrature edges)
    direction : +1 or -1, sign of counts against the positive joint angle
    offset : rad, joint angle at which the counter reads 0
    phase : fraction of a count the counter is already into its cell at
        ``angle == offset``. 0.5 (default) puts the zero in the middle of a
        cell, so the reading is the nearest count and the error is within
        +-half a count; 0 gives a floor quantiser (error in [0, 1) count).
    """

    def __init__(self, counts_per_rev: int, direction: int = 1, offset: float = 0.0, phase: float = 0.5):
        if counts_per_rev < 1:
            raise ValueError(f'counts_per_rev = {counts_per_rev} must be >= 1')
        if direction not in (1, -1):
            raise ValueError(f'direction = {direction} must be +1 or -1')
        if not 0.0 <= phase < 1.0:
            raise ValueError(f'phase = {phase} must be in [0, 1)')
        self.counts_per_rev = int(counts_per_rev)
        self.direction = int(direction)
        self.offset = float(offset)
        self.phase = float(phase)
        self.resolution = 2.0 * math.pi / self.counts_per_rev

    @classmethod
    def from_config(cls, cfg: EncoderConfig, phase: float = 0.5) -> 'Encoder':
        """Encoder of a ``link_encoder``/``motor_encoder`` section of plant.yaml."""
        return cls(cfg.counts_per_rev, cfg.direction, cfg.offset, phase)

    def counts(self, angle: float, xp=SCALAR) -> int:
        """Return what the counter reads at the true joint ``angle`` (rad; an array over trials with ``xp=NUMPY``)."""
        return xp.floor(self.direction * (angle - self.offset) / self.resolution + self.phase)

    def angle(self, counts: int) -> float:
        """Joint angle (rad) of a counter reading: the value the sim and the bridge publish."""
        return self.direction * counts * self.resolution + self.offset

    def measure(self, angle: float, xp=SCALAR) -> float:
        """Quantised measurement of ``angle`` (rad): ``angle(counts(angle))`` (floats, or arrays with ``xp=NUMPY``)."""
        return self.angle(self.counts(angle, xp))


class DifferenceVelocity:
    """The simple velocity published in ``/joint_states`` (rad/s), for tools only.

    Backward difference of the published angle over a window of ``window``
    samples: ``(theta[n] - theta[n-window]) / (t[n] - t[n-window])``. The
    controller does not use it; it runs its own estimator on the positions.
    """

    def __init__(self, window: int = 8):
        if window < 1:
            raise ValueError(f'window = {window} must be >= 1')
        self.window = window
        self._angles = [0.0] * (window + 1)
        self._times = [0.0] * (window + 1)
        self._n = 0

    def update(self, angle: float, t: float) -> float:
        """Add a sample (rad, s) and return the velocity estimate (rad/s); 0 until two samples."""
        i = self._n % (self.window + 1)
        self._angles[i] = angle
        self._times[i] = t
        self._n += 1
        if self._n < 2:
            return 0.0
        j = (self._n - 1 - min(self.window, self._n - 1)) % (self.window + 1)
        dt = t - self._times[j]
        return (angle - self._angles[j]) / dt if dt > 0 else 0.0
