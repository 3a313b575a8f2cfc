"""Endpoint details that need a hand-made frame: fields newer than pymavlink's dialect."""

import math
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator.mavcrc import x25crc

from sitl.autopilot import Autopilot, Mode
from sitl.config import load_field_origin
from sitl.mavlink_endpoint import THRUST_BODY_SET, MavlinkEndpoint, thrust_body
from sitl.vehicle import Vehicle

M = mavlink


def attitude_target_frame(type_mask: int, thrust: float, thrust_body: tuple[float, float, float]) -> bytes:
    """A MAVLink 2 SET_ATTITUDE_TARGET with the thrust_body extension, framed by hand."""
    payload = struct.pack("<I4f4f3B", 0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, thrust, 1, 1, type_mask)
    payload += struct.pack("<3f", *thrust_body)
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 255, 190,
                         M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, 0)
    crc = x25crc(header[1:])
    crc.accumulate(payload)
    crc.accumulate(bytes([M.MAVLink_set_attitude_target_message.crc_extra]))
    return header + payload + struct.pack("<H", crc.crc)


def decode(frame: bytes):
    rx = M.MAVLink(None, 1, 1)
    (msg,) = rx.parse_buffer(frame)
    return msg


def test_thrust_body_extension_is_read_from_the_raw_payload():
    msg = decode(attitude_target_frame(THRUST_BODY_SET | 7, 0.0, (0.0, 0.0, -0.4)))
    assert thrust_body(msg) == pytest.approx((0.0, 0.0, -0.4))
    trimmed = decode(M.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.0)
                     .pack(M.MAVLink(None, 255, 190)))
    assert thrust_body(trimmed) == (0.0, 0.0, 0.0)  # trimmed trailing zeros read as zeros


class FakeLink:
    """Collects what the endpoint sends, so handlers can be driven without sockets."""

    name = "test"

    def __init__(self):
        from collections import Counter

        self.counters = Counter()
        self.sent = []
        outer = self

        class Out:
            def write(self, buf):
                outer.sent.extend(M.MAVLink(None, 255, 1).parse_buffer(buf) or [])

        self.mav = M.MAVLink(Out(), 1, 1)


def test_thrust_body_setpoint_is_flown_like_thrust(cfg):
    v = Vehicle(cfg, spawn_ned_m=(0, 0, -10), airborne=True)
    ap = Autopilot(v)
    link = FakeLink()
    ep = MavlinkEndpoint(ap, [link], load_field_origin(), 1)
    ep.handle(link, decode(attitude_target_frame(THRUST_BODY_SET | 7, 0.9, (0, 0, -0.3))), 0)
    assert ap.set_mode(0, 6, 0).name == "ACCEPTED" and ap.mode is Mode.OFFBOARD
    assert v.command[2] == pytest.approx(0.3)  # thrust_body wins over the thrust field
    ep.handle(link, decode(attitude_target_frame(THRUST_BODY_SET | 7, 0.0, (0, 0, 0.5))), 0)
    assert link.counters["rx_rejected_setpoint"] == 1  # negative thrust: refused
    assert v.command[2] == pytest.approx(0.3)


def test_a_reposition_over_command_int_flies_its_point_in_its_frame(cfg):
    """MAV_CMD_DO_REPOSITION as MAVSDK sends it (COMMAND_INT, degrees x 1e7): AMSL in a GLOBAL frame,
    above home in a GLOBAL_RELATIVE_ALT one; INT32_MAX keeps the vehicle's own; other frames refused."""
    import pymap3d

    origin = load_field_origin()
    v = Vehicle(cfg, spawn_ned_m=(0, 0, -10), airborne=True)
    ap = Autopilot(v)
    link = FakeLink()
    ep = MavlinkEndpoint(ap, [link], origin, 1)
    lat, lon, _ = pymap3d.ned2geodetic(6.0, -2.0, 0.0, origin.lat_deg, origin.lon_deg, origin.alt_m)

    def reposition(frame, x, y, z, speed=-1.0):
        msg = M.MAVLink_command_int_message(1, 1, frame, M.MAV_CMD_DO_REPOSITION, 0, 0, speed, 1, 0, math.nan,
                                            x, y, z)
        ep.handle(link, decode(msg.pack(M.MAVLink(None, 255, 190))), v.clock.t_us)
        return [m for m in link.sent if m.get_type() == "COMMAND_ACK"][-1].result

    assert reposition(M.MAV_FRAME_GLOBAL_INT, round(lat * 1e7), round(lon * 1e7), origin.alt_m + 12.0) == 0
    assert ap.mode is Mode.HOLD and ap._route[0] == pytest.approx([6.0, -2.0, -12.0], abs=0.01)
    assert reposition(M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 2**31 - 1, 2**31 - 1, 11.0, speed=1.5) == 0
    assert ap._route[0] == pytest.approx([0.0, 0.0, ap.home_ned_m[2] - 11.0], abs=0.01) and ap._cruise_m_s == 1.5
    assert reposition(M.MAV_FRAME_LOCAL_NED, 0, 0, 0.0) == M.MAV_RESULT_UNSUPPORTED
