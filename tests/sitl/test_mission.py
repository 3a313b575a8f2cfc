"""PX4's missions in the simulated autopilot: the mission protocol's vehicle side, message by
message, and Mission mode flying the items as PX4's navigator does."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl import mission
from sitl.autopilot import Autopilot, Mode, Result
from sitl.config import FieldOrigin, load_vehicle_config
from sitl.mission import MissionTransfer, Step
from sitl.vehicle import Vehicle

M = mavlink
CFG = load_vehicle_config()
ORIGIN = FieldOrigin(47.397742, 8.545594, 488.0)
NAN = math.nan


# --- the protocol ---------------------------------------------------------------------------

class _Buffer:
    def __init__(self):
        self.data = bytearray()

    def write(self, b):
        self.data += b


class _Link:
    """What the transfer needs of a link: a MAVLink encoder; what it sent, parsed back."""

    def __init__(self):
        self.out = _Buffer()
        self.mav = M.MAVLink(self.out, srcSystem=1, srcComponent=1)
        self._parser = M.MAVLink(None)

    def sent(self) -> list:
        msgs = self._parser.parse_buffer(bytes(self.out.data)) or []
        self.out.data.clear()
        return msgs


class _Gcs:
    """Messages as a ground station (system 255, component 190) sends them, with their header."""

    def __init__(self, system: int = 255, component: int = 190):
        self.mav = M.MAVLink(None, srcSystem=system, srcComponent=component)
        self._parser = M.MAVLink(None)

    def __call__(self, name: str, *args, **kw):
        msg = getattr(self.mav, f"{name}_encode")(*args, **kw)
        return self._parser.parse_buffer(msg.pack(self.mav))[0]


def _transfer():
    got = {}
    t = MissionTransfer(1, 1, on_mission=lambda items, cur: got.update(items=items, current=cur),
                        on_set_current=lambda seq: True)
    return t, got


def _item(gcs, seq, lat=47.3978, lon=8.5456, alt=10.0, command=M.MAV_CMD_NAV_WAYPOINT,
          frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, current=0, p1=0.0, p2=0.0):
    return gcs("mission_item_int", 1, 1, seq, frame, command, current, 1, p1, p2, 0.0, NAN,
               int(round(lat * 1e7)), int(round(lon * 1e7)), alt, M.MAV_MISSION_TYPE_MISSION)


def _upload(t, link, gcs, items, t_us=0):
    t.handle(link, gcs("mission_count", 1, 1, len(items), M.MAV_MISSION_TYPE_MISSION), t_us)
    replies = link.sent()
    for item in items:
        t.handle(link, item, t_us)
        replies += link.sent()
    return replies


def test_an_upload_asks_for_every_item_in_turn_and_ends_with_an_accepting_ack():
    t, got = _transfer()
    link, gcs = _Link(), _Gcs()
    items = [_item(gcs, k, lat=47.3978 + 1e-5 * k, current=int(k == 1)) for k in range(4)]
    replies = _upload(t, link, gcs, items)
    kinds = [m.get_type() for m in replies]
    assert kinds == ["MISSION_REQUEST_INT"] * 4 + ["MISSION_ACK"]
    assert [m.seq for m in replies[:4]] == [0, 1, 2, 3]
    assert replies[0].target_system == 255 and replies[0].target_component == 190
    assert replies[-1].type == M.MAV_MISSION_ACCEPTED
    assert len(got["items"]) == 4 and got["current"] == 1 and t.state == t.IDLE
    assert got["items"][2].x == pytest.approx(47.39782) and got["items"][2].relative is True


def test_out_of_order_items_are_ignored_and_the_request_repeats_every_250_ms_until_5_s_of_silence():
    t, got = _transfer()
    link, gcs = _Link(), _Gcs()
    t.handle(link, gcs("mission_count", 1, 1, 2, M.MAV_MISSION_TYPE_MISSION), 0)
    assert link.sent()[0].seq == 0
    assert not t.handle(link, _item(gcs, 1), 10_000)  # skipped ahead: ignored, no answer
    assert link.sent() == []
    t.tick(mission.RETRY_US)                           # not yet more than 250 ms since the request
    assert link.sent() == []
    t.tick(mission.RETRY_US + 1)
    assert [m.seq for m in link.sent()] == [0]         # asked again
    t.handle(link, _item(gcs, 0), 300_000)
    assert link.sent()[0].seq == 1
    t.tick(300_000 + mission.TIMEOUT_US)               # still within 5 s of the last item
    link.sent()
    assert t.state == t.GETLIST
    t.tick(300_001 + mission.TIMEOUT_US)
    out = link.sent()
    assert [m.get_type() for m in out] == ["STATUSTEXT"] and out[0].text == "Operation timeout"
    assert t.state == t.IDLE and "items" not in got    # abandoned: no ack, the old mission stays


@pytest.mark.parametrize("kw, result", [
    (dict(command=M.MAV_CMD_NAV_LOITER_TURNS), M.MAV_MISSION_UNSUPPORTED),
    (dict(frame=M.MAV_FRAME_LOCAL_NED), M.MAV_MISSION_UNSUPPORTED_FRAME),
    (dict(frame=M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT), M.MAV_MISSION_UNSUPPORTED_FRAME),
    (dict(command=M.MAV_CMD_DO_CHANGE_SPEED), M.MAV_MISSION_UNSUPPORTED),  # a do item in a global frame
    (dict(lat=91.0), M.MAV_MISSION_INVALID_PARAM5_X),
    (dict(lon=-181.0), M.MAV_MISSION_INVALID_PARAM6_Y),
    (dict(alt=NAN), M.MAV_MISSION_INVALID_PARAM7),
    (dict(command=M.MAV_CMD_DO_JUMP, frame=M.MAV_FRAME_MISSION, p1=NAN), M.MAV_MISSION_INVALID_PARAM1),
    (dict(command=M.MAV_CMD_DO_JUMP, frame=M.MAV_FRAME_MISSION, p2=math.inf), M.MAV_MISSION_INVALID_PARAM2),
    (dict(command=M.MAV_CMD_DO_SET_ROI, p1=7.0), M.MAV_MISSION_INVALID_PARAM1),
    (dict(command=M.MAV_CMD_NAV_FENCE_RETURN_POINT), M.MAV_MISSION_UNSUPPORTED),
])
def test_an_item_px4_refuses_ends_the_upload_with_its_result(kw, result):
    t, got = _transfer()
    link, gcs = _Link(), _Gcs()
    replies = _upload(t, link, gcs, [_item(gcs, 0), _item(gcs, 1, **kw)])
    assert replies[-1].get_type() == "MISSION_ACK" and replies[-1].type == result
    assert t.state == t.IDLE and "items" not in got


def test_payload_items_px4_takes_are_taken():
    t, got = _transfer()
    link, gcs = _Link(), _Gcs()
    roi = _item(gcs, 1, command=M.MAV_CMD_DO_SET_ROI_LOCATION)
    gimbal = gcs("mission_item_int", 1, 1, 2, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, 0, 1,
                 -45.0, 0.0, NAN, NAN, 0, 0, NAN, M.MAV_MISSION_TYPE_MISSION)  # z NaN, as MAVSDK sends
    assert _upload(t, link, gcs, [_item(gcs, 0), roi, gimbal])[-1].type == M.MAV_MISSION_ACCEPTED
    assert [s.has_position for s in mission.steps(got["items"], ORIGIN)] == [True, False, False]


def test_a_download_asked_again_starts_again():
    t, _ = _transfer()
    link, gcs = _Link(), _Gcs()
    _upload(t, link, gcs, [_item(gcs, 0), _item(gcs, 1)])
    for _ in range(2):  # the first MISSION_COUNT lost: the station asks again
        t.handle(link, gcs("mission_request_list", 1, 1, M.MAV_MISSION_TYPE_MISSION), 0)
        assert link.sent()[-1].get_type() == "MISSION_COUNT"
    t.handle(link, gcs("mission_request_int", 1, 1, 0, M.MAV_MISSION_TYPE_MISSION), 0)
    assert link.sent()[-1].get_type() == "MISSION_ITEM_INT"


def test_counts_px4_has_no_room_for_and_plans_it_does_not_keep():
    t, got = _transfer()
    link, gcs = _Link(), _Gcs()
    for count, kind, result in [(mission.MAX_ITEMS + 1, M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_NO_SPACE),
                                (3, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_NO_SPACE),
                                (3, M.MAV_MISSION_TYPE_RALLY, M.MAV_MISSION_NO_SPACE),
                                (0, M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_ACCEPTED)]:
        t.handle(link, gcs("mission_count", 1, 1, count, kind), 0)
        ack = link.sent()[-1]
        assert ack.get_type() == "MISSION_ACK" and ack.type == result and ack.mission_type == kind
    assert got["items"] == []  # a count of 0 clears


def test_a_second_ground_station_cannot_break_into_an_upload():
    t, _ = _transfer()
    link, gcs, other = _Link(), _Gcs(), _Gcs(system=254)
    t.handle(link, gcs("mission_count", 1, 1, 2, M.MAV_MISSION_TYPE_MISSION), 0)
    t.handle(link, gcs("mission_item_int", 1, 1, 0, 6, 16, 0, 1, 0, 0, 0, NAN, 473978000, 85456000, 10.0, 0), 0)
    link.sent()
    assert not t.handle(link, other("mission_count", 1, 1, 5, M.MAV_MISSION_TYPE_MISSION), 0)
    assert link.sent()[-1].type == M.MAV_MISSION_ERROR
    assert not t.handle(link, _item(other, 1), 0)
    assert link.sent()[-1].text == "REJ. WP CMD: partner id mismatch"
    assert t.state == t.GETLIST


def test_a_download_gives_back_what_was_uploaded_in_either_form():
    t, _ = _transfer()
    link, gcs = _Link(), _Gcs()
    speed = gcs("mission_item_int", 1, 1, 1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, 0, 1, 1.0, 2.5,
                -1.0, 0.0, 0, 0, 0.0, M.MAV_MISSION_TYPE_MISSION)
    sent = [_item(gcs, 0, alt=12.5, p1=2.0, p2=0.7), speed, _item(gcs, 2, frame=M.MAV_FRAME_GLOBAL_INT, alt=500.0)]
    _upload(t, link, gcs, sent)
    for request in ("mission_request_int", "mission_request"):
        t.handle(link, gcs("mission_request_list", 1, 1, M.MAV_MISSION_TYPE_MISSION), 0)
        assert link.sent()[0].count == 3
        got = []
        for k in range(3):
            t.handle(link, gcs(request, 1, 1, k, M.MAV_MISSION_TYPE_MISSION), 0)
            got += link.sent()
        t.handle(link, gcs("mission_ack", 1, 1, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION), 0)
        assert t.state == t.IDLE
        for a, b in zip(sent, got, strict=True):
            assert b.get_type() == ("MISSION_ITEM_INT" if request == "mission_request_int" else "MISSION_ITEM")
            assert (b.command, b.param1, b.param2, b.z) == (a.command, a.param1, a.param2, a.z)
            scale, tol = (1, 0) if request == "mission_request_int" or a.frame == M.MAV_FRAME_MISSION else (1e7, 40)
            assert b.x * scale == pytest.approx(a.x, abs=tol) and b.y * scale == pytest.approx(a.y, abs=tol)  # float32
        assert [b.frame for b in got] == (
            [6, 2, 5] if request == "mission_request_int" else [3, 2, 0])


def test_clear_all_and_set_current():
    t, got = _transfer()
    link, gcs = _Link(), _Gcs()
    _upload(t, link, gcs, [_item(gcs, 0), _item(gcs, 1)])
    assert t.handle(link, gcs("mission_set_current", 1, 1, 1), 0)
    assert not t.handle(link, gcs("mission_set_current", 1, 1, 2), 0)
    assert link.sent()[-1].text == "WPM: WP CURR CMD: Not in list"
    assert t.handle(link, gcs("mission_clear_all", 1, 1, M.MAV_MISSION_TYPE_MISSION), 0)
    assert link.sent()[-1].type == M.MAV_MISSION_ACCEPTED and got["items"] == [] and t.items == []


# --- Mission mode ---------------------------------------------------------------------------

def _step(command=mission.WAYPOINT, n=NAN, e=NAN, up=NAN, params=(0.0, 0.0, 0.0, NAN), autocontinue=True):
    return Step(command, n, e, NAN, up, params, autocontinue)


def _fly(v, ap, seconds, each=None):
    """Fly ``seconds`` at the commander's 50 Hz; ``each(t_us)`` after every update."""
    for _ in range(int(round(seconds / 0.02))):
        v.step(8)
        ap.update(v.clock.t_us)
        if each is not None and each(v.clock.t_us):
            return


