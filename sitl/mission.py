"""PX4's mission: its items, and the MAVLink mission protocol that carries them (PX4 v1.15).

:class:`MissionTransfer` is the vehicle's side of the protocol, one transfer at a time over all
links (PX4's static ``_transfer_in_progress``): upload (MISSION_COUNT, then MISSION_REQUEST_INT or
MISSION_REQUEST per item, retried every :data:`RETRY_US` for as long as the ground station answers
within :data:`TIMEOUT_US`; MISSION_ACK at the end), download (MISSION_REQUEST_LIST, MISSION_COUNT,
the items as asked for, the ground station's MISSION_ACK), MISSION_CLEAR_ALL and MISSION_SET_CURRENT.
What PX4 refuses is refused with PX4's result: an unknown command MAV_MISSION_UNSUPPORTED, a frame
other than the global ones (or MAV_FRAME_MISSION for items without a position)
MAV_MISSION_UNSUPPORTED_FRAME, too many items MAV_MISSION_NO_SPACE, geofence and rally plans (which
this vehicle does not keep, and does not advertise) MAV_MISSION_NO_SPACE as PX4 answers a plan
type it has no room for. Beyond PX4, items whose coordinates are not a place are refused
(MAV_MISSION_INVALID_PARAM5_X / _PARAM6_Y / _PARAM7), not left to a later feasibility check.

:func:`steps` turns the stored items into what the :class:`~sitl.autopilot.Autopilot` flies.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import pymap3d
from pymavlink.dialects.v20 import common as mavlink

from sitl.config import FieldOrigin

M = mavlink
log = logging.getLogger(__name__)

TIMEOUT_US = 5_000_000      # MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT: a transfer silent this long is abandoned
RETRY_US = 250_000          # MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT: an unanswered request is sent again
MAX_ITEMS = 500             # PX4's default mission storage
PLANNER_COMPONENT = 190     # MAV_COMP_ID_MISSIONPLANNER: PX4 takes mission messages addressed to it too

WAYPOINT, LOITER_UNLIM, LOITER_TIME, TAKEOFF, LAND = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM,
                                                M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND)
JUMP, CHANGE_SPEED, RETURN = M.MAV_CMD_DO_JUMP, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_NAV_RETURN_TO_LAUNCH
DELAYS = frozenset({M.MAV_CMD_NAV_DELAY, M.MAV_CMD_CONDITION_DELAY})  # param1 seconds, held where it stops
# MISSION_CURRENT.mission_state
UNKNOWN, NO_MISSION, NOT_STARTED, ACTIVE, PAUSED, COMPLETE = (
    M.MISSION_STATE_UNKNOWN, M.MISSION_STATE_NO_MISSION, M.MISSION_STATE_NOT_STARTED, M.MISSION_STATE_ACTIVE,
    M.MISSION_STATE_PAUSED, M.MISSION_STATE_COMPLETE)

GLOBAL_FRAMES = {M.MAV_FRAME_GLOBAL: False, M.MAV_FRAME_GLOBAL_RELATIVE_ALT: True}       # frame -> relative
GLOBAL_INT_FRAMES = {M.MAV_FRAME_GLOBAL_INT: False, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: True}

# Items with a position (in a global frame), and those without (MAV_FRAME_MISSION), that PX4 takes.
POSITION_COMMANDS = frozenset({M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TIME,
                               M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_TAKEOFF})
# Flown here: speed, jumps, delays and Return; the payload's (camera, gimbal, gripper, winch, ROI, actuator)
# are accepted and pass as on a PX4 without that payload.
FLOWN_COMMANDS = frozenset({M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_JUMP, M.MAV_CMD_NAV_DELAY,
                            M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_CONDITION_DELAY})
PAYLOAD_COMMANDS = frozenset({
    M.MAV_CMD_DO_WINCH, M.MAV_CMD_DO_GRIPPER, M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_LAND_START,
    M.MAV_CMD_DO_TRIGGER_CONTROL, M.MAV_CMD_DO_DIGICAM_CONTROL, M.MAV_CMD_DO_MOUNT_CONFIGURE,
    M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
    M.MAV_CMD_SET_CAMERA_FOCUS, M.MAV_CMD_IMAGE_START_CAPTURE, M.MAV_CMD_IMAGE_STOP_CAPTURE,
    M.MAV_CMD_VIDEO_START_CAPTURE, M.MAV_CMD_VIDEO_STOP_CAPTURE, M.MAV_CMD_DO_CONTROL_VIDEO,
    M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, M.MAV_CMD_OBLIQUE_SURVEY,
    M.MAV_CMD_SET_CAMERA_MODE, M.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET, M.MAV_CMD_DO_SET_ROI_NONE,
    M.MAV_CMD_CONDITION_DISTANCE, M.MAV_CMD_DO_SET_ACTUATOR})
ROI = frozenset({M.MAV_CMD_DO_SET_ROI, M.MAV_CMD_NAV_ROI})  # param1 the kind of region of interest
MISSION_FRAME_COMMANDS = FLOWN_COMMANDS | PAYLOAD_COMMANDS | ROI
# In a global frame beside the nav items: where the payload looks, a gate; accepted, and they pass
GLOBAL_PAYLOAD_COMMANDS = ROI | {M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_CONDITION_GATE}
INT32 = 2**31 - 1


@dataclass(frozen=True)
class Item:
    """One stored mission item, as it came (and goes back on download). ``relative`` is None for
    an item without a position (MAV_FRAME_MISSION: x, y, z are its params 5-7 as sent)."""

    command: int
    relative: bool | None
    params: tuple[float, float, float, float]
    x: float  # latitude (degrees) for a position item
    y: float  # longitude (degrees)
    z: float  # altitude (m): AMSL, or above home when relative
    autocontinue: bool = True


def parse_item(msg) -> Item | int:
    """A MISSION_ITEM_INT or MISSION_ITEM as an :class:`Item`, or the MAV_MISSION_RESULT refusing it."""
    int_mode = msg.get_type() == "MISSION_ITEM_INT"
    frames = GLOBAL_FRAMES | GLOBAL_INT_FRAMES if int_mode else GLOBAL_FRAMES  # the _INT frames only in _INT
    params = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
    if msg.frame == M.MAV_FRAME_MISSION:
        if msg.command not in MISSION_FRAME_COMMANDS:
            return M.MAV_MISSION_UNSUPPORTED
        if msg.command in ROI and params[0] not in (M.MAV_ROI_NONE, M.MAV_ROI_WPNEXT, M.MAV_ROI_WPINDEX):
            return M.MAV_MISSION_INVALID_PARAM1
        if msg.command == JUMP:  # the item to jump to and how often: whole numbers
            for k, result in ((0, M.MAV_MISSION_INVALID_PARAM1), (1, M.MAV_MISSION_INVALID_PARAM2)):
                if not (math.isfinite(params[k]) and abs(params[k]) <= INT32):
                    return result
        for v, result in ((msg.x, M.MAV_MISSION_INVALID_PARAM5_X), (msg.y, M.MAV_MISSION_INVALID_PARAM6_Y)):
            if not (math.isfinite(v) and abs(v) <= INT32):  # they go back as int32 on a download (z as sent)
                return result
        return Item(msg.command, None, params, float(msg.x), float(msg.y), float(msg.z), bool(msg.autocontinue))
    if msg.frame not in frames:
        return M.MAV_MISSION_UNSUPPORTED_FRAME
    if msg.command not in POSITION_COMMANDS | GLOBAL_PAYLOAD_COMMANDS:
        return M.MAV_MISSION_UNSUPPORTED
    if msg.command in ROI and params[0] not in (M.MAV_ROI_LOCATION, M.MAV_ROI_NONE):
        return M.MAV_MISSION_INVALID_PARAM1
    lat, lon = (msg.x * 1e-7, msg.y * 1e-7) if int_mode else (float(msg.x), float(msg.y))
    if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
        return M.MAV_MISSION_INVALID_PARAM5_X
    if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
        return M.MAV_MISSION_INVALID_PARAM6_Y
    if not (math.isfinite(msg.z) and abs(msg.z) <= 1e5):
        return M.MAV_MISSION_INVALID_PARAM7
    return Item(msg.command, frames[msg.frame], params, lat, lon, float(msg.z), bool(msg.autocontinue))


@dataclass(frozen=True)
class Step:
    """A mission item as the autopilot flies it: a place in local NED (``down_m`` NaN with
    ``up_from_home_m`` set when the altitude is above home, which is known only when flown), or
    none (``north_m`` NaN) for items without a position."""

    command: int
    north_m: float
    east_m: float
    down_m: float
    up_from_home_m: float
    params: tuple[float, float, float, float]
    autocontinue: bool

    @property
    def has_position(self) -> bool:
        return self.command in POSITION_COMMANDS


def steps(items: list[Item], origin: FieldOrigin) -> list[Step]:
    """The stored items in the vehicle's local frame about ``origin``."""
    out = []
    for it in items:
        n = e = d = up = math.nan
        if it.relative is not None:
            n, e, _ = pymap3d.geodetic2ned(it.x, it.y, origin.alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m)
            if it.relative:
                up = it.z
            else:
                d = -(it.z - origin.alt_m)
        out.append(Step(it.command, float(n), float(e), float(d), float(up), it.params, it.autocontinue))
    return out


