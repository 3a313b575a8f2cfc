"""MAV_CMD_INJECT_FAILURE on the endpoint, as PX4 answers it, and what each failure does."""

import math
from collections import Counter

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl.autopilot import Autopilot, Mode, Result
from sitl.config import load_field_origin
from sitl.mavlink_endpoint import MavlinkEndpoint
from sitl.vehicle import Vehicle

M = mavlink


class FakeLink:
    """Collects what the endpoint sends, so commands can be driven without sockets."""

    def __init__(self, name):
        self.name, self.counters, self.sent, self.cut = name, Counter(), [], False
        outer = self

        class Out:
            def write(self, buf):
                if not outer.cut:
                    outer.sent.extend(M.MAVLink(None, 255, 1).parse_buffer(buf) or [])

        self.mav = M.MAVLink(Out(), 1, 1)
        self.intervals_us = {}

    def due(self, t_us):
        return []

    def next_due_us(self):
        return None


@pytest.fixture
def rig(cfg):
    v = Vehicle(cfg, spawn_ned_m=(0, 0, -10), airborne=True)
    ap = Autopilot(v)
    links = [FakeLink("offboard"), FakeLink("gcs")]
    return v, ap, links, MavlinkEndpoint(ap, links, load_field_origin(), 1)


def inject(ep, link, unit, ftype, instance=0, t_us=0):
    link.sent.clear()
    ep.handle(link, M.MAVLink_command_long_message(1, 1, M.MAV_CMD_INJECT_FAILURE, 0, unit, ftype, instance,
                                                  0, 0, 0, 0), t_us)
    (ack,) = [m for m in link.sent if m.get_type() == "COMMAND_ACK"]
    return Result(ack.result)


def enable(v):
    v.set_param("SYS_FAILURE_EN", 1)


def test_failure_injection_is_denied_unless_sys_failure_en_is_set(rig):
    v, ap, links, ep = rig
    assert v.params["SYS_FAILURE_EN"] == 0  # PX4's default
    assert inject(ep, links[1], M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_OFF) is Result.DENIED
    assert ap.position_valid and not ep.failures.now.gps_off


def test_what_the_vehicle_cannot_fail_is_unsupported_and_bad_arguments_denied(rig):
    v, ap, links, ep = rig
    enable(v)
    gcs = links[1]
    assert inject(ep, gcs, M.FAILURE_UNIT_SENSOR_BARO, M.FAILURE_TYPE_OFF) is Result.UNSUPPORTED
    assert inject(ep, gcs, M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_STUCK) is Result.UNSUPPORTED
    assert inject(ep, gcs, M.FAILURE_UNIT_SYSTEM_AVOIDANCE, M.FAILURE_TYPE_OFF) is Result.UNSUPPORTED  # no receiver
    assert inject(ep, gcs, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF, 5) is Result.DENIED
    assert inject(ep, gcs, M.FAILURE_UNIT_SYSTEM_MOTOR, math.nan, 1) is Result.DENIED
    assert inject(ep, gcs, M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL, M.FAILURE_TYPE_OFF, 3) is Result.DENIED
    assert ep.failures.now.motors_off == set() and not ep.failures.now.links_cut


def test_a_motor_off_brings_the_vehicle_down_and_ok_restores_it(rig):
    v, ap, links, ep = rig
    enable(v)
    assert inject(ep, links[1], M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF, 1) is Result.ACCEPTED
    assert any("Failure injected: motor 1 off" in m.text for m in links[1].sent if m.get_type() == "STATUSTEXT")
    v.step(400)  # 1 s
    assert v.rotor_speeds[0] < 0.05 * v.rotor_speeds[1:].max()
    assert v.position[2] > -9.5  # it sinks, spinning: no yaw control on three rotors
    assert abs(v.measure().rate_body_rad_s[2]) > 3.0
    assert inject(ep, links[1], M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OK, 1) is Result.ACCEPTED
    assert ep.failures.now.motors_off == set()
    v.step(40)
    assert v.rotor_speeds[0] > 0.5 * v.rotor_speeds[1:].max()


def test_gps_off_stops_the_position_messages_and_hold_fails_safe_to_land(rig):
    v, ap, links, ep = rig
    enable(v)
    gcs = links[1]
    assert inject(ep, gcs, M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_OFF) is Result.ACCEPTED
    ap.update(20_000)
    assert ap.mode is Mode.LAND and ap.failsafe
    assert any("no local position" in e.text for e in ap.events)
    assert ap.set_mode(40_000, *Mode.HOLD.value) is Result.TEMPORARILY_REJECTED
    gcs.sent.clear()
    for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                   M.MAVLINK_MSG_ID_ODOMETRY, M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_SYS_STATUS):
        ep._send_stream(gcs, msg_id, 40_000)
    assert [m.get_type() for m in gcs.sent] == ["GPS_RAW_INT", "SYS_STATUS"]
    gps, status = gcs.sent
    assert gps.fix_type == M.GPS_FIX_TYPE_NO_FIX and gps.satellites_visible == 0
    assert not status.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS
    assert inject(ep, gcs, M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_OK) is Result.ACCEPTED
    assert ap.set_mode(60_000, *Mode.HOLD.value) is Result.ACCEPTED


def test_offboard_on_attitude_setpoints_flies_on_without_a_position(rig):
    v, ap, links, ep = rig
    enable(v)
    ap.offboard_attitude(0, [1.0, 0.0, 0.0, 0.0], 0.25)
    assert ap.set_mode(0, *Mode.OFFBOARD.value) is Result.ACCEPTED
    assert inject(ep, links[1], M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_OFF) is Result.ACCEPTED
    assert not ap.position_valid
    ap.update(20_000)
    assert ap.mode is Mode.OFFBOARD  # as PX4: attitude control needs no position
    assert ap.takeoff(40_000) is Result.TEMPORARILY_REJECTED  # nor can it take off without one


def test_mavlink_signal_off_silences_the_offboard_link_until_restored_from_the_gcs(rig):
    v, ap, links, ep = rig
    enable(v)
    offboard, gcs = links
    assert inject(ep, gcs, M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL, M.FAILURE_TYPE_OFF, 1) is Result.ACCEPTED
    assert offboard.cut and not gcs.cut and ep.failures.now.links_cut == {"offboard"}
    assert inject(ep, gcs, M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL, M.FAILURE_TYPE_OK, 1) is Result.ACCEPTED
    assert not offboard.cut and not ep.failures.now.links_cut
    np.testing.assert_array_equal(v.params["SYS_FAILURE_EN"], 1)
