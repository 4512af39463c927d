"""Typed loader for the fjm configuration files (no rclpy).

The YAML files in ``fjm_description/config`` are ROS 2 parameter files
(``/**: ros__parameters: ...``), so the same file loads into a node with
``--ros-args --params-file`` and into the offline tools through this module.

Every key has a range in :data:`RANGES`; the loader and the nodes' parameter
descriptors both read it, so a value refused offline is refused at runtime
with the same message.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import yaml

PACKAGE = 'fjm_description'


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


@dataclass(frozen=True)
class Range:
    """Allowed interval of a parameter; open ends exclude the bound."""

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    choices: tuple = ()

    def contains(self, value: Any) -> bool:
        if self.choices:
            return value in self.choices
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if not math.isfinite(value) and not (math.isinf(self.high) or math.isinf(self.low)):
            return False
        if math.isnan(value):
            return False
        if value < self.low or (self.low_open and value == self.low):
            return False
        if value > self.high or (self.high_open and value == self.high):
            return False
        return True

    def describe(self) -> str:
        if self.choices:
            return 'one of ' + ', '.join(repr(c) for c in self.choices)
        lo = '(' if self.low_open or math.isinf(self.low) else '['
        hi = ')' if self.high_open or math.isinf(self.high) else ']'
        return f'{lo}{_fmt(self.low)}, {_fmt(self.high)}{hi}'


def _fmt(x: float) -> str:
    if math.isinf(x):
        return 'inf' if x > 0 else '-inf'
    return f'{x:g}'


POS = Range(0.0, math.inf, low_open=True)
NONNEG = Range(0.0, math.inf)

#: Allowed range of every configuration key, by its dotted ROS parameter name.
RANGES: dict[str, Range] = {
    'plant.m': POS, 'plant.k': POS, 'plant.J': POS, 'plant.I': POS,
    'plant.g': NONNEG, 'plant.l': POS, 'plant.N': POS,
    'plant.u_max': Range(0.0, 48.0, low_open=True),
    'link_encoder.counts_per_rev': Range(4, 2 ** 24),
    'link_encoder.direction': Range(choices=(1, -1)),
    'link_encoder.offset': Range(-2 * math.pi, 2 * math.pi),
    'motor_encoder.counts_per_rev': Range(4, 2 ** 24),
    'motor_encoder.gear_ratio': POS,
    'motor_encoder.direction': Range(choices=(1, -1)),
    'motor_encoder.offset': Range(-2 * math.pi, 2 * math.pi),
    'control_period': Range(1e-4, 0.1),
    'synergetic.K': Range(-math.inf, 0.0, high_open=True),
    'synergetic.T2': POS, 'synergetic.T3': POS,
    'synergetic.c1': POS, 'synergetic.k1': POS, 'synergetic.gamma': POS,
    'synergetic.beta': Range(0.5, 1.0, low_open=True, high_open=True),
    'synergetic.manifold': Range(choices=('printed', 'tracking')),
    'synergetic.adaptation': Range(choices=('derived', 'printed', 'off')),
    'synergetic.d_max': POS,
    'shaper.enabled': Range(choices=(True, False)),
    'shaper.min_duration': Range(0.0, 60.0),
    'shaper.max_velocity': POS,
    'shaper.max_acceleration': POS,
    'shaper.mode': Range(choices=('fixed', 'min-time')),
    'shaper.voltage_margin': Range(0.0, 48.0),
    'estimator.kind': Range(choices=('kalman', 'levant', 'difference', 'exact')),
    'estimator.accel_noise_link': POS, 'estimator.accel_noise_motor': POS,
    'estimator.disturbance_noise': POS,
    'estimator.deadzone_link': Range(0.0, 1.0), 'estimator.deadzone_motor': Range(0.0, 1.0),
    'pid.kp': NONNEG, 'pid.ki': NONNEG, 'pid.kd': NONNEG, 'pid.kl': Range(-1000.0, 1000.0),
    'pid.integral_limit': POS,
    'lqr.q_link': POS, 'lqr.q_link_velocity': NONNEG, 'lqr.q_motor': NONNEG,
    'lqr.q_motor_velocity': NONNEG, 'lqr.q_integral': POS, 'lqr.r': POS, 'lqr.integral_limit': POS,
}


def check(name: str, value: Any) -> None:
    """Raise :class:`ConfigError` unless ``value`` lies in the range of ``name``."""
    rng = RANGES.get(name)
    if rng is None:
        return
    if isinstance(value, bool) and not rng.choices:
        raise ConfigError(f'{name} = {value!r} is not a number; allowed range {rng.describe()}')
    if not rng.contains(value):
        raise ConfigError(f'{name} = {value!r} is outside the allowed range {rng.describe()}')


def check_message(name: str, value: Any) -> str:
    """The refusal message for ``name = value``, or '' when it is allowed."""
    try:
        check(name, value)
    except ConfigError as exc:
        return str(exc)
    return ''


@dataclass(frozen=True)
class EncoderConfig:
    """An incremental encoder: ``angle = direction * counts * 2*pi/counts_per_rev + offset`` (rad)."""

    counts_per_rev: int
    direction: int = 1
    offset: float = 0.0
    gear_ratio: float = 1.0

    @property
    def resolution(self) -> float:
        """One count, rad."""
        return 2.0 * math.pi / self.counts_per_rev


@dataclass(frozen=True)
class PlantConfig:
    """Parameters of the FJM, eq. (6)/(7), in SI units."""

    m: float = 0.25
    k: float = 20.0
    J: float = 1.0
    I: float = 0.2  # noqa: E741 - the paper's symbol
    g: float = 9.81
    l: float = 0.35  # noqa: E741 - the paper's symbol
    N: float = 30.0
    u_max: float = 12.0
    link_encoder: EncoderConfig = EncoderConfig(4000)
    motor_encoder: EncoderConfig = EncoderConfig(16896, gear_ratio=264.0)

    @property
    def mgl(self) -> float:
        """Gravity torque amplitude m*g*l, N*m."""
        return self.m * self.g * self.l


@dataclass(frozen=True)
class ShaperConfig:
    """Reference shaper limits (saturation safety, see fjm_controller.shaper)."""

    enabled: bool = True
    min_duration: float = 0.5
    max_velocity: float = 20.0
    max_acceleration: float = 120.0
    #: 'fixed': the duration from min_duration and the kinematic limits; 'min-time': the shortest
    #: merge whose feed-forward voltage stays within +-(u_max - voltage_margin) (docs/planner.md)
    mode: str = 'fixed'
    #: V left for feedback, the error of d_hat and of the model (min-time mode)
    voltage_margin: float = 2.0


@dataclass(frozen=True)
class ObserverConfig:
    """Tuning of the Kalman observer (fjm_controller.estimator.KalmanObserver)."""

    accel_noise_link: float = 0.01
    accel_noise_motor: float = 0.01
    disturbance_noise: float = 0.3
    deadzone_link: float = 0.3
    deadzone_motor: float = 0.5


@dataclass(frozen=True)
class SynergeticConfig:
    """Gains and options of the adaptive finite-time synergetic law, eqs. (10)-(25)."""

    K: float = -90.0
    T2: float = 0.12
    T3: float = 0.12
    c1: float = 100.0
    beta: float = 0.9
    k1: float = 100.0
    gamma: float = 0.01
    manifold: str = 'printed'
    adaptation: str = 'derived'
    d_max: float = 100.0
    control_period: float = 0.0025
    shaper: ShaperConfig = ShaperConfig()
    estimator: str = 'kalman'
    observer: ObserverConfig = ObserverConfig()


@dataclass(frozen=True)
class PidConfig:
    """Baseline PID with gravity compensation (fjm_controller.pid)."""

    kp: float = 106.0
    ki: float = 88.0
    kd: float = 8.7
    kl: float = 77.0
    integral_limit: float = 2.0
    control_period: float = 0.0025


@dataclass(frozen=True)
class LqrConfig:
    """Baseline discrete LQR with integral action (fjm_controller.lqr): weights of Q and R."""

    q_link: float = 40000.0
    q_link_velocity: float = 1.0
    q_motor: float = 100.0
    q_motor_velocity: float = 1.0
    q_integral: float = 400000.0
    r: float = 0.01
    integral_limit: float = 2.0


def config_dir() -> Path:
    """Folder of the installed config files (ament index), else the source tree's."""
    try:
        from ament_index_python.packages import get_package_share_directory
        share = Path(get_package_share_directory(PACKAGE)) / 'config'
        if share.is_dir():
            return share
    except Exception:  # not installed with colcon, or ament_index not importable
        pass
    return Path(__file__).resolve().parent.parent / 'config'


