"""The track table's rules, without a network: what it keeps, what it refuses and why."""

import threading

import pytest

from broadcast import wire
from fc.frames import Origin, ned_to_geodetic
from fc.tracks import TrackTable

ORIGIN = Origin(47.397742, 8.545594, 488.0)
NOW = 1_700_000_000_000_000
KEY = b"fleet-key-for-tests-only"


def report(aircraft_id="i1", t_us=NOW, ned=(2.0, 2.0, -10.0), seq=None, key=None):
    lat, lon, alt = ned_to_geodetic(ned, ORIGIN)
    s = wire.TrafficState(aircraft_id, t_us, lat, lon, alt, (-0.7, -0.7, 0.0), 0.3, 0.1, 0.1, 0.1, seq)
    return wire.traffic_key("cmpc", aircraft_id), s.encode(key)


def test_a_report_becomes_a_local_ned_track():
    table = TrackTable(ORIGIN, own_id="own")
    assert table.offer(*report(), now_us=NOW)
    (track,) = table.snapshot(NOW)
    assert track.pos_ned_m == pytest.approx([2.0, 2.0, -10.0], abs=1e-6)
    assert track.vel_ned_m_s == pytest.approx([-0.7, -0.7, 0.0]) and track.radius_m == 0.3


def test_refusals_are_counted_by_reason():
    table = TrackTable(ORIGIN, own_id="own", max_tracks=2)
    assert table.offer(*report(t_us=NOW), NOW)
    assert not table.offer(*report(t_us=NOW), NOW)                       # duplicate
    assert not table.offer(*report(t_us=NOW - 1), NOW)                   # out of order
    assert not table.offer(*report("own"), NOW)                          # our own broadcast
    assert not table.offer(*report(t_us=NOW + 2_000_000), NOW)           # from the future
    assert not table.offer("cmpc/traffic/i1/state", b"garbage", NOW)    # undecodable
    key, payload = report("i2")
    assert not table.offer("cmpc/traffic/i3/state", payload, NOW)        # id differs from the key
    assert not table.offer("cmpc/nope", payload, NOW)                    # not a traffic key
    assert table.offer(*report("i2"), NOW)
    assert not table.offer(*report("i4"), NOW)                           # full of live tracks
    c = table.counters()
    assert c.pop("accepted") == 2 and c.pop("accepted_zenoh") == 2 and table.ignored_own == 1
    assert c == {
        "rejected_duplicate": 1, "rejected_out-of-order": 1, "rejected_future": 1,
        "rejected_not-json": 1, "rejected_id-mismatch": 1, "rejected_bad-key": 1, "rejected_capacity": 1}


def test_stale_tracks_leave_the_snapshot_and_make_room():
    table = TrackTable(ORIGIN, max_tracks=1, stale_us=1_000_000, forget_us=5_000_000)
    table.offer(*report(), NOW)
    assert [t.id for t in table.snapshot(NOW + 900_000)] == ["i1"]
    assert table.snapshot(NOW + 1_100_000) == [] and table.lost(NOW + 1_100_000) == ["i1"]
    assert table.offer(*report("i2", t_us=NOW + 1_100_000), NOW + 1_100_000)  # the lost one gave way
    assert [t.id for t in table.snapshot(NOW + 1_200_000)] == ["i2"]


def test_with_a_fleet_key_only_signed_reports_count():
    table = TrackTable(ORIGIN, fleet_key=KEY)
    assert not table.offer(*report(), NOW)
    assert not table.offer(*report(t_us=NOW + 1, key=b"wrong-key-wrong-key"), NOW)
    assert table.offer(*report(t_us=NOW + 2, key=KEY), NOW)
    assert table.counters() == {"accepted": 1, "accepted_zenoh": 1, "rejected_unsigned": 1, "rejected_bad-signature": 1}


def test_offers_from_many_threads_at_once():
    table = TrackTable(ORIGIN, max_tracks=64)

    def send(j):
        for k in range(200):
            table.offer(*report(f"i{j}", t_us=NOW + k), NOW + 1000)

    threads = [threading.Thread(target=send, args=(j,)) for j in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert table.accepted == 8 * 200 and len(table.snapshot(NOW + 1000)) == 8
