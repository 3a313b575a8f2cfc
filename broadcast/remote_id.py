"""Remote ID (ASTM F3411) as MAVLink carries it: ``OPEN_DRONE_ID_BASIC_ID`` (12901) and
``OPEN_DRONE_ID_LOCATION`` (12902), for an aircraft another one hears, with their own conventions:

================  ====================================================================================
id_or_mac         for data received from another aircraft, its transmitter's MAC address: here a
                  locally administered unicast address from SHA-256 of the id, zero-padded to 20 bytes
uas_id            the aircraft id in ASCII, its first 20 characters, zero-padded to 20 bytes (ids longer than
                  that can collide; the transmitter address tells them apart); ``id_type`` SERIAL_NUMBER (a real
                  one is ANSI/CTA-2063-A formatted), ``ua_type`` HELICOPTER_OR_MULTIROTOR
direction         course over ground, cdeg 0..35999 (36100: unknown)
speed_horizontal  cm/s, at most 25425 (25500: unknown)
speed_vertical    cm/s, positive up, within +-6200 (6300: unknown)
latitude, -itude  degrees x 1e7
altitude_geodetic metres, WGS-84 (the Zenoh report's ``alt_m``); barometric and height: -1000 (unknown)
*_accuracy        ASTM categories of a 95 % bound: the tightest category ("< bound") that holds twice the report's
                  1-sigma (0: unknown, for a sigma of 0)
timestamp         seconds after the full UTC hour of the report's time, 0.1 s resolution
================  ====================================================================================

Standard library only.
"""

from __future__ import annotations

import hashlib
import math

from broadcast.wire import TrafficState

ID_TYPE_SERIAL_NUMBER, UA_TYPE_MULTIROTOR, STATUS_AIRBORNE, HEIGHT_REF_OVER_TAKEOFF = 1, 2, 2, 0
UNKNOWN_ALTITUDE_M = -1000.0
# (bound in m or m/s, category), tightest first
HORIZONTAL = ((1.0, 12), (3.0, 11), (10.0, 10), (30.0, 9), (92.6, 8), (185.2, 7), (555.6, 6), (926.0, 5))
VERTICAL = ((1.0, 6), (3.0, 5), (10.0, 4), (25.0, 3), (45.0, 2), (150.0, 1))
SPEED = ((0.3, 4), (1.0, 3), (3.0, 2), (10.0, 1))
TIME_ACCURACY_0_1_S = 1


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
