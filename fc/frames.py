"""Frames: geodetic (WGS-84) <-> local NED about the field origin, and quaternion/Euler helpers.

Local NED is the tangent frame at the field origin as pymap3d computes it. Quaternions are
``[w, x, y, z]`` rotating body (FRD) to NED; Euler angles are 3-2-1 (yaw, pitch, roll), radians.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pymap3d

DEFAULT_FIELD_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "field.toml"


@dataclass(frozen=True)
class Origin:
    """The field origin: WGS-84 latitude and longitude (deg), height above the ellipsoid (m)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self):
        for name, lo, hi in (("lat_deg", -90, 90), ("lon_deg", -180, 180), ("alt_m", -1000, 10000)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
                    or not lo <= value <= hi:
                raise ValueError(f"origin {name} must be a number within [{lo}, {hi}], got {value!r}")

    @classmethod
    def parse(cls, text: str) -> Origin:
        """``LAT,LON,ALT`` from the command line."""
        try:
            lat, lon, alt = (float(v) for v in text.split(","))
        except ValueError:
            raise ValueError(f"--origin: expected LAT,LON,ALT (deg,deg,m), got {text!r}") from None
        return cls(lat, lon, alt)

    @classmethod
    def load(cls, path: str | Path | None = None) -> Origin:
        """``[origin]`` of a field TOML file (default ``configs/field.toml``)."""
        path = Path(path) if path else DEFAULT_FIELD_CONFIG
        try:
            doc = tomllib.loads(path.read_text())
            table = doc["origin"]
            if set(doc) != {"origin"} or set(table) != {"lat_deg", "lon_deg", "alt_m"}:
                raise KeyError("expected exactly [origin] lat_deg, lon_deg, alt_m")
            return cls(table["lat_deg"], table["lon_deg"], table["alt_m"])
        except (OSError, tomllib.TOMLDecodeError, KeyError, ValueError) as e:
            raise ValueError(f"{path}: {e}") from None


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float, origin: Origin) -> np.ndarray:
    n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.array([n, e, d], float)


def ned_to_geodetic(ned_m, origin: Origin) -> tuple[float, float, float]:
    lat, lon, alt = pymap3d.ned2geodetic(ned_m[0], ned_m[1], ned_m[2], origin.lat_deg, origin.lon_deg, origin.alt_m)
    return float(lat), float(lon), float(alt)


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def quat_to_euler(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw
