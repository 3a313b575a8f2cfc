"""Traffic avoidance as the autopilots do it onboard, from the ADS-B the vehicle hears (pure).

Two autopilots' own logic, by their parameter names and units, for comparison with the offboard
CMPC on one vehicle model; the :class:`~sitl.autopilot.Autopilot` carries out what they decide.

* **PX4** (``NAV_TRAFF_*``, as PX4 main's DetectAndAvoid in its crosstrack mode, 2026): a report
  is a conflict when the vehicle is within ``NAV_TRAFF_A_HOR`` of the traffic's track line
  (crosstrack distance to the infinite line along its course), within ``NAV_TRAFF_A_VER`` of its
  altitude, and the 3-D distance over the two speeds summed (the closing speed if they flew at each
  other) is below ``NAV_TRAFF_COLL_T``. Up to 5 conflicts are tracked (a closer one displaces the
  farthest), each until its first report out of conflict or 20 s unheard. The action is decided once,
  when the most urgent conflict rises from none, and commanded only if it is more severe than what
  the vehicle flies (Takeoff < Hold < Return < Land; never in Offboard, never on the ground: PX4's
  DaaActionPolicy). PX4 v1.14-1.16 differ: they act on every new conflict and again every 60 s,
  from any mode, and their Hold does nothing (the commander refuses NAV_LOITER_UNLIM).
* **ArduPilot** (``AVD_*``, ``AP_Avoidance`` with a copter's handler): at 10 Hz each obstacle heard
  in the last 5 s is projected with both velocities held: HIGH when its closest horizontal approach
  within ``AVD_F_TIME`` (plus the report's age) is below ``AVD_F_DIST_XY``, LOW within the warning
  values, and demoted by the vertical test (ArduPilot's ``closest_approach_D``, whose frames differ
  in sign, so it never predicts a vertical closing: reproduced as it is). The most serious threat
  (level, then time to closest approach) drives the state, which rises at once and falls no sooner
  than 2 s after its last change. While HIGH the copter flies ``AVD_F_ACTION``'s escape, commanded
  anew every cycle; on leaving HIGH, ``AVD_F_RCVRY``.

Positions here are local NED about the field origin (the autopilot converts the reports' WGS-84;
over these distances the difference from PX4's and ArduPilot's spherical formulas is below a
millimetre).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# PX4 DetectAndAvoid (crosstrack)
PX4_MAX_TRAFFIC = 5               # kDaaMaxTraffic
PX4_TRAFFIC_TIMEOUT_US = 20_000_000  # DAA_TRAFF_TOUT
PX4_WARN, PX4_RETURN, PX4_LAND, PX4_HOLD = 1, 2, 3, 4  # NAV_TRAFF_AVOID
# DaaActionPolicy's ladder: an action is commanded only above what the vehicle flies
PX4_SEVERITY = {PX4_WARN: 1, PX4_HOLD: 2, PX4_RETURN: 3, PX4_LAND: 4}
# ArduPilot AP_Avoidance
AP_MAX_AGE_US = 5_000_000
AP_RECOVERY_US = 2_000_000        # the state falls no sooner than this after its last change
AP_LOW_VELOCITY_M_S = 1.0         # an obstacle slower than this is fled straight away from
AP_PERIOD_US = 100_000            # AP_Avoidance::update at 10 Hz
NONE, LOW, HIGH = 0, 1, 2
CLIMB_OR_DESCEND, MOVE_HORIZONTALLY, MOVE_PERPENDICULARLY, AP_RTL, AP_HOVER = 2, 3, 4, 5, 6


@dataclass(frozen=True)
class Traffic:
    """One aircraft as the vehicle's receiver heard it: an ADSB_VEHICLE in local NED and SI units."""

    id: str
    heard_us: int                 # the vehicle's clock when it arrived, less its time since last contact
    pos_ned_m: np.ndarray
    course_rad: float             # over ground, from north
    ground_speed_m_s: float
    climb_rate_m_s: float         # up

    @property
    def vel_ned_m_s(self) -> np.ndarray:
        v = self.ground_speed_m_s
        return np.array([v * math.cos(self.course_rad), v * math.sin(self.course_rad), -self.climb_rate_m_s])


