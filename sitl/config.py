"""The simulated vehicle's configuration: ``configs/vehicle.toml`` into frozen, validated dataclasses.

Every key carries its unit in its name (``mass_kg``, ``time_constant_s``) except the ``[px4]``
section, which uses PX4's parameter names and units (see :mod:`sitl.params`). Unknown keys,
missing keys, wrong types, out-of-range values and keys with another unit than expected are
errors that name the file, the section and the key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from sitl.params import PARAMS

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_VEHICLE_CONFIG = CONFIG_DIR / "vehicle.toml"
DEFAULT_FIELD_CONFIG = CONFIG_DIR / "field.toml"

Vec3 = tuple[float, float, float]


class ConfigError(ValueError):
    """A configuration file is unreadable or does not match its schema."""


def _positive(**extra: float) -> dict:
    return {"gt": 0.0, **extra}


@dataclass(frozen=True)
class Airframe:
    mass_kg: float = field(metadata=_positive())
    arm_length_m: float = field(metadata=_positive())
    thrust_coefficient_n_s2: float = field(metadata=_positive())
    drag_torque_coefficient_n_m_s2: float = field(metadata=_positive())
    inertia_kg_m2: Vec3 = field(metadata=_positive())
    rotor_inertia_kg_m2: float = field(metadata={"ge": 0.0})
    linear_drag_kg_s: Vec3 = field(metadata={"ge": 0.0})
    max_thrust_to_weight: float = field(metadata={"gt": 1.0, "le": 20.0})
    collision_radius_m: float = field(metadata=_positive())


@dataclass(frozen=True)
class Motors:
    time_constant_s: float = field(metadata={"ge": 0.001, "le": 1.0})
    rotor_speed_min_rad_s: float = field(metadata={"ge": 0.0})


@dataclass(frozen=True)
class Simulation:
    physics_rate_hz: int = field(metadata={"ge": 50, "le": 10000})
    gravity_m_s2: float = field(metadata=_positive())
    ground_down_m: float = field(metadata={})


@dataclass(frozen=True)
class Noise:
    seed: int = field(metadata={"ge": 0})
    position_m: float = field(metadata={"ge": 0.0})
    velocity_m_s: float = field(metadata={"ge": 0.0})
    attitude_rad: float = field(metadata={"ge": 0.0})
    body_rate_rad_s: float = field(metadata={"ge": 0.0})


@dataclass(frozen=True)
class VehicleConfig:
    """The whole vehicle configuration; derived quantities are properties, not stored twice."""

    airframe: Airframe
    motors: Motors
    simulation: Simulation
    noise: Noise
    px4: Mapping[str, float]
    source: str = "<defaults>"

    @property
    def weight_n(self) -> float:
        return self.airframe.mass_kg * self.simulation.gravity_m_s2

    @property
    def max_thrust_n(self) -> float:
        """Total thrust at normalized thrust 1 (all rotors at full speed)."""
        return self.airframe.max_thrust_to_weight * self.weight_n

    @property
    def rotor_speed_max_rad_s(self) -> float:
        return math.sqrt(self.max_thrust_n / 4.0 / self.airframe.thrust_coefficient_n_s2)

    @property
    def hover_thrust(self) -> float:
        """Normalized thrust that balances gravity (0.25 for a 4:1 thrust-to-weight airframe)."""
        return 1.0 / self.airframe.max_thrust_to_weight

    @property
    def physics_dt_s(self) -> float:
        return 1.0 / self.simulation.physics_rate_hz


@dataclass(frozen=True)
class FieldOrigin:
    """The geodetic point at local NED (0, 0, 0); WGS-84, height above the ellipsoid."""

    lat_deg: float = field(metadata={"ge": -90.0, "le": 90.0})
    lon_deg: float = field(metadata={"ge": -180.0, "le": 180.0})
    alt_m: float = field(metadata={"ge": -1000.0, "le": 10000.0})


def load_field_origin(path: str | Path | None = None) -> FieldOrigin:
    """Read ``[origin]`` from a field TOML file (default ``configs/field.toml``)."""
    path = Path(path) if path is not None else DEFAULT_FIELD_CONFIG
    doc = _read_toml(path)
    _check_keys(doc, {"origin"}, path, "")
    return _build(FieldOrigin, doc["origin"], path, "origin")


def parse_origin(text: str) -> FieldOrigin:
    """``LAT,LON,ALT`` (degrees, degrees, metres) from the command line."""
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"--origin: expected LAT,LON,ALT (deg,deg,m), got {text!r}") from None
    table = {"lat_deg": lat, "lon_deg": lon, "alt_m": alt}
    return _build(FieldOrigin, table, Path("--origin"), "")


_SECTIONS: dict[str, type] = {
    "airframe": Airframe,
    "motors": Motors,
    "simulation": Simulation,
    "noise": Noise,
}


def load_vehicle_config(path: str | Path | None = None) -> VehicleConfig:
    """Read and validate a vehicle TOML file (default ``configs/vehicle.toml``).

    Raises:
        ConfigError: naming the file, section and key of the first problem found.
    """
    path = Path(path) if path is not None else DEFAULT_VEHICLE_CONFIG
    doc = _read_toml(path)
    _check_keys(doc, set(_SECTIONS) | {"px4"}, path, "")
    sections = {name: _build(cls, doc[name], path, name) for name, cls in _SECTIONS.items()}
    px4 = _read_px4(doc["px4"], path)
    return VehicleConfig(**sections, px4=types.MappingProxyType(px4), source=str(path))


def _read_toml(path: Path) -> dict:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


def _where(path: Path, section: str, key: str = "") -> str:
    return f"{path}: [{section}] {key}".rstrip() if section else f"{path}: {key}"


def _check_keys(table: object, expected: set[str], path: Path, section: str) -> None:
    if not isinstance(table, dict):
        raise ConfigError(f"{_where(path, section)}: expected a table")
    for key in sorted(set(table) - expected):
        # A key that differs from an expected one only in its unit suffix is a unit mistake.
        stems = [e for e in expected if key.startswith(_stem(e) + "_") and _stem(e) != e]
        hint = f" (wrong unit? this file expects '{stems[0]}')" if stems else ""
        raise ConfigError(f"{_where(path, section, key)}: unknown key{hint}")
    for key in sorted(expected - set(table)):
        raise ConfigError(f"{_where(path, section, key)}: missing key")


_UNIT_SUFFIXES = ("_n_m_s2", "_n_s2", "_kg_m2", "_kg_s", "_m_s2", "_m_s", "_rad_s", "_rad", "_kg",
                  "_hz", "_m", "_s")


def _stem(key: str) -> str:
    for suffix in _UNIT_SUFFIXES:
        if key.endswith(suffix):
            return key[: -len(suffix)]
    return key


def _build(cls: type, table: object, path: Path, section: str):
    fields = dataclasses.fields(cls)
    _check_keys(table, {f.name for f in fields}, path, section)
    hints = typing.get_type_hints(cls)
    values = {}
    for f in fields:
        where = _where(path, section, f.name)
        value = _coerce(table[f.name], hints[f.name], where)
        for item in value if isinstance(value, tuple) else (value,):
            _check_range(item, f.metadata, where)
        values[f.name] = value
    return cls(**values)


def _coerce(value: object, hint: object, where: str):
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        return _as_float(value, where)
    if typing.get_origin(hint) is tuple:
        n = len(typing.get_args(hint))
        if not isinstance(value, list) or len(value) != n:
            raise ConfigError(f"{where}: expected a list of {n} numbers, got {value!r}")
        return tuple(_as_float(v, where) for v in value)
    raise AssertionError(f"unsupported config type {hint}")  # a schema bug, not user input


def _as_float(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite, got {value!r}")
    return float(value)


def _check_range(value: float, bounds: Mapping[str, float], where: str) -> None:
    if "gt" in bounds and not value > bounds["gt"]:
        raise ConfigError(f"{where}: must be > {bounds['gt']}, got {value}")
    if "ge" in bounds and not value >= bounds["ge"]:
        raise ConfigError(f"{where}: must be >= {bounds['ge']}, got {value}")
    if "le" in bounds and not value <= bounds["le"]:
        raise ConfigError(f"{where}: must be <= {bounds['le']}, got {value}")


def _read_px4(table: object, path: Path) -> dict[str, float]:
    _check_keys(table, set(PARAMS), path, "px4")
    out = {}
    for name, spec in PARAMS.items():
        where = _where(path, "px4", name)
        value = _as_float(table[name], where)
        if spec.type == "int" and not float(value).is_integer():
            raise ConfigError(f"{where}: expected an integer, got {table[name]!r}")
        _check_range(value, {"ge": spec.min, "le": spec.max}, f"{where} ({spec.unit or 'no unit'})")
        out[name] = value
    return out
