"""Remote ID (ASTM F3411) as MAVLink carries it: ``OPEN_DRONE_ID_BASIC_ID`` (12901) and
``OPEN_DRONE_ID_LOCATION`` (12902), for an aircraft another one hears, with their own conventions:

================  ====================================================================================
id_or_mac         for data received from another aircraft, its transmitter's MAC address: here a
                  locally administered unicast address from SHA-256 of the id, zero-padded to 20 bytes
uas_id            the aircraft id in ASCII, its first 20 characters, zero-padded to 20 bytes; ``id_type``
                  SERIAL_NUMBER (a real one is ANSI/CTA-2063-A formatted), ``ua_type`` HELICOPTER_OR_MULTIROTOR.
                  A reader names an aircraft by a uas_id that fills all 20 bytes by its transmitter
                  (``rid-<address>``): it may be a longer id cut short, which another aircraft's could share
direction         course over ground, cdeg 0..35999 (36100: unknown)
speed_horizontal  cm/s, at most 25425 (25500: unknown)
speed_vertical    cm/s, positive up, within +-6200 (6300: unknown)
latitude, -itude  degrees x 1e7
altitude_geodetic metres, WGS-84 (the Zenoh report's ``alt_m``); barometric and height: -1000 (unknown)
*_accuracy        ASTM categories of a 95 % bound: the tightest category ("< bound") that holds twice the report's
                  1-sigma (0: unknown, for a sigma of 0)
timestamp         seconds after the full UTC hour of the report's time, 0.1 s resolution
================  ====================================================================================

Read back (:func:`location_report`, :func:`basic_id`) with the same conventions, every field checked:
a category maps to a 1-sigma of half its bound (0, unknown, stays 0: the reader's own assumption
applies); the time is the full hour nearest the receiver's clock plus the timestamp.

Standard library only.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

from broadcast.wire import ID_PATTERN, Rejected, TrafficState

ID_TYPE_SERIAL_NUMBER, UA_TYPE_MULTIROTOR, STATUS_AIRBORNE, HEIGHT_REF_OVER_TAKEOFF = 1, 2, 2, 0
UNKNOWN_ALTITUDE_M = -1000.0
# (bound in m or m/s, category), tightest first
HORIZONTAL = ((1.0, 12), (3.0, 11), (10.0, 10), (30.0, 9), (92.6, 8), (185.2, 7), (555.6, 6), (926.0, 5))
VERTICAL = ((1.0, 6), (3.0, 5), (10.0, 4), (25.0, 3), (45.0, 2), (150.0, 1))
SPEED = ((0.3, 4), (1.0, 3), (3.0, 2), (10.0, 1))
TIME_ACCURACY_0_1_S = 1
TIME_RESOLUTION_S = 0.1     # the timestamp's; its accuracy category says no better of this receiver's reports
UNKNOWN_DIRECTION, UNKNOWN_SPEED, UNKNOWN_CLIMB, UNKNOWN_TIMESTAMP = 36100, 25500, 6300, 0xFFFF
HOUR_US = 3_600_000_000


def category(sigma: float, table) -> int:
    """The ASTM accuracy category of a 1-sigma error: the tightest whose bound holds 2 sigma."""
    if not sigma > 0:
        return 0
    return next((cat for bound, cat in table if 2.0 * sigma < bound), 0)


def transmitter(aircraft_id: str) -> list[int]:
    mac = bytearray(hashlib.sha256(aircraft_id.encode("utf-8")).digest()[:6])
    mac[0] = (mac[0] | 0x02) & 0xFE  # locally administered, unicast
    return list(mac) + [0] * 14


def basic_id_fields(state: TrafficState) -> dict:
    uas = state.id.encode("ascii")[:20]
    return {"target_system": 0, "target_component": 0, "id_or_mac": transmitter(state.id),
            "id_type": ID_TYPE_SERIAL_NUMBER, "ua_type": UA_TYPE_MULTIROTOR, "uas_id": list(uas.ljust(20, b"\0"))}


def location_fields(state: TrafficState) -> dict:
    vn, ve, vd = state.vel_ned_m_s
    return {"target_system": 0, "target_component": 0, "id_or_mac": transmitter(state.id), "status": STATUS_AIRBORNE,
            "direction": round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) % 36000,
            "speed_horizontal": min(round(math.hypot(vn, ve) * 100), 25425),
            "speed_vertical": max(-6200, min(6200, round(-vd * 100))),
            "latitude": round(state.lat_deg * 1e7), "longitude": round(state.lon_deg * 1e7),
            "altitude_barometric": UNKNOWN_ALTITUDE_M, "altitude_geodetic": state.alt_m,
            "height_reference": HEIGHT_REF_OVER_TAKEOFF, "height": UNKNOWN_ALTITUDE_M,
            "horizontal_accuracy": category(state.pos_acc_h_m, HORIZONTAL),
            "vertical_accuracy": category(state.pos_acc_v_m, VERTICAL), "barometer_accuracy": 0,
            "speed_accuracy": category(state.vel_acc_m_s, SPEED),
            "timestamp": round((state.t_us * 1e-6) % 3600.0, 1) % 3600.0, "timestamp_accuracy": TIME_ACCURACY_0_1_S}


@dataclass(frozen=True)
class RemoteIdLocation:
    """One OPEN_DRONE_ID_LOCATION in SI units; accuracies as 1-sigma (0: unknown)."""

    transmitter: tuple[int, ...]  # id_or_mac's first 6 bytes
    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_ned_m_s: tuple[float, float, float]
    seconds_after_hour: float
    pos_acc_h_m: float
    pos_acc_v_m: float
    vel_acc_m_s: float

    def time_us(self, now_us: int) -> int:
        """The report's UNIX time: its seconds after the hour, in the hour nearest ``now_us``."""
        t = now_us - now_us % HOUR_US + round(self.seconds_after_hour * 1e6)
        return t - HOUR_US if t > now_us + HOUR_US // 2 else t + HOUR_US if t < now_us - HOUR_US // 2 else t