def heard(report, aircraft_id: str, origin, now_us: int) -> Traffic:
    """A received ADSB_VEHICLE (:class:`broadcast.adsb.AdsbReport`, its units already SI) in the
    vehicle's local NED about ``origin`` (a :class:`~sitl.config.FieldOrigin`), heard at ``now_us``
    less its time since last contact."""
    import pymap3d

    n, e, d = pymap3d.geodetic2ned(report.lat_deg, report.lon_deg, report.alt_m, origin.lat_deg, origin.lon_deg,
                                   origin.alt_m)
    return Traffic(aircraft_id, now_us - int(report.tslc_s * 1_000_000), np.array([n, e, d]),
                   math.radians(report.course_deg), report.ground_speed_m_s, report.climb_rate_m_s)


@dataclass
class Event:
    text: str
    action: int | None = None     # what the autopilot is to do (PX4: NAV_TRAFF_AVOID's action)


def px4_conflict(own_pos: np.ndarray, own_vel: np.ndarray, t: Traffic, a_hor_m: float, a_ver_m: float,
                 coll_t_s: float) -> tuple[bool, float]:
    """PX4's conflict test (AdsbConflict::detect_traffic_conflict): (conflict, crosstrack distance m)."""
    rel = np.asarray(own_pos, float) - t.pos_ned_m
    d_hor = math.hypot(rel[0], rel[1])
    d_vert = abs(rel[2])
    # distance to the line through the traffic along its course; the line runs d_hor + 1000 m ahead,
    # so the vehicle is never past its end, and PX4 has no test before its start
    cross = abs(-math.sin(t.course_rad) * rel[0] + math.cos(t.course_rad) * rel[1])
    speed = math.hypot(t.ground_speed_m_s, t.climb_rate_m_s) + float(np.linalg.norm(own_vel))
    soon = speed > 1.1920929e-07 and math.hypot(d_hor, d_vert) / speed < coll_t_s
    return bool(cross < a_hor_m and d_vert < a_ver_m and soon), cross


class Px4TrafficAvoidance:
    """PX4's traffic check: one call per report heard, with the vehicle's state then. It says when the
    most urgent conflict rises from none (an :class:`Event` with NAV_TRAFF_AVOID's action, which the
    autopilot commands if it escalates) and when the last one is resolved."""

    def __init__(self):
        self.conflicts: dict[str, tuple[int, float]] = {}  # aircraft id -> (last heard, 3-D distance)

    def report(self, t: Traffic, own_pos, own_vel, params: dict, now_us: int) -> Event | None:
        mode = int(params["NAV_TRAFF_AVOID"])
        before = bool(self.conflicts)
        conflict, cross = px4_conflict(own_pos, own_vel, t, params["NAV_TRAFF_A_HOR"], params["NAV_TRAFF_A_VER"],
                                       params["NAV_TRAFF_COLL_T"])
        distance = float(np.linalg.norm(np.asarray(own_pos, float) - t.pos_ned_m))
        if conflict:
            if t.id not in self.conflicts and len(self.conflicts) >= PX4_MAX_TRAFFIC:
                farthest = max(self.conflicts, key=lambda k: self.conflicts[k][1])
                if self.conflicts[farthest][1] <= distance:
                    return None  # less urgent than every one tracked
                del self.conflicts[farthest]
            self.conflicts[t.id] = (now_us, distance)
        else:
            self.conflicts.pop(t.id, None)
        if mode == 0 or bool(self.conflicts) == before:
            return None
        if not self.conflicts:
            return Event(f"Traffic conflict resolved: {t.id[:24]}")
        suffix = {PX4_RETURN: ", returning", PX4_LAND: ", landing", PX4_HOLD: ", holding"}.get(mode, "")
        # STATUSTEXT carries 50 characters
        return Event(f"Traffic alert {t.id[:12]}! {min(cross, 9999.0):.1f} m off{suffix}",
                     mode if mode in PX4_SEVERITY and mode != PX4_WARN else None)

    def expire(self, now_us: int) -> Event | None:
        """Forget conflicts not heard for DAA_TRAFF_TOUT."""
        before = bool(self.conflicts)
        self.conflicts = {k: v for k, v in self.conflicts.items() if now_us - v[0] <= PX4_TRAFFIC_TIMEOUT_US}
        return Event("Traffic conflicts expired") if before and not self.conflicts else None


