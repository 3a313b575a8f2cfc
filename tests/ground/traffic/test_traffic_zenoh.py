"""Intruder traffic over real Zenoh: `cmpc router` and `cmpc traffic` processes, a track table here;
what the stack's Zenoh configuration asks of the router."""

import math
import time

import numpy as np
import pytest

from broadcast import wire
from broadcast.bus import ZenohBus
from fc.broadcaster import OwnshipBroadcaster
from fc.frames import Origin, geodetic_to_ned
from fc.tracks import TrackTable
from tests.zenoh_procs import process, router, unique_ns, wait_for

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

ORIGIN = Origin.load()
A, F = 6378137.0, 1 / 298.257223563


def now_us() -> int:
    return int(time.time() * 1e6)


def listen(endpoint, ns, table=None, raw=None):
    bus = ZenohBus(ns, connect=[endpoint]).open()

    def on_sample(key, payload):
        if raw is not None:
            raw.append((time.monotonic(), key, payload))
        if table is not None:
            table.offer(key, payload, now_us())

    bus.subscribe(wire.traffic_selector(ns), on_sample)
    return bus


def test_a_held_intruder_arrives_where_it_is(tmp_path):
    ns = unique_ns()
    table = TrackTable(ORIGIN, own_id="own")
    raw = []
    with router() as (ep, _):
        bus = listen(ep, ns, table, raw)
        try:
            with process("traffic", "--id", "i1", "--behavior", "hold", "--at", "3,-4,-10", "--rate", "20",
                         "--zenoh-connect", ep, "--ns", ns, "--duration", "3") as proc:
                wait_for(lambda: table.snapshot(now_us()), 10, "a track")
                time.sleep(0.5)
                (track,) = table.snapshot(now_us())
                assert track.pos_ned_m == pytest.approx([3.0, -4.0, -10.0], abs=1e-3)
                proc.wait(10)
        finally:
            bus.close()
    assert proc.returncode == 0 and "sent" in proc.stderr_text
    # The wire carries WGS-84: check the raw report against the radii of curvature by hand.
    state = wire.decode_traffic(raw[-1][2], "i1")
    phi = math.radians(ORIGIN.lat_deg)
    e2 = F * (2 - F)
    meridian = A * (1 - e2) / (1 - e2 * math.sin(phi) ** 2) ** 1.5
    normal = A / math.sqrt(1 - e2 * math.sin(phi) ** 2)
    assert math.radians(state.lat_deg - ORIGIN.lat_deg) * meridian == pytest.approx(3.0, abs=0.01)
    assert math.radians(state.lon_deg - ORIGIN.lon_deg) * normal * math.cos(phi) == pytest.approx(-4.0, abs=0.01)
    assert state.alt_m - ORIGIN.alt_m == pytest.approx(10.0, abs=0.01)


def test_a_line_intruder_moves_along_its_line_then_goes_stale():
    ns = unique_ns()
    table = TrackTable(ORIGIN, stale_us=1_000_000)
    with router() as (ep, _):
        bus = listen(ep, ns, table)
        try:
            with process("traffic", "--id", "i1", "--behavior", "line", "--from", "2,2,-10", "--to", "0,0,-10",
                         "--speed", "1", "--rate", "20", "--zenoh-connect", ep, "--ns", ns, "--duration", "2.5"):
                wait_for(lambda: table.snapshot(now_us()), 10, "a track")
                time.sleep(1.0)
                (track,) = table.snapshot(now_us())
                assert track.pos_ned_m[0] == pytest.approx(track.pos_ned_m[1], abs=1e-3)  # on the diagonal
                assert 0.0 < track.pos_ned_m[0] < 2.0 and track.pos_ned_m[2] == pytest.approx(-10.0, abs=1e-3)
                assert track.vel_ned_m_s == pytest.approx([-1 / math.sqrt(2), -1 / math.sqrt(2), 0.0], abs=0.02)
                wait_for(lambda: table.lost(now_us()) == ["i1"], 10, "the track to go stale")
            assert table.snapshot(now_us()) == []
        finally:
            bus.close()


