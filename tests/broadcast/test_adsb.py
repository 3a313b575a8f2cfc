"""ADS-B identity, ADSB_VEHICLE units both ways, and the plausibility rules for ADS-B reports."""

import dataclasses
import hashlib

import pytest
from pymavlink.dialects.v20 import common as mavlink

from broadcast import adsb, wire
from broadcast.reports import ReportTable
from fc.frames import Origin, geodetic_to_ned, ned_to_geodetic

ORIGIN = Origin(47.397742, 8.545594, 488.0)
NOW = 1_700_000_000_000_000
KEY = b"fleet-key-for-tests-only"


def state(aircraft_id="intruder-1", ned=(2.0, 2.0, -10.0), vel=(-0.7, -0.7, 0.2), t_us=NOW):
    lat, lon, alt = ned_to_geodetic(ned, ORIGIN)
    return wire.TrafficState(aircraft_id, t_us, lat, lon, alt, vel, 0.3)


def over_the_air(s: wire.TrafficState, **changes):
    """ADSB_VEHICLE packed and parsed by pymavlink, as a reader gets it."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    fields = adsb.message_fields(s) | changes
    buf = mavlink.MAVLink_adsb_vehicle_message(**fields).pack(mav)
    return mavlink.MAVLink(None).parse_char(buf)


def test_identity_is_the_designs():
    assert adsb.icao_address("intruder-1") == int.from_bytes(hashlib.sha256(b"intruder-1").digest()[:3], "big")
    assert adsb.callsign("intruder-1") == "INTRUDER" and adsb.callsign("i1") == "I1      "
    assert adsb.bridged_id(0xA1B2C3) == "icao-A1B2C3" and wire.ID_PATTERN.match(adsb.bridged_id(1))
    ids = [f"aircraft-{i}" for i in range(5000)]
    assert all(0 < adsb.icao_address(i) < 0xFFFFFF for i in ids)


def test_a_state_survives_the_message_within_its_resolution():
    s = state()
    msg = over_the_air(s)
    assert msg.altitude_type == 1 and msg.emitter_type == 14 and msg.flags & adsb.FLAG_SIMULATED
    assert msg.ver_velocity == -20  # 0.2 m/s down is -20 cm/s: positive is up
    r = adsb.report_from_message(msg)
    assert r.callsign == "INTRUDER" and r.icao == adsb.icao_address(s.id)
    back = adsb.traffic_state(r, s.id, NOW, 0.3)
    pos, pos0 = geodetic_to_ned(back.lat_deg, back.lon_deg, back.alt_m, ORIGIN), geodetic_to_ned(
        s.lat_deg, s.lon_deg, s.alt_m, ORIGIN)
    assert pos == pytest.approx(pos0, abs=0.012)       # 1e-7 deg is 1.1 cm of latitude
    assert back.alt_m == pytest.approx(s.alt_m, abs=0.0005)
    assert back.vel_ned_m_s == pytest.approx(s.vel_ned_m_s, abs=0.006)  # 1 cm/s and 0.01 deg of course


@pytest.mark.parametrize(("changes", "reason"), [
    ({"flags": adsb.FLAG_COORDS | adsb.FLAG_ALTITUDE}, "invalid-fields"),
    ({"altitude_type": 0}, "pressure-altitude"),
    ({"ICAO_address": 0}, "bad-icao"),
    ({"lat": 91 * 10**7}, "range"),
])
def test_bad_messages_are_refused_by_reason(changes, reason):
    r = adsb.report_from_message(over_the_air(state(), **changes))
    table = ReportTable()
    assert not (r and table.offer_adsb(r, NOW))
    assert (r.reason if not r else next(iter(table.rejected))) == reason


def report(s, **changes):
    return adsb.report_from_message(over_the_air(s, **changes))


def test_an_adsb_aircraft_is_named_by_its_address_until_zenoh_names_it_and_zenoh_is_preferred_while_live():
    table = ReportTable(own_id="own", stale_us=1_500_000)
    s = state()
    assert table.offer_adsb(report(s), NOW)
    (h,) = table.heard(NOW)
    assert h.id == adsb.bridged_id(adsb.icao_address(s.id)) and h.source == "adsb"
    assert table.offer(wire.traffic_key("cmpc", s.id), state(t_us=NOW + 50_000).encode(), NOW + 60_000)
    assert [(h.id, h.source) for h in table.heard(NOW + 60_000)] == [(s.id, "zenoh")]  # one aircraft, one entry
    relay = table.offer_adsb(report(state(ned=(1.95, 1.95, -10.0))), NOW + 100_000)
    assert not relay and relay.reason == "superseded" and table.superseded == 1  # the broadcast is live
    assert not table.rejected  # and that is no refusal
    later = NOW + 60_000 + 1_600_000  # the broadcast has stopped: ADS-B keeps the aircraft
    assert table.offer_adsb(report(state(ned=(1.0, 1.0, -10.0))), later)
    assert [(h.id, h.source) for h in table.heard(later)] == [(s.id, "adsb")]
    c = table.counters()
    assert c["accepted_adsb"] == 2 and c["accepted_zenoh"] == 1 and c["superseded"] == 1


def test_implausible_adsb_reports_are_refused_and_counted():
    table = ReportTable(max_speed_m_s=30.0, jump_tolerance_m=1.0)
    s = state()
    assert table.offer_adsb(report(s), NOW)
    assert not table.offer_adsb(report(state(ned=(80.0, 2.0, -10.0))), NOW + 1_000_000)  # 78 m in 1 s
    assert not table.offer_adsb(report(state(vel=(40.0, 0.0, 0.0))), NOW + 2_000_000)    # faster than any
    assert table.offer_adsb(report(state(ned=(20.0, 2.0, -10.0))), NOW + 1_000_000)      # 18 m in 1 s: can be
    assert not table.offer_adsb(report(state(ned=(20.0, 2.0, -10.0))), NOW + 1_000_000)  # the same again
    assert table.rejected == {"jump": 1, "too-fast": 1, "duplicate": 1}


def test_many_small_steps_cannot_drag_a_track_faster_than_the_limit():
    table = ReportTable(max_speed_m_s=30.0, jump_tolerance_m=1.0)
    assert table.offer_adsb(report(state()), NOW)
    moved = 0
    for k in range(1, 201):  # 0.99 m every millisecond, claiming to hover: 990 m/s
        moved += bool(table.offer_adsb(report(state(ned=(2.0 + 0.99 * k, 2.0, -10.0), vel=(0, 0, 0))), NOW + 1000 * k))
    assert moved == 0 and table.rejected["jump"] == 200


def test_with_a_fleet_key_adsb_must_agree_with_the_signed_zenoh_report():
    table = ReportTable(fleet_key=KEY)
    s = state(vel=(-0.7, -0.7, 0.0))
    assert table.offer(wire.traffic_key("cmpc", s.id), s.encode(KEY), NOW)
    relay = table.offer_adsb(report(state(ned=(1.9, 1.9, -10.0))), NOW + 200_000)
    assert not relay and relay.reason == "superseded"
    spoof = state(ned=(6.0, 2.0, -10.0))  # 4 m off: an aircraft at 1 m/s cannot be there
    assert not table.offer_adsb(report(spoof), NOW + 300_000)
    assert table.rejected == {"disagrees-signed": 1} and [h.source for h in table.heard(NOW + 300_000)] == ["zenoh"]


def test_a_zenoh_aircraft_takes_the_place_of_made_up_adsb_addresses():
    table = ReportTable(max_tracks=4)
    for k in range(4):  # four ADS-B aircraft nobody broadcasts: the table is full of live ones
        fake = adsb.AdsbReport(0x100 + k, 47.4, 8.5, 500.0, 0.0, 0.0, 0.0, "FAKE", 14, 0, 1200)
        assert table.offer_adsb(fake, NOW)
    assert table.offer(wire.traffic_key("cmpc", "real"), state("real").encode(), NOW + 1000)
    assert "real" in [h.id for h in table.heard(NOW + 1000)] and len(table.heard(NOW + 1000)) == 4
    fake = adsb.AdsbReport(0x200, 47.4, 8.5, 500.0, 0.0, 0.0, 0.0, "FAKE", 14, 0, 1200)
    assert not table.offer_adsb(fake, NOW + 2000) and table.rejected == {"capacity": 1}  # ADS-B cannot


def test_a_reports_age_counts_from_when_it_was_last_heard():
    table = ReportTable(adsb_stale_us=3_000_000)
    old = dataclasses.replace(report(state()), tslc_s=2)
    assert table.offer_adsb(old, NOW)
    (h,) = table.heard(NOW)
    assert h.received_us == h.t_us == NOW - 2_000_000
    assert table.heard(NOW + 900_000) and not table.heard(NOW + 1_100_000)  # lost 3 s after it was heard
    assert not table.offer_adsb(dataclasses.replace(report(state("i9")), tslc_s=4), NOW)
    assert table.rejected == {"stale": 1}


def test_adsb_tracks_stay_live_longer():
    table = ReportTable(stale_us=1_500_000, adsb_stale_us=3_000_000)
    assert table.offer_adsb(report(state()), NOW)
    assert table.heard(NOW + 2_500_000) and not table.heard(NOW + 3_100_000)


def test_our_own_address_and_a_bridged_ones_address():
    table = ReportTable(own_id="ownship-0")
    assert not table.offer_adsb(report(state("ownship-0")), NOW) and table.ignored_own == 1
    assert adsb.icao_address(adsb.bridged_id(0xABCDEF)) == 0xABCDEF  # re-sent, it keeps its address


def test_a_vertical_speed_not_marked_valid_is_level_flight():
    msg = over_the_air(state(vel=(1.0, 0.0, -0.5)), flags=adsb.FLAGS_NEEDED)
    r = adsb.report_from_message(msg)
    assert r and r.climb_rate_m_s == 0.0 and r.velocity_ned_m_s() == pytest.approx((1.0, 0.0, 0.0), abs=0.01)


def test_remote_id_accuracy_categories_are_95_percent_bounds():
    from broadcast import remote_id

    assert remote_id.category(0.0, remote_id.HORIZONTAL) == 0           # unknown
    assert remote_id.category(0.4, remote_id.HORIZONTAL) == 12          # 2 sigma 0.8 m: < 1 m
    assert remote_id.category(0.5, remote_id.HORIZONTAL) == 11          # 1.0 m is not below 1 m: < 3 m
    assert remote_id.category(0.8, remote_id.VERTICAL) == 5             # 1.6 m: < 3 m
    assert remote_id.category(0.2, remote_id.SPEED) == 3                # 0.4 m/s: < 1 m/s
    assert remote_id.category(1e6, remote_id.HORIZONTAL) == 0           # beyond every category
