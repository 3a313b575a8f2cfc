"""The simulated vehicle's configuration: ``configs/vehicle.toml`` into frozen, validated dataclasses.

Every key carries its unit in its name (``mass_kg``, ``time_constant_s``) except the ``[px4]``
section, which uses PX4's parameter names and units (see :mod:`sitl.params`). Unknown keys,
missing keys, wrong types, out-of-range values and keys with another unit than expected are
errors that name the file, the section and the key.
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from configschema import CONFIG_DIR, Rule, check_keys, check_table, integer, number, parse_toml, read_toml, vector
from configschema import where as _where
from sitl.params import PARAMS

DEFAULT_VEHICLE_CONFIG = CONFIG_DIR / "vehicle.toml"
DEFAULT_FIELD_CONFIG = CONFIG_DIR / "field.toml"

Vec3 = tuple[float, float, float]


class ConfigError(ValueError):
    """A configuration file is unreadable or does not match its schema."""


def _rule(rule: Rule) -> dict:
    return {"rule": rule}


@dataclass(frozen=True)
class Airframe:
    mass_kg: float = field(metadata=_rule(number(gt=0.0)))
    arm_length_m: float = field(metadata=_rule(number(gt=0.0)))
    thrust_coefficient_n_s2: float = field(metadata=_rule(number(gt=0.0)))
    drag_torque_coefficient_n_m_s2: float = field(metadata=_rule(number(gt=0.0)))
    inertia_kg_m2: Vec3 = field(metadata=_rule(vector(3, gt=0.0)))
    rotor_inertia_kg_m2: float = field(metadata=_rule(number(0.0)))
    linear_drag_kg_s: Vec3 = field(metadata=_rule(vector(3, 0.0)))
    max_thrust_to_weight: float = field(metadata=_rule(number(hi=20.0, gt=1.0)))
    collision_radius_m: float = field(metadata=_rule(number(gt=0.0)))


@dataclass(frozen=True)
class Motors:
    time_constant_s: float = field(metadata=_rule(number(0.001, 1.0)))
    rotor_speed_min_rad_s: float = field(metadata=_rule(number(0.0)))


@dataclass(frozen=True)
class Simulation:
    physics_rate_hz: int = field(metadata=_rule(integer(50, 10000)))
    gravity_m_s2: float = field(metadata=_rule(number(gt=0.0)))
    ground_down_m: float = field(metadata=_rule(number()))


@dataclass(frozen=True)
class Noise:
    seed: int = field(metadata=_rule(integer(0)))
    position_m: float = field(metadata=_rule(number(0.0)))
    velocity_m_s: float = field(metadata=_rule(number(0.0)))
    attitude_rad: float = field(metadata=_rule(number(0.0)))
    body_rate_rad_s: float = field(metadata=_rule(number(0.0)))


@dataclass(frozen=True)
class Wind:
    """The air the vehicle flies in: a mean wind and Dryden turbulence (sitl/wind.py); off by default."""

    speed_m_s: float = field(default=0.0, metadata=_rule(number(0.0, 50.0)))
    direction_deg: float = field(default=0.0, metadata=_rule(number(-360.0, 360.0)))  # where it blows from
    turbulence_w20_m_s: float = field(default=0.0, metadata=_rule(number(0.0, 50.0)))  # 0: none
    seed: int = field(default=0, metadata=_rule(integer(0)))

    @property
    def on(self) -> bool:
        return self.speed_m_s > 0.0 or self.turbulence_w20_m_s > 0.0


@dataclass(frozen=True)
class VehicleConfig:
    """The whole vehicle configuration; derived quantities are properties, not stored twice."""

    airframe: Airframe
    motors: Motors
    simulation: Simulation
    noise: Noise
    px4: Mapping[str, float]
    source: str = "<defaults>"
    wind: Wind = Wind()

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

    lat_deg: float = field(metadata=_rule(number(-90.0, 90.0)))
    lon_deg: float = field(metadata=_rule(number(-180.0, 180.0)))
    alt_m: float = field(metadata=_rule(number(-1000.0, 10000.0)))


def load_field_origin(path: str | Path | None = None) -> FieldOrigin:
    """Read ``[origin]`` from a field TOML file (default ``configs/field.toml``)."""
    path = Path(path) if path is not None else DEFAULT_FIELD_CONFIG
    doc = read_toml(path, ConfigError)
    check_keys(doc, {"origin"}, path, "", ConfigError, kind="section")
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
    return vehicle_config_from_doc(read_toml(path, ConfigError), path)


def vehicle_config_from_text(text: str, source: str | Path) -> VehicleConfig:
    """A vehicle configuration from a file's text (as a campaign carries it to its workers)."""
    return vehicle_config_from_doc(parse_toml(text, source, ConfigError), Path(source))


def vehicle_config_from_doc(doc: dict, path: Path) -> VehicleConfig:
    check_keys(doc, set(_SECTIONS) | {"px4"}, path, "", ConfigError, kind="section", optional=frozenset({"wind"}))
    sections = {name: _build(cls, doc[name], path, name) for name, cls in _SECTIONS.items()}
    px4 = _read_px4(doc["px4"], path)
    wind = _build(Wind, doc["wind"], path, "wind") if "wind" in doc else Wind()
    return VehicleConfig(**sections, px4=types.MappingProxyType(px4), source=str(path), wind=wind)


def _build(cls: type, table: object, path: Path, section: str):
    """A section's dataclass from its table, each field checked by the rule in its metadata."""
    rules = {f.name: f.metadata["rule"] for f in dataclasses.fields(cls)}
    return cls(**check_table(table, rules, path, section, ConfigError))


PX4_DEFAULTS = {name: spec.default for name, spec in PARAMS.items() if spec.default is not None}  # may be left out


def _read_px4(table: object, path: Path) -> dict[str, float]:
    """PX4's parameters by their own names and units; integer parameters as whole numbers."""
    check_keys(table, set(PARAMS) - set(PX4_DEFAULTS), path, "px4", ConfigError, optional=frozenset(PX4_DEFAULTS))
    out = {}
    for name, spec in PARAMS.items():
        here = _where(path, "px4", name)
        raw = table.get(name, PX4_DEFAULTS.get(name))
        value = number(spec.min, spec.max).check(raw, f"{here} ({spec.unit or 'no unit'})", ConfigError)
        if spec.type == "int" and not value.is_integer():
            raise ConfigError(f"{here}: expected an integer, got {raw!r}")
        out[name] = value
    return out