def test_pursuit_turns_toward_a_moving_target():
    ns = unique_ns()
    table = TrackTable(ORIGIN, own_id="own")
    with router() as (ep, _):
        bus = listen(ep, ns, table)
        try:
            own = OwnshipBroadcaster(bus, "own", ORIGIN, 0.3, rate_hz=20)
            with process("traffic", "--id", "chaser", "--behavior", "pursuit", "--target", "own", "--from",
                         "0,0,-10", "--max-speed", "1.5", "--rate", "20", "--zenoh-connect", ep, "--ns", ns,
                         "--duration", "8"):
                t0 = time.monotonic()
                headings = []
                while time.monotonic() - t0 < 7.0:
                    t = time.monotonic() - t0
                    target = np.array([0.0, 6.0 + 0.5 * t, -10.0]) if t < 3.5 else np.array([8.0, 8.0, -10.0])
                    own.maybe_publish(now_us(), target, [0.0, 0.5, 0.0])
                    tracks = table.snapshot(now_us())
                    if tracks and np.linalg.norm(tracks[0].vel_ned_m_s) > 1.0:
                        offset = target - tracks[0].pos_ned_m
                        v = tracks[0].vel_ned_m_s
                        headings.append((t, float(v @ offset / np.linalg.norm(v) / np.linalg.norm(offset))))
                    time.sleep(0.02)
        finally:
            bus.close()
    east_phase = [c for t, c in headings if 2.0 < t < 3.4]
    north_phase = [c for t, c in headings if 5.5 < t < 7.0]
    assert east_phase and min(east_phase) > 0.95  # flying at the target...
    assert north_phase and min(north_phase) > 0.9  # ...and after it jumped, turned toward it again


def test_with_a_fleet_key_unsigned_reports_are_refused(tmp_path):
    ns = unique_ns()
    key_file = tmp_path / "fleet.key"
    key_file.write_text("correct horse battery staple")
    key = wire.read_fleet_key(key_file)
    table = TrackTable(ORIGIN, fleet_key=key)
    with router() as (ep, _):
        bus = listen(ep, ns, table)
        try:
            common = ["--behavior", "hold", "--at", "1,1,-10", "--rate", "20", "--zenoh-connect", ep, "--ns", ns,
                      "--duration", "3"]
            with process("traffic", "--id", "friend", "--fleet-key", str(key_file), *common), \
                    process("traffic", "--id", "spoofer", *common):
                wait_for(lambda: table.counters().get("rejected_unsigned", 0) >= 10
                         and [t.id for t in table.snapshot(now_us())] == ["friend"], 15, "friend in, spoofer out")
        finally:
            bus.close()


def test_twenty_intruders_at_50_hz_lose_nothing(tmp_path):
    ns = unique_ns()
    scenario = tmp_path / "twenty.toml"
    scenario.write_text("".join(f'[[intruders]]\nid = "i{j:02d}"\nbehavior = "hold"\nat = [{j}, 0, -10]\n'
                                f"rate_hz = 50\n" for j in range(20)))
    raw = []
    with router() as (ep, _):
        bus = listen(ep, ns, raw=raw)
        try:
            time.sleep(0.5)
            with process("traffic", "--scenario", str(scenario), "--zenoh-connect", ep, "--ns", ns,
                         "--duration", "10", timeout_s=20) as proc:
                proc.wait(30)
            time.sleep(0.5)
        finally:
            bus.close()
    assert proc.returncode == 0, proc.stderr_text
    seqs: dict[str, list[int]] = {}
    for _, key, payload in raw:
        s = wire.decode_traffic(payload, wire.id_from_key(key))
        seqs.setdefault(s.id, []).append(s.seq)
    assert sorted(seqs) == [f"i{j:02d}" for j in range(20)]
    for aircraft_id, got in seqs.items():
        # Nothing is lost once the link is up; before the new peer has learned of our subscription
        # its very first report or two can go unheard, as any broadcast would.
        assert got[0] <= 2, f"{aircraft_id}: first report heard was seq {got[0]}"
        assert got == list(range(got[0], 500)), f"{aircraft_id}: missing {sorted(set(range(got[0], 500)) - set(got))}"