def ap_closest_approach_ne(own_pos, own_vel, obs_pos, obs_vel, horizon_s: float) -> float:
    """ArduPilot's closest_approach_NE: the least horizontal distance over [0, horizon_s], both
    velocities held."""
    p = np.asarray(own_pos[:2], float) - np.asarray(obs_pos[:2], float)   # from the obstacle to us
    w = (np.asarray(obs_vel[:2], float) - np.asarray(own_vel[:2], float)) * horizon_s
    l2 = float(w @ w)
    if l2 < 1.1920929e-07:
        closest = w
    else:
        s = float(p @ w) / l2
        closest = np.zeros(2) if s <= 0 else w if s >= 1 else w * s
    return float(np.linalg.norm(closest - p))


def ap_closest_approach_d(own_pos, own_vel, obs_pos, obs_vel, horizon_s: float) -> float:
    """ArduPilot's closest_approach_D as written: the position difference is up-positive, the
    velocity difference down-positive, so converging traffic gives today's separation and diverging
    traffic a larger one (ArduPilot issue #9460)."""
    dv_down = float(obs_vel[2] - own_vel[2])
    dp_up = float(-(obs_pos[2] - own_pos[2]))
    if dp_up >= 0 and dv_down >= 0:
        return dp_up
    if dp_up <= 0 and dv_down <= 0:
        return abs(dp_up)
    return abs(dp_up - dv_down * horizon_s)


@dataclass
class _Obstacle:
    traffic: Traffic
    level: int = NONE
    time_to_ca_s: float = 0.0


