"""The vehicle's MAVLink endpoint: PX4's wire behaviour on top of :class:`~sitl.autopilot.Autopilot`.

What MAVSDK 4.x, QGroundControl and MAVProxy need of a PX4 SITL vehicle: HEARTBEAT with PX4
custom modes (sent at once after a mode or arming change), COMMAND_ACK for every COMMAND_LONG /
COMMAND_INT addressed to us (UNSUPPORTED for unknown commands), arm/disarm, set mode, takeoff,
land, go-to, Return, missions (the mission protocol of :mod:`sitl.mission`, MISSION_CURRENT and
MISSION_ITEM_REACHED, MAV_CMD_MISSION_START, MAV_CMD_DO_SET_MISSION_CURRENT), message intervals,
message requests, offboard setpoints with PX4's type_mask semantics, the parameter protocol (PX4's
byte-wise encoding of integers), TIMESYNC, STATUSTEXT, and the telemetry set. Everything that
arrives is validated; what is rejected is counted per link.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections import Counter

import numpy as np
import pymap3d
from pymavlink.dialects.v20 import common as mavlink

from sitl import mission, quat
from sitl.adsb_receiver import AdsbReceiver
from sitl.autopilot import FORCE_MAGIC, Autopilot, Event, Mode, Result, Severity
from sitl.config import FieldOrigin
from sitl.failures import FailureInjector
from sitl.mavlink_link import Link
from sitl.params import PARAMS
from sitl.vehicle import SetpointError, VehicleState

log = logging.getLogger(__name__)
M = mavlink

# Newer common.xml values that pymavlink's dialect lacks.
THRUST_BODY_SET = 32             # ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET
PARAM_ERROR_TYPE_MISMATCH = 7    # MAV_PARAM_ERROR_TYPE_MISMATCH
ATTITUDE_RATES_IGNORE = (M.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                         | M.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                         | M.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
POS_IGNORE, VEL_IGNORE, ACC_IGNORE = 0b111, 0b111 << 3, 0b111 << 6
YAW_IGNORE, YAW_RATE_IGNORE = 1 << 10, 1 << 11
MIN_INTERVAL_US = 1_000              # faster than 1 kHz is refused
MAX_INTERVAL_US = 3_600_000_000      # one hour
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as PX4 v1.15.0 release
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
           | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
           | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY)
BAD_SETPOINT_WARN_US = 5_000_000     # at most one STATUSTEXT per this about rejected setpoints
HEARTBEAT_MAX_GAP_S = 1.0            # wall time: a ground station hears the vehicle at least this often
MISSION_STATUS_US = 1_000_000        # MISSION_CURRENT, and the repeats of MISSION_ITEM_REACHED, at 1 Hz
REACHED_REPEATS = 10                 # PX4 sends an item's MISSION_ITEM_REACHED this many times more

# Telemetry streams and their default rates (Hz), as PX4 SITL's "onboard" and "normal" links.
STREAMS = (M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
           M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
           M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_BATTERY_STATUS,
           M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_ATTITUDE_TARGET, M.MAVLINK_MSG_ID_VFR_HUD,
           M.MAVLINK_MSG_ID_ODOMETRY)
OFFBOARD_RATES_HZ = dict(zip(STREAMS, (1, 5, 5, 50, 50, 50, 50, 5, 1, 0.5, 10, 5, 50), strict=True))
GCS_RATES_HZ = dict(zip(STREAMS, (1, 1, 1, 30, 20, 10, 10, 1, 0.5, 0.5, 2, 4, 0), strict=True))
POSITION_STREAMS = frozenset({M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                              M.MAVLINK_MSG_ID_ODOMETRY})  # not sent without a position (a failed GPS)
UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20

# A simple 4S battery: full at 16.8 V, empty at 14.0 V, drained by flight time.
BATTERY_CELLS, CELL_FULL_V, CELL_EMPTY_V = 4, 4.2, 3.5
BATTERY_ENDURANCE_S = 20 * 60.0


class MavlinkEndpoint:
    """Routes every MAVLink message of the vehicle's links to the autopilot, and streams telemetry.

    Args:
        autopilot: the commander of the vehicle.
        links: the links to serve (typically offboard and GCS), already configured.
        origin: the field origin, for geodetic telemetry.
        system_id: our system id (targets other than it and 0 are ignored).
        adsb: the simulated ADS-B receiver, if any: SET_MESSAGE_INTERVAL of ADSB_VEHICLE sets its rate.
    """

    def __init__(self, autopilot: Autopilot, links: list[Link], origin: FieldOrigin, system_id: int,
                 adsb: AdsbReceiver | None = None):
        self.ap = autopilot
        self.adsb = adsb
        self.links = links
        self.origin = origin
        self.system_id = system_id
        self.counters: Counter[str] = Counter()
        self._param_names = list(PARAMS)
        self._seen_mode_changes = -1
        self._state: VehicleState | None = None
        self._flight_s = 0.0
        self._last_state_us = 0
        self._last_setpoint_warning_us: int | None = None
        self.failures = FailureInjector(autopilot, links, adsb is not None)
        self.mission = mission.MissionTransfer(
            system_id, M.MAV_COMP_ID_AUTOPILOT1,
            on_mission=lambda items, current: autopilot.set_mission(mission.steps(items, origin), current),
            on_set_current=autopilot.set_mission_current)
        self._next_mission_status_us = 0
        self._sent_seq: int | None = None
        self._reached: tuple[int, int] | None = None  # the last item reached, repeats left
        self._handlers = {
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
        }

    # --- receiving --------------------------------------------------------------------------

    def poll(self, link: Link, t_us: int) -> None:
        """Handle everything waiting on ``link``."""
        for msg in link.receive():
            self.handle(link, msg, t_us)

    def handle(self, link: Link, msg, t_us: int) -> None:
        """One message received on ``link``, by its type; counted and logged, never raised, when bad."""
        if msg.get_type() in self.mission.handlers:
            return self._on_mission(link, msg, t_us)
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return  # HEARTBEAT, SYSTEM_TIME, ... from ground software: nothing to do
        if not self._for_us(msg):
            link.counters["rx_wrong_target"] += 1
            return
        try:
            handler(link, msg, t_us)
        except Exception:  # noqa: BLE001 - one bad message must never take the vehicle down
            link.counters["rx_handler_error"] += 1
            log.exception("%s: error handling %s", link.name, msg.get_type())

    def _for_us(self, msg) -> bool:
        target_sys = getattr(msg, "target_system", 0)
        target_comp = getattr(msg, "target_component", 0)
        return target_sys in (0, self.system_id) and target_comp in (0, M.MAV_COMP_ID_AUTOPILOT1)

    def _on_mission(self, link: Link, msg, t_us: int) -> None:
        if not self.mission.for_us(msg):
            link.counters["rx_wrong_target"] += 1
            return
        try:
            if not self.mission.handle(link, msg, t_us):
                link.counters["rx_rejected_mission"] += 1
        except Exception:  # noqa: BLE001 - one bad message must never take the vehicle down
            link.counters["rx_handler_error"] += 1
            log.exception("%s: error handling %s", link.name, msg.get_type())
        self.send_pending(t_us)

    # --- commands ---------------------------------------------------------------------------

    def _on_command(self, link: Link, msg, t_us: int) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4]
        if msg.get_type() == "COMMAND_INT":
            params += [msg.x, msg.y, msg.z]
        else:
            params += [msg.param5, msg.param6, msg.param7]
        if msg.command == M.MAV_CMD_DO_REPOSITION:
            result = self._reposition(params, msg.frame if msg.get_type() == "COMMAND_INT" else None, t_us)
        else:
            result = self._command(link, msg.command, params, t_us)
        if result is Result.UNSUPPORTED:
            link.counters["rx_unsupported_command"] += 1
        link.mav.command_ack_send(msg.command, int(result), target_system=msg.get_srcSystem(),
                                  target_component=msg.get_srcComponent())
        self.send_pending(t_us)  # a mode change shows in a heartbeat right after the ack

    def _command(self, link: Link, command: int, p: list[float], t_us: int) -> Result:
        ap = self.ap
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]) or p[0] not in (0.0, 1.0):
                return Result.DENIED
            force = p[1] == FORCE_MAGIC
            return ap.arm(t_us, force) if p[0] == 1.0 else ap.disarm(t_us, force)
        if command == M.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:3]) or not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return Result.DENIED
            return ap.set_mode(t_us, int(p[1]), int(p[2]))
        if command == M.MAV_CMD_NAV_TAKEOFF:
            alt_amsl = p[6]
            target = None if not math.isfinite(alt_amsl) else -(alt_amsl - self.origin.alt_m)
            return ap.takeoff(t_us, target)
        if command == M.MAV_CMD_NAV_LAND:
            return ap.land(t_us)
        if command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.rtl(t_us)
        if command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(link, p[0], p[1])
        if command == M.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, p[0], t_us)
        if command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(link, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, t_us)
        if command == M.MAV_CMD_GET_HOME_POSITION:
            return self._request_message(link, M.MAVLINK_MSG_ID_HOME_POSITION, t_us)
        if command == M.MAV_CMD_INJECT_FAILURE:
            return self.failures.inject(t_us, p[0], p[1], p[2])
        if command == M.MAV_CMD_MISSION_START:
            if not (math.isfinite(p[0]) and -1 <= p[0] < max(len(ap.mission), 1)):
                return Result.DENIED
            return ap.start_mission(t_us, int(p[0]))
        if command == M.MAV_CMD_DO_SET_MISSION_CURRENT:
            return self._set_mission_current(p[0], p[1])
        return Result.UNSUPPORTED

    def _set_mission_current(self, seq: float, reset: float) -> Result:
        """PX4 main's MAV_CMD_DO_SET_MISSION_CURRENT: param1 the item (-1 the current one), param2 1 to
        start the mission afresh (jump counters and the finished state reset)."""
        if not (math.isfinite(seq) and seq >= -1 and reset in (0.0, 1.0)):
            return Result.DENIED
        ap = self.ap
        target = ap.mission_seq if seq == -1 else int(seq)
        if reset == 1.0 and ap.mission:
            ap.set_mission(ap.mission, ap.mission_seq)
        return Result.ACCEPTED if ap.set_mission_current(target) else Result.FAILED

    def _reposition(self, p: list[float], frame: int | None, t_us: int) -> Result:
        """MAV_CMD_DO_REPOSITION (MAVSDK's goto_location): param1 speed (m/s; <= 0 or NaN: the cruise
        speed), param2 bit 0 switch to Hold, param5/6 latitude and longitude (degrees, or degrees x 1e7
        in COMMAND_INT), param7 altitude (AMSL; in a GLOBAL_RELATIVE_ALT frame above home). A missing
        coordinate (NaN, or INT32_MAX in COMMAND_INT) keeps the vehicle's own; all missing: a pause, at
        the braking point (as PX4)."""
        flags = p[1]
        if not math.isfinite(flags) or int(flags) & ~1:
            return Result.UNSUPPORTED  # PX4 refuses any flag but "change mode"
        relative = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        if frame is not None and frame not in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, *relative):
            return Result.UNSUPPORTED
        lat, lon, alt = p[4], p[5], p[6]
        if frame is not None:
            lat, lon = (math.nan if v == 2**31 - 1 else v * 1e-7 for v in (lat, lon))
        ap = self.ap
        here = ap.vehicle.position
        if not any(math.isfinite(v) for v in (lat, lon, alt)):
            return ap.goto(t_us, ap.braking_point(), change_mode=bool(int(flags) & 1))
        if math.isfinite(lat) and math.isfinite(lon):
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                return Result.DENIED
            n, e, _ = pymap3d.geodetic2ned(lat, lon, self.origin.alt_m, self.origin.lat_deg, self.origin.lon_deg,
                                           self.origin.alt_m)
        else:
            n, e = here[0], here[1]
        if not math.isfinite(alt):
            d = here[2]
        else:
            d = ap.home_ned_m[2] - alt if frame in relative else -(alt - self.origin.alt_m)
        if not all(math.isfinite(v) for v in (n, e, d)) or max(abs(n), abs(e), abs(d)) > 1e6:
            return Result.DENIED
        speed = p[0] if math.isfinite(p[0]) and 0.0 < p[0] <= 100.0 else None
        return ap.goto(t_us, [n, e, d], change_mode=bool(int(flags) & 1), speed_m_s=speed)

    def _set_interval(self, link: Link, msg_id: float, interval: float) -> Result:
        if not (math.isfinite(msg_id) and math.isfinite(interval)):
            return Result.DENIED
        adsb = self.adsb is not None and int(msg_id) == M.MAVLINK_MSG_ID_ADSB_VEHICLE
        if int(msg_id) not in STREAMS and not adsb:
            return Result.DENIED
        interval = int(interval)
        if interval not in (-1, 0) and not MIN_INTERVAL_US <= interval <= MAX_INTERVAL_US:
            return Result.DENIED
        if adsb:
            self.adsb.set_interval(link.name, interval)
        else:
            link.set_interval(int(msg_id), interval)
        return Result.ACCEPTED

    def _request_message(self, link: Link, msg_id: float, t_us: int) -> Result:
        if not math.isfinite(msg_id):
            return Result.DENIED
        msg_id = int(msg_id)
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send_autopilot_version(link)
        elif msg_id in STREAMS:
            self._send_stream(link, msg_id, t_us)
        else:
            return Result.DENIED
        return Result.ACCEPTED

    # --- offboard setpoints -----------------------------------------------------------------

    def _on_set_attitude_target(self, link: Link, msg, t_us: int) -> None:
        mask = msg.type_mask
        try:
            if mask & THRUST_BODY_SET:
                thrust = -thrust_body(msg)[2]  # multicopter: thrust along body -z
            elif mask & M.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
                raise SetpointError("a setpoint without thrust is not supported")
            else:
                thrust = float(msg.thrust)
            if not mask & M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
                self.ap.offboard_attitude(t_us, msg.q, thrust)
            elif (mask & ATTITUDE_RATES_IGNORE) == 0:
                self.ap.offboard_rates(t_us, [msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate], thrust)
            else:
                raise SetpointError("neither attitude nor body rates are set")
        except SetpointError as e:
            self._bad_setpoint(link, t_us, e)

    def _on_set_position_target(self, link: Link, msg, t_us: int) -> None:
        mask = msg.type_mask
        try:
            if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
                raise SetpointError(f"coordinate frame {msg.coordinate_frame} is not supported (use LOCAL_NED)")
            if (mask & ACC_IGNORE) != ACC_IGNORE:
                raise SetpointError("acceleration setpoints are not supported")
            pos = [math.nan if mask & (1 << i) else v for i, v in enumerate((msg.x, msg.y, msg.z))]
            if mask & POS_IGNORE == POS_IGNORE and mask & VEL_IGNORE == VEL_IGNORE:
                raise SetpointError("neither position nor velocity is set")
            vel = [0.0 if mask & (1 << (3 + i)) else v for i, v in enumerate((msg.vx, msg.vy, msg.vz))]
            yaw = None if mask & YAW_IGNORE else msg.yaw
            self.ap.offboard_position(t_us, pos, vel, yaw)
        except SetpointError as e:
            self._bad_setpoint(link, t_us, e)

    def _bad_setpoint(self, link: Link, t_us: int, err: Exception) -> None:
        link.counters["rx_rejected_setpoint"] += 1
        last = self._last_setpoint_warning_us
        if last is None or t_us - last >= BAD_SETPOINT_WARN_US:
            self._last_setpoint_warning_us = t_us
            self.ap.events.append(Event(Severity.WARNING, f"Offboard setpoint rejected: {err}"))

    # --- parameters -------------------------------------------------------------------------

    def _on_param_request_list(self, link: Link, msg, t_us: int) -> None:
        for i in range(len(self._param_names)):
            self._send_param(link, i)

    def _on_param_request_read(self, link: Link, msg, t_us: int) -> None:
        index = msg.param_index
        if index >= 0:
            if index >= len(self._param_names):
                self._param_error(link, msg, b"", index, M.MAV_PARAM_ERROR_DOES_NOT_EXIST)
                return
        else:
            name = _param_name(msg.param_id)
            if name not in PARAMS:
                self._param_error(link, msg, msg.param_id, -1, M.MAV_PARAM_ERROR_DOES_NOT_EXIST)
                return
            index = self._param_names.index(name)
        self._send_param(link, index)

    def _on_param_set(self, link: Link, msg, t_us: int) -> None:
        name = _param_name(msg.param_id)
        spec = PARAMS.get(name)
        if spec is None:
            self._param_error(link, msg, msg.param_id, -1, M.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            return
        expected = M.MAV_PARAM_TYPE_INT32 if spec.type == "int" else M.MAV_PARAM_TYPE_REAL32
        if msg.param_type != expected:
            self._param_error(link, msg, msg.param_id, -1, PARAM_ERROR_TYPE_MISMATCH)
            return
        value = decode_param_int(msg.param_value) if spec.type == "int" else msg.param_value
        try:
            self.ap.vehicle.set_param(name, value)
        except ValueError as e:
            self._param_error(link, msg, msg.param_id, -1, M.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
            self.ap.events.append(Event(Severity.WARNING, f"Param {name} not set: {e}"))
            return
        index = self._param_names.index(name)
        for each in self.links:  # as PX4: every link hears of the change
            self._send_param(each, index)

    def _send_param(self, link: Link, index: int) -> None:
        name = self._param_names[index]
        value = self.ap.vehicle.params[name]
        if PARAMS[name].type == "int":
            link.mav.param_value_send(name.encode(), encode_param_int(int(value)), M.MAV_PARAM_TYPE_INT32,
                                      len(self._param_names), index)
        else:
            link.mav.param_value_send(name.encode(), value, M.MAV_PARAM_TYPE_REAL32, len(self._param_names), index)

    def _param_error(self, link: Link, msg, param_id, index: int, error: int) -> None:
        link.counters["rx_rejected_param"] += 1
        pid = param_id if isinstance(param_id, bytes) else str(param_id).encode()
        link.mav.param_error_send(msg.get_srcSystem(), msg.get_srcComponent(), pid[:16], index, error)

    # --- time sync --------------------------------------------------------------------------

    def _on_timesync(self, link: Link, msg, t_us: int) -> None:
        if msg.tc1 == 0:  # a request: answer with our clock (ns)
            link.mav.timesync_send(t_us * 1000, msg.ts1)

    # --- sending ----------------------------------------------------------------------------

    def send_pending(self, t_us: int) -> None:
        """STATUSTEXT for new events; a HEARTBEAT on every link right after a mode/arming change."""
        events, self.ap.events[:] = list(self.ap.events), []
        for ev in events:
            log.info("%s", ev.text)
            for link in self.links:
                link.mav.statustext_send(int(ev.severity), ev.text.encode()[:50])
        if self.ap.mode_changes != self._seen_mode_changes:
            self._seen_mode_changes = self.ap.mode_changes
            for link in self.links:
                self._send_stream(link, M.MAVLINK_MSG_ID_HEARTBEAT, t_us)

    def send_telemetry(self, t_us: int) -> None:
        """Every stream due at ``t_us`` on every link; the mission protocol's retries."""
        self.send_pending(t_us)
        for link in self.links:
            for msg_id in link.due(t_us):
                self._send_stream(link, msg_id, t_us)
        self.mission.tick(t_us)
        self._send_mission_status(t_us)

    def _send_mission_status(self, t_us: int) -> None:
        """As PX4's mission manager: MISSION_CURRENT at 1 Hz and at once when the item changes;
        MISSION_ITEM_REACHED when an item is reached, then again at each 1 Hz tick, 10 more times."""
        ap = self.ap
        if ap.reached:
            for seq in ap.reached:  # each at once; the last again at the 1 Hz ticks
                for link in self.links:
                    link.mav.mission_item_reached_send(seq)
            self._reached = (ap.reached[-1], REACHED_REPEATS)
            ap.reached.clear()
        if ap.mission_seq != self._sent_seq:
            self._next_mission_status_us = t_us
        if t_us < self._next_mission_status_us:
            return
        self._next_mission_status_us = t_us + MISSION_STATUS_US
        self._sent_seq = ap.mission_seq
        total = len(ap.mission) or 0xFFFF
        for link in self.links:
            link.mav.mission_current_send(ap.mission_seq, total, ap.mission_state, 0)
        if self._reached is not None:
            seq, left = self._reached
            for link in self.links:
                link.mav.mission_item_reached_send(seq)
            self._reached = (seq, left - 1) if left > 1 else None

    def keep_alive(self, t_us: int, now_s: float) -> None:
        """A HEARTBEAT now on every link whose heartbeat stream is on and that has sent none for
        :data:`HEARTBEAT_MAX_GAP_S` of wall time (``now_s``, ``time.monotonic()``): the streams run on
        simulated time, which falls behind when the machine is overloaded (or runs slower with
        ``--speed`` < 1), while a ground station's link-loss timer runs on wall time."""
        for link in self.links:
            if (link.intervals_us.get(M.MAVLINK_MSG_ID_HEARTBEAT, -1) > 0
                    and now_s - link.heartbeat_sent_s >= HEARTBEAT_MAX_GAP_S):
                self._send_stream(link, M.MAVLINK_MSG_ID_HEARTBEAT, t_us)

    def next_due_us(self) -> int | None:
        times = [t for t in (link.next_due_us() for link in self.links) if t is not None]
        return min(times) if times else None

    def _measure(self, t_us: int) -> VehicleState:
        """One measurement per simulated instant, shared by every message of that instant."""
        if self._state is None or self._state.t_us != t_us:
            if self.ap.armed:
                self._flight_s += (t_us - self._last_state_us) * 1e-6
            self._last_state_us = t_us
            self._state = self.ap.vehicle.measure()
        return self._state

    def _geodetic(self, ned) -> tuple[float, float, float]:
        o = self.origin
        return pymap3d.ned2geodetic(ned[0], ned[1], ned[2], o.lat_deg, o.lon_deg, o.alt_m)

    def _send_stream(self, link: Link, msg_id: int, t_us: int) -> None:
        ap, mav = self.ap, link.mav
        if msg_id in POSITION_STREAMS and self.failures.now.gps_off:
            return  # as PX4: no valid position estimate, no position message
        s = self._measure(t_us)
        boot_ms = (t_us // 1000) & 0xFFFFFFFF
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            if ap.mode is not Mode.POSCTL:
                base |= M.MAV_MODE_FLAG_GUIDED_ENABLED | (M.MAV_MODE_FLAG_AUTO_ENABLED if ap.mode.value[0] == 4 else 0)
            if ap.armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            status = (M.MAV_STATE_CRITICAL if ap.failsafe else
                      M.MAV_STATE_ACTIVE if ap.armed else M.MAV_STATE_STANDBY)
            mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, ap.mode.custom_mode, status)
            link.heartbeat_sent_s = time.monotonic()
        elif msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            health = SENSORS | (M.MAV_SYS_STATUS_PREARM_CHECK if not ap.failsafe else 0)
            if self.failures.now.gps_off:
                health &= ~M.MAV_SYS_STATUS_SENSOR_GPS
            volts, _, remaining = self._battery()
            mav.sys_status_send(SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK, SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK,
                                health, 0, int(volts * 1000), self._current_ca(), remaining, 0, 0, 0, 0, 0, 0)
        elif msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            mav.extended_sys_state_send(M.MAV_VTOL_STATE_UNDEFINED, int(ap.landed_state))
        elif msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v = s.pos_ned_m, s.vel_ned_m_s
            mav.local_position_ned_send(boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])
        elif msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            r, w = s.euler_rad, s.rate_body_rad_s
            mav.attitude_send(boot_ms, r[0], r[1], r[2], w[0], w[1], w[2])
        elif msg_id == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q, w = s.q_wxyz, s.rate_body_rad_s
            mav.attitude_quaternion_send(boot_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2])
        elif msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self._geodetic(s.pos_ned_m)
            v = s.vel_ned_m_s
            rel = (ap.home_ned_m[2] - s.pos_ned_m[2]) * 1000
            mav.global_position_int_send(boot_ms, _e7(lat), _e7(lon), int(round(alt * 1000)), int(round(rel)),
                                         *_cm_s(v), _cdeg(s.euler_rad[2]))
        elif msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = self._geodetic(s.pos_ned_m)
            v = s.vel_ned_m_s
            ground = math.hypot(v[0], v[1])
            cog = _cdeg(math.atan2(v[1], v[0])) if ground > 0.1 else 65535
            mm = int(round(alt * 1000))
            fix, sats = (M.GPS_FIX_TYPE_NO_FIX, 0) if self.failures.now.gps_off else (M.GPS_FIX_TYPE_3D_FIX, 12)
            mav.gps_raw_int_send(t_us, fix, _e7(lat), _e7(lon), mm, 90, 120,
                                 int(round(ground * 100)), cog, sats, alt_ellipsoid=mm, h_acc=500, v_acc=800,
                                 vel_acc=200, hdg_acc=0)
        elif msg_id == M.MAVLINK_MSG_ID_BATTERY_STATUS:
            volts, consumed_mah, remaining = self._battery()
            cells = [int(volts / BATTERY_CELLS * 1000)] * BATTERY_CELLS + [65535] * (10 - BATTERY_CELLS)
            mav.battery_status_send(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, cells,
                                    self._current_ca(), consumed_mah, -1, remaining)
        elif msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            home = ap.home_ned_m
            lat, lon, alt = self._geodetic(home)
            mav.home_position_send(_e7(lat), _e7(lon), int(round(alt * 1000)), home[0], home[1], home[2],
                                   [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, time_usec=t_us)
        elif msg_id == M.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            _, q_sp, thrust = ap.vehicle.command
            mav.attitude_target_send(boot_ms, ATTITUDE_RATES_IGNORE, q_sp, 0.0, 0.0, 0.0, thrust)
        elif msg_id == M.MAVLINK_MSG_ID_ODOMETRY:
            # As PX4: pose in local NED, velocity in body FRD; time_usec is the vehicle's clock, which
            # lets an offboard computer pace itself on simulated time.
            p, q, w = s.pos_ned_m, s.q_wxyz, s.rate_body_rad_s
            v_body = quat.to_dcm(q).T @ s.vel_ned_m_s
            mav.odometry_send(t_us, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, p[0], p[1], p[2], q.tolist(),
                              v_body[0], v_body[1], v_body[2], w[0], w[1], w[2], UNKNOWN_COVARIANCE,
                              UNKNOWN_COVARIANCE, estimator_type=M.MAV_ESTIMATOR_TYPE_NAIVE)
        elif msg_id == M.MAVLINK_MSG_ID_VFR_HUD:
            v = s.vel_ned_m_s
            _, _, alt = self._geodetic(s.pos_ned_m)
            heading = int(round(math.degrees(s.euler_rad[2]))) % 360
            throttle = int(round(ap.vehicle.command[2] * 100))
            mav.vfr_hud_send(0.0, math.hypot(v[0], v[1]), heading, throttle, alt, -v[2])

    def _send_autopilot_version(self, link: Link) -> None:
        link.mav.autopilot_version_send(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                        0x434D5043_00000000 | self.system_id)

    def _battery(self) -> tuple[float, int, int]:
        """Voltage (V), consumed (mAh), remaining (%) of the simple battery model."""
        frac = max(0.0, 1.0 - self._flight_s / BATTERY_ENDURANCE_S)
        volts = BATTERY_CELLS * (CELL_EMPTY_V + frac * (CELL_FULL_V - CELL_EMPTY_V))
        consumed = int(self._flight_s / 3600.0 * self._current_ca() * 10)
        return volts, consumed, int(round(frac * 100))

    def _current_ca(self) -> int:
        """Current in centiamperes: proportional to thrust, 0 when disarmed."""
        return int(self.ap.vehicle.command[2] * 4000) if self.ap.armed else 0


def thrust_body(msg) -> tuple[float, float, float]:
    """SET_ATTITUDE_TARGET's ``thrust_body`` extension (float[3] at payload offset 39), which
    pymavlink's dialect predates; MAVLink 2 trims trailing zero bytes, so pad before reading."""
    buf = bytes(msg.get_msgbuf())
    if buf[0] == 0xFD:  # MAVLink 2: 10-byte header, optional 13-byte signature
        payload = buf[10:len(buf) - 2 - (13 if buf[2] & 0x01 else 0)]
    else:
        payload = buf[6:-2]
    return struct.unpack_from("<3f", payload.ljust(51, b"\0"), 39)


def _param_name(param_id) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return str(param_id).split("\x00", 1)[0]


def encode_param_int(value: int) -> float:
    """PX4's byte-wise encoding: the int32's bytes read as a float32."""
    return struct.unpack("<f", struct.pack("<i", value))[0]


def decode_param_int(value: float) -> int:
    """The int32 that :func:`encode_param_int` sent as ``value``."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


def _e7(deg: float) -> int:
    return int(round(deg * 1e7))


def _cm_s(v: np.ndarray) -> list[int]:
    return [int(max(-32767, min(32767, round(x * 100)))) for x in v]


def _cdeg(rad: float) -> int:
    return int(round(math.degrees(rad) * 100)) % 36000