def test_with_a_start_time_the_intruder_waits_at_its_start_reported_from_half_a_second_before():
    """`--start-at T`: silent until T - 0.5 s, then reported at rest where it starts; it flies from T
    (so that a controller's tick at T knows it, however the first report races that tick)."""
    from ground.traffic.sim import LEAD_IN_S

    ns = unique_ns()
    raw = []
    with router() as (ep, _):
        bus = listen(ep, ns, raw=raw)
        try:
            start = time.time() + 4.0
            with process("traffic", "--id", "i1", "--behavior", "line", "--from", "0,0,-10", "--to", "5,0,-10",
                         "--speed", "1", "--rate", "20", "--zenoh-connect", ep, "--ns", ns, "--start-at",
                         f"{start:.6f}", "--duration", "1") as proc:
                proc.wait(20)
        finally:
            bus.close()
    assert proc.returncode == 0, proc.stderr_text
    states = [wire.decode_traffic(payload, wire.id_from_key(key)) for _, key, payload in raw]
    t_s = np.array([s.t_us * 1e-6 - start for s in states])
    north = np.array([geodetic_to_ned(s.lat_deg, s.lon_deg, s.alt_m, ORIGIN)[0] for s in states])
    speed = np.array([np.linalg.norm(s.vel_ned_m_s) for s in states])
    assert -LEAD_IN_S - 0.01 <= t_s[0] < -LEAD_IN_S + 0.15, t_s[0]  # heard from the lead-in's start
    before = t_s < -0.005
    assert before.sum() >= 7
    assert np.all(np.abs(north[before]) < 0.01) and np.all(speed[before] == 0.0)
    # at its rate (20 Hz) by the mean: on the 50 Hz kinematics step the gaps alternate 0.04 / 0.06 s
    assert np.mean(np.diff(t_s[before])) == pytest.approx(0.05, abs=0.005), t_s
    assert speed[-1] > 0.9 and north[-1] > 0.5  # and it flew from T on


def test_router_and_traffic_stop_cleanly_on_sigint():
    import signal

    ns = unique_ns()
    raw = []
    with router() as (ep, rproc):
        bus = listen(ep, ns, raw=raw)
        with process("traffic", "--id", "i1", "--behavior", "hold", "--at", "0,0,-10", "--zenoh-connect", ep,
                     "--ns", ns) as tproc:
            try:
                wait_for(lambda: raw, 20, "a report (the traffic is up)")  # a slow start is not the test
            finally:
                bus.close()
            for p in (tproc, rproc):
                p.send_signal(signal.SIGINT)
                p.wait(5)  # within 5 s, or TimeoutExpired
                assert p.returncode == 0
    assert "Traceback" not in tproc.stderr_text + rproc.stderr_text


def test_bad_options_are_clear_errors():
    with process("traffic", "--id", "x", "--behavior", "line", "--from", "1,2,3", "--to", "0,0,0") as p:
        p.wait(20)
    assert p.returncode == 2 and "--speed: required by behavior 'line'" in p.stderr_text
    with process("traffic", "--id", "x", "--behavior", "hold", "--at", "0,0,0", "--zenoh-connect", "nowhere") as p:
        p.wait(20)
    assert p.returncode == 2 and "endpoint" in p.stderr_text and "Traceback" not in p.stderr_text
    with process("traffic", "--id", "x", "--behavior", "hold", "--at", "0,0,0", "--start-at", "12") as p:
        p.wait(20)
    assert p.returncode == 2 and "--start-at must be a UNIX time within an hour of now" in p.stderr_text
    import socket

    with socket.socket() as holder:  # the port is taken: the router must say so and exit
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        with process("router", "--listen", f"tcp/127.0.0.1:{holder.getsockname()[1]}") as p:
            p.wait(20)
    assert p.returncode == 1 and "Traceback" not in p.stderr_text and "router" in p.stderr_text


def test_a_router_signalled_as_soon_as_it_listens_stops_cleanly():
    """Peers can use the router's port while its session is still opening: a signal then must stop
    it as cleanly as later (exit 0, not an interrupted start)."""
    import signal

    for _ in range(3):
        with router() as (_, rproc):  # returns the moment the port accepts a connection
            rproc.send_signal(signal.SIGINT)
            rproc.wait(5)
            assert rproc.returncode == 0, rproc.stderr.read() if rproc.stderr else ""


