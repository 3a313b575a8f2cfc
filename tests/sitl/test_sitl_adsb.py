"""`cmpc sitl --adsb`: traffic heard on Zenoh reaches both MAVLink links as ADSB_VEHICLE, in the
message's own units, and MAVSDK's Transponder plugin reads it; over real processes."""

import math
import time

import pytest
from mavsdk.asyncio.plugins.transponder import TransponderAsync

from broadcast import adsb, wire
from broadcast.bus import ZenohBus
from fc.frames import Origin, geodetic_to_ned
from tests.gcs import GroundStation
from tests.sitl.test_sitl_mavsdk import connect, first, run
from tests.sitl_process import sitl_process
from tests.zenoh_procs import process, router, unique_ns

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

ORIGIN = Origin.load()


def adsb_args(ep, ns, *extra):
    return ("--adsb", "--adsb-rate", "10", "--zenoh-connect", ep, "--ns", ns, *extra)


def test_an_intruder_on_zenoh_reaches_the_gcs_as_adsb_vehicle_in_its_units():
    ns = unique_ns()
    with router() as (ep, _), sitl_process(*adsb_args(ep, ns)) as v, GroundStation(v.gcs) as gcs, \
            process("traffic", "--id", "intruder-1", "--behavior", "line", "--from", "20,0,-12", "--to", "20,30,-12",
                    "--speed", "3", "--rate", "20", "--zenoh-connect", ep, "--ns", ns, "--duration", "8"), \
            process("traffic", "--id", "ownship-0", "--behavior", "hold", "--at", "0,0,-10", "--rate", "20",
                    "--zenoh-connect", ep, "--ns", ns, "--duration", "8"):
        gcs.wait_heartbeat()
        first_msg = gcs.wait_type("ADSB_VEHICLE", 15.0)
        time.sleep(2.0)
        msgs = [m for m in gcs.received if m.get_type() == "ADSB_VEHICLE"]
    assert {m.ICAO_address for m in msgs} == {adsb.icao_address("intruder-1")}  # not our own id
    m = msgs[-1]
    assert m.callsign == "INTRUDER" and m.altitude_type == 1 and m.emitter_type == 14 and m.tslc == 0
    assert m.flags & adsb.FLAGS_NEEDED == adsb.FLAGS_NEEDED and m.flags & adsb.FLAG_SIMULATED
    pos = geodetic_to_ned(m.lat * 1e-7, m.lon * 1e-7, m.altitude * 1e-3, ORIGIN)
    assert pos[0] == pytest.approx(20.0, abs=0.02) and pos[2] == pytest.approx(-12.0, abs=0.002)
    assert 0.0 < pos[1] < 30.0
    assert m.heading == 9000 and m.hor_velocity == 300 and m.ver_velocity == 0  # east at 3 m/s, cdeg and cm/s
    rate = (len(msgs) - 1) / (msgs[-1].received_at - first_msg.received_at)
    assert 7.0 <= rate <= 11.0  # per aircraft, at most 10 Hz


def test_the_message_matches_the_zenoh_report_it_relays_within_its_resolution():
    """The last report on Zenoh and the last ADSB_VEHICLE of a held aircraft are the same point."""
    ns = unique_ns()
    reports = []
    with router() as (ep, _), sitl_process(*adsb_args(ep, ns)) as v, GroundStation(v.gcs) as gcs:
        bus = ZenohBus(ns, connect=[ep]).open()
        bus.subscribe(wire.traffic_selector(ns), lambda k, p: reports.append(wire.decode_traffic(p)))
        try:
            with process("traffic", "--id", "i7", "--behavior", "hold", "--at", "-7.25,3.5,-11.125", "--rate", "10",
                         "--zenoh-connect", ep, "--ns", ns, "--duration", "4"):
                m = gcs.wait_type("ADSB_VEHICLE", 15.0)
        finally:
            bus.close()
    s = reports[-1]
    assert (m.lat, m.lon, m.altitude) == (round(s.lat_deg * 1e7), round(s.lon_deg * 1e7), round(s.alt_m * 1e3))
    assert m.hor_velocity == 0 and m.ver_velocity == 0 and m.callsign == "I7      "  # space-padded to 8


def test_mavsdk_transponder_receives_it_and_the_rate_can_be_set():
    ns = unique_ns()

    async def read(url):
        mavsdk, system = await connect(url)
        try:
            transponder = TransponderAsync(system)
            await transponder.set_rate_transponder(5.0)
            return await first(transponder.subscribe_transponder(), timeout_s=15.0)
        finally:
            mavsdk.destroy()

    with router() as (ep, _), sitl_process(*adsb_args(ep, ns)) as v, \
            process("traffic", "--id", "intruder-2", "--behavior", "hold", "--at", "5,5,-10", "--rate", "10",
                    "--zenoh-connect", ep, "--ns", ns, "--duration", "20"):
        a = run(read(v.mavsdk_url), 30.0)
    assert a.icao_address == adsb.icao_address("intruder-2") and a.callsign.strip() == "INTRUDER"
    pos = geodetic_to_ned(a.latitude_deg, a.longitude_deg, a.absolute_altitude_m, ORIGIN)
    assert pos == pytest.approx([5.0, 5.0, -10.0], abs=0.02)


