"""The simulated autopilot's commander: PX4's flight modes, arming rules and failsafes.

Pure: it owns a :class:`~sitl.vehicle.Vehicle`, takes commands and setpoints with the simulated
time passed in (microseconds), and says what it did through return values and :attr:`events`
(STATUSTEXT-like messages). The MAVLink endpoint translates the wire to these calls.

PX4 behaviours reproduced:

* modes OFFBOARD, POSCTL (sticks centred: holds position), AUTO.LOITER (Hold), AUTO.TAKEOFF (to
  ``MIS_TAKEOFF_ALT`` at ``MPC_TKO_SPEED``, then Hold) and AUTO.LAND (``MPC_LAND_SPEED``, land
  detection, auto-disarm after ``COM_DISARM_LAND``), with PX4's custom mode numbers;
* OFFBOARD is refused unless a setpoint arrived in the last 0.5 s; in OFFBOARD, setpoints that
  stop for ``COM_OF_LOSS_T`` trigger the ``COM_OBL_RC_ACT`` failsafe (Hold, or Land);
* without a position (``SENSOR_GPS`` failed, :mod:`sitl.failures`) Hold, Position and Takeoff are
  refused, and a vehicle flying one of them (or Offboard on position setpoints) fails safe to Land;
* arming is refused in the air and during a failsafe; disarming is refused in the air unless forced;
  an armed vehicle that never takes off disarms after ``COM_DISARM_PRFLT``;
* go-to (``MAV_CMD_DO_REPOSITION``): Hold flies to the point on PX4's auto trajectory (cruise at
  ``MPC_XY_CRUISE``, accelerating at ``MPC_ACC_HOR``, braking so as to stop there, as PX4's
  jerk-limited profile does, the jerk itself not modelled) and holds it; Return (AUTO.RTL) climbs
  to ``RTL_RETURN_ALT`` above home, flies home, descends to ``RTL_DESCEND_ALT`` and lands;
* Mission (AUTO.MISSION, :mod:`sitl.mission`): PX4's navigator flying the stored items in order: a
  waypoint is reached within its acceptance radius (param2, else ``NAV_ACC_RAD``) and
  ``NAV_MC_ALT_RAD``, then held for its param1 seconds; below the next item's altitude the vehicle
  first climbs there (a take-off when landed); a land item flies to its point at its altitude and
  lands; a return item switches to Return; DO_CHANGE_SPEED, DO_JUMP and delays act, payload items
  pass; at the end it holds at the last point, still in Mission. Hold pauses at the braking point;
  Mission again resumes at the current item;
* traffic avoidance from the ADS-B the vehicle hears (:mod:`sitl.traffic_avoidance`): PX4's
  ``NAV_TRAFF_AVOID`` (warn, Return, Land, Hold), and ArduPilot's ``AVD_*`` (its AVOID_ADSB velocity
  escape flown as a sub-state of Hold: PX4 has no such mode), each off unless its parameters say so.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from sitl import mission
from sitl import traffic_avoidance as daa
from sitl.mission import Step
from sitl.params import OBL_ACT_LAND
from sitl.vehicle import (
    SetpointError,
    Vehicle,
    check_attitude_setpoint,
    check_position_setpoint,
    check_rate_setpoint,
)

OFFBOARD_FRESH_US = 500_000  # OFFBOARD needs a setpoint this recent to engage
LAND_DETECT_US = 300_000     # resting on the ground this long counts as landed
TAKEOFF_DONE_M = 0.1         # within this of the takeoff altitude, takeoff is complete
ARRIVED_M = 0.05             # a go-to or Return leg within this of its point (and slowed) is done
PX4_NAVIGATOR_US = 50_000    # PX4's navigator checks traffic at about 20 Hz
FORCE_MAGIC = 21196          # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (dis)arming


class Result(enum.IntEnum):
    """MAV_RESULT values."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Severity(enum.IntEnum):
    """MAV_SEVERITY values used here."""

    CRITICAL = 2
    WARNING = 4
    NOTICE = 5
    INFO = 6


