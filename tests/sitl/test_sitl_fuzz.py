"""Hostile MAVLink at a flying `cmpc sitl`: random bytes, mutated frames, valid frames with absurd fields.

The process must stay up, keep answering and keep flying (holding its position); every frame is
thrown at both links for a bounded number of examples.
"""

import math
import socket
import struct
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from tests.gcs import GroundStation
from tests.sitl_process import sitl_process

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

M = mavlink
# Commands that legitimately change the flight (arm, mode, takeoff, land, return, go-to) are left out
# of the valid-frame generator: the point is that nothing *else* can disturb the vehicle.
FLIGHT_COMMANDS = {M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_NAV_TAKEOFF,
                   M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_DO_REPOSITION,
                   M.MAV_CMD_MISSION_START}

floats = st.one_of(st.floats(width=32), st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e38, -1e38]))
ints8 = st.integers(0, 255)


@st.composite
def hostile_message(draw):
    kind = draw(st.sampled_from(["command_long", "command_int", "attitude", "position", "param_set",
                                 "param_read", "interval", "timesync", "mission"]))
    ts, tc = draw(ints8 | st.just(1)), draw(ints8 | st.just(1))
    if kind == "command_long":
        cmd = draw(st.integers(0, 65535).filter(lambda c: c not in FLIGHT_COMMANDS))
        return M.MAVLink_command_long_message(ts, tc, cmd, draw(ints8), *draw(st.lists(floats, min_size=7,
                                                                                              max_size=7)))
    if kind == "command_int":
        cmd = draw(st.integers(0, 65535).filter(lambda c: c not in FLIGHT_COMMANDS))
        return M.MAVLink_command_int_message(ts, tc, draw(ints8), cmd, 0, 0, *draw(st.lists(floats, min_size=4,
                                                                                              max_size=4)),
                                             draw(st.integers(-2**31, 2**31 - 1)), draw(st.integers(-2**31, 2**31 - 1)),
                                             draw(floats))
    if kind == "attitude":
        return M.MAVLink_set_attitude_target_message(draw(st.integers(0, 2**32 - 1)), ts, tc, draw(ints8),
                                                     draw(st.lists(floats, min_size=4, max_size=4)),
                                                     draw(floats), draw(floats), draw(floats), draw(floats))
    if kind == "position":
        return M.MAVLink_set_position_target_local_ned_message(
            0, ts, tc, draw(ints8), draw(st.integers(0, 65535)), *draw(st.lists(floats, min_size=11, max_size=11)))
    if kind == "param_set":
        name = draw(st.sampled_from([b"MC_ROLL_P", b"COM_OF_LOSS_T", b"MPC_THR_HOVER", b"", b"\xff\xfe"])
                    | st.binary(max_size=16))
        return M.MAVLink_param_set_message(ts, tc, name, draw(floats), draw(ints8))
    if kind == "param_read":
        return M.MAVLink_param_request_read_message(ts, tc, draw(st.binary(max_size=16)),
                                                    draw(st.integers(-32768, 32767)))
    if kind == "interval":
        return M.MAVLink_command_long_message(ts, tc, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                              *draw(st.lists(floats, min_size=7, max_size=7)))
    if kind == "mission":
        return draw(mission_message(ts, tc))
    return M.MAVLink_timesync_message(draw(st.integers(-2**63, 2**63 - 1)), draw(st.integers(-2**63, 2**63 - 1)))


