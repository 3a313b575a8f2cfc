"""`cmpc sitl` seen from a pymavlink ground station on its GCS link, over real UDP."""

import math
import re
import signal
import socket
import statistics
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from ground.ports import free_udp_ports
from sitl.mavlink_endpoint import PARAM_ERROR_TYPE_MISMATCH
from sitl.params import PARAMS
from tests.gcs import GroundStation, int_from_param
from tests.sitl_process import sitl_process

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

M = mavlink
HOLD = (4 << 16) | (3 << 24)


@pytest.fixture(scope="module")
def vehicle():
    with sitl_process() as sitl, GroundStation(sitl.gcs) as gcs:
        gcs.wait_heartbeat()
        yield sitl, gcs


def test_heartbeat_says_px4_quadrotor_in_hold_armed(vehicle):
    _, gcs = vehicle
    hb = gcs.wait_heartbeat()
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.custom_mode == HOLD
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    pos = gcs.wait_type("LOCAL_POSITION_NED")
    assert pos.z == pytest.approx(-10.0, abs=0.05)
    glob = gcs.wait_type("GLOBAL_POSITION_INT")
    assert glob.lat == pytest.approx(473977420, abs=2) and glob.relative_alt == pytest.approx(10000, abs=50)


def test_parameters_read_and_set(vehicle):
    _, gcs = vehicle
    hover = gcs.param_read("MPC_THR_HOVER")
    assert hover.get_type() == "PARAM_VALUE" and hover.param_value == pytest.approx(0.25)
    assert hover.param_type == M.MAV_PARAM_TYPE_REAL32 and hover.param_count == len(PARAMS)
    act = gcs.param_read("COM_OBL_RC_ACT")
    assert act.param_type == M.MAV_PARAM_TYPE_INT32 and int_from_param(act.param_value) == 5

    echo = gcs.param_set("MC_ROLL_P", 5.5)
    assert echo.get_type() == "PARAM_VALUE" and echo.param_value == pytest.approx(5.5)
    assert gcs.param_read("MC_ROLL_P").param_value == pytest.approx(5.5)

    assert gcs.param_set("MC_ROLL_P", 100.0).get_type() == "PARAM_ERROR"
    assert gcs.param_read("MC_ROLL_P").param_value == pytest.approx(5.5)
    assert gcs.param_set("MC_ROLL_P", 1.0, M.MAV_PARAM_TYPE_INT32).error == PARAM_ERROR_TYPE_MISMATCH
    assert gcs.param_read("NO_SUCH_PARAM").error == M.MAV_PARAM_ERROR_DOES_NOT_EXIST


def test_parameter_list_is_complete(vehicle):
    _, gcs = vehicle
    since = time.monotonic()
    gcs.mav.param_request_list_send(1, 1)
    gcs.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_index == len(PARAMS) - 1, 3.0, "last param", since)
    time.sleep(0.2)
    names = {m.param_id for m in gcs.received if m.get_type() == "PARAM_VALUE" and m.received_at >= since}
    assert names == set(PARAMS)


def test_command_results(vehicle):
    _, gcs = vehicle
    assert gcs.command(31000) == M.MAV_RESULT_UNSUPPORTED
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) == M.MAV_RESULT_TEMPORARILY_REJECTED  # in the air
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, math.nan) == M.MAV_RESULT_DENIED
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == M.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoints
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 4) == M.MAV_RESULT_TEMPORARILY_REJECTED  # no mission yet
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 9) == M.MAV_RESULT_UNSUPPORTED  # no such mode here
    since = time.monotonic()
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    version = gcs.wait_type("AUTOPILOT_VERSION", since=since)
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, 9999) == M.MAV_RESULT_DENIED
    assert any("not possible" in t for t in gcs.statustexts)


def test_message_interval_sets_the_stream_rate(vehicle):
    _, gcs = vehicle
    lpn = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 10_000) == M.MAV_RESULT_ACCEPTED
    time.sleep(0.3)
    since = time.monotonic()
    time.sleep(2.0)
    times = [m.received_at for m in gcs.received if m.get_type() == "LOCAL_POSITION_NED" and m.received_at >= since]
    assert len(times) == pytest.approx(200, rel=0.1)
    assert statistics.median(b - a for a, b in zip(times, times[1:], strict=False)) == pytest.approx(0.01, rel=0.2)
    for absurd in (500, -5, math.nan):
        assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, absurd) == M.MAV_RESULT_DENIED
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 0) == M.MAV_RESULT_ACCEPTED  # default again


