"""Geodetic <-> local NED against hand-computed WGS-84 geometry, and the Euler/quaternion helpers."""

import math

import numpy as np
import pytest

from fc.frames import Origin, euler_to_quat, geodetic_to_ned, ned_to_geodetic, quat_to_euler

ORIGIN = Origin(47.397742, 8.545594, 488.0)
A, F = 6378137.0, 1 / 298.257223563  # WGS-84
E2 = F * (2 - F)


def test_small_offsets_match_the_radii_of_curvature():
    phi = math.radians(ORIGIN.lat_deg)
    meridian = A * (1 - E2) / (1 - E2 * math.sin(phi) ** 2) ** 1.5
    normal = A / math.sqrt(1 - E2 * math.sin(phi) ** 2)
    d_lat, d_lon = 1e-5, 2e-5  # degrees: about 1.1 m north, 1.5 m east
    ned = geodetic_to_ned(ORIGIN.lat_deg + d_lat, ORIGIN.lon_deg + d_lon, ORIGIN.alt_m + 3.0, ORIGIN)
    assert ned[0] == pytest.approx(meridian * math.radians(d_lat), abs=1e-3)
    assert ned[1] == pytest.approx(normal * math.cos(phi) * math.radians(d_lon), abs=1e-3)
    assert ned[2] == pytest.approx(-3.0, abs=1e-3)


def test_round_trip():
    for ned in ([0, 0, 0], [2.0, 2.0, -10.0], [-150.0, 80.0, 5.0]):
        back = geodetic_to_ned(*ned_to_geodetic(ned, ORIGIN), ORIGIN)
        assert back == pytest.approx(ned, abs=1e-6)


def test_origin_validation():
    assert Origin.parse("1,2,3") == Origin(1.0, 2.0, 3.0)
    assert Origin.load().lat_deg == ORIGIN.lat_deg
    for bad in ("1,2", "x,2,3", "91,0,0", "0,0,nan"):
        with pytest.raises(ValueError):
            Origin.parse(bad)


def test_euler_quaternion_round_trip():
    for angles in ((0.1, -0.2, 0.3), (0.0, 0.0, math.pi / 2), (-0.5, 0.4, -2.0)):
        q = euler_to_quat(*angles)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        assert quat_to_euler(q) == pytest.approx(angles)


def test_matches_pymap3d():
    import pymap3d  # the reference the float port must reproduce (to far below a millimetre)

    rng = np.random.default_rng(1)
    for origin in (ORIGIN, Origin(-33.9, 151.2, 10.0), Origin(0.0, 0.0, 0.0), Origin(89.5, -179.0, 0.0)):
        for ned in rng.normal(0.0, 300.0, (50, 3)):
            lat, lon, alt = ned_to_geodetic(ned, origin)
            ref = pymap3d.ned2geodetic(*ned, origin.lat_deg, origin.lon_deg, origin.alt_m)
            assert (lat, lon) == pytest.approx(ref[:2], abs=1e-12) and alt == pytest.approx(ref[2], abs=1e-8)
            back = pymap3d.geodetic2ned(lat, lon, alt, origin.lat_deg, origin.lon_deg, origin.alt_m)
            assert geodetic_to_ned(lat, lon, alt, origin) == pytest.approx(back, abs=1e-8)
