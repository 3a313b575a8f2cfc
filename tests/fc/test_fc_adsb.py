"""`cmpc fc --traffic-source mavlink`: traffic only through the vehicle's ADS-B receiver, over real
processes (router, `cmpc sitl --adsb`, traffic, fc, MAVSDK's Transponder plugin)."""

import json
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from broadcast import adsb
from fc.frames import Origin, ned_to_geodetic
from tests.fc.test_fc_e2e import fc_process, stop, ticks
from tests.gcs import GroundStation
from tests.sitl_process import sitl_process
from tests.zenoh_procs import process, router, unique_ns, wait_for

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

ORIGIN = Origin.load()


def adsb_vehicle(aircraft_id, ned, t_us):
    """A packed ADSB_VEHICLE of ``aircraft_id`` at ``ned``, sent as the vehicle (system 1) would."""
    from broadcast.wire import TrafficState

    lat, lon, alt = ned_to_geodetic(ned, ORIGIN)
    fields = adsb.message_fields(TrafficState(aircraft_id, t_us, lat, lon, alt, (0.0, 0.0, 0.0), 0.3))
    return mavlink.MAVLink_adsb_vehicle_message(**fields).pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=1))


def test_a_teleporting_spoof_is_refused_and_counted(tmp_path):
    ns, log = unique_ns(), tmp_path / "fc.jsonl"
    with router() as (ep, _), sitl_process("--adsb", "--adsb-rate", "10", "--zenoh-connect", ep, "--ns", ns,
                                           "--id", "ownship-0") as v, GroundStation(v.gcs) as gcs, \
            process("traffic", "--id", "intruder-1", "--behavior", "hold", "--at", "6,6,-10", "--rate", "10",
                    "--zenoh-connect", ep, "--ns", ns, "--duration", "30"):
        fc = fc_process(v, ep, ns, log, "--traffic-source", "mavlink", "--id", "ownship-0", goal="0,0,-10")
        try:
            gcs.wait_mode(6, 0, timeout_s=30)
            wait_for(lambda: any(t["intruders"] for t in ticks(log)), 15, "a track from ADS-B")
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as spoofer:
                for _ in range(5):  # the same aircraft, 300 m away, 0.1 s later
                    spoofer.sendto(adsb_vehicle("intruder-1", (300.0, 6.0, -10.0), 0), ("127.0.0.1", v.offboard))
                    time.sleep(0.1)
            time.sleep(1.0)
        finally:
            out, err = stop(fc)
    assert fc.returncode == 0, err[-2000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["traffic_rejected"].get("rejected_jump", 0) >= 4, summary
    assert summary["traffic_by_source"]["adsb"] > 10 and "zenoh" not in summary["traffic_by_source"]
    seen = [i for t in ticks(log) for i in t["intruders"]]
    assert seen and all(abs(i["pos_ned_m"][0] - 6.0) < 1.0 for i in seen)  # the spoof never reached a plan
    assert {i["id"] for i in seen} == {adsb.bridged_id(adsb.icao_address("intruder-1"))}

