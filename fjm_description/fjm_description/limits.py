"""Joint limits from the URDF, the one place they are written (no rclpy).

``urdf/fjm.urdf`` declares, per joint, ``<limit lower upper velocity>`` (the mechanical end
stops, rad, and the over-speed limit, rad/s) and ``<safety_controller soft_lower_limit
soft_upper_limit>`` (the range a reference may ask for, rad). The controller clamps references
to the soft range and latches a ``limit`` fault beyond it plus a margin; the sim puts its end
stops at ``lower``/``upper``. Both read them through :func:`load_limits`.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from .config import ConfigError, config_dir

LINK_JOINT = 'link_joint'
MOTOR_JOINT = 'motor_joint'


@dataclass(frozen=True)
class JointLimit:
    """Limits of one revolute joint: end stops and soft range in rad, velocity in rad/s."""

    lower: float
    upper: float
    velocity: float
    soft_lower: float
    soft_upper: float

    def clamp(self, position: float) -> float:
        """``position`` (rad) bounded to the soft range."""
        return min(max(position, self.soft_lower), self.soft_upper)

    def violation(self, position: float, velocity: float, margin: float) -> str:
        """Why ``position`` (rad) / ``velocity`` (rad/s) break the limits, or '' when they do not.

        A position beyond the soft range by more than ``margin`` (rad), or a speed above
        ``velocity``.
        """
        if position > self.soft_upper + margin or position < self.soft_lower - margin:
            return (f'position {position:.4g} rad outside [{self.soft_lower:g}, {self.soft_upper:g}] '
                    f'+- {margin:g} rad')
        if abs(velocity) > self.velocity:
            return f'speed {abs(velocity):.4g} rad/s over {self.velocity:g} rad/s'
        return ''


@dataclass(frozen=True)
class JointLimits:
    """Limits of the link (q1 = x1) and the motor side (q2 = x3)."""

    link: JointLimit
    motor: JointLimit


def urdf_path() -> Path:
    """The package's URDF (installed share, else the source tree)."""
    return config_dir().parent / 'urdf' / 'fjm.urdf'


def _attr(el, name: str, joint: str, default: float | None = None) -> float:
    text = el.get(name) if el is not None else None
    if text is None:
        if default is None:
            raise ConfigError(f'URDF joint {joint!r}: no {name}')
        return default
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f'URDF joint {joint!r}: {name} = {text!r} is not a number') from None
    if not math.isfinite(value):
        raise ConfigError(f'URDF joint {joint!r}: {name} = {text!r} is not finite')
    return value


def parse_limits(urdf_text: str) -> JointLimits:
    """:class:`JointLimits` of ``link_joint`` and ``motor_joint`` in a URDF document."""
    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError as exc:
        raise ConfigError(f'URDF: {exc}') from None
    out = {}
    for name in (LINK_JOINT, MOTOR_JOINT):
        joint = root.find(f"joint[@name='{name}']")
        if joint is None:
            raise ConfigError(f'URDF: no joint {name!r}')
        lim = joint.find('limit')
        lower, upper = _attr(lim, 'lower', name), _attr(lim, 'upper', name)
        velocity = _attr(lim, 'velocity', name)
        safety = joint.find('safety_controller')
        soft_lower = _attr(safety, 'soft_lower_limit', name, lower)
        soft_upper = _attr(safety, 'soft_upper_limit', name, upper)
        if not (lower <= soft_lower < soft_upper <= upper) or velocity <= 0:
            raise ConfigError(f'URDF joint {name!r}: need lower <= soft_lower < soft_upper <= upper and '
                              f'velocity > 0, got {lower}, {soft_lower}, {soft_upper}, {upper}, {velocity}')
        out[name] = JointLimit(lower, upper, velocity, soft_lower, soft_upper)
    return JointLimits(link=out[LINK_JOINT], motor=out[MOTOR_JOINT])


def load_limits(path: str | Path | None = None) -> JointLimits:
    """Read the limits of ``path`` (default: the package's URDF)."""
    path = Path(path) if path else urdf_path()
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f'{path}: cannot read: {exc}') from None
    return parse_limits(text)


__all__ = ['JointLimit', 'JointLimits', 'parse_limits', 'load_limits', 'urdf_path']
