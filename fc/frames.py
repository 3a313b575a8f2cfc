"""Frames: geodetic (WGS-84) <-> local NED about the field origin, and quaternion/Euler helpers.

Local NED is the tangent frame at the field origin as pymap3d computes it. Quaternions are
``[w, x, y, z]`` rotating body (FRD) to NED; Euler angles are 3-2-1 (yaw, pitch, roll), radians.
"""

from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pymap3d

from configschema import CONFIG_DIR

DEFAULT_FIELD_CONFIG = CONFIG_DIR / "field.toml"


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


_A, _B = 6378137.0, 6356752.31424518  # WGS-84 semi-axes (m), pymap3d's values
_E2 = _A**2 - _B**2


@functools.lru_cache(maxsize=16)
def _frame(origin: Origin) -> tuple[float, ...]:
    """The origin's ECEF position and the sines and cosines of its latitude and longitude."""
    lat, lon = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    return (*_geodetic2ecef(lat, lon, origin.alt_m), math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon))


def _geodetic2ecef(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    n = _A**2 / math.hypot(_A * math.cos(lat), _B * math.sin(lat))
    return ((n + alt) * math.cos(lat) * math.cos(lon), (n + alt) * math.cos(lat) * math.sin(lon),
            (n * (_B / _A) ** 2 + alt) * math.sin(lat))


def _ecef2geodetic(x: float, y: float, z: float) -> tuple[float, float, float] | None:
    """pymap3d's closed form (You 2000) on floats, radians; None near the poles or the centre."""
    r = math.sqrt(x**2 + y**2 + z**2)
    e = math.sqrt(_E2)
    u = math.sqrt(0.5 * (r**2 - e**2) + 0.5 * math.hypot(r**2 - e**2, 2 * e * z))
    hxy = math.hypot(x, y)
    hue = math.hypot(u, e)
    if u < 1.0 or hxy < 1.0:
        return None
    beta = math.atan(hue / u * z / hxy)
    beta += ((_B * u - _A * hue + e**2) * math.sin(beta)) / (_A * hue * 1 / math.cos(beta) - e**2 * math.cos(beta))
    lat = math.atan(_A / _B * math.tan(beta))
    alt = math.hypot(z - _B * math.sin(beta), hxy - _A * math.cos(beta))
    if x**2 / _A**2 + y**2 / _A**2 + z**2 / _B**2 < 1:
        alt = -alt
    return lat, math.atan2(y, x), alt


# pymap3d's formulas on plain floats: the same numbers (to ~1e-9 m), ~20x faster than its numpy
# path, which would be a third of a lockstep run without a controller (each report is encoded, decoded).
def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float, origin: Origin) -> np.ndarray:
    x0, y0, z0, slat, clat, slon, clon = _frame(origin)
    x, y, z = _geodetic2ecef(math.radians(lat_deg), math.radians(lon_deg), alt_m)
    u, v, w = x - x0, y - y0, z - z0
    t = clon * u + slon * v
    east = -slon * u + clon * v
    up = clat * t + slat * w
    north = -slat * t + clat * w
    return np.array([north, east, -up], float)


def ned_to_geodetic(ned_m, origin: Origin) -> tuple[float, float, float]:
    x0, y0, z0, slat, clat, slon, clon = _frame(origin)
    north, east, up = float(ned_m[0]), float(ned_m[1]), -float(ned_m[2])
    t = clat * up - slat * north
    w = slat * up + clat * north
    out = _ecef2geodetic(x0 + clon * t - slon * east, y0 + slon * t + clon * east, z0 + w)
    if out is None:  # pymap3d handles those
        lat, lon, alt = pymap3d.ned2geodetic(ned_m[0], ned_m[1], ned_m[2], origin.lat_deg, origin.lon_deg,
                                             origin.alt_m)
        return float(lat), float(lon), float(alt)
    return math.degrees(out[0]), math.degrees(out[1]), out[2]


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