@dataclass
class ArduPilotAvoidance:
    """AP_Avoidance with ArduPilot Copter's handler; :meth:`update` at 10 Hz."""

    obstacles: dict[str, _Obstacle] = field(default_factory=dict)
    level: int = NONE
    last_change_us: int = 0
    active: bool = False          # copter.failsafe.adsb: an avoidance event is running

    def heard(self, t: Traffic, params: dict) -> None:
        if t.id not in self.obstacles and len(self.obstacles) >= int(params["AVD_OBS_MAX"]):
            oldest = min(self.obstacles.values(), key=lambda o: o.traffic.heard_us)
            if oldest.traffic.heard_us >= t.heard_us:
                return
            del self.obstacles[oldest.traffic.id]
        self.obstacles[t.id] = _Obstacle(t)

    def threat_level(self, o: _Obstacle, own_pos, own_vel, params: dict, now_us: int) -> int:
        """update_threat_level: HIGH, LOW or NONE, and the obstacle's time to closest approach."""
        t = o.traffic
        age_us = now_us - t.heard_us
        extra = age_us // 1_000_000  # the horizon grows by the report's age in whole seconds
        f_time, w_time = params["AVD_F_TIME"] + extra, params["AVD_W_TIME"] + extra
        vel = t.vel_ned_m_s
        level = NONE
        ne = ap_closest_approach_ne(own_pos, own_vel, t.pos_ned_m, vel, f_time)
        if ne < params["AVD_F_DIST_XY"]:
            level = HIGH
        else:
            ne = ap_closest_approach_ne(own_pos, own_vel, t.pos_ned_m, vel, w_time)
            if ne < params["AVD_W_DIST_XY"]:
                level = LOW
        if level != NONE:
            if ap_closest_approach_d(own_pos, own_vel, t.pos_ned_m, vel, w_time) > params["AVD_W_DIST_Z"]:
                level = NONE
            elif ap_closest_approach_d(own_pos, own_vel, t.pos_ned_m, vel, f_time) > params["AVD_F_DIST_Z"]:
                level = LOW
        now_xy = math.hypot(own_pos[0] - t.pos_ned_m[0], own_pos[1] - t.pos_ned_m[1])
        net = math.hypot(own_vel[0] - vel[0], own_vel[1] - vel[1])
        o.time_to_ca_s = (now_xy - ne) / net if now_xy - ne != 0 and net != 0 else 0.0
        return NONE if age_us > AP_MAX_AGE_US else level

    def update(self, own_pos, own_vel, params: dict, now_us: int) -> tuple[int, _Obstacle | None, bool]:
        """(state, the most serious threat, whether the state just left HIGH): check_for_threats
        and the state machine of handle_avoidance_local."""
        worst = None
        for o in self.obstacles.values():
            o.level = self.threat_level(o, own_pos, own_vel, params, now_us)
            if now_us - o.traffic.heard_us > AP_MAX_AGE_US:
                continue
            if worst is None or o.level > worst.level or (
                    o.level == worst.level and o.time_to_ca_s < worst.time_to_ca_s):
                worst = o
        new = worst.level if worst is not None else NONE
        left_high = False
        if new != self.level and (new > self.level or now_us - self.last_change_us > AP_RECOVERY_US):
            left_high = self.level == HIGH
            self.last_change_us, self.level = now_us, new
        return self.level, worst, left_high

    @staticmethod
    def escape(action: int, own_pos, threat: Traffic, params: dict, home_down_m: float) -> np.ndarray | None:
        """The AVOID_ADSB velocity (NED m/s) of a copter for ``action``, or None (no velocity action).
        A descent is never commanded below RTL_ALT above home (``home_down_m``: home's NED down)."""
        speed_xy = params["WPNAV_SPEED"] * 0.01  # cm/s
        up, down = params["WPNAV_SPEED_UP"] * 0.01, params["WPNAV_SPEED_DN"] * 0.01
        above_floor = -(own_pos[2] - home_down_m) >= params["RTL_ALT"] * 0.01
        if action == CLIMB_OR_DESCEND:
            climb = -own_pos[2] > -threat.pos_ned_m[2]  # higher than the obstacle: climb; else descend
            vd = -up if climb else (down if above_floor else 0.0)
            return np.array([0.0, 0.0, vd])  # and stop horizontally
        if action not in (MOVE_HORIZONTALLY, MOVE_PERPENDICULARLY):
            return None
        u = _perpendicular(own_pos, threat)
        if u is None:
            return None
        if action == MOVE_HORIZONTALLY:
            h = np.array([u[0], u[1], 0.0])
            n = float(np.linalg.norm(h))
            return None if n == 0 else h / n * speed_xy
        out = np.array([u[0] * speed_xy, u[1] * speed_xy, 0.0])
        if u[2] < 0:             # NED: up
            out[2] = u[2] * up
        elif above_floor:
            out[2] = u[2] * down
        return out


def _perpendicular(own_pos, threat: Traffic) -> np.ndarray | None:
    """get_vector_perpendicular: away from the obstacle's track, on the side we are on (straight away
    from a slow obstacle); a unit vector (NED), or None exactly on the track."""
    rel = np.asarray(own_pos, float) - threat.pos_ned_m
    vel = threat.vel_ned_m_s
    if float(np.linalg.norm(vel)) < AP_LOW_VELOCITY_M_S:
        n = float(np.linalg.norm(rel))
        return None if n == 0 else rel / n
    v = vel / float(np.linalg.norm(vel))
    perp = rel - (rel @ v) * v
    n = float(np.linalg.norm(perp))
    return None if n == 0 else perp / n