def _landed_vehicle():
    v = Vehicle(CFG, (0.0, 0.0, 0.0), airborne=False)
    return v, Autopilot(v)


def test_a_mission_from_the_ground_takes_off_flies_its_waypoints_within_their_radius_and_lands():
    v, ap = _landed_vehicle()
    ap.set_mission([
        _step(mission.TAKEOFF, up=4.0),
        _step(n=5.0, e=0.0, up=4.0),
        _step(mission.CHANGE_SPEED, params=(1.0, 2.0, -1.0, 0.0)),
        _step(n=5.0, e=5.0, up=4.0, params=(1.5, 0.4, 0.0, NAN)),  # held 1.5 s, reached within 0.4 m
        _step(n=0.0, e=5.0, up=4.0),
        _step(mission.LAND, n=0.0, e=0.0, up=0.0),
    ])
    assert ap.set_mode(0, 4, 4) is Result.ACCEPTED and ap.arm(0) is Result.ACCEPTED
    reached, arrivals, speeds = {}, {}, []

    def watch(t_us):
        pos = v.position.copy()
        if np.hypot(*(pos[:2] - [5.0, 5.0])) <= 0.4 and abs(pos[2] + 4.0) <= 0.8:
            arrivals.setdefault(3, t_us)
        if ap.mission_seq == 4:
            speeds.append(float(np.hypot(*v.velocity[:2])))
        for seq in ap.reached:
            reached[seq] = (t_us, pos)
        ap.reached.clear()
        return not ap.armed

    _fly(v, ap, 60.0, watch)
    assert sorted(reached) == [0, 1, 2, 3, 4, 5]
    assert [s for s, _ in sorted(reached.items(), key=lambda kv: kv[1][0])] == [0, 1, 2, 3, 4, 5]
    assert -reached[0][1][2] >= 4.0 - 0.8                               # take-off: within NAV_MC_ALT_RAD
    for seq, (point, radius) in {1: ((5, 0), 1.0), 3: ((5, 5), 0.4), 4: ((0, 5), 1.0)}.items():
        assert np.hypot(*(reached[seq][1][:2] - point)) <= radius      # NAV_ACC_RAD 1 m, or the item's own
        assert abs(reached[seq][1][2] + 4.0) <= 0.8
    assert reached[3][0] - arrivals[3] >= 1.5e6 - 20_000                # the hold time, from the arrival
    assert max(speeds) <= 2.0 + 0.1                                     # DO_CHANGE_SPEED's 2 m/s
    assert np.hypot(*reached[5][1][:2]) < 0.3 and not ap.armed          # landed on its point, disarmed
    assert ap.mode is Mode.MISSION and ap.mission_state == mission.COMPLETE
    assert "Mission finished, landed" in [e.text for e in ap.events]


def test_hold_pauses_at_the_braking_point_and_mission_resumes_at_the_current_item():
    v = Vehicle(CFG, (0.0, 0.0, -5.0), airborne=True)
    v.warm_up()
    ap = Autopilot(v)
    ap.set_mission([_step(n=10.0, e=0.0, up=5.0), _step(n=10.0, e=6.0, up=5.0)])
    ap.home_ned_m = np.zeros(3)
    assert ap.set_mode(0, 4, 4) is Result.ACCEPTED
    _fly(v, ap, 1.5)
    assert ap.mission_seq == 0 and ap.mission_state == mission.NOT_STARTED
    expected = ap.braking_point()
    assert ap.set_mode(0, 4, 3) is Result.ACCEPTED and ap.mode is Mode.HOLD
    _fly(v, ap, 6.0)
    assert np.linalg.norm(v.position - expected) < 0.3 and np.linalg.norm(v.velocity) < 0.1
    assert ap.mission_seq == 0                                          # paused, not moved on
    assert ap.set_mode(0, 4, 4) is Result.ACCEPTED
    _fly(v, ap, 20.0, lambda _: ap.mission_finished)
    assert ap.mission_finished and ap.reached == [0, 1]
    assert np.hypot(*(v.position[:2] - [10.0, 6.0])) <= 1.0
    _fly(v, ap, 4.0)
    assert np.linalg.norm(v.position - [10.0, 6.0, -5.0]) < 0.1 and ap.mode is Mode.MISSION  # holds its last point


def test_mission_is_refused_without_one_and_its_items_act_as_px4_s():
    v = Vehicle(CFG, (0.0, 0.0, -5.0), airborne=True)
    v.warm_up()
    ap = Autopilot(v)
    ap.home_ned_m = np.zeros(3)
    assert ap.set_mode(0, 4, 4) is Result.TEMPORARILY_REJECTED and ap.mode is Mode.HOLD
    assert "Switching to Mission is currently not available" in [e.text for e in ap.events]
    assert ap.start_mission(0) is Result.DENIED
    # a jump back twice, then Return
    ap.set_mission([_step(n=2.0, e=0.0, up=5.0), _step(n=0.0, e=0.0, up=5.0),
                    _step(mission.JUMP, params=(0.0, 2.0, 0.0, 0.0)), _step(mission.RETURN)])
    assert ap.set_mode(0, 4, 0) is Result.ACCEPTED and ap.mode is Mode.MISSION  # AUTO with no sub mode
    seen = []

    def watch(_):
        seen.extend(ap.reached)
        ap.reached.clear()
        return ap.mode is not Mode.MISSION

    _fly(v, ap, 60.0, watch)
    assert seen == [0, 1, 0, 1, 0, 1, 2, 3] and ap.mode is Mode.RTL  # jumped twice, then passed on
    # an unlimited loiter holds until the operator moves the mission on
    ap.set_mission([_step(mission.LOITER_UNLIM, n=1.0, e=1.0, up=5.0), _step(n=0.0, e=0.0, up=5.0)])
    assert ap.set_mode(0, 4, 4) is Result.ACCEPTED
    _fly(v, ap, 8.0)
    assert ap.mission_seq == 0 and np.hypot(*(v.position[:2] - 1.0)) < 0.2
    assert ap.set_mission_current(1) and not ap.set_mission_current(2)
    _fly(v, ap, 8.0, lambda _: ap.mission_finished)
    assert ap.mission_finished


def test_a_mission_that_lands_on_its_way_goes_on_when_armed_again_and_a_finished_one_stays_finished():
    v, ap = _landed_vehicle()
    ap.set_mission([_step(n=1.0, e=0.0, up=1.5), _step(mission.LAND, n=1.0, e=0.0, up=0.0),
                    _step(n=1.0, e=1.0, up=1.5), _step(mission.RETURN)])
    assert ap.set_mode(0, 4, 4) is Result.ACCEPTED and ap.arm(0) is Result.ACCEPTED
    _fly(v, ap, 40.0, lambda _: not ap.armed)
    assert not ap.armed and ap.mission_seq == 2                  # landed at item 1, disarmed
    assert ap.arm(v.clock.t_us) is Result.ACCEPTED
    _fly(v, ap, 40.0, lambda _: ap.mode is not Mode.MISSION)
    assert ap.mode is Mode.RTL and 2 in ap.reached and 3 in ap.reached  # took off again, flew on, returned
    # a return item flown on the ground: the mission ends, once
    v, ap = _landed_vehicle()
    ap.set_mission([_step(mission.RETURN)])
    ap.set_mode(0, 4, 4)
    ap.arm(0)
    _fly(v, ap, 1.0)
    assert ap.mission_finished and ap.reached == [] and [e.text for e in ap.events].count(
        "Mission finished, landed") == 1
    # a finished mission entered again stays finished, holding where it is
    v = Vehicle(CFG, (0.0, 0.0, -5.0), airborne=True)
    v.warm_up()
    ap = Autopilot(v)
    ap.home_ned_m = np.zeros(3)
    ap.set_mission([_step(n=1.0, e=0.0, up=5.0)])
    ap.set_mode(0, 4, 4)
    _fly(v, ap, 10.0, lambda _: ap.mission_finished)
    ap.set_mode(0, 4, 3)
    _fly(v, ap, 1.0)
    ap.reached.clear()
    assert ap.set_mode(0, 4, 4) is Result.ACCEPTED
    _fly(v, ap, 2.0)
    assert ap.mission_finished and ap.reached == []
