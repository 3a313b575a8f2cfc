"""The autopilots' own traffic avoidance (PX4's NAV_TRAFF_AVOID, ArduPilot's AVD_*) and the go-to
they act on: each acts at its documented threshold and not before."""

import math

import numpy as np
import pytest

from sitl import traffic_avoidance as daa
from sitl.autopilot import Autopilot, Mode, Result, max_speed_from_distance
from sitl.config import load_vehicle_config
from sitl.params import PARAMS
from sitl.vehicle import Vehicle

CFG = load_vehicle_config()
OWN = np.array([0.0, 0.0, -10.0])
STILL = np.zeros(3)
PX4 = {"NAV_TRAFF_AVOID": 3, "NAV_TRAFF_A_HOR": 10.0, "NAV_TRAFF_A_VER": 10.0, "NAV_TRAFF_COLL_T": 6}
AP = {name: PARAMS[name].default for name in PARAMS if name.startswith(("AVD_", "WPNAV_", "RTL_ALT", "GUID_"))} | {
    "AVD_ENABLE": 1, "AVD_F_ACTION": 4, "AVD_F_RCVRY": 1, "AVD_F_TIME": 3, "AVD_W_TIME": 3, "AVD_F_DIST_XY": 2,
    "AVD_W_DIST_XY": 6.0, "AVD_F_DIST_Z": 2, "AVD_W_DIST_Z": 6.0}


def traffic(pos, course_deg: float, speed: float, heard_us: int = 0, climb: float = 0.0, aid: str = "t1"):
    return daa.Traffic(aid, heard_us, np.array(pos, float), math.radians(course_deg), speed, climb)


def test_px4_conflicts_at_its_crosstrack_distance_and_not_beyond():
    """Eastbound traffic 10 m west of us: a conflict just inside NAV_TRAFF_A_HOR of its track line,
    none just outside; the time gate (3-D distance over the speeds summed) and the vertical gate too."""
    inside, cross = daa.px4_conflict(OWN, STILL, traffic([9.9, -10.0, -10.0], 90.0, 3.0), 10.0, 10.0, 6)
    assert inside and cross == pytest.approx(9.9)
    assert not daa.px4_conflict(OWN, STILL, traffic([10.1, -10.0, -10.0], 90.0, 3.0), 10.0, 10.0, 6)[0]
    # 14.07 m away at 3 m/s: 4.7 s to go, under NAV_TRAFF_COLL_T; at 2 m/s 7.0 s, over it
    assert not daa.px4_conflict(OWN, STILL, traffic([9.9, -10.0, -10.0], 90.0, 2.0), 10.0, 10.0, 6)[0]
    assert not daa.px4_conflict(OWN, STILL, traffic([5.0, -10.0, -20.1], 90.0, 3.0), 10.0, 10.0, 6)[0]
    # the track line runs both ways: traffic flying away conflicts as well (PX4's test has no "before start")
    assert daa.px4_conflict(OWN, STILL, traffic([1.0, -5.0, -10.0], 270.0, 3.0), 10.0, 10.0, 6)[0]


def test_px4_acts_once_as_a_conflict_rises_and_again_after_it_is_resolved():
    p = daa.Px4TrafficAvoidance()
    near, far = traffic([2.0, -10.0, -10.0], 90.0, 3.0), traffic([12.0, -10.0, -10.0], 90.0, 3.0)
    assert p.report(far, OWN, STILL, PX4, 0) is None
    first = p.report(near, OWN, STILL, PX4, 100_000)
    assert first.action == daa.PX4_LAND and "landing" in first.text and len(first.text) <= 50  # one STATUSTEXT
    assert p.report(near, OWN, STILL, PX4, 200_000) is None                  # once, not every report
    assert p.report(traffic([3.0, -10.0, -10.0], 90.0, 3.0, aid="t2"), OWN, STILL, PX4, 250_000) is None  # still HIGH
    assert p.report(far, OWN, STILL, PX4, 300_000) is None                   # t2 still in conflict
    assert "resolved" in p.report(traffic([12.0, -10.0, -10.0], 90.0, 3.0, aid="t2"), OWN, STILL, PX4,
                                  350_000).text
    assert p.report(near, OWN, STILL, PX4, 400_000).action == daa.PX4_LAND    # rises again
    assert "expired" in p.expire(400_000 + daa.PX4_TRAFFIC_TIMEOUT_US + 1).text
    warn_only = daa.Px4TrafficAvoidance().report(near, OWN, STILL, PX4 | {"NAV_TRAFF_AVOID": 1}, 0)
    assert warn_only.action is None and "Traffic alert" in warn_only.text


def test_px4_tracks_five_conflicts_the_most_urgent_first():
    p = daa.Px4TrafficAvoidance()
    for k in range(5):
        p.report(traffic([2.0 + k, -10.0, -10.0], 90.0, 3.0, aid=f"t{k}"), OWN, STILL, PX4, 0)
    p.report(traffic([8.0, -10.0, -10.0], 90.0, 3.0, aid="farther"), OWN, STILL, PX4, 0)
    assert "farther" not in p.conflicts and len(p.conflicts) == 5
    p.report(traffic([0.5, -10.0, -10.0], 90.0, 3.0, aid="closer"), OWN, STILL, PX4, 0)
    assert "closer" in p.conflicts and "t4" not in p.conflicts


def _flying(**params) -> tuple[Vehicle, Autopilot]:
    v = Vehicle(CFG, tuple(OWN), airborne=True)
    v.warm_up()
    for k, value in params.items():
        v.set_param(k, value)
    return v, Autopilot(v)


def _fly(v: Vehicle, ap: Autopilot, seconds: float, each=None) -> None:
    for _ in range(int(round(seconds / 0.02))):
        if each is not None:
            each()
        v.step(8)
        ap.update(v.clock.t_us)


def test_a_goto_flies_to_its_point_on_px4_s_auto_trajectory_and_holds_it():
    v, ap = _flying()
    assert ap.goto(v.clock.t_us, [6.0, 3.0, -10.0]) is Result.ACCEPTED and ap.mode is Mode.HOLD
    speeds = []
    _fly(v, ap, 12.0, lambda: speeds.append(float(np.linalg.norm(v.velocity))))
    assert np.linalg.norm(v.position - [6.0, 3.0, -10.0]) < 0.1
    assert max(speeds) <= v.params["MPC_XY_CRUISE"] + 0.2 and speeds[-1] < 0.05
    assert ap.goto(v.clock.t_us, [0.0, 0.0, -10.0], change_mode=False) is Result.UNSUPPORTED  # PX4: no mode flag
    # PX4's braking profile: from the speed it returns, a jerk- and acceleration-limited stop takes that distance
    assert max_speed_from_distance(4.0, 3.0, 0.0) == 0.0
    assert max_speed_from_distance(4.0, 3.0, 10.0) == pytest.approx(0.5 * (-9.0 + math.sqrt(81.0 + 240.0)))


def test_the_vehicle_lands_on_a_px4_conflict_and_not_on_traffic_just_clear_of_it():
    v, ap = _flying(**PX4)
    ap.goto(v.clock.t_us, [6.0, 0.0, -10.0])
    clear = traffic([-10.1, -10.0, -10.0], 90.0, 3.0)  # its line > A_HOR from every point of the go-to
    _fly(v, ap, 1.0, lambda: ap.hear_traffic(daa.Traffic(clear.id, v.clock.t_us, clear.pos_ned_m, clear.course_rad,
                                                         3.0, 0.0)))
    assert ap.mode is Mode.HOLD
    near = traffic([3.0, -10.0, -10.0], 90.0, 3.0)
    ap.hear_traffic(daa.Traffic(near.id, v.clock.t_us, near.pos_ned_m, near.course_rad, 3.0, 0.0))
    _fly(v, ap, 0.1)
    assert ap.mode is Mode.LAND and any("landing" in e.text for e in ap.events)
    v2, ap2 = _flying(**(PX4 | {"NAV_TRAFF_AVOID": 2}))
    ap2.hear_traffic(daa.Traffic(near.id, v2.clock.t_us, near.pos_ned_m, near.course_rad, 3.0, 0.0))
    _fly(v2, ap2, 2.0)
    assert ap2.mode is Mode.RTL and v2.velocity[2] < -1.0  # climbing to RTL_RETURN_ALT