def test_the_mavlink_bridge_round_trips_a_recorded_adsb_stream_into_zenoh(tmp_path):
    """A recorded ADSB_VEHICLE stream (a tlog) played into `cmpc traffic --bridge-mavlink` arrives on
    Zenoh as traffic states of `icao-XXXXXX`; a teleport and a pressure altitude are refused."""
    import socket

    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mavlink

    from broadcast import adsb
    from fc.frames import ned_to_geodetic
    from ground.ports import free_udp_ports

    def fields(ned, t):
        lat, lon, alt = ned_to_geodetic(ned, ORIGIN)
        return adsb.message_fields(wire.TrafficState("real-1", t, lat, lon, alt, (1.0, 0.5, -0.2), 0.3))

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    track = [(5.0 + 0.2 * k, 1.0 + 0.1 * k, -20.0 - 0.04 * k) for k in range(10)]
    frames = [mavlink.MAVLink_adsb_vehicle_message(**fields(p, 0)).pack(mav) for p in track]
    frames.insert(5, mavlink.MAVLink_adsb_vehicle_message(**fields((900.0, 0.0, -20.0), 0)).pack(mav))
    frames.insert(7, mavlink.MAVLink_adsb_vehicle_message(**(fields(track[6], 0) | {"altitude_type": 0})).pack(mav))
    tlog = tmp_path / "adsb.tlog"
    with tlog.open("wb") as f:
        for k, buf in enumerate(frames):
            f.write(int((1_700_000_000 + 0.2 * k) * 1e6).to_bytes(8, "big") + buf)
    recorded = mavutil.mavlink_connection(str(tlog))
    played = []
    while (m := recorded.recv_match(type="ADSB_VEHICLE")) is not None:
        played.append(m.get_msgbuf())
    assert len(played) == 12

    ns, (port,) = unique_ns(), free_udp_ports(1)
    name = adsb.bridged_id(adsb.icao_address("real-1"))
    got = []
    with router() as (ep, _):
        bus = listen(ep, ns, raw=got)
        try:
            with process("traffic", "--bridge-mavlink", f"udpin:127.0.0.1:{port}", "--zenoh-connect", ep,
                         "--ns", ns, "--duration", "15") as proc:
                time.sleep(2.0)  # the bridge is listening and connected
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    for buf in played:
                        s.sendto(bytes(buf), ("127.0.0.1", port))
                        time.sleep(0.2)
                wait_for(lambda: len(got) >= 10, 5, "ten bridged reports")
        finally:
            bus.close()
    states = [wire.decode_traffic(p, name) for _, key, p in got]
    assert all(states) and [s.seq for s in states] == list(range(10))
    for s, p in zip(states, track, strict=True):
        assert geodetic_to_ned(s.lat_deg, s.lon_deg, s.alt_m, ORIGIN) == pytest.approx(p, abs=0.012)
        assert s.vel_ned_m_s == pytest.approx((1.0, 0.5, -0.2), abs=0.006) and s.radius_m == 0.3
    assert "published 10, refused 2" in proc.stderr_text and "jump 1" in proc.stderr_text
    assert "pressure-altitude 1" in proc.stderr_text


def _rss_shmem_kib(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("RssShmem:"):
            return int(line.split()[1])
    raise AssertionError("no RssShmem in /proc/<pid>/status")


def test_a_plan_sized_message_passes_the_router_without_shared_memory(tmp_path):
    """Zenoh puts a message over 3 KB into a shared-memory pool of the sender's, which the router and
    every receiver map and keep mapped after the sender is gone (they grow with each restart of a
    publisher). The stack's sessions turn it off, even for a configuration file that turns it on."""
    ns = unique_ns()
    config = tmp_path / "zenoh.json5"
    config.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } }, '
                      'transport: { shared_memory: { enabled: true } } }')
    got = []
    with router("--zenoh-config", str(config)) as (ep, proc):
        listener = ZenohBus(ns, connect=[ep], config_path=config).open()
        try:
            listener.subscribe(wire.plan_selector(ns), lambda key, payload: got.append(len(payload)))
            sender = ZenohBus(ns, connect=[ep], config_path=config).open()
            try:
                payload = bytes(range(256)) * 20  # 5 KB: a plan with its contingencies
                for _ in range(20):
                    sender.put(wire.plan_key(ns, "fc-1"), payload)
                    time.sleep(0.05)
                wait_for(lambda: len(got) >= 10, 10, "the messages through the router")
            finally:
                sender.close()
        finally:
            listener.close()
        assert set(got) == {len(payload)}
        assert _rss_shmem_kib(proc.pid) == 0