def test_out_of_range_and_dropped_aircraft_are_not_sent_and_are_counted():
    ns = unique_ns()
    with router() as (ep, _), sitl_process(*adsb_args(ep, ns, "--adsb-range", "50", "--adsb-drop", "0.5",
                                                      "--adsb-seed", "3")) as v, GroundStation(v.gcs) as gcs, \
            process("traffic", "--id", "far", "--behavior", "hold", "--at", "100,0,-10", "--rate", "10",
                    "--zenoh-connect", ep, "--ns", ns, "--duration", "6"), \
            process("traffic", "--id", "near", "--behavior", "hold", "--at", "10,0,-10", "--rate", "10",
                    "--zenoh-connect", ep, "--ns", ns, "--duration", "6"):
        gcs.wait_type("ADSB_VEHICLE", 15.0)
        time.sleep(3.0)
        sent = [m for m in gcs.received if m.get_type() == "ADSB_VEHICLE"]
    assert {m.ICAO_address for m in sent} == {adsb.icao_address("near")}
    assert "adsb.out_of_range" in v.stderr and "adsb.dropped" in v.stderr


def test_bad_adsb_options_are_refused_with_their_name():
    with process("sitl", "--adsb", "--adsb-rate", "20") as proc:
        proc.wait(10)
    assert proc.returncode == 2 and "--adsb-rate must be within [1, 10] Hz" in proc.stderr_text


def test_remote_id_carries_the_aircraft_in_its_own_units():
    ns = unique_ns()
    with router() as (ep, _), sitl_process(*adsb_args(ep, ns, "--remote-id")) as v, GroundStation(v.gcs) as gcs, \
            process("traffic", "--id", "intruder-3", "--behavior", "line", "--from", "0,10,-15", "--to", "-40,10,-14",
                    "--speed", "2", "--rate", "10", "--zenoh-connect", ep, "--ns", ns, "--duration", "6"):
        basic = gcs.wait_type("OPEN_DRONE_ID_BASIC_ID", 15.0)
        # the intruder accelerates to its 2 m/s over its first second: a report from then on
        loc = gcs.wait_type("OPEN_DRONE_ID_LOCATION", 8.0, lambda m: m.speed_horizontal >= 199,
                            since=basic.received_at)
    assert bytes(basic.uas_id).rstrip(b"\0") == b"intruder-3" and basic.id_type == 1 and basic.ua_type == 2
    assert list(basic.id_or_mac) == list(loc.id_or_mac) and any(loc.id_or_mac[:6]) and not any(loc.id_or_mac[6:])
    pos = geodetic_to_ned(loc.latitude * 1e-7, loc.longitude * 1e-7, loc.altitude_geodetic, ORIGIN)
    assert pos[1] == pytest.approx(10.0, abs=0.02) and -15.0 <= pos[2] <= -14.0
    assert loc.direction == 18000 and loc.status == 2  # flying south, airborne
    assert loc.speed_horizontal == pytest.approx(200, abs=1)
    assert loc.speed_vertical == pytest.approx(-5, abs=1)  # cm/s, positive up: it descends (D grows)
    assert loc.altitude_barometric == -1000 and loc.height == -1000  # unknown
    assert abs((time.time() % 3600) - loc.timestamp) < 2.0 or abs((time.time() % 3600) - loc.timestamp) > 3598


def _int_param(value: int) -> float:
    """PX4's byte-wise encoding of an integer parameter in PARAM_SET's float."""
    import struct

    return struct.unpack("<f", struct.pack("<i", value))[0]


def test_px4_traffic_avoidance_set_over_mavlink_lands_the_vehicle_on_its_goto():
    """As on PX4: NAV_TRAFF_* set by a GCS, a go-to (MAV_CMD_DO_REPOSITION), an intruder heard on the
    vehicle's ADS-B receiver crossing its track: the vehicle warns and lands."""
    from pymavlink.dialects.v20 import common as M  # noqa: N812 - pymavlink's module, named as MAVLink's docs do

    from fc.frames import ned_to_geodetic

    ns = unique_ns()
    with router() as (ep, _), sitl_process(*adsb_args(ep, ns)) as v, GroundStation(v.gcs) as gcs:
        gcs.wait_heartbeat()
        for name, value in (("NAV_TRAFF_A_HOR", 10.0), ("NAV_TRAFF_A_VER", 10.0)):
            assert gcs.param_set(name, value).param_value == pytest.approx(value)
        for name, value in (("NAV_TRAFF_COLL_T", 6), ("NAV_TRAFF_AVOID", 3)):
            assert gcs.param_set(name, _int_param(value), M.MAV_PARAM_TYPE_INT32).get_type() == "PARAM_VALUE"
        lat, lon, alt = ned_to_geodetic([8.0, 0.0, -10.0], ORIGIN)
        assert gcs.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, lon, alt) == M.MAV_RESULT_ACCEPTED
        moving = gcs.wait_type("LOCAL_POSITION_NED", 10.0, lambda m: m.vx > 0.5)
        assert moving.x > 0.0
        with process("traffic", "--id", "crossing", "--behavior", "line", "--from", "6,-12,-10", "--to", "6,12,-10",
                     "--speed", "3", "--rate", "10", "--zenoh-connect", ep, "--ns", ns, "--duration", "10"):
            gcs.wait_mode(4, 6, timeout_s=15.0)  # AUTO.LAND
        texts = gcs.statustexts
        assert any("Traffic alert" in t and "landing" in t for t in texts), texts