def test_px4_commands_only_what_is_more_severe_than_what_the_vehicle_flies():
    """PX4's DaaActionPolicy: Hold during a go-to (flown in Hold) does nothing but warn; nothing
    overrides Offboard; Return flies its legs: up, home, down, and lands there."""
    near = traffic([3.0, -10.0, -10.0], 90.0, 3.0)

    def hear(ap, v):
        ap.hear_traffic(daa.Traffic(near.id, v.clock.t_us, near.pos_ned_m, near.course_rad, 3.0, 0.0))

    v, ap = _flying(**(PX4 | {"NAV_TRAFF_AVOID": 4}))
    ap.goto(v.clock.t_us, [6.0, 0.0, -10.0])
    hear(ap, v)
    _fly(v, ap, 4.0)
    assert ap.mode is Mode.HOLD and v.position[0] > 3.0  # the go-to goes on
    assert any("holding" in e.text for e in ap.events)
    v, ap = _flying(**PX4)
    ap.offboard_attitude(v.clock.t_us, [1.0, 0.0, 0.0, 0.0], 0.25)
    assert ap.set_mode(v.clock.t_us, *Mode.OFFBOARD.value) is Result.ACCEPTED
    hear(ap, v)
    _fly(v, ap, 0.2, lambda: ap.offboard_attitude(v.clock.t_us, [1.0, 0.0, 0.0, 0.0], 0.25))
    assert ap.mode is Mode.OFFBOARD and any("landing" in e.text for e in ap.events)
    v, ap = _flying(**(PX4 | {"NAV_TRAFF_AVOID": 2, "RTL_RETURN_ALT": 12.0, "RTL_DESCEND_ALT": 11.0}))
    ap.goto(v.clock.t_us, [4.0, 0.0, -10.0])
    _fly(v, ap, 3.0)
    hear(ap, v)
    tops = []
    _fly(v, ap, 25.0, lambda: tops.append(-v.position[2]))
    assert max(tops) == pytest.approx(12.0, abs=0.15)           # up to RTL_RETURN_ALT above home
    assert ap.mode is Mode.LAND and np.linalg.norm(v.position[:2]) < 0.2  # home, landing


def test_ardupilot_is_high_just_inside_its_fail_distance_and_low_just_outside():
    """An obstacle southbound at 2 m/s, 5 m north: closest approach at 2.5 s, inside AVD_F_TIME; its
    miss distance just inside AVD_F_DIST_XY is HIGH, just outside LOW; 2.5 m above, LOW (vertical)."""
    a = daa.ArduPilotAvoidance()
    for miss, level in ((1.9, daa.HIGH), (2.1, daa.LOW)):
        o = daa._Obstacle(traffic([5.0, miss, -10.0], 180.0, 2.0))
        assert a.threat_level(o, OWN, STILL, AP, 0) == level
        assert daa.ap_closest_approach_ne(OWN, STILL, o.traffic.pos_ned_m, o.traffic.vel_ned_m_s, 3.0) == \
            pytest.approx(miss)
    above = daa._Obstacle(traffic([5.0, 0.0, -12.5], 180.0, 2.0))
    assert a.threat_level(above, OWN, STILL, AP, 0) == daa.LOW
    old = daa._Obstacle(traffic([5.0, 0.0, -10.0], 180.0, 2.0, heard_us=0))
    assert a.threat_level(old, OWN, STILL, AP, daa.AP_MAX_AGE_US + 1) == daa.NONE  # not heard for 5 s


def test_ardupilot_rises_at_once_falls_after_2_s_and_escapes_perpendicular_to_the_track():
    a = daa.ArduPilotAvoidance()
    threat = traffic([5.0, 1.0, -10.0], 180.0, 2.0, heard_us=0)
    a.heard(threat, AP)
    state, worst, left = a.update(OWN, STILL, AP, 0)
    assert state == daa.HIGH and worst.traffic.id == "t1" and not left
    gone = traffic([50.0, 40.0, -10.0], 180.0, 2.0, heard_us=1_000_000)
    a.heard(gone, AP)
    assert a.update(OWN, STILL, AP, 1_000_000)[0] == daa.HIGH       # falls no sooner than 2 s after rising
    state, _, left = a.update(OWN, STILL, AP, 2_100_000)
    assert state == daa.NONE and left
    escape = daa.ArduPilotAvoidance.escape(daa.MOVE_PERPENDICULARLY, OWN, threat, AP, 0.0)
    assert escape == pytest.approx([0.0, -10.0, 0.0])  # away from its track, on our side, at WPNAV_SPEED
    climb = daa.ArduPilotAvoidance.escape(daa.CLIMB_OR_DESCEND, OWN, traffic([5.0, 1.0, -9.0], 180.0, 2.0), AP, 0.0)
    assert climb == pytest.approx([0.0, 0.0, -2.5])  # higher than it: climb at WPNAV_SPEED_UP, and stop
    # lower than it, but below RTL_ALT (15 m) above home: ArduPilot never descends there
    low = daa.ArduPilotAvoidance.escape(daa.CLIMB_OR_DESCEND, OWN, traffic([5.0, 1.0, -11.0], 180.0, 2.0), AP, 0.0)
    assert low == pytest.approx([0.0, 0.0, 0.0])


def test_ardupilot_escapes_and_then_resumes_its_goto():
    v, ap = _flying(**(AP | {"NAV_TRAFF_AVOID": 0}))
    ap.goto(v.clock.t_us, [8.0, 0.0, -10.0])
    threat = traffic([6.0, 0.5, -10.0], 180.0, 2.0)
    def heard():  # southbound at 2 m/s
        moved = threat.pos_ned_m - [2.0 * v.clock.t_us * 1e-6, 0.0, 0.0]
        ap.hear_traffic(daa.Traffic("t1", v.clock.t_us, moved, threat.course_rad, 2.0, 0.0))

    _fly(v, ap, 1.5, heard)
    assert v.velocity[1] < -1.0 and any("avoiding" in e.text for e in ap.events)  # away from its track
    _fly(v, ap, 20.0)  # nothing heard: the threat ages out, the state falls, the go-to resumes
    assert any("cleared" in e.text for e in ap.events)
    assert np.linalg.norm(v.position - [8.0, 0.0, -10.0]) < 0.2


def test_ardupilot_leaves_a_landing_alone_and_an_operator_s_mode_too():
    threat = traffic([4.0, 0.5, -10.0], 180.0, 2.0)

    def heard(ap, v):
        moved = threat.pos_ned_m - [2.0 * v.clock.t_us * 1e-6, 0.0, 0.0]
        ap.hear_traffic(daa.Traffic("t1", v.clock.t_us, moved, threat.course_rad, 2.0, 0.0))

    v, ap = _flying(**(AP | {"NAV_TRAFF_AVOID": 0}))
    ap.land(v.clock.t_us)
    _fly(v, ap, 1.0, lambda: heard(ap, v))
    assert ap.mode is Mode.LAND and not any("avoiding" in e.text for e in ap.events)
    v, ap = _flying(**(AP | {"NAV_TRAFF_AVOID": 0}))
    _fly(v, ap, 0.5, lambda: heard(ap, v))
    assert any("avoiding" in e.text for e in ap.events)
    ap.set_mode(v.clock.t_us, *Mode.POSCTL.value)  # the operator takes over
    _fly(v, ap, 1.0, lambda: heard(ap, v))
    _fly(v, ap, 10.0)
    assert ap.mode is Mode.POSCTL  # neither overridden while the threat lasts nor recovered after
