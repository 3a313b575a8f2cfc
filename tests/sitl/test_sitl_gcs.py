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
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 4) == M.MAV_RESULT_UNSUPPORTED  # mission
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