class MissionTransfer:
    """The vehicle's side of the mission protocol, for one vehicle over all its links.

    Args:
        system_id, component_id: the vehicle's; messages for other targets are not ours.
        on_mission: called with the new items (and the current index) when an upload completes or
            the mission is cleared.
        on_set_current: called with an index; returns whether the autopilot took it.
    """

    IDLE, GETLIST, SENDLIST = "idle", "getlist", "sendlist"

    def __init__(self, system_id: int, component_id: int, on_mission: Callable[[list[Item], int], None],
                 on_set_current: Callable[[int], bool]):
        self.system_id, self.component_id = system_id, component_id
        self.items: list[Item] = []
        self.on_mission, self.on_set_current = on_mission, on_set_current
        self.state = self.IDLE
        self._link = None
        self._partner = (0, 0)
        self._seq = 0              # the item to be asked for (upload) or that was sent last + 1 (download)
        self._count = 0
        self._int_mode = True      # asked with MISSION_REQUEST_INT; a station that answers UNSUPPORTED, the other way
        self._incoming: list[Item] = []
        self._current = 0          # the item marked current in the upload
        self._last_recv_us = self._last_sent_us = 0
        self.handlers = {"MISSION_COUNT": self._on_count, "MISSION_ITEM_INT": self._on_item,
                         "MISSION_ITEM": self._on_item, "MISSION_REQUEST_INT": self._on_request,
                         "MISSION_REQUEST": self._on_request, "MISSION_REQUEST_LIST": self._on_request_list,
                         "MISSION_ACK": self._on_ack, "MISSION_CLEAR_ALL": self._on_clear_all,
                         "MISSION_SET_CURRENT": self._on_set_current}

    def for_us(self, msg) -> bool:
        """PX4's CHECK_SYSID_COMPID_MISSION: our system, and our component, the planner's or all."""
        return (msg.target_system == self.system_id
                and msg.target_component in (self.component_id, PLANNER_COMPONENT, M.MAV_COMP_ID_ALL))

    def handle(self, link, msg, t_us: int) -> bool:
        """One mission message; False when it was refused (the caller counts it)."""
        if self.state != self.IDLE and (msg.get_srcSystem(), msg.get_srcComponent()) == self._partner:
            self._last_recv_us = t_us
        return self.handlers[msg.get_type()](link, msg, t_us)

    def tick(self, t_us: int) -> None:
        """Retries and the time-out: call often (the vehicle's telemetry loop)."""
        if self.state == self.IDLE:
            return
        if t_us - self._last_recv_us > TIMEOUT_US:
            self._say(self._link, M.MAV_SEVERITY_CRITICAL, "Operation timeout")
            self.state = self.IDLE
        elif self.state == self.GETLIST and t_us - self._last_sent_us > RETRY_US:
            self._request(t_us)

    # --- upload -----------------------------------------------------------------------------

    def _on_count(self, link, msg, t_us: int) -> bool:
        if self.state == self.SENDLIST:
            self._say(link, M.MAV_SEVERITY_INFO, "WPM: IGN MISSION_COUNT: Busy")
            return self._ack(link, msg, M.MAV_MISSION_ERROR)
        if self.state == self.GETLIST:
            if self._seq == 0 and (msg.get_srcSystem(), msg.get_srcComponent()) == self._partner:
                self._request(t_us)  # the count again, before any item: ask for the first again
                return True
            self._say(link, M.MAV_SEVERITY_INFO, "WPM: REJ. CMD: Busy")
            return self._ack(link, msg, M.MAV_MISSION_ERROR)
        if msg.mission_type != M.MAV_MISSION_TYPE_MISSION:
            if msg.count == 0:
                return self._ack(link, msg, M.MAV_MISSION_ACCEPTED)  # nothing of that kind kept: nothing to clear
            return self._ack(link, msg, M.MAV_MISSION_NO_SPACE)
        if msg.count > MAX_ITEMS:
            return self._ack(link, msg, M.MAV_MISSION_NO_SPACE)
        if msg.count == 0:
            self._replace([], 0)
            return self._ack(link, msg, M.MAV_MISSION_ACCEPTED)
        self._begin(link, msg, self.GETLIST, msg.count, t_us)
        self._incoming, self._current = [], 0
        self._request(t_us)
        return True

    def _on_item(self, link, msg, t_us: int) -> bool:
        if self.state == self.SENDLIST:
            self._say(link, M.MAV_SEVERITY_INFO, "IGN MISSION_ITEM: Busy")
            return self._ack(link, msg, M.MAV_MISSION_ERROR)
        if self.state == self.IDLE:
            if self.items and msg.seq == len(self.items) - 1:
                return self._ack(link, msg, M.MAV_MISSION_ACCEPTED)  # our final ack was lost
            self._say(link, M.MAV_SEVERITY_INFO, "IGN MISSION_ITEM: No transfer")
            return self._ack(link, msg, M.MAV_MISSION_ERROR)
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self._partner:
            self._say(link, M.MAV_SEVERITY_INFO, "REJ. WP CMD: partner id mismatch")
            return False
        if msg.mission_type != M.MAV_MISSION_TYPE_MISSION:
            return self._ack(link, msg, M.MAV_MISSION_ERROR)
        if msg.seq != self._seq:
            return False  # a duplicate or one out of order: the retry asks for the right one
        item = parse_item(msg)
        if isinstance(item, int):
            log.warning("mission item %d refused (command %d, frame %d): %s", msg.seq, msg.command, msg.frame,
                        M.enums["MAV_MISSION_RESULT"][item].name)
            self._say(link, M.MAV_SEVERITY_CRITICAL, "IGN MISSION_ITEM: Invalid item")
            self.state = self.IDLE
            return self._ack(link, msg, item)
        self._int_mode = msg.get_type() == "MISSION_ITEM_INT"
        if msg.current:
            self._current = msg.seq
        self._incoming.append(item)
        self._seq += 1
        if self._seq < self._count:
            self._request(t_us)
            return True
        self.state = self.IDLE
        self._replace(self._incoming, self._current)
        return self._ack(link, msg, M.MAV_MISSION_ACCEPTED)

    def _request(self, t_us: int) -> None:
        s, c = self._partner
        if self._int_mode:
            self._link.mav.mission_request_int_send(s, c, self._seq, M.MAV_MISSION_TYPE_MISSION)
        else:
            self._link.mav.mission_request_send(s, c, self._seq, M.MAV_MISSION_TYPE_MISSION)
        self._last_sent_us = t_us

    # --- download ---------------------------------------------------------------------------

    def _on_request_list(self, link, msg, t_us: int) -> bool:
        if self.state == self.SENDLIST and (msg.get_srcSystem(), msg.get_srcComponent()) == self._partner:
            self.state = self.IDLE  # the same ground station asks again (its count, or our ack, was lost)
        if self.state != self.IDLE:
            self._say(link, M.MAV_SEVERITY_INFO, "Mission download request ignored, already active")
            return False
        count = len(self.items) if msg.mission_type == M.MAV_MISSION_TYPE_MISSION else 0
        link.mav.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(), count, msg.mission_type)
        if count:
            self._begin(link, msg, self.SENDLIST, count, t_us)
        return True

    def _on_request(self, link, msg, t_us: int) -> bool:
        if self.state == self.IDLE:
            return False  # PX4 ignores requests outside a transfer
        if self.state == self.GETLIST:
            self._say(link, M.MAV_SEVERITY_INFO, "WPM: REJ. CMD: Busy")
            return False
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self._partner:
            self._say(link, M.MAV_SEVERITY_INFO, "WPM: REJ. CMD: partner id mismatch")
            return False
        if msg.mission_type != M.MAV_MISSION_TYPE_MISSION:
            return False
        if msg.seq not in (self._seq, self._seq - 1) or not 0 <= msg.seq < self._count:
            self.state = self.IDLE
            self._say(link, M.MAV_SEVERITY_INFO, "WPM: REJ. CMD: Req. WP was unexpected")
            return self._ack(link, msg, M.MAV_MISSION_ERROR)
        self._int_mode = msg.get_type() == "MISSION_REQUEST_INT"
        self._send_item(link, msg.seq)
        self._seq = max(self._seq, msg.seq + 1)
        self._last_sent_us = t_us
        return True

    def _send_item(self, link, seq: int) -> None:
        it = self.items[seq]
        s, c = self._partner
        current = int(seq == self._current)
        if it.relative is None:
            frame, x, y = M.MAV_FRAME_MISSION, it.x, it.y
            if self._int_mode:
                x, y = int(x), int(y)
        elif self._int_mode:
            frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if it.relative else M.MAV_FRAME_GLOBAL_INT
            x, y = int(round(it.x * 1e7)), int(round(it.y * 1e7))
        else:
            frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT if it.relative else M.MAV_FRAME_GLOBAL
            x, y = it.x, it.y
        send = link.mav.mission_item_int_send if self._int_mode else link.mav.mission_item_send
        send(s, c, seq, frame, it.command, current, int(it.autocontinue), *it.params, x, y, it.z,
             M.MAV_MISSION_TYPE_MISSION)

    def _on_ack(self, link, msg, t_us: int) -> bool:
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self._partner or self.state == self.IDLE:
            return False
        if self.state == self.SENDLIST:
            self.state = self.IDLE
        elif msg.type == M.MAV_MISSION_UNSUPPORTED:  # the ground station wants the other request form
            self._int_mode = not self._int_mode
            self._request(t_us)
        elif msg.type == M.MAV_MISSION_OPERATION_CANCELLED:
            self.state = self.IDLE
        return True

    # --- clear and current ------------------------------------------------------------------

    def _on_clear_all(self, link, msg, t_us: int) -> bool:
        if self.state != self.IDLE:
            self._say(link, M.MAV_SEVERITY_INFO, "WPM: IGN CLEAR CMD: Busy")
            return False
        if msg.mission_type in (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_ALL):
            self._replace([], 0)
        return self._ack(link, msg, M.MAV_MISSION_ACCEPTED)

    def _on_set_current(self, link, msg, t_us: int) -> bool:
        if self.state != self.IDLE:
            self._say(link, M.MAV_SEVERITY_INFO, "WPM: IGN WP CURR CMD: Busy")
            return False
        if not 0 <= msg.seq < len(self.items) or not self.on_set_current(msg.seq):
            self._say(link, M.MAV_SEVERITY_INFO, "WPM: WP CURR CMD: Not in list")
            return False
        self._current = msg.seq
        return True

    # --- plumbing ---------------------------------------------------------------------------

    def _begin(self, link, msg, state: str, count: int, t_us: int) -> None:
        self.state, self._link, self._count, self._seq = state, link, count, 0
        self._partner = (msg.get_srcSystem(), msg.get_srcComponent())
        self._last_recv_us = self._last_sent_us = t_us

    def _replace(self, items: list[Item], current: int) -> None:
        self.items, self._current = list(items), current
        self.on_mission(self.items, current)

    def _ack(self, link, msg, result: int) -> bool:
        """MISSION_ACK to the sender; True when it accepts."""
        mission_type = getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION)
        link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type)
        return result == M.MAV_MISSION_ACCEPTED

    @staticmethod
    def _say(link, severity: int, text: str) -> None:
        if link is not None:
            link.mav.statustext_send(severity, text.encode()[:50])