def _fields(fields: dict, names: tuple[str, ...]) -> list | Rejected:
    try:
        values = [fields[n] for n in names]
    except (KeyError, TypeError):
        return Rejected("missing-field")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return Rejected("bad-type")
    if not all(math.isfinite(v) for v in values):
        return Rejected("nonfinite")
    return values


def _transmitter(fields: dict) -> tuple[int, ...] | Rejected:
    mac = fields.get("id_or_mac") if isinstance(fields, dict) else None
    if not (isinstance(mac, list) and len(mac) == 20 and all(isinstance(b, int) and 0 <= b <= 255 for b in mac)):
        return Rejected("bad-transmitter")
    if not any(mac[:6]):
        return Rejected("bad-transmitter", "no address")
    return tuple(mac[:6])


def sigma(cat: int, table) -> float:
    """The 1-sigma of an accuracy category: half its 95 % bound; 0 for unknown."""
    return next((bound / 2.0 for bound, c in table if c == cat), 0.0)


def location_report(fields: dict) -> RemoteIdLocation | Rejected:
    """OPEN_DRONE_ID_LOCATION's fields (as MAVLink carries them) as a report, or why not."""
    mac = _transmitter(fields)
    if isinstance(mac, Rejected):
        return mac
    values = _fields(fields, ("latitude", "longitude", "altitude_geodetic", "direction", "speed_horizontal",
                              "speed_vertical", "timestamp", "horizontal_accuracy", "vertical_accuracy",
                              "speed_accuracy"))
    if isinstance(values, Rejected):
        return values
    lat, lon, alt, direction, speed, climb, stamp, h_cat, v_cat, s_cat = values
    if (lat, lon) == (0, 0) or not (abs(lat) <= 900_000_000 and abs(lon) <= 1_800_000_000):
        return Rejected("range", f"position {lat}, {lon}")
    if alt == UNKNOWN_ALTITUDE_M or not -1000.0 < alt <= 31_767.5:
        return Rejected("no-altitude", "a report without a geodetic altitude cannot be placed")
    if stamp == UNKNOWN_TIMESTAMP or not 0.0 <= stamp < 3600.0:
        return Rejected("no-time", f"timestamp {stamp}")
    if direction == UNKNOWN_DIRECTION or speed == UNKNOWN_SPEED or climb == UNKNOWN_CLIMB:
        return Rejected("no-velocity", "the avoidance needs where it is going")
    if not (0 <= direction < 36000 and 0 <= speed <= 25425 and abs(climb) <= 6200):
        return Rejected("range", f"velocity {direction}, {speed}, {climb}")
    course, ground = math.radians(direction / 100.0), speed / 100.0
    return RemoteIdLocation(mac, lat * 1e-7, lon * 1e-7, float(alt),
                            (ground * math.cos(course), ground * math.sin(course), -climb / 100.0), float(stamp),
                            sigma(int(h_cat), HORIZONTAL), sigma(int(v_cat), VERTICAL), sigma(int(s_cat), SPEED))


def basic_id(fields: dict) -> tuple[tuple[int, ...], str] | Rejected:
    """OPEN_DRONE_ID_BASIC_ID's transmitter and the aircraft id it names, or why not."""
    mac = _transmitter(fields)
    if isinstance(mac, Rejected):
        return mac
    uas = fields.get("uas_id")
    if not (isinstance(uas, list) and len(uas) == 20 and all(isinstance(b, int) and 0 <= b <= 255 for b in uas)):
        return Rejected("bad-id")
    text = bytes(uas).split(b"\0", 1)[0].decode("ascii", errors="replace")
    if not ID_PATTERN.match(text):
        return Rejected("bad-id", repr(text))
    return mac, (text if len(text) < 20 else bridged_id(mac))  # 20 bytes full: maybe cut short


def bridged_id(mac: tuple[int, ...]) -> str:
    """The id of an aircraft heard on Remote ID before (or without) its basic ID."""
    return "rid-" + "".join(f"{b:02x}" for b in mac)


def traffic_state(r: RemoteIdLocation, aircraft_id: str, t_us: int, radius_m: float) -> TrafficState:
    """The report as a traffic state; Remote ID carries no size (``radius_m`` is the reader's)."""
    return TrafficState(aircraft_id, int(t_us), r.lat_deg, r.lon_deg, r.alt_m, r.vel_ned_m_s, float(radius_m),
                        r.pos_acc_h_m, r.pos_acc_v_m, r.vel_acc_m_s)
