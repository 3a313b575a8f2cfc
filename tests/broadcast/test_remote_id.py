"""Remote ID read back: OPEN_DRONE_ID_LOCATION / _BASIC_ID fields checked and turned into reports,
and the report table holding them to ADS-B's rules, one aircraft whatever its source."""

import math

import pytest

from broadcast import remote_id, wire
from broadcast.reports import REMOTE_ID, ReportTable

HOUR_US = remote_id.HOUR_US
NOW_US = (1_765_998_000 + 1234) * 1_000_000   # 1234 s after a full hour (490555 h)


def state(aid="intruder-1", t_us=NOW_US, lat=47.3978, lon=8.5456, alt=500.0, vel=(3.0, 0.0, -0.5), acc=(0.4, 1.0, 0.2)):
    return wire.TrafficState(aid, t_us, lat, lon, alt, vel, 0.3, *acc)


def location(s=None, **over):
    """The fields as MAVSDK's MAVLink-direct plugin hands them over (JSON of the message)."""
    return remote_id.location_fields(s or state()) | over


def table(**kw):
    return ReportTable("ownship-0", **kw)


def test_a_location_reads_back_as_it_was_sent_within_the_messages_resolution():
    s = state()
    r = remote_id.location_report(location(s))
    assert (r.lat_deg, r.lon_deg, r.alt_m) == (pytest.approx(s.lat_deg, abs=1e-7), pytest.approx(s.lon_deg, abs=1e-7),
                                              pytest.approx(s.alt_m))
    assert r.vel_ned_m_s == pytest.approx((3.0, 0.0, -0.5), abs=0.01)
    assert r.time_us(NOW_US + 300_000) == NOW_US          # 0.1 s resolution: 1234.0 s after the hour
    # the accuracy categories as 1-sigma: half the bound of the category that held 2 sigma
    assert (r.pos_acc_h_m, r.pos_acc_v_m, r.vel_acc_m_s) == (0.5, 1.5, 0.5)
    assert remote_id.sigma(0, remote_id.HORIZONTAL) == 0.0   # unknown stays unknown


def test_the_hour_is_the_one_nearest_the_receivers_clock():
    r = remote_id.location_report(location(state(t_us=NOW_US - 1234 * 1_000_000 + 3599_900_000)))  # 3599.9 s
    now = NOW_US - 1234 * 1_000_000 + HOUR_US + 200_000  # 0.2 s into the next hour
    assert r.time_us(now) == now - 300_000


@pytest.mark.parametrize("over, reason", [
    ({"latitude": 0, "longitude": 0}, "range"),
    ({"latitude": 900_000_001}, "range"),
    ({"altitude_geodetic": -1000.0}, "no-altitude"),
    ({"timestamp": 0xFFFF}, "no-time"),
    ({"direction": 36100}, "no-velocity"),
    ({"speed_horizontal": 25500}, "no-velocity"),
    ({"speed_vertical": 6300}, "no-velocity"),
    ({"direction": 36050}, "range"),
    ({"latitude": math.nan}, "nonfinite"),
    ({"latitude": "47"}, "bad-type"),
    ({"id_or_mac": [0] * 20}, "bad-transmitter"),
    ({"id_or_mac": [1, 2, 3]}, "bad-transmitter"),
])
def test_a_location_that_cannot_place_the_aircraft_is_refused_and_counted(over, reason):
    t = table()
    assert remote_id.location_report(location(**over)).reason == reason
    assert not t.offer_remote_id(location(**over), NOW_US)
    assert t.counters() == {"accepted": 0, f"rejected_{reason}": 1}


def test_a_location_missing_a_field_is_refused():
    missing = location()
    del missing["timestamp"]
    assert remote_id.location_report(missing).reason == "missing-field"


def test_the_basic_id_names_the_aircraft_and_merges_it_with_its_broadcast():
    t = table()
    first = t.offer_remote_id(location(), NOW_US)
    mac = remote_id.transmitter("intruder-1")[:6]
    assert first.id == remote_id.bridged_id(tuple(mac)) and first.source == REMOTE_ID  # before its basic ID
    assert t.offer_basic_id(remote_id.basic_id_fields(state())) == "intruder-1"
    later = t.offer_remote_id(location(state(t_us=NOW_US + 100_000)), NOW_US + 150_000)
    assert later.id == "intruder-1" and [h.id for h in t.heard(NOW_US + 150_000)] == ["intruder-1"]
    # its Zenoh broadcast, while live, is preferred: the Remote ID report is not needed
    t.offer(wire.traffic_key("ns", "intruder-1"), state(t_us=NOW_US + 200_000).encode(), NOW_US + 200_000)
    assert t.offer_remote_id(location(state(t_us=NOW_US + 300_000)), NOW_US + 300_000).reason == "superseded"
    assert t.offer_basic_id({"id_or_mac": list(mac) + [0] * 14, "uas_id": list(b"bad id!".ljust(20, b"\0"))}) \
        .reason == "bad-id"
    assert t.offer_remote_id(location(state("ownship-0")), NOW_US).id.startswith("rid-")  # not named yet
    t.offer_basic_id(remote_id.basic_id_fields(state("ownship-0")))
    assert t.offer_remote_id(location(state("ownship-0", t_us=NOW_US + 500_000)), NOW_US + 500_000).reason == "own"


def test_remote_id_is_held_to_adsb_s_plausibility_rules():
    t = table(max_speed_m_s=20.0)
    t.offer_basic_id(remote_id.basic_id_fields(state()))
    assert t.offer_remote_id(location(), NOW_US)
    jump = state(t_us=NOW_US + 500_000, lat=47.3988)                      # 111 m in 0.5 s
    assert t.offer_remote_id(location(jump), NOW_US + 500_000).reason == "jump"
    assert t.offer_remote_id(location(), NOW_US + 600_000).reason == "duplicate"
    assert t.offer_remote_id(location(state(vel=(25.0, 0.0, 0.0), t_us=NOW_US + 700_000)),
                             NOW_US + 700_000).reason == "too-fast"
    assert t.offer_remote_id(location(state(t_us=NOW_US + 2_000_000)), NOW_US).reason == "future"
    assert t.offer_remote_id(location(state(t_us=NOW_US - 4_000_000)), NOW_US).reason == "stale"
    assert t.counters()["accepted_remote-id"] == 1


def test_one_aircraft_heard_on_adsb_and_remote_id_is_one_track_and_long_ids_stay_apart():
    from broadcast import adsb

    t = table()
    s = state()
    t.offer_basic_id(remote_id.basic_id_fields(s))
    report = adsb.report_from_message(type("M", (), adsb.message_fields(s, 0.0))())
    assert t.offer_adsb(report, NOW_US).id == "intruder-1"  # named by the basic ID, not icao-...
    assert t.offer_remote_id(location(state(t_us=NOW_US + 100_000)), NOW_US + 100_000).id == "intruder-1"
    assert [h.id for h in t.heard(NOW_US + 100_000)] == ["intruder-1"]
    # two ids that share their first 20 characters: named by their transmitters, two aircraft
    a, b = (state("a-very-long-aircraft-id-" + x, lat=47.3978 + d) for x, d in (("one", 0.0), ("two", 1e-4)))
    named = {t.offer_basic_id(remote_id.basic_id_fields(x)) for x in (a, b)}
    assert len(named) == 2 and all(n.startswith("rid-") for n in named)
    assert t.offer_remote_id(location(a), NOW_US) and t.offer_remote_id(location(b), NOW_US)
