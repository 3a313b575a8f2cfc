"""ADS-B as MAVLink carries it (``ADSB_VEHICLE``, id 246): identity, units and conventions, both ways.

Identity, the same for the emitter (the vehicle's simulated receiver) and every reader (the
controller, the monitor, the bridge):

* the ICAO address of an aircraft id is the first 24 bits of SHA-256 of its UTF-8 id; 0 and
  0xFFFFFF are not addresses, so then the next 24 bits;
* the callsign is the id's first 8 characters, upper-cased, padded with spaces to 8;
* an aircraft heard only on ADS-B, whose id we do not know, is ``icao-XXXXXX`` (its address in six
  upper-case hex digits), and the address of such an id is that address.

The message's units (pymavlink field names):

=============  ==========================================================================
lat, lon       degrees x 1e7 (int32)
altitude       millimetres (int32), ``altitude_type`` 1 (geometric, from GNSS): the WGS-84
               height above the ellipsoid, the datum of ``alt_m`` on our Zenoh wire.
               A pressure altitude (type 0) cannot be put in that frame without the QNH: refused
heading        course over ground, centidegrees clockwise from true north, 0..35999 (uint16)
hor_velocity   ground speed, cm/s (uint16)
ver_velocity   vertical speed, cm/s, positive up (int16): the opposite sign of NED down
flags          ADSB_FLAGS: which fields are valid (coordinates, altitude, heading, velocity,
               vertical velocity, callsign, squawk) and SIMULATED
squawk         the transponder code as its four octal digits read as a decimal number (1200: VFR)
tslc           whole seconds since the receiver last heard the aircraft (uint8)
=============  ==========================================================================

Standard library only (the vehicle and the controller both use it).
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass

from broadcast.wire import ID_PATTERN, MAX_SPEED_M_S, Rejected, TrafficState

MSG_ID = 246
ALTITUDE_GEOMETRIC = 1
EMITTER_UAV = 14
SQUAWK_VFR = 1200
FLAG_COORDS, FLAG_ALTITUDE, FLAG_HEADING, FLAG_VELOCITY = 1, 2, 4, 8
FLAG_CALLSIGN, FLAG_SQUAWK, FLAG_SIMULATED, FLAG_VERTICAL_VELOCITY = 16, 32, 64, 128
FLAGS_EMITTED = (FLAG_COORDS | FLAG_ALTITUDE | FLAG_HEADING | FLAG_VELOCITY | FLAG_VERTICAL_VELOCITY
                 | FLAG_CALLSIGN | FLAG_SQUAWK | FLAG_SIMULATED)
FLAGS_NEEDED = FLAG_COORDS | FLAG_ALTITUDE | FLAG_HEADING | FLAG_VELOCITY
BRIDGED = re.compile(r"^icao-[0-9A-F]{6}$")


def icao_address(aircraft_id: str) -> int:
    if BRIDGED.match(aircraft_id):  # an aircraft named by its address: that address
        return int(aircraft_id[5:], 16)
    digest = hashlib.sha256(aircraft_id.encode("utf-8")).digest()
    for i in range(0, len(digest) - 2, 3):
        address = int.from_bytes(digest[i:i + 3], "big")
        if address not in (0, 0xFFFFFF):
            return address
    raise AssertionError("unreachable: SHA-256 has more than one usable 24-bit group")


def callsign(aircraft_id: str) -> str:
    return aircraft_id[:8].upper().ljust(8)


def bridged_id(address: int) -> str:
    """The id of an aircraft heard only on ADS-B."""
    return f"icao-{address:06X}"


@dataclass(frozen=True)
class AdsbReport:
    """One ADSB_VEHICLE in SI units. ``flags`` is None where the reader does not get them (MAVSDK's
    Transponder plugin passes every field but the flags)."""

    icao: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    course_deg: float
    ground_speed_m_s: float
    climb_rate_m_s: float       # positive up
    callsign: str
    emitter_type: int
    tslc_s: int
    squawk: int
    altitude_type: int = ALTITUDE_GEOMETRIC
    flags: int | None = None

    def velocity_ned_m_s(self) -> tuple[float, float, float]:
        c = math.radians(self.course_deg)
        return (self.ground_speed_m_s * math.cos(c), self.ground_speed_m_s * math.sin(c), -self.climb_rate_m_s)


def message_fields(state: TrafficState, tslc_s: float = 0.0, squawk: int = SQUAWK_VFR,
                   emitter_type: int = EMITTER_UAV) -> dict:
    """The ADSB_VEHICLE fields (pymavlink's keyword names) that report ``state``."""
    vn, ve, vd = state.vel_ned_m_s
    course = math.degrees(math.atan2(ve, vn)) % 360.0
    return {"ICAO_address": icao_address(state.id), "lat": round(state.lat_deg * 1e7),
            "lon": round(state.lon_deg * 1e7), "altitude_type": ALTITUDE_GEOMETRIC,
            "altitude": round(state.alt_m * 1e3),
            "heading": round(course * 100) % 36000, "hor_velocity": min(round(math.hypot(vn, ve) * 100), 65535),
            "ver_velocity": max(-32768, min(32767, round(-vd * 100))), "callsign": callsign(state.id).encode(),
            "emitter_type": emitter_type, "tslc": max(0, min(255, int(tslc_s))), "flags": FLAGS_EMITTED,
            "squawk": squawk}


def report_from_message(msg) -> AdsbReport | Rejected:
    """A received ADSB_VEHICLE (a pymavlink message or anything with its field names), checked: it
    must say its position, altitude, course and speed are valid (a vertical speed not marked valid,
    a flag older receivers do not set, is taken as level flight)."""
    try:
        flags = int(msg.flags)
        if flags & FLAGS_NEEDED != FLAGS_NEEDED:
            return Rejected("invalid-fields", f"flags {flags:#06x} lack position, altitude or velocity")
        name = msg.callsign
        name = (name.decode("ascii", "replace") if isinstance(name, bytes | bytearray) else str(name)).rstrip("\x00")
        climb = msg.ver_velocity * 1e-2 if flags & FLAG_VERTICAL_VELOCITY else 0.0
        return AdsbReport(int(msg.ICAO_address), msg.lat * 1e-7, msg.lon * 1e-7, msg.altitude * 1e-3,
                          msg.heading * 1e-2, msg.hor_velocity * 1e-2, climb, name,
                          int(msg.emitter_type), int(msg.tslc), int(msg.squawk), int(msg.altitude_type), flags)
    except (AttributeError, TypeError, ValueError) as e:
        return Rejected("not-adsb", str(e)[:80])


def check_report(r: AdsbReport) -> Rejected | None:
    """None if the report can become a traffic state; else why not."""
    if not 0 < r.icao < 0xFFFFFF:
        return Rejected("bad-icao", f"{r.icao:#x}")
    if r.altitude_type != ALTITUDE_GEOMETRIC:
        return Rejected("pressure-altitude", "a barometric altitude has no WGS-84 height without the QNH")
    values = (r.lat_deg, r.lon_deg, r.alt_m, r.course_deg, r.ground_speed_m_s, r.climb_rate_m_s)
    if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
        return Rejected("nonfinite")
    if not (-90.0 <= r.lat_deg <= 90.0 and -180.0 <= r.lon_deg <= 180.0 and -1000.0 <= r.alt_m <= 100_000.0):
        return Rejected("range", f"position {r.lat_deg}, {r.lon_deg}, {r.alt_m}")
    if not (0.0 <= r.course_deg <= 360.0 and 0.0 <= r.ground_speed_m_s <= MAX_SPEED_M_S
            and abs(r.climb_rate_m_s) <= MAX_SPEED_M_S):
        return Rejected("range", f"velocity {r.course_deg} deg, {r.ground_speed_m_s}, {r.climb_rate_m_s} m/s")
    if not 0 <= r.tslc_s <= 255:
        return Rejected("range", f"tslc {r.tslc_s}")
    return None


def traffic_state(r: AdsbReport, aircraft_id: str, t_us: int, radius_m: float, seq: int | None = None) -> TrafficState:
    """The report as a traffic state of ``aircraft_id`` at ``t_us``; ADS-B carries no size (``radius_m``
    is the reader's assumption) and no accuracies here (zero: unknown)."""
    if not ID_PATTERN.match(aircraft_id):
        raise ValueError(f"aircraft id {aircraft_id!r}")
    return TrafficState(aircraft_id, int(t_us), float(r.lat_deg), float(r.lon_deg), float(r.alt_m),
                        r.velocity_ned_m_s(), float(radius_m), seq=seq)
