"""Input-disturbance models d(t), N*m (the ``d`` of eq. (6)), no rclpy."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping


@dataclass(frozen=True)
class Constant:
    """``d(t) = value`` (N*m). The paper's simulations use 50 N*m."""

    value: float = 0.0

    def __call__(self, t: float) -> float:
        return self.value


@dataclass(frozen=True)
class Step:
    """``d(t) = before`` for ``t < time`` (s), ``after`` from then on (N*m)."""

    time: float
    after: float
    before: float = 0.0

    def __call__(self, t: float) -> float:
        return self.after if t >= self.time else self.before


@dataclass(frozen=True)
class Sinusoid:
    """``d(t) = offset + amplitude sin(omega t + phase)``: N*m, rad/s, rad."""

    amplitude: float
    omega: float
    phase: float = 0.0
    offset: float = 0.0

    def __call__(self, t: float) -> float:
        return self.offset + self.amplitude * math.sin(self.omega * t + self.phase)


KINDS = {'constant': Constant, 'step': Step, 'sinusoid': Sinusoid}


@dataclass(frozen=True)
class StartingAt:
    """``d(t) = 0`` before ``start`` (s), then ``inner(t - start)``: d's own clock starts there (N*m).

    A scenario's t = 0 is its first setpoint; ``start = None`` (not yet known) gives 0 throughout.
    """

    inner: Any
    start: float | None = None

    def __call__(self, t: float) -> float:
        if self.start is None or t < self.start:
            return 0.0
        return self.inner(t - self.start)


def from_spec(spec: Mapping[str, Any] | float | None):
    """Build a disturbance from ``{'kind': 'step', 'time': 1, 'after': 50}`` or a number (constant)."""
    if spec is None:
        return Constant(0.0)
    if isinstance(spec, (int, float)):
        return Constant(float(spec))
    spec = dict(spec)
    kind = spec.pop('kind', 'constant')
    if kind not in KINDS:
        raise ValueError(f'disturbance kind = {kind!r} is not one of {", ".join(KINDS)}')
    try:
        return KINDS[kind](**{k: float(v) for k, v in spec.items()})
    except TypeError as exc:
        raise ValueError(f'disturbance {kind}: {exc}') from None