@st.composite
def mission_message(draw, ts, tc):
    """Any message of the mission protocol, its fields anything; an upload may complete, never fly."""
    seq, kind = draw(st.integers(0, 65535) | st.integers(0, 3)), draw(ints8 | st.just(0))
    which = draw(st.sampled_from(["count", "item_int", "item", "request_int", "request", "list", "ack", "clear",
                                  "current"]))
    if which == "count":
        return M.MAVLink_mission_count_message(ts, tc, seq, kind)
    if which in ("item_int", "item"):
        xy = st.integers(-2**31, 2**31 - 1) if which == "item_int" else floats
        cls = M.MAVLink_mission_item_int_message if which == "item_int" else M.MAVLink_mission_item_message
        return cls(ts, tc, seq, draw(ints8), draw(st.integers(0, 65535) | st.sampled_from([16, 17, 19, 21, 22, 177,
                                                                                             178])),
                   draw(ints8), draw(ints8), *draw(st.lists(floats, min_size=4, max_size=4)), draw(xy), draw(xy),
                   draw(floats), kind)
    if which == "request_int":
        return M.MAVLink_mission_request_int_message(ts, tc, seq, kind)
    if which == "request":
        return M.MAVLink_mission_request_message(ts, tc, seq, kind)
    if which == "list":
        return M.MAVLink_mission_request_list_message(ts, tc, kind)
    if which == "ack":
        return M.MAVLink_mission_ack_message(ts, tc, draw(ints8), kind)
    if which == "clear":
        return M.MAVLink_mission_clear_all_message(ts, tc, kind)
    return M.MAVLink_mission_set_current_message(ts, tc, seq)


def pack(msg) -> bytes:
    return msg.pack(M.MAVLink(None, 255, 190))


@st.composite
def hostile_datagram(draw):
    how = draw(st.sampled_from(["random", "valid", "mutated", "truncated", "concatenated"]))
    if how == "random":
        return draw(st.binary(max_size=300))
    frame = pack(draw(hostile_message()))
    if how == "mutated":
        buf = bytearray(frame)
        for _ in range(draw(st.integers(1, 4))):
            buf[draw(st.integers(0, len(buf) - 1))] = draw(ints8)
        return bytes(buf)
    if how == "truncated":
        return frame[: draw(st.integers(0, len(frame) - 1))]
    if how == "concatenated":
        return frame + pack(draw(hostile_message())) + draw(st.binary(max_size=20))
    return frame


def test_the_vehicle_survives_hostile_mavlink():
    with sitl_process() as sitl, GroundStation(sitl.gcs) as gcs:
        gcs.wait_heartbeat()
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        targets = [("127.0.0.1", sitl.offboard_bind), ("127.0.0.1", sitl.gcs_bind)]
        sent = [0]
        deadline = time.monotonic() + 20.0  # bounded whatever hypothesis decides

        @settings(max_examples=3000, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(datagram=hostile_datagram())
        def throw(datagram):
            if time.monotonic() > deadline:
                return
            for target in targets:
                out.sendto(datagram, target)
            sent[0] += 1
            if sent[0] % 50 == 0:
                time.sleep(0.005)  # let the vehicle breathe: this is abuse, not a flood test

        throw()
        out.close()
        assert sent[0] > 300  # hypothesis draws ~100 a second on a loaded machine, ~3000 in all when idle
        assert sitl.proc.poll() is None, "cmpc sitl died"
        since = time.monotonic()
        hb = gcs.wait_type("HEARTBEAT", 3.0, since=since)
        assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        pos = gcs.wait_type("LOCAL_POSITION_NED", 3.0, since=since)
        assert abs(pos.z + 10.0) < 1.0 and math.hypot(pos.x, pos.y) < 1.0
        # ...and it still does its job.
        assert gcs.param_read("MPC_THR_HOVER").param_value == pytest.approx(0.25)
    assert sitl.proc.returncode == 0
    assert "Traceback" not in sitl.stderr, sitl.stderr[-3000:]


def test_int_param_encoding_round_trips():
    from sitl.mavlink_endpoint import decode_param_int, encode_param_int

    for v in (0, 1, 5, 7, -1, 2**31 - 1, -(2**31)):
        assert decode_param_int(encode_param_int(v)) == v
    assert struct.pack("<f", encode_param_int(5)) == struct.pack("<i", 5)