class Mode(enum.Enum):
    """Flight modes as PX4 custom (main, sub) modes."""

    POSCTL = (3, 0)
    HOLD = (4, 3)
    TAKEOFF = (4, 2)
    LAND = (4, 6)
    RTL = (4, 5)
    MISSION = (4, 4)
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode: main << 16 | sub << 24."""
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @property
    def label(self) -> str:
        return {"POSCTL": "Position", "HOLD": "Hold", "TAKEOFF": "Takeoff", "LAND": "Land", "RTL": "Return",
                "MISSION": "Mission", "OFFBOARD": "Offboard"}[self.name]

    @classmethod
    def from_px4(cls, main: int, sub: int) -> Mode | None:
        if (main, sub) == (4, 0):
            return cls.MISSION  # PX4: AUTO with no sub mode is Mission
        for mode in cls:
            m, s = mode.value
            if m == main and (m != 4 or s == sub):
                return mode
        return None


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE values."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


NEEDS_POSITION = frozenset({Mode.HOLD, Mode.POSCTL, Mode.TAKEOFF, Mode.RTL, Mode.MISSION})
AUTO_FLIGHT = frozenset({Mode.HOLD, Mode.RTL, Mode.MISSION})  # modes flown on PX4's auto trajectory


@dataclass(frozen=True)
class Event:
    severity: Severity
    text: str


class Autopilot:
    """PX4-like commander around one simulated vehicle.

    Args:
        vehicle: the vehicle it flies; an airborne vehicle starts in Hold, a landed one disarmed.
        t_us: the simulated time now.
    """

    def __init__(self, vehicle: Vehicle, t_us: int = 0):
        self.vehicle = vehicle
        self.events: list[Event] = []
        self.failsafe = False
        self.position_valid = True
        self.mode = Mode.HOLD
        self.mode_changes = 0  # bumps on every change of mode or arming, for an immediate heartbeat
        self.home_ned_m = vehicle.position.copy()
        if not vehicle.landed:
            self.home_ned_m[2] = vehicle.cfg.simulation.ground_down_m
        self._offboard_sp: tuple | None = None
        self._offboard_t_us: int | None = None
        self._airborne_since_arming = not vehicle.landed
        self._armed_t_us = t_us
        self._landed_since_us: int | None = None
        self._takeoff_xy = np.zeros(2)
        self._takeoff_target_d = 0.0
        self._takeoff_sp_d = 0.0
        self._takeoff_yaw = 0.0
        self._last_update_us = t_us
        self._route: list[np.ndarray] = []   # Hold's go-to point, or Return's legs still to fly
        self._cruise_m_s: float | None = None  # a go-to's own speed (None: MPC_XY_CRUISE)
        self._traj_p = self._traj_v = None    # the auto trajectory's point and velocity (NED)
        self._heard: list[daa.Traffic] = []  # ADS-B heard since the navigator's last check
        self._px4_daa = daa.Px4TrafficAvoidance()
        self._ap_daa = daa.ArduPilotAvoidance()
        self._next_navigator_us = self._next_avoidance_us = t_us
        self._escape: tuple[np.ndarray, int] | None = None  # ArduPilot's AVOID_ADSB velocity and when set
        self._before_escape: tuple[Mode, list] | None = None
        self._avoidance_owns = False  # the mode is the one ArduPilot's avoidance set (ModeReason::AVOIDANCE)
        self.avoidance_actions = 0    # what the onboard traffic avoidance commanded: PX4's actions, ArduPilot's events
        self.mission: list[Step] = []
        self.mission_seq = 0          # the current item
        self.mission_finished = False
        self.mission_started = False  # an item was reached since the mission was set
        self.reached: list[int] = []  # items reached since the endpoint last looked (MISSION_ITEM_REACHED)
        self._phase: str | None = None  # the current item's: None (to begin), takeoff, climb, approach, fly, hold,
                                        # loiter, descend, landed; done past the last
        self._hold_until_us: int | None = None
        self._mission_speed: float | None = None
        self._jumps: dict[int, int] = {}  # DO_JUMP item -> jumps made
        self._enter(Mode.HOLD, t_us, announce=False)

    # --- parameters -------------------------------------------------------------------------

    def param(self, name: str) -> float:
        return self.vehicle.params[name]

    # --- state ------------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        return self.vehicle.armed

    @property
    def landed_state(self) -> LandedState:
        if self.vehicle.landed:
            return LandedState.ON_GROUND
        if self.mode is Mode.TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode is Mode.LAND:
            return LandedState.LANDING
        if self.mode is Mode.MISSION and self._phase == "descend":
            return LandedState.LANDING
        if self.mode is Mode.MISSION and self._phase == "takeoff":
            return LandedState.TAKEOFF
        return LandedState.IN_AIR

    @property
    def avoiding(self) -> bool:
        """The onboard traffic avoidance holds the vehicle in a mode of its own (ArduPilot's)."""
        return self._avoidance_owns

    def offboard_fresh(self, t_us: int) -> bool:
        return self._offboard_t_us is not None and t_us - self._offboard_t_us <= OFFBOARD_FRESH_US

    # --- commands ---------------------------------------------------------------------------

    def arm(self, t_us: int, force: bool = False) -> Result:
        if self.armed:
            return Result.ACCEPTED
        if not force and not self.vehicle.landed:
            return self._reject("Arming denied: not landed")
        if not force and self.failsafe:
            return self._reject("Arming denied: failsafe active, change mode first")
        self.vehicle.arm()
        if self.mode is Mode.MISSION and self._phase == "landed":
            self._phase = None  # a mission that landed on its way goes on
        self._armed_t_us = t_us
        self._airborne_since_arming = not self.vehicle.landed
        self.home_ned_m = self.vehicle.position.copy()
        self.mode_changes += 1
        self._say(Severity.INFO, "Armed by external command")
        self._apply_mode(t_us)
        return Result.ACCEPTED

    def disarm(self, t_us: int, force: bool = False, reason: str = "external command") -> Result:
        if not self.armed:
            return Result.ACCEPTED
        if not force and not self.vehicle.landed:
            return self._reject("Disarming denied: not landed")
        self.vehicle.disarm()
        self.mode_changes += 1
        self._say(Severity.INFO, f"Disarmed by {reason}")
        return Result.ACCEPTED

    def set_mode(self, t_us: int, main: int, sub: int) -> Result:
        mode = Mode.from_px4(main, sub)
        if mode is None:
            return self._reject(f"Mode {main}.{sub} is not supported by this vehicle", Result.UNSUPPORTED)
        if mode in NEEDS_POSITION and not self.position_valid:
            return self._reject(f"Switching to {mode.label} is currently not possible: no local position")
        if mode is Mode.OFFBOARD and not self.offboard_fresh(t_us):
            return self._reject("Switching to Offboard is currently not possible: no recent setpoints")
        if mode is Mode.TAKEOFF:
            return self.takeoff(t_us)
        if mode is Mode.LAND:
            return self.land(t_us)
        if mode is Mode.RTL:
            return self.rtl(t_us)
        if mode is Mode.MISSION and not self.mission:
            self._say(Severity.CRITICAL, "No valid mission available")
            return self._reject("Switching to Mission is currently not available")
        if mode is Mode.HOLD and self.mode is Mode.MISSION:  # a pause: stop at the braking point
            stop = self.braking_point()
            self._enter(Mode.HOLD, t_us)
            self._start_route([stop])
            return Result.ACCEPTED
        self._enter(mode, t_us)
        return Result.ACCEPTED

    def takeoff(self, t_us: int, target_down_m: float | None = None) -> Result:
        """Climb to ``target_down_m`` (NED down), default ``MIS_TAKEOFF_ALT`` above home, then Hold."""
        if not self.position_valid:
            return self._reject("Takeoff is currently not possible: no local position")
        if not self.armed:
            return self._reject("Takeoff denied: disarmed")
        if target_down_m is None or not math.isfinite(target_down_m):
            target_down_m = self.home_ned_m[2] - self.param("MIS_TAKEOFF_ALT")
        pos = self.vehicle.position
        if target_down_m > pos[2]:
            return self._reject("Takeoff denied: target altitude is below the vehicle", Result.DENIED)
        self._takeoff_xy = pos[:2].copy()
        self._takeoff_target_d = float(target_down_m)
        self._takeoff_sp_d = float(pos[2])
        self._takeoff_yaw = float(self.vehicle.euler[2])
        self._enter(Mode.TAKEOFF, t_us)
        return Result.ACCEPTED

    def land(self, t_us: int) -> Result:
        self._enter(Mode.LAND, t_us)
        return Result.ACCEPTED

    def goto(self, t_us: int, target_ned_m, change_mode: bool = True, speed_m_s: float | None = None) -> Result:
        """MAV_CMD_DO_REPOSITION: fly to ``target_ned_m`` (NaN axes: where the vehicle is) in Hold and
        hold there, at ``speed_m_s`` (default MPC_XY_CRUISE). As PX4 main: the commander switches to
        Hold only when asked (``change_mode``; otherwise it answers UNSUPPORTED), and the navigator
        flies the point when the vehicle is in Hold."""
        if not self.armed or self.vehicle.landed:
            return self._reject("Reposition denied: not flying", Result.DENIED)
        target = np.array(target_ned_m, float)
        if target.shape != (3,) or not np.all(np.isfinite(np.where(np.isnan(target), 0.0, target))):
            return self._reject("Reposition denied: not a point", Result.DENIED)
        target = np.where(np.isnan(target), self.vehicle.position, target)
        if change_mode and self.mode is not Mode.HOLD:
            if not self.position_valid:
                return self._reject("Switching to Hold is currently not possible: no local position")
            self._enter(Mode.HOLD, t_us)
        if self.mode is Mode.HOLD:
            self._escape, self._avoidance_owns = None, False  # an operator's go-to ends an avoidance's hold
            self._start_route([target])
            self._cruise_m_s = speed_m_s
        return Result.ACCEPTED if change_mode else Result.UNSUPPORTED

    def braking_point(self) -> np.ndarray:
        """Where the vehicle stops if it brakes now, as PX4's Loiter places its hold point:
        v (v / (2 MPC_ACC_HOR) + 0.6) ahead along its course, at its altitude."""
        v = self.vehicle.velocity
        speed = math.hypot(v[0], v[1])
        pos = self.vehicle.position
        if speed < 1e-3:
            return pos
        ahead = speed * (speed / (2.0 * self.param("MPC_ACC_HOR")) + 0.6)
        return pos + np.array([v[0], v[1], 0.0]) / speed * ahead

    def rtl(self, t_us: int) -> Result:
        """Return: climb to RTL_RETURN_ALT above home if below it, fly home, descend to RTL_DESCEND_ALT
        above home, land."""
        if not self.position_valid:
            return self._reject("Return is currently not possible: no local position")
        if not self.armed or self.vehicle.landed:
            return self._reject("Return denied: not flying", Result.DENIED)
        self._enter(Mode.RTL, t_us)
        return Result.ACCEPTED

    def hear_traffic(self, traffic: daa.Traffic) -> None:
        """An aircraft the vehicle's ADS-B receiver heard (for the onboard traffic avoidance)."""
        if len(self._heard) < 256:
            self._heard.append(traffic)

    # --- offboard setpoints -----------------------------------------------------------------

    def offboard_attitude(self, t_us: int, q_wxyz, thrust: float) -> None:
        """Store (and in OFFBOARD fly) an attitude setpoint; raises SetpointError if invalid."""
        self._offboard(t_us, ("attitude", *check_attitude_setpoint(q_wxyz, thrust)))

    def offboard_rates(self, t_us: int, rate_body_rad_s, thrust: float) -> None:
        self._offboard(t_us, ("rates", *check_rate_setpoint(rate_body_rad_s, thrust)))

    def offboard_position(self, t_us: int, pos_ned_m, vel_ned_m_s, yaw_rad) -> None:
        """Position (NaN axes free) / velocity / yaw (None = keep heading) setpoint."""
        pos, vel, yaw = check_position_setpoint(pos_ned_m, vel_ned_m_s, yaw_rad)
        if pos is None:
            raise SetpointError("offboard position setpoint needs a position (NaN for free axes)")
        self._offboard(t_us, ("position", pos, vel, yaw))

    def _offboard(self, t_us: int, setpoint: tuple) -> None:
        self._offboard_sp, self._offboard_t_us = setpoint, t_us
        if self.mode is Mode.OFFBOARD:
            self._fly_offboard()

    def _fly_offboard(self) -> None:
        kind, *args = self._offboard_sp
        if kind == "attitude":
            self.vehicle.set_attitude_target(*args)
        elif kind == "rates":
            self.vehicle.set_rate_target(*args)
        else:
            self.vehicle.set_position_target(*args)

    # --- the periodic update ----------------------------------------------------------------

    def update(self, t_us: int) -> None:
        """Failsafes, mode progress and land detection; call at a steady rate (e.g. 50 Hz)."""
        dt = (t_us - self._last_update_us) * 1e-6
        self._last_update_us = t_us
        if self.mode is Mode.OFFBOARD:
            loss_us = self.param("COM_OF_LOSS_T") * 1e6
            if self._offboard_t_us is None or t_us - self._offboard_t_us > loss_us:
                self._offboard_lost(t_us)
        if not self.position_valid and self._needs_position() and not self.vehicle.landed:
            self._say(Severity.CRITICAL, "Failsafe: no local position, activating Land")
            self._enter(Mode.LAND, t_us, announce=False)
            self.failsafe = True
        if self.mode is Mode.TAKEOFF:
            self._takeoff_progress(t_us, dt)
        self._avoid_traffic(t_us)
        if self.mode is Mode.MISSION and self.armed:
            self._fly_mission(t_us, dt)
        elif self.mode in AUTO_FLIGHT and self.armed and not self.vehicle.landed:
            self._fly_auto(t_us, dt)
        self._land_detector(t_us)

    def lose_position(self, t_us: int) -> None:
        """The position estimate is gone (a failed GPS); the next :meth:`update` fails safe."""
        self.position_valid = False

    def regain_position(self) -> None:
        self.position_valid = True

    def say_failure(self, text: str) -> None:
        self._say(Severity.WARNING, text)

    def _needs_position(self) -> bool:
        return self.mode in NEEDS_POSITION or (self.mode is Mode.OFFBOARD and self._offboard_sp is not None
                                               and self._offboard_sp[0] == "position")

    def _offboard_lost(self, t_us: int) -> None:
        action = Mode.LAND if int(self.param("COM_OBL_RC_ACT")) == OBL_ACT_LAND else Mode.HOLD
        self._say(Severity.CRITICAL, f"Failsafe: offboard control lost, activating {action.label}")
        self._enter(action, t_us, announce=False)
        self.failsafe = True

    def _takeoff_progress(self, t_us: int, dt: float) -> None:
        step = self.param("MPC_TKO_SPEED") * dt
        self._takeoff_sp_d = max(self._takeoff_target_d, self._takeoff_sp_d - step)
        if self.armed:
            self.vehicle.set_position_target([*self._takeoff_xy, self._takeoff_sp_d], yaw_rad=self._takeoff_yaw)
        if abs(self.vehicle.position[2] - self._takeoff_target_d) < TAKEOFF_DONE_M:
            self._say(Severity.INFO, "Takeoff complete, holding")
            self._enter(Mode.HOLD, t_us, announce=False)

    def _land_detector(self, t_us: int) -> None:
        if not self.armed:
            self._landed_since_us = None
            return
        if not self.vehicle.landed:
            self._landed_since_us = None
            self._airborne_since_arming = True
            return
        if self._landed_since_us is None:
            self._landed_since_us = t_us
            if self._airborne_since_arming:
                self._say(Severity.INFO, "Landing detected")
            self._apply_mode(t_us)  # on the ground the motors idle
        if self._airborne_since_arming:
            delay = self.param("COM_DISARM_LAND")
            since = self._landed_since_us + LAND_DETECT_US
            reason = "auto disarm after landing"
        else:
            delay = self.param("COM_DISARM_PRFLT")
            since = self._armed_t_us
            reason = "auto disarm: no takeoff"
        if delay >= 0.0 and t_us - since >= delay * 1e6:
            self.disarm(t_us, reason=reason)

    # --- mode plumbing ----------------------------------------------------------------------

    def _enter(self, mode: Mode, t_us: int, announce: bool = True) -> None:
        if mode is not self.mode:
            self.mode_changes += 1
            if announce:
                self._say(Severity.INFO, f"Mode: {mode.label}")
        self.mode = mode
        self.failsafe = False
        self._route, self._escape, self._cruise_m_s = [], None, None
        self._phase, self._hold_until_us = None, None
        self._traj_p = self._traj_v = None  # a mode's auto flight starts from the vehicle's state
        self._avoidance_owns = False  # a mode the ArduPilot avoidance set says so after this
        if mode is Mode.RTL:
            self._start_route(self._return_legs())
        self._apply_mode(t_us)

    def _apply_mode(self, t_us: int) -> None:
        """Point the vehicle's controllers at what the current mode wants."""
        v = self.vehicle
        if self.mode is Mode.OFFBOARD:
            self._fly_offboard()
        elif v.landed and self.mode is not Mode.TAKEOFF:
            yaw = v.euler[2]
            v.set_attitude_target([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], 0.0)  # idle
        elif self.mode in (Mode.HOLD, Mode.POSCTL, Mode.RTL, Mode.MISSION):
            v.set_position_target(v.position, yaw_rad=None)
        elif self.mode is Mode.LAND:
            pos = v.position
            v.set_position_target([pos[0], pos[1], math.nan], [0.0, 0.0, self.param("MPC_LAND_SPEED")])
        elif self.mode is Mode.TAKEOFF:
            self._takeoff_progress(t_us, 0.0)

    # --- auto flight: go-to and Return ---------------------------------------------------------

    def _start_route(self, legs: list[np.ndarray]) -> None:
        self._route = [np.asarray(p, float) for p in legs]
        self._traj_p, self._traj_v = self.vehicle.position, self.vehicle.velocity

    def _return_legs(self) -> list[np.ndarray]:
        home, pos = self.home_ned_m, self.vehicle.position
        climb_d = home[2] - self.param("RTL_RETURN_ALT")
        descend_d = home[2] - self.param("RTL_DESCEND_ALT")
        top = min(pos[2], climb_d)  # NED down: never lower than it is
        return [np.array([pos[0], pos[1], top]), np.array([home[0], home[1], top]),
                np.array([home[0], home[1], max(top, descend_d)])]

    def _fly_auto(self, t_us: int, dt: float) -> None:
        """PX4's auto trajectory toward the route's next point (Hold's go-to, Return's legs); a leg
        reached hands over to the next, Return's last to Land."""
        if self._escape is not None:
            self._fly_escape(t_us)
            return
        if not self._route:
            if self.mode is Mode.RTL:
                self._enter(Mode.LAND, t_us, announce=False)
            return
        target = self._route[0]
        p, v = self._traj_p, self._traj_v
        offset = target - p
        xy, z = math.hypot(offset[0], offset[1]), abs(offset[2])
        up = offset[2] < 0
        v_xy = min(min(self._cruise_m_s or self.param("MPC_XY_CRUISE"), self.param("MPC_XY_VEL_MAX")),
                   max_speed_from_distance(self.param("MPC_JERK_AUTO"), self.param("MPC_ACC_HOR"), xy))
        acc_z = self.param("MPC_ACC_UP_MAX") if up else self.param("MPC_ACC_DOWN_MAX")
        v_z = min(self.param("MPC_Z_V_AUTO_UP") if up else self.param("MPC_Z_V_AUTO_DN"),
                  max_speed_from_distance(self.param("MPC_JERK_AUTO"), acc_z, z))
        dist = math.hypot(xy, z)
        want = np.zeros(3)
        if dist > 1e-9:
            want = offset / dist * math.hypot(v_xy, v_z)
            h = math.hypot(want[0], want[1])
            if h > v_xy:
                want[:2] *= v_xy / h
            want[2] = max(-v_z, min(v_z, want[2]))
        # PX4 slows its trajectory's time while the vehicle lags behind it (MPC_XY_ERR_MAX, 2 m by default)
        lag = p - self.vehicle.position
        behind = float(lag @ v) > 0.0
        dt = dt * (1.0 - min(float(np.linalg.norm(lag)) / 2.0, 1.0) if behind else 1.0)
        change = want - v
        a_xy = self.param("MPC_ACC_HOR") * dt
        h = math.hypot(change[0], change[1])
        if h > a_xy:
            change[:2] *= a_xy / h
        change[2] = max(-acc_z * dt, min(acc_z * dt, change[2]))
        v = v + change
        p = p + v * dt
        if float(np.linalg.norm(target - p)) < ARRIVED_M and float(np.linalg.norm(v)) < 0.1:
            p, v = target.copy(), np.zeros(3)
            self._route = self._route[1:]
        self._traj_p, self._traj_v = p, v
        self.vehicle.set_position_target(p, v, yaw_rad=None)

    # --- Mission ----------------------------------------------------------------------------

    def set_mission(self, steps: list[Step], current: int = 0) -> None:
        """A new mission (empty: none), flown from ``current``; in Mission mode at once."""
        self.mission = list(steps)
        self.mission_seq = min(max(current, 0), max(len(self.mission) - 1, 0))
        self.mission_finished = self.mission_started = False
        self._jumps, self._mission_speed = {}, None
        if self.mode is Mode.MISSION:
            if not self.mission:
                self._say(Severity.CRITICAL, "No valid mission available, loitering")
                self._start_route([self.braking_point()])
                self._phase = "done"
            else:
                self._phase = None

    def set_mission_current(self, seq: int) -> bool:
        """Fly item ``seq`` next (MISSION_SET_CURRENT); False if there is no such item."""
        if not 0 <= seq < len(self.mission):
            return False
        self.mission_seq, self.mission_finished = seq, False
        if self.mode is Mode.MISSION:
            self._phase = None
        return True

    def start_mission(self, t_us: int, first: int = -1) -> Result:
        """MAV_CMD_MISSION_START: Mission from item ``first`` (-1: the current one), arming if need be."""
        if not self.mission:
            return self._reject("Mission start denied! No valid mission", Result.DENIED)
        if first >= 0:
            self.set_mission_current(first)
        if not self.armed:
            result = self.arm(t_us)
            if result is not Result.ACCEPTED:
                return result
        return self.set_mode(t_us, *Mode.MISSION.value)

    def _fly_mission(self, t_us: int, dt: float) -> None:
        """PX4's navigator in Mission: begin the current item, fly it, on to the next once it is reached."""
        if self._phase is None:
            self._begin_item(t_us)
        phase = self._phase
        if phase is None or phase == "landed" or (phase == "done" and self.vehicle.landed):
            return
        if phase == "descend":
            if self.vehicle.landed:
                self._item_reached(t_us)
            return
        self._fly_auto(t_us, dt)
        if phase in ("done", "loiter"):
            return
        step, end = self.mission[self.mission_seq], self._route_end()
        if phase in ("takeoff", "climb"):
            if self.vehicle.position[2] - end[2] <= self.param("NAV_MC_ALT_RAD"):
                self._phase = "fly"
                self._fly_to(self._target(step))
        elif phase == "approach":  # a land item: over its point at this altitude first
            if self._horizontal_to(end) <= self.param("NAV_ACC_RAD"):
                self._phase = "descend"
                self._traj_p = self._traj_v = None  # what flies next starts from the vehicle's state
                self.vehicle.set_position_target([end[0], end[1], math.nan], [0.0, 0.0, self.param("MPC_LAND_SPEED")])
        elif phase == "fly":
            if (self._horizontal_to(end) <= self._acceptance(step)
                    and abs(self.vehicle.position[2] - end[2]) <= self.param("NAV_MC_ALT_RAD")):
                hold_s = step.params[0] if step.command in (mission.WAYPOINT, mission.LOITER_TIME) else 0.0
                self._hold(t_us, hold_s)
        if self._phase == "hold" and t_us >= self._hold_until_us:
            if step.command == mission.LOITER_UNLIM or not step.autocontinue:
                self._phase = "loiter"  # until the operator moves on
            else:
                self._item_reached(t_us)

    def _begin_item(self, t_us: int) -> None:
        """Act on the items without a position up to the next that has one, and set out for it."""
        if self.mission_finished:
            return self._finish()  # it stays finished until its current item is set again
        for _ in range(len(self.mission) + 1):
            if self.mission_seq >= len(self.mission):
                return self._finish()
            step = self.mission[self.mission_seq]
            if step.has_position:
                return self._set_out(step)
            if step.command == mission.JUMP and all(math.isfinite(p) for p in step.params[:2]):
                target, repeat = int(step.params[0]), int(step.params[1])
                done = self._jumps.get(self.mission_seq, 0)
                if 0 <= target < len(self.mission) and (repeat < 0 or done < repeat):
                    self._jumps[self.mission_seq] = done + 1
                    self.mission_seq = target
                    continue
            elif step.command == mission.CHANGE_SPEED:
                self._mission_speed = step.params[1] if step.params[1] > 0 else None
                self._cruise_m_s = self._mission_speed
            elif step.command == mission.RETURN:
                if self.rtl(t_us) is Result.ACCEPTED:
                    self.reached.append(self.mission_seq)
                else:  # on the ground: nothing to return from
                    self._finish()
                return
            elif step.command in mission.DELAYS:
                self._start_route([self.braking_point()])
                return self._hold(t_us, step.params[0])
            self.reached.append(self.mission_seq)
            self.mission_seq += 1
        self._finish()  # jumps that loop with no place between: flown as far as they go

    def _set_out(self, step: Step) -> None:
        target, pos = self._target(step), self.vehicle.position
        self._cruise_m_s = self._mission_speed
        if step.command != mission.LAND and pos[2] - target[2] > self.param("NAV_MC_ALT_RAD"):
            # below the item: climb to its altitude over this point first (a take-off from the ground)
            self._phase = "takeoff" if self.vehicle.landed else "climb"
            self._fly_to(np.array([pos[0], pos[1], target[2]]))
            self._say(Severity.INFO, f"Climb to {self.home_ned_m[2] - target[2]:.1f} meters above home")
        elif step.command == mission.LAND:
            self._phase = "approach"
            self._fly_to(np.array([target[0], target[1], pos[2]]))
        else:
            self._phase = "fly"
            self._fly_to(target)

    def _hold(self, t_us: int, seconds: float) -> None:
        self._phase = "hold"
        self._hold_until_us = t_us + (int(seconds * 1e6) if math.isfinite(seconds) and seconds > 0 else 0)

    def _item_reached(self, t_us: int) -> None:
        self.reached.append(self.mission_seq)
        self.mission_started = True
        landed = self.mission[self.mission_seq].command == mission.LAND
        self.mission_seq += 1
        self._phase = None
        if landed:  # on the ground: the rest waits for the next arming (the navigator runs only armed)
            if self.mission_seq >= len(self.mission):
                self._finish()
            else:
                self._phase = "landed"
        else:
            self._begin_item(t_us)

    def _finish(self) -> None:
        """Past the last item: PX4 stays in Mission, holding at its last point (or on the ground)."""
        self.mission_seq = max(len(self.mission) - 1, 0)
        if not self.mission_finished:
            self._say(Severity.INFO, "Mission finished, landed" if self.vehicle.landed else
                      "Mission finished, loitering")
        self.mission_finished, self.mission_started = True, True
        self._jumps = {}
        self._phase = "done"

    def _target(self, step: Step) -> np.ndarray:
        """The item's point in local NED: its own coordinates, the vehicle's where it has none."""
        pos = self.vehicle.position
        n = step.north_m if math.isfinite(step.north_m) else pos[0]
        e = step.east_m if math.isfinite(step.east_m) else pos[1]
        d = step.down_m if math.isfinite(step.down_m) else (
            self.home_ned_m[2] - step.up_from_home_m if math.isfinite(step.up_from_home_m) else pos[2])
        if step.command == mission.TAKEOFF:
            n, e = pos[0], pos[1]  # a multicopter takes off straight up where it is
        return np.array([n, e, d])

    def _fly_to(self, target: np.ndarray) -> None:
        """The auto trajectory's next point, from where the trajectory is (no jump in the setpoint), or
        from the vehicle's state when a mode begins."""
        if self._traj_p is None:
            self._start_route([target])
        else:
            self._route = [np.asarray(target, float)]

    def _route_end(self) -> np.ndarray:
        return self._route[-1] if self._route else self._traj_p

    def _horizontal_to(self, point) -> float:
        pos = self.vehicle.position
        return math.hypot(point[0] - pos[0], point[1] - pos[1])

    def _acceptance(self, step: Step) -> float:
        """A multicopter's acceptance radius: the item's param2 when positive, else NAV_ACC_RAD."""
        if step.command == mission.WAYPOINT and math.isfinite(step.params[1]) and step.params[1] > 0:
            return step.params[1]
        return self.param("NAV_ACC_RAD")

    @property
    def mission_state(self) -> int:
        """MISSION_CURRENT.mission_state, as PX4 main reports it."""
        if not self.mission:
            return mission.NO_MISSION
        if self.mission_finished:
            return mission.COMPLETE
        if not self.mission_started:
            return mission.NOT_STARTED
        return {Mode.MISSION: mission.ACTIVE, Mode.HOLD: mission.PAUSED}.get(self.mode, mission.UNKNOWN)

    # --- traffic avoidance ------------------------------------------------------------------

    def _avoid_traffic(self, t_us: int) -> None:
        """The onboard traffic checks: PX4's navigator on every report heard (~20 Hz), ArduPilot's
        AP_Avoidance at 10 Hz."""
        params = self.vehicle.params
        pos, vel = self.vehicle.position, self.vehicle.velocity
        flying = self.armed and not self.vehicle.landed
        if t_us >= self._next_navigator_us:
            self._next_navigator_us += PX4_NAVIGATOR_US * max(1, -(-(t_us - self._next_navigator_us) //
                                                                    PX4_NAVIGATOR_US))
            for traffic in self._heard:
                self._px4_event(self._px4_daa.report(traffic, pos, vel, params, t_us), flying, t_us)
            self._px4_event(self._px4_daa.expire(t_us), flying, t_us)
            if params["AVD_ENABLE"]:
                for traffic in self._heard:
                    self._ap_daa.heard(traffic, params)
            self._heard = []
        if params["AVD_ENABLE"] and t_us >= self._next_avoidance_us:
            self._next_avoidance_us = t_us + daa.AP_PERIOD_US
            self._ardupilot(t_us, pos, vel, params, flying)

    def _px4_event(self, event: daa.Event | None, flying: bool, t_us: int) -> None:
        """PX4's DaaActionPolicy: say it; command the action only in the air, and only if it is more
        severe than what the vehicle flies (Takeoff < Hold < Return < Land; Offboard never)."""
        if event is None:
            return
        self._say(Severity.WARNING if event.action else Severity.NOTICE, event.text)
        flies = {Mode.TAKEOFF: 0, Mode.MISSION: 0, Mode.HOLD: 2, Mode.RTL: 3, Mode.LAND: 4,
                 Mode.POSCTL: 4}.get(self.mode, 6)
        if event.action is None or not flying or daa.PX4_SEVERITY[event.action] <= flies:
            return
        self.avoidance_actions += 1
        if event.action == daa.PX4_RETURN:
            self.rtl(t_us)
        elif event.action == daa.PX4_LAND:
            self.land(t_us)
        else:  # Hold (from Takeoff): at the braking point, as PX4's Loiter does
            stop = self.braking_point()
            self._enter(Mode.HOLD, t_us)
            self._start_route([stop])

    def _ardupilot(self, t_us: int, pos, vel, params: dict, flying: bool) -> None:
        """AP_Avoidance::handle_avoidance_local and AP_Avoidance_Copter's handler: the escape while the
        state is HIGH, re-commanded each cycle while the vehicle is still in the mode the avoidance set
        (an operator's mode change ends it), none while landing; the recovery on leaving HIGH."""
        state, threat, left_high = self._ap_daa.update(pos, vel, params, t_us)
        if left_high and self._ap_daa.active:
            self._ap_daa.active = False
            self._say(Severity.INFO, "ADS-B threat cleared")
            if self._avoidance_owns:  # the mode is still the avoidance's: ModeReason::AVOIDANCE
                self._ardupilot_recovery(int(params["AVD_F_RCVRY"]), t_us)
        action = int(params["AVD_F_ACTION"])
        if state != daa.HIGH or threat is None or threat.level != daa.HIGH or action <= 1:
            return
        if self.mode is Mode.LAND:
            return  # no action while landing
        if not flying:
            if self.armed:  # a landed, armed copter is disarmed instead
                self.disarm(t_us, force=True, reason="ADS-B avoidance")
            return
        if not self._ap_daa.active:  # the first call of this event: its one mode change
            self._ap_daa.active = True
            self.avoidance_actions += 1
            self._before_escape = (self.mode, [p.copy() for p in self._route])
            self._say(Severity.WARNING, f"ADS-B threat {threat.traffic.id[:16]}: avoiding")
            if action == daa.AP_RTL:
                self.rtl(t_us)
            else:  # AVOID_ADSB (a velocity escape, braking until one is set) or, for Hover, Loiter
                self._enter(Mode.HOLD, t_us, announce=False)
                if action != daa.AP_HOVER:
                    self._escape = (np.zeros(3), t_us)
            self._avoidance_owns = True
            return self._ardupilot_escape(action, pos, threat, params, t_us)
        if self._avoidance_owns:
            self._ardupilot_escape(action, pos, threat, params, t_us)

    def _ardupilot_escape(self, action: int, pos, threat, params: dict, t_us: int) -> None:
        escape = daa.ArduPilotAvoidance.escape(action, pos, threat.traffic, params, self.home_ned_m[2])
        if escape is not None and self._escape is not None:  # none this cycle: the last one goes on
            self._escape = (escape, t_us)

    def _ardupilot_recovery(self, recovery: int, t_us: int) -> None:
        mode, route = self._before_escape or (Mode.HOLD, [])
        if recovery == 1:  # the previous mode (and its go-to), else Return, else Land
            main, sub = mode.value
            if self.set_mode(t_us, main, sub) is not Result.ACCEPTED and self.rtl(t_us) is not Result.ACCEPTED:
                self.land(t_us)
            elif self.mode is Mode.HOLD and route:
                self._start_route(route)
        elif recovery == 2:
            if self.rtl(t_us) is not Result.ACCEPTED:
                self.land(t_us)
        # else stay (3: resume only an AUTO mission, which a go-to is not): Guided keeps its last velocity
        # until GUID_TIMEOUT after it was commanded, then stops

    def _fly_escape(self, t_us: int) -> None:
        velocity, since_us = self._escape
        if t_us - since_us > self.param("GUID_TIMEOUT") * 1e6:
            velocity = np.zeros(3)
        self.vehicle.set_position_target([math.nan] * 3, velocity, yaw_rad=None)

    def _reject(self, text: str, result: Result = Result.TEMPORARILY_REJECTED) -> Result:
        self._say(Severity.WARNING if result is Result.TEMPORARILY_REJECTED else Severity.NOTICE, text)
        return result

    def _say(self, severity: Severity, text: str) -> None:
        self.events.append(Event(severity, text))


def max_speed_from_distance(jerk: float, accel: float, distance: float, final_speed: float = 0.0) -> float:
    """PX4's computeMaxSpeedFromDistance: the speed from which a jerk- and acceleration-limited stop
    ends at ``final_speed`` within ``distance``."""
    b = 4.0 * accel * accel / jerk
    c = -2.0 * accel * distance - final_speed * final_speed
    return max(0.5 * (-b + math.sqrt(b * b - 4.0 * c)), final_speed)