def test_commands_for_another_system_are_ignored(vehicle):
    _, gcs = vehicle
    with pytest.raises(AssertionError, match="timed out"):
        gcs.command(31000, target_system=7, timeout_s=0.5)


def test_a_mission_over_pymavlink_upload_with_a_retried_request_download_fly_and_clear(vehicle):
    """PX4's mission protocol as a ground station speaks it: the vehicle asks again every 250 ms
    for an item not sent; the download returns the plan; MISSION_START flies it with MISSION_CURRENT
    and MISSION_ITEM_REACHED; MISSION_CLEAR_ALL empties it, and the vehicle holds."""
    _, gcs = vehicle
    lat, lon = 47.397742, 8.545594  # the field origin: the vehicle hovers over it at 10 m
    plan = [(lat, lon), (lat + 1.0e-5, lon), (lat, lon)]  # 1.1 m north and back
    since = time.monotonic()
    gcs.mav.mission_count_send(1, 1, len(plan), M.MAV_MISSION_TYPE_MISSION)
    first = gcs.wait_type("MISSION_REQUEST_INT", predicate=lambda m: m.seq == 0, since=since)
    third = gcs.wait(lambda m: m.get_type() == "MISSION_REQUEST_INT" and m.received_at > first.received_at + 0.4,
                     3.0, "the request asked again", since)  # every 250 ms of the vehicle's clock
    asked = [m for m in gcs.received if m.get_type() == "MISSION_REQUEST_INT" and since <= m.received_at
             <= third.received_at]
    assert len(asked) >= 3 and {m.seq for m in asked} == {0}
    for seq, (la, lo) in enumerate(plan):
        gcs.mav.mission_item_int_send(1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                      0.5, 0.3, 0.0, math.nan, int(round(la * 1e7)), int(round(lo * 1e7)), 10.0,
                                      M.MAV_MISSION_TYPE_MISSION)
        if seq + 1 < len(plan):
            gcs.wait_type("MISSION_REQUEST_INT", predicate=lambda m, s=seq + 1: m.seq == s, since=since)
    assert gcs.wait_type("MISSION_ACK", since=since).type == M.MAV_MISSION_ACCEPTED

    since = time.monotonic()
    gcs.mav.mission_request_list_send(1, 1, M.MAV_MISSION_TYPE_MISSION)
    assert gcs.wait_type("MISSION_COUNT", since=since).count == 3
    for seq in range(3):
        gcs.mav.mission_request_int_send(1, 1, seq, M.MAV_MISSION_TYPE_MISSION)
        item = gcs.wait_type("MISSION_ITEM_INT", predicate=lambda m, s=seq: m.seq == s, since=since)
        assert (item.x, item.param1, item.param2) == (int(round(plan[seq][0] * 1e7)), 0.5, pytest.approx(0.3))
    gcs.mav.mission_ack_send(1, 1, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION)

    since = time.monotonic()
    assert gcs.command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED
    gcs.wait_mode(4, 4, since=since)
    done = gcs.wait_type("MISSION_CURRENT", 20.0, lambda m: m.mission_state == M.MISSION_STATE_COMPLETE, since)
    assert done.total == 3
    reached = {m.seq for m in gcs.received if m.get_type() == "MISSION_ITEM_REACHED" and m.received_at >= since}
    assert reached == {0, 1, 2}
    pos = gcs.wait_type("LOCAL_POSITION_NED", since=time.monotonic())
    assert math.hypot(pos.x, pos.y) <= 0.3 and abs(pos.z + 10.0) <= 0.8  # within the last item's 0.3 m

    since = time.monotonic()
    gcs.mav.mission_clear_all_send(1, 1, M.MAV_MISSION_TYPE_MISSION)
    assert gcs.wait_type("MISSION_ACK", since=since).type == M.MAV_MISSION_ACCEPTED
    assert gcs.wait_type("MISSION_CURRENT", 3.0, lambda m: m.total == 0xFFFF, since).mission_state == (
        M.MISSION_STATE_NO_MISSION)
    assert gcs.command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_DENIED
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 3) == M.MAV_RESULT_ACCEPTED  # back to Hold for what follows