def config_path(name: str) -> Path:
    """Path of a config file of this package, e.g. ``config_path('plant.yaml')``."""
    return config_dir() / name


def read_parameters(path: str | Path) -> dict[str, Any]:
    """Flatten the ``ros__parameters`` of a ROS 2 parameter file into dotted keys.

    Accepts the ``/**`` wildcard or any node name; keys of several node
    sections are merged in file order.
    """
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f'{path}: cannot read: {exc}') from exc
    if not isinstance(doc, dict):
        raise ConfigError(f'{path}: not a ROS 2 parameter file (no mapping at the top)')
    flat: dict[str, Any] = {}
    for section in doc.values():
        if isinstance(section, dict) and 'ros__parameters' in section:
            _flatten(section['ros__parameters'] or {}, '', flat)
    if not flat:
        raise ConfigError(f'{path}: no ros__parameters section')
    return flat


def _flatten(tree: Mapping[str, Any], prefix: str, out: dict[str, Any]) -> None:
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            _flatten(value, name + '.', out)
        else:
            out[name] = value


def _take(params: Mapping[str, Any], name: str, default: Any, source: str) -> Any:
    value = params.get(name, default)
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    try:
        check(name, value)
    except ConfigError as exc:
        raise ConfigError(f'{source}: {exc}') from None
    return value


