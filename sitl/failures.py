"""PX4's failure injection: ``MAV_CMD_INJECT_FAILURE``, gated by ``SYS_FAILURE_EN``.

As PX4: with ``SYS_FAILURE_EN = 0`` (the default) the command is DENIED; with 1, a failure the
vehicle can simulate is ACCEPTED and takes effect at once, and any other is UNSUPPORTED.
``param1`` is the unit (``FAILURE_UNIT``), ``param2`` the type (``FAILURE_TYPE``: OFF fails it,
OK restores it; the others are UNSUPPORTED), ``param3`` the instance. MAVSDK's Failure plugin
sends exactly this.

=====================  ==================================  ===============================================
unit                   instance                            OFF
=====================  ==================================  ===============================================
SYSTEM_MOTOR (101)     1..4 a motor (PX4 order), 0 all     the motor makes no thrust (one off: the vehicle
                                                           spins and falls; it is not controllable)
SENSOR_GPS (4)         0 or 1                              no position: LOCAL_POSITION_NED,
                                                           GLOBAL_POSITION_INT and ODOMETRY stop,
                                                           GPS_RAW_INT reports no fix, SYS_STATUS the GPS
                                                           unhealthy; a mode that needs a position fails
                                                           safe to Land (:meth:`Autopilot.lose_position`)
SYSTEM_MAVLINK_SIGNAL  0 or 1 the offboard link, 2 the     the link goes silent both ways (a cut cable or
(105)                  GCS link                            radio); restore it from the other link
SYSTEM_AVOIDANCE       0                                   the traffic receiver (``--adsb``) stops sending
(103)                                                      ADSB_VEHICLE (UNSUPPORTED without one)
=====================  ==================================  ===============================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from sitl.autopilot import Autopilot, Result

M = mavlink
LINK_BY_INSTANCE = {0: "offboard", 1: "offboard", 2: "gcs"}
UNIT_NAMES = {M.FAILURE_UNIT_SYSTEM_MOTOR: "motor", M.FAILURE_UNIT_SENSOR_GPS: "gps",
              M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL: "mavlink_signal", M.FAILURE_UNIT_SYSTEM_AVOIDANCE: "avoidance"}


@dataclass
class Failures:
    """What is failed now."""

    motors_off: set[int] = field(default_factory=set)  # 1..4
    gps_off: bool = False
    links_cut: set[str] = field(default_factory=set)
    receiver_off: bool = False


class FailureInjector:
    """Applies ``MAV_CMD_INJECT_FAILURE`` to the autopilot (its vehicle and position), the links
    (by name, each with a ``cut`` flag) and the traffic receiver (``has_receiver``)."""

    def __init__(self, autopilot: Autopilot, links: list, has_receiver: bool):
        self.ap = autopilot
        self.links = {link.name: link for link in links}
        self.has_receiver = has_receiver
        self.now = Failures()

    def inject(self, t_us: int, unit: float, ftype: float, instance: float) -> Result:
        if int(self.ap.param("SYS_FAILURE_EN")) != 1:
            return Result.DENIED
        if not all(math.isfinite(v) and v == int(v) for v in (unit, ftype, instance)):
            return Result.DENIED
        unit, ftype, instance = int(unit), int(ftype), int(instance)
        if ftype not in (M.FAILURE_TYPE_OK, M.FAILURE_TYPE_OFF) or unit not in UNIT_NAMES:
            return Result.UNSUPPORTED
        off = ftype == M.FAILURE_TYPE_OFF
        if unit == M.FAILURE_UNIT_SYSTEM_MOTOR:
            if not 0 <= instance <= 4:
                return Result.DENIED
            motors = {instance} if instance else {1, 2, 3, 4}
            self.now.motors_off = self.now.motors_off | motors if off else self.now.motors_off - motors
            self.ap.vehicle.set_motors_off(self.now.motors_off)
        elif unit == M.FAILURE_UNIT_SENSOR_GPS:
            if instance not in (0, 1):
                return Result.DENIED
            self.now.gps_off = off
            self.ap.lose_position(t_us) if off else self.ap.regain_position()
        elif unit == M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL:
            name = LINK_BY_INSTANCE.get(instance)
            if name not in self.links:
                return Result.DENIED
            self.links[name].cut = off
            self.now.links_cut = self.now.links_cut | {name} if off else self.now.links_cut - {name}
        else:
            if not self.has_receiver:
                return Result.UNSUPPORTED
            if instance != 0:
                return Result.DENIED
            self.now.receiver_off = off
        self.ap.say_failure(f"Failure injected: {UNIT_NAMES[unit]}{f' {instance}' if instance else ''} "
                            f"{'off' if off else 'ok'}")
        return Result.ACCEPTED