def test_bad_input_is_counted_and_never_applied():
    with sitl_process() as sitl, GroundStation(sitl.gcs) as gcs:
        gcs.wait_heartbeat()
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        vehicle = ("127.0.0.1", sitl.offboard_bind)
        sender = M.MAVLink(None, 255, 190)
        nan_setpoint = M.MAVLink_set_attitude_target_message(0, 1, 1, 7, [math.nan, 0, 0, 0], 0, 0, 0, 0.9)
        raw.sendto(nan_setpoint.pack(sender), vehicle)
        too_much = M.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 1.5)
        raw.sendto(too_much.pack(sender), vehicle)
        raw.sendto(b"\xfd\x09garbage-that-is-not-mavlink", vehicle)
        raw.sendto(M.MAVLink_command_long_message(42, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(sender), vehicle)
        time.sleep(0.5)
        raw.close()
        pos = gcs.wait_type("LOCAL_POSITION_NED")
        assert pos.z == pytest.approx(-10.0, abs=0.05)  # still holding: nothing was applied
        assert gcs.wait_heartbeat().base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert sitl.proc.returncode == 0
    counts = dict(re.findall(r"(offboard\.rx_\w+) (\d+)", sitl.stderr))
    assert counts.get("offboard.rx_rejected_setpoint") == "2"
    assert counts.get("offboard.rx_wrong_target") == "1"
    assert counts.get("offboard.rx_truncated") == "1"


def test_signing_rejects_unsigned_commands(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text("correct horse battery staple")
    import hashlib

    key = hashlib.sha256(b"correct horse battery staple").digest()
    with sitl_process("--signing-key", str(key_file)) as sitl:
        with GroundStation(sitl.gcs) as unsigned:
            unsigned.wait_heartbeat()  # heartbeats are readable by anyone
            with pytest.raises(AssertionError, match="timed out"):
                unsigned.command(31000, timeout_s=1.0)
        with GroundStation(sitl.gcs, signing_key=key) as signed:
            signed.wait_heartbeat()
            assert signed.command(31000) == M.MAV_RESULT_UNSUPPORTED
            assert signed.param_read("MPC_THR_HOVER").param_value == pytest.approx(0.25)
    assert re.search(r"gcs\.rx_rejected_signature [1-9]", sitl.stderr)


def test_two_instances_side_by_side():
    with sitl_process("--instance", "1") as one, sitl_process("--instance", "2") as two:
        with GroundStation(one.gcs) as g1, GroundStation(two.gcs) as g2:
            assert g1.wait_heartbeat().get_srcSystem() == 2
            assert g2.wait_heartbeat().get_srcSystem() == 3
            assert g1.command(31000, target_system=2) == M.MAV_RESULT_UNSUPPORTED
            assert g2.command(31000, target_system=3) == M.MAV_RESULT_UNSUPPORTED
            with pytest.raises(AssertionError, match="timed out"):
                g1.command(31000, target_system=3, timeout_s=0.5)


def test_sigint_stops_cleanly_and_frees_the_ports():
    with sitl_process() as sitl, GroundStation(sitl.gcs) as gcs:
        gcs.wait_heartbeat()
        t0 = time.monotonic()
        sitl.proc.send_signal(signal.SIGINT)
        sitl.proc.wait(timeout=5)
        assert time.monotonic() - t0 < 5
    assert sitl.proc.returncode == 0 and "Traceback" not in sitl.stderr
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", sitl.offboard_bind))
    s.close()


def test_port_in_use_is_a_clear_error():
    (port,) = free_udp_ports(1)
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", port))
    try:
        with sitl_process("--offboard-bind-port", str(port)) as sitl:
            sitl.proc.wait(timeout=10)
    finally:
        holder.close()
    assert sitl.proc.returncode != 0
    assert f"cannot bind udp 127.0.0.1:{port}" in sitl.stderr and "Traceback" not in sitl.stderr