def _encoder(params: Mapping[str, Any], prefix: str, default: EncoderConfig, source: str) -> EncoderConfig:
    return EncoderConfig(
        counts_per_rev=int(_take(params, f'{prefix}.counts_per_rev', default.counts_per_rev, source)),
        direction=int(_take(params, f'{prefix}.direction', default.direction, source)),
        offset=_take(params, f'{prefix}.offset', default.offset, source),
        gear_ratio=_take(params, f'{prefix}.gear_ratio', default.gear_ratio, source)
        if prefix == 'motor_encoder' else 1.0,
    )


def plant_from_parameters(params: Mapping[str, Any], source: str = 'parameters') -> PlantConfig:
    """Build a :class:`PlantConfig` from dotted parameters; missing keys take the paper's values."""
    d = PlantConfig()
    values = {f.name: _take(params, f'plant.{f.name}', getattr(d, f.name), source)
              for f in dataclasses.fields(PlantConfig) if not f.name.endswith('encoder')}
    return PlantConfig(**values,
                       link_encoder=_encoder(params, 'link_encoder', d.link_encoder, source),
                       motor_encoder=_encoder(params, 'motor_encoder', d.motor_encoder, source))


def synergetic_from_parameters(params: Mapping[str, Any], source: str = 'parameters') -> SynergeticConfig:
    """Build a :class:`SynergeticConfig` from dotted parameters; missing keys take the paper's values."""
    d = SynergeticConfig()
    values = {f.name: _take(params, f'synergetic.{f.name}', getattr(d, f.name), source)
              for f in dataclasses.fields(SynergeticConfig)
              if f.name not in ('shaper', 'estimator', 'observer', 'control_period')}
    s = d.shaper
    shaper = ShaperConfig(**{f.name: _take(params, f'shaper.{f.name}', getattr(s, f.name), source)
                             for f in dataclasses.fields(ShaperConfig)})
    o = d.observer
    observer = ObserverConfig(**{f.name: _take(params, f'estimator.{f.name}', getattr(o, f.name), source)
                                 for f in dataclasses.fields(ObserverConfig)})
    return SynergeticConfig(**values, shaper=shaper, observer=observer,
                            control_period=_take(params, 'control_period', d.control_period, source),
                            estimator=_take(params, 'estimator.kind', d.estimator, source))


def pid_from_parameters(params: Mapping[str, Any], source: str = 'parameters') -> PidConfig:
    """Build a :class:`PidConfig` from dotted parameters."""
    d = PidConfig()
    values = {f.name: _take(params, f'pid.{f.name}', getattr(d, f.name), source)
              for f in dataclasses.fields(PidConfig) if f.name != 'control_period'}
    return PidConfig(**values, control_period=_take(params, 'control_period', d.control_period, source))


def lqr_from_parameters(params: Mapping[str, Any], source: str = 'parameters') -> LqrConfig:
    """Build a :class:`LqrConfig` from dotted parameters."""
    d = LqrConfig()
    return LqrConfig(**{f.name: _take(params, f'lqr.{f.name}', getattr(d, f.name), source)
                        for f in dataclasses.fields(LqrConfig)})


def load_plant_config(path: str | Path | None = None) -> PlantConfig:
    """Load ``plant.yaml`` (default: the package's) into a validated :class:`PlantConfig`."""
    path = Path(path) if path else config_path('plant.yaml')
    return plant_from_parameters(read_parameters(path), str(path))


def load_synergetic_config(path: str | Path | None = None) -> SynergeticConfig:
    """Load ``synergetic.yaml`` (default: the package's) into a validated :class:`SynergeticConfig`."""
    path = Path(path) if path else config_path('synergetic.yaml')
    return synergetic_from_parameters(read_parameters(path), str(path))


def load_pid_config(path: str | Path | None = None) -> PidConfig:
    """Load ``pid.yaml`` (default: the package's) into a validated :class:`PidConfig`."""
    path = Path(path) if path else config_path('pid.yaml')
    return pid_from_parameters(read_parameters(path), str(path))


def load_lqr_config(path: str | Path | None = None) -> LqrConfig:
    """Load ``lqr.yaml`` (default: the package's) into a validated :class:`LqrConfig`."""
    path = Path(path) if path else config_path('lqr.yaml')
    return lqr_from_parameters(read_parameters(path), str(path))


def default_parameters() -> dict[str, Any]:
    """Every dotted parameter name with its default (the paper's values), as the nodes declare them."""
    out: dict[str, Any] = {}
    plant = PlantConfig()
    for f in dataclasses.fields(PlantConfig):
        value = getattr(plant, f.name)
        if isinstance(value, EncoderConfig):
            for g in dataclasses.fields(EncoderConfig):
                if g.name != 'gear_ratio' or f.name == 'motor_encoder':
                    out[f'{f.name}.{g.name}'] = getattr(value, g.name)
        else:
            out[f'plant.{f.name}'] = value
    syn = SynergeticConfig()
    for f in dataclasses.fields(SynergeticConfig):
        if f.name == 'shaper':
            for g in dataclasses.fields(ShaperConfig):
                out[f'shaper.{g.name}'] = getattr(syn.shaper, g.name)
        elif f.name == 'estimator':
            out['estimator.kind'] = syn.estimator
        elif f.name == 'observer':
            for g in dataclasses.fields(ObserverConfig):
                out[f'estimator.{g.name}'] = getattr(syn.observer, g.name)
        elif f.name == 'control_period':
            out['control_period'] = syn.control_period
        else:
            out[f'synergetic.{f.name}'] = getattr(syn, f.name)
    pid = PidConfig()
    for f in dataclasses.fields(PidConfig):
        if f.name != 'control_period':
            out[f'pid.{f.name}'] = getattr(pid, f.name)
    lqr = LqrConfig()
    for f in dataclasses.fields(LqrConfig):
        out[f'lqr.{f.name}'] = getattr(lqr, f.name)
    return out


__all__ = [
    'ConfigError', 'Range', 'RANGES', 'check', 'check_message', 'EncoderConfig', 'PlantConfig',
    'ShaperConfig', 'ObserverConfig', 'SynergeticConfig', 'PidConfig', 'LqrConfig', 'config_dir', 'config_path',
    'read_parameters',
    'plant_from_parameters', 'synergetic_from_parameters', 'pid_from_parameters', 'lqr_from_parameters',
    'load_plant_config', 'load_synergetic_config', 'load_pid_config', 'load_lqr_config', 'default_parameters',
]
