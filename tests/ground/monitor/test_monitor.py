"""`cmpc monitor`: airspace geometry, the GCS link over real UDP, Zenoh input, recording, --once.
(The dashboard in a real browser: tests/ground/monitor/test_dashboard.py.)"""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from broadcast import wire
from broadcast.bus import ZenohBus
from fc.frames import Origin, ned_to_geodetic
from ground.monitor.airspace import MonitorConfig, MonitorConfigError, encounter, load_monitor_config, px4_mode_name
from ground.monitor.app import Monitor, open_recording, status_table
from ground.monitor.gcs_link import GcsLink, parse_url
from ground.monitor.recording import TlogWriter
from ground.ports import free_tcp_port, free_udp_ports
from tests.sitl_process import sitl_process
from tests.zenoh_procs import CMPC, process, router, unique_ns, wait_for

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

CFG = MonitorConfig()


# --- pure -----------------------------------------------------------------------------------------

def test_encounter_head_on_and_diverging():
    # 10 m apart, closing at 2 m/s along north: CPA 0 m in 5 s
    enc = encounter([0, 0, 0], [1, 0, 0], [10, 0, 0], [-1, 0, 0], CFG)
    assert enc.distance_m == pytest.approx(10.0) and enc.closing_m_s == pytest.approx(2.0)
    assert enc.cpa_t_s == pytest.approx(5.0) and enc.cpa_m == pytest.approx(0.0, abs=1e-9)
    assert enc.level == "warning"  # the closest approach (0 m) comes within the 5 s look-ahead
    # passing 3 m to the side: CPA 3 m -> clear; 1.5 m -> caution
    assert encounter([0, 0, 0], [0, 0, 0], [10, 3, 0], [-2, 0, 0], CFG).level == "clear"
    enc = encounter([0, 0, 0], [0, 0, 0], [4, 1.5, 0], [-2, 0, 0], CFG)
    assert enc.cpa_t_s == pytest.approx(2.0) and enc.cpa_m == pytest.approx(1.5) and enc.level == "caution"
    # diverging: the closest approach is now
    enc = encounter([0, 0, 0], [0, 0, 0], [3, 0, 0], [1, 0, 0], CFG)
    assert enc.cpa_t_s == 0.0 and enc.cpa_m == pytest.approx(3.0) and enc.closing_m_s == pytest.approx(-1.0)
    # a head-on beyond the look-ahead is judged where it will be at the look-ahead (18 m away)
    assert encounter([0, 0, 0], [0, 0, 0], [20, 0, 0], [-0.4, 0, 0], CFG).level == "clear"


def test_px4_mode_names():
    assert px4_mode_name((4 << 16) | (3 << 24)) == "Hold"
    assert px4_mode_name((4 << 16) | (6 << 24)) == "Land"
    assert px4_mode_name(6 << 16) == "Offboard"
    assert px4_mode_name(3 << 16) == "Position"
    assert px4_mode_name(9 << 16) == "Mode 9.0"


@pytest.mark.parametrize("edit, words", [
    (lambda s: s.replace("caution_m = 2.0", "caution_m = 2.0\nbogus = 1"), "[alerts] bogus: unknown key"),
    (lambda s: s.replace("warning_m = 1.0", "warning_m = 3.0"), "must not exceed"),
    (lambda s: s.replace("push_hz = 20.0", 'push_hz = "fast"'), "[display] push_hz: expected a number"),
    (lambda s: s.replace("push_hz = 20.0", "push_hz = 2.0"), "push_hz: must be within [10.0, 60.0], got 2.0"),
    (lambda s: s.replace("statustext_keep = 50", "statustext_keep = 5.5"), "statustext_keep: expected an integer"),
    (lambda s: s.replace("[display]", "[displya]"), "displya: unknown section"),
    (lambda s: s + "\n[[", "not valid TOML"),
])
def test_monitor_config_rejects_bad_files(tmp_path, edit, words):
    from ground.monitor.airspace import DEFAULT_MONITOR_CONFIG

    path = tmp_path / "monitor.toml"
    path.write_text(edit(DEFAULT_MONITOR_CONFIG.read_text()))
    with pytest.raises(MonitorConfigError) as e:
        load_monitor_config(path)
    assert words in str(e.value) and str(path) in str(e.value)
    assert load_monitor_config() == MonitorConfig()  # the shipped file is the documented defaults


def test_parse_url():
    assert parse_url("udpin:0.0.0.0:14550") == ("0.0.0.0", 14550)
    assert parse_url("udpin://127.0.0.1:14551") == ("127.0.0.1", 14551)
    for bad in ("udpout:127.0.0.1:14550", "udpin:127.0.0.1", "tcp:1.2.3.4:5", "udpin:127.0.0.1:99999", ""):
        with pytest.raises(ValueError, match="udpin:HOST:PORT"):
            parse_url(bad)


# --- the GCS link over real UDP -------------------------------------------------------------------

class FakeVehicle:
    """A MAVLink sender on its own loopback port, as a PX4 vehicle's GCS link."""

    def __init__(self, system_id: int, link_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.dest = ("127.0.0.1", link_port)
        outer = self

        class Out:
            def write(self, buf):
                outer.sock.sendto(buf, outer.dest)

        self.mav = mavlink.MAVLink(Out(), srcSystem=system_id, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True

    def heartbeat(self, custom_mode=(4 << 16) | (3 << 24), armed=True, status=mavlink.MAV_STATE_ACTIVE):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, custom_mode, status)

    def receive(self, timeout_s: float = 2.0) -> list:
        out, deadline = [], time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                if out:
                    break
                continue
            out += [m for m in self.parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        return out

    def close(self):
        self.sock.close()


@pytest.fixture
def link(tmp_path):
    (port,) = free_udp_ports(1)
    tlog = TlogWriter(tmp_path / "flight.tlog")
    gl = GcsLink(f"udpin:127.0.0.1:{port}", tlog).start()
    yield gl
    gl.stop()
    tlog.close()


def test_link_tells_vehicles_apart_counts_garbage_and_sends_gcs_heartbeats(link, tmp_path):
    a, b = FakeVehicle(1, link.port), FakeVehicle(2, link.port)
    try:
        a.heartbeat()
        b.heartbeat(custom_mode=6 << 16, armed=False)
        a.mav.local_position_ned_send(1000, 1.0, 2.0, -3.0, 0.3, 0.4, 0.0)
        b.mav.local_position_ned_send(1000, -1.0, 0.0, -5.0, 0.0, 0.0, 0.0)
        a.mav.statustext_send(mavlink.MAV_SEVERITY_WARNING, b"Failsafe enabled: no offboard")
        a.mav.sys_status_send(0, 0, 0, 0, 15800, 0, 73, 0, 0, 0, 0, 0, 0)
        a.sock.sendto(b"\xfd\x09garbage-that-is-no-frame" * 3, a.dest)      # malformed
        frame = bytearray(a.mav.heartbeat_encode(2, 12, 0, 0, 0).pack(a.mav))
        frame[-1] ^= 0xFF                                                    # bad checksum
        a.sock.sendto(bytes(frame), a.dest)
        a.heartbeat()  # the link still works after garbage

        def both():
            vs = {v["system_id"]: v for v in link.snapshot()[0]}
            done = len(vs) == 2 and vs[1]["pos_ned_m"] and vs[2]["pos_ned_m"] and vs[1]["statustexts"]
            return vs if done and vs[1]["battery_pct"] is not None else None  # SYS_STATUS is sent last

        vs = wait_for(both, 3.0, "two vehicles")
        assert vs[1]["mode"] == "Hold" and vs[1]["armed"] and vs[1]["pos_ned_m"] == pytest.approx([1, 2, -3])
        assert vs[1]["speed_m_s"] == pytest.approx(0.5) and vs[1]["battery_pct"] == 73
        assert vs[1]["voltage_v"] == pytest.approx(15.8)
        assert vs[1]["statustexts"][-1]["text"] == "Failsafe enabled: no offboard"
        assert vs[1]["statustexts"][-1]["severity"] == "warning"
        assert vs[2]["mode"] == "Offboard" and not vs[2]["armed"] and vs[2]["pos_ned_m"] == pytest.approx([-1, 0, -5])
        counters = wait_for(lambda: link.snapshot()[1] if link.snapshot()[1].get("bad_data", 0) >= 2 else None,
                            2.0, "bad data counted")
        assert counters["bad_data"] >= 2
        # a GCS heartbeat reaches each vehicle at the address it sends from
        for v in (a, b):
            hb = [m for m in v.receive(2.5) if m.get_type() == "HEARTBEAT"]
            assert hb and hb[0].type == mavlink.MAV_TYPE_GCS and hb[0].get_srcSystem() == 255
    finally:
        a.close()
        b.close()


def test_link_command_waits_for_its_ack(link):
    v = FakeVehicle(1, link.port)
    try:
        v.heartbeat()
        wait_for(lambda: link.snapshot()[0], 2.0, "vehicle")
        import threading

        results = {}
        t = threading.Thread(target=lambda: results.update(r=link.hold(1)))
        t.start()
        cmd = next(m for m in v.receive(2.0) if m.get_type() == "COMMAND_LONG")
        assert cmd.command == mavlink.MAV_CMD_DO_SET_MODE and (cmd.param2, cmd.param3) == (4, 3)
        v.mav.command_ack_send(cmd.command, mavlink.MAV_RESULT_DENIED)
        t.join(5.0)
        assert results["r"] == "DENIED"
        with pytest.raises(KeyError):
            link.hold(7)  # no such vehicle
    finally:
        v.close()
    assert link.land(1) == "TIMEOUT"  # nobody answers any more


def test_same_command_twice_at_once_gets_both_acks_and_in_progress_is_waited_out(link):
    import threading

    v = FakeVehicle(1, link.port)
    try:
        v.heartbeat()
        wait_for(lambda: link.snapshot()[0], 2.0, "vehicle")
        results = []
        callers = [threading.Thread(target=lambda: results.append(link.hold(1))) for _ in range(2)]
        for c in callers:
            c.start()
        answered = 0
        deadline = time.monotonic() + 8.0
        while answered < 2 and time.monotonic() < deadline:
            for m in v.receive(0.5):
                if m.get_type() == "COMMAND_LONG" and m.confirmation == 0:  # a first transmission
                    v.mav.command_ack_send(m.command, mavlink.MAV_RESULT_IN_PROGRESS)
                    time.sleep(0.2)
                    v.mav.command_ack_send(m.command, mavlink.MAV_RESULT_ACCEPTED)
                    answered += 1
        for c in callers:
            c.join(5.0)
        assert results == ["ACCEPTED", "ACCEPTED"]
    finally:
        v.close()


def test_only_the_autopilot_speaks_for_a_vehicle(link):
    v, camera = FakeVehicle(1, link.port), FakeVehicle(1, link.port)
    camera.mav.srcComponent = mavlink.MAV_COMP_ID_CAMERA
    try:
        v.heartbeat()
        v.mav.local_position_ned_send(0, 1.0, 1.0, -10.0, 0.0, 0.0, 0.0)
        wait_for(lambda: [x for x in link.snapshot()[0] if x["pos_ned_m"]], 2.0, "vehicle")
        camera.heartbeat(custom_mode=6 << 16)
        camera.mav.local_position_ned_send(0, 50.0, 50.0, 0.0, 0.0, 0.0, 0.0)
        wait_for(lambda: link.snapshot()[1].get("ignored", 0) >= 2, 2.0, "the camera ignored")
        (vs,) = link.snapshot()[0]
        assert vs["mode"] == "Hold" and vs["pos_ned_m"] == pytest.approx([1, 1, -10])
        assert [m for m in camera.receive(1.5) if m.get_type() == "HEARTBEAT"] == []  # heartbeats go to the autopilot
    finally:
        v.close()
        camera.close()


def test_port_in_use_is_a_clear_error(link):
    with pytest.raises(OSError, match=f"cannot listen for MAVLink on udp 127.0.0.1:{link.port}"):
        GcsLink(f"udpin:127.0.0.1:{link.port}")


# --- Zenoh input and recording --------------------------------------------------------------------

def _traffic(aircraft_id, ned, vel, t_us, origin):
    lat, lon, alt = ned_to_geodetic(ned, origin)
    return wire.TrafficState(aircraft_id, t_us, lat, lon, alt, tuple(vel), 0.3, seq=1)


def test_zenoh_traffic_plans_and_bad_payloads(tmp_path):
    origin, ns = Origin.load(), unique_ns()
    with router() as (endpoint, _):
        (port,) = free_udp_ports(1)
        tlog, *recording = open_recording(tmp_path)
        mon = Monitor(CFG, origin, GcsLink(f"udpin:127.0.0.1:{port}", tlog),
                      ZenohBus(ns, connect=[endpoint]), recording=recording).open()
        pub = ZenohBus(ns, connect=[endpoint]).open()
        v = FakeVehicle(1, port)
        try:
            v.heartbeat()
            v.mav.local_position_ned_send(0, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0)
            t_us = int(time.time() * 1e6)
            plan = wire.PlanMessage("ownship-0", t_us, "optimal", None, 3.5, (0, 0, 0.25), (2, 2, -10), 4.0,
                                    (("nominal", ((0, 0, -10), (0.1, 0.1, -10))),
                                     ("constant-velocity", ((0, 0, -10), (0.1, 0, -10.1)))))

            def plan_arrived():  # until the new peer's routes have reached the monitor (a put may be lost)
                pub.put(wire.plan_key(ns, "ownship-0"), plan.encode())
                return mon.plans

            wait_for(plan_arrived, 5.0, "the first plan", period_s=0.2)
            pub.put(wire.traffic_key(ns, "intr-1"), _traffic("intr-1", [4, 0, -10], [-1, 0, 0], t_us, origin).encode())
            pub.put(wire.traffic_key(ns, "intr-2"), b"\xff not json")
            pub.put(wire.traffic_key(ns, "intr-3"), json.dumps({"v": 1, "id": "intr-3"}).encode())
            pub.put(wire.traffic_key(ns, "intr-4"),
                    _traffic("intr-5", [1, 1, -10], [0, 0, 0], t_us, origin).encode())  # id not the key's
            pub.put(wire.plan_key(ns, "ownship-0"), b'{"v": 1, "id": "ownship-0", "status": "optimal"}')

            def ready():
                s = mon.snapshot()
                return s if s["traffic"] and s["plans"] and sum(s["counters"]["zenoh_rejected"].values()) >= 4 else None

            snap = wait_for(ready, 5.0, "traffic, plan and rejections")
        finally:
            v.close()
            pub.close()
            mon.close()
    (intr,) = snap["traffic"]
    assert intr["id"] == "intr-1" and not intr["own"] and intr["nearest_own"] == "ownship-0"
    assert intr["distance_m"] == pytest.approx(4.0, abs=0.01) and intr["closing_m_s"] == pytest.approx(1.0, abs=0.01)
    assert intr["cpa_t_s"] == pytest.approx(4.0, abs=0.05) and intr["level"] == "warning"
    assert snap["level"] == "warning" and snap["alerts"][0]["intruder"] == "intr-1"
    (p,) = snap["plans"]
    assert p["status"] == "optimal" and [h["name"] for h in p["horizons"]] == ["nominal", "constant-velocity"]
    rejected = snap["counters"]["zenoh_rejected"]
    assert rejected == {"traffic:not-json": 1, "traffic:missing-field": 1, "traffic:id-mismatch": 1,
                        "plan:missing-field": 1}
    assert "(own)" not in status_table(snap) and "warning" in status_table(snap)
    # recorded: traffic and plans as JSONL, MAVLink as a tlog pymavlink reads
    lines = [json.loads(x) for x in (tmp_path / "traffic.jsonl").read_text().splitlines()]
    assert [x["msg"]["id"] for x in lines] == ["intr-1"]
    assert lines[0]["pos_ned_m"] == pytest.approx([4, 0, -10], abs=0.01)
    assert json.loads((tmp_path / "plans.jsonl").read_text().splitlines()[0])["msg"]["solve_ms"] == 3.5


def test_goal_action_reaches_the_controllers_key(tmp_path):
    ns = unique_ns()
    with router() as (endpoint, _):
        (port,) = free_udp_ports(1)
        mon = Monitor(CFG, Origin.load(), GcsLink(f"udpin:127.0.0.1:{port}"), ZenohBus(ns, connect=[endpoint])).open()
        sub = ZenohBus(ns, connect=[endpoint]).open()
        got = []
        sub.subscribe(wire.goal_key(ns, "ownship-0"), lambda k, p: got.append(wire.decode_goal(p, "ownship-0")))
        try:
            def sent():  # again until the subscriber's route has reached the monitor (a put may be lost)
                assert mon.act("goal", aircraft_id="ownship-0", goal_ned_m=[1, 2, -11])["result"] == "SENT"
                return got

            wait_for(sent, 5.0, "the goal", period_s=0.2)
            for bad in ({"aircraft_id": "own ship", "goal_ned_m": [0, 0, 0]},
                        {"aircraft_id": "ownship-0", "goal_ned_m": [0, 0]},
                        {"aircraft_id": "ownship-0", "goal_ned_m": [float("nan"), 0, 0]},
                        {"aircraft_id": "ownship-0", "goal_ned_m": [1e6, 0, 0]}):
                with pytest.raises(ValueError):
                    mon.act("goal", **bad)
            with pytest.raises(ValueError, match="unknown action"):
                mon.act("reboot", system_id=1)
            with pytest.raises(ValueError, match="no vehicle"):
                mon.act("hold", system_id=3)
        finally:
            sub.close()
            mon.close()
    assert got[0].goal_ned_m == (1.0, 2.0, -11.0)


# --- the process: --once, recording a real vehicle, a killed monitor ---------------------------------

def listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _monitor_args(port: int, *extra: str) -> list[str]:
    return ["monitor", "--mavlink", f"udpin:127.0.0.1:{port}", "--no-zenoh", *extra]


def _monitor_cmd(port: int, *extra: str) -> list[str]:
    return [*CMPC, *_monitor_args(port, *extra)]


def test_once_reports_a_real_vehicle_and_fails_without_one(tmp_path):
    with sitl_process() as sitl:
        r = subprocess.run(_monitor_cmd(sitl.gcs, "--once", "--timeout", "8"), capture_output=True, text=True,
                           timeout=30)
    assert r.returncode == 0, r.stderr
    assert "Hold" in r.stdout and "-10.00" in r.stdout and "(no traffic heard)" in r.stdout
    (port,) = free_udp_ports(1)
    r = subprocess.run(_monitor_cmd(port, "--once", "--timeout", "1"), capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and "(no vehicle heard)" in r.stdout
    r = subprocess.run(_monitor_cmd(port, "--once", "--mavlink", "tcp:1.2.3.4:5"), capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2 and "udpin:HOST:PORT" in r.stderr
    # an earlier recording is never overwritten
    (tmp_path / "flight.tlog").write_bytes(b"the last flight")
    r = subprocess.run(_monitor_cmd(port, "--once", "--timeout", "1", "--record", str(tmp_path)), capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2 and "exists" in r.stderr and (tmp_path / "flight.tlog").read_bytes() == b"the last flight"


def test_recorded_tlog_is_read_back_and_a_killed_monitor_loses_at_most_a_second(tmp_path):
    http = free_tcp_port()
    with sitl_process() as sitl:
        proc = subprocess.Popen(_monitor_cmd(sitl.gcs, "--record", str(tmp_path), "--http", f"127.0.0.1:{http}"),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            tlog = tmp_path / "flight.tlog"
            wait_for(lambda: tlog.exists() and tlog.stat().st_size > 20_000, 20.0, "the tlog filling")
            time.sleep(0.5)
            killed_at = time.time()
            proc.send_signal(signal.SIGKILL)
            proc.wait(5)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.communicate()
    log = mavutil.mavlink_connection(str(tlog))
    types, last_us = {}, 0
    while (m := log.recv_match()) is not None:
        types[m.get_type()] = types.get(m.get_type(), 0) + 1
        if m.get_type() == "LOCAL_POSITION_NED":
            assert m.z == pytest.approx(-10.0, abs=0.5)
        last_us = max(last_us, int(m._timestamp * 1e6))
    assert types.get("HEARTBEAT", 0) >= 2 and types.get("LOCAL_POSITION_NED", 0) >= 50, types
    # flushed every second; the bound allows the flush's own scheduling on a loaded machine
    assert killed_at - last_us / 1e6 < 2.0, f"lost {killed_at - last_us / 1e6:.2f} s of flight"
    # the standard tool reads it too
    dump = Path(sys.executable).with_name("mavlogdump.py")
    r = subprocess.run([sys.executable, str(dump), "--types", "HEARTBEAT", str(tlog)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and r.stdout.count("HEARTBEAT") >= 2, r.stderr


def _http(url: str, body: bytes | None = None, headers: dict | None = None) -> tuple[int, str]:
    req = urllib.request.Request(url, data=body, headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


def test_http_rejects_bad_requests_and_stops_cleanly_on_sigterm(tmp_path):
    (port,), http = free_udp_ports(1), free_tcp_port()
    base = f"http://127.0.0.1:{http}"
    with process(*_monitor_args(port, "--http", f"127.0.0.1:{http}")) as proc:  # SIGTERM at the end
        wait_for(lambda: listening(http), 15.0, "the dashboard")
        assert _http(base + "/")[0] == 200 and "cmpc monitor" in _http(base + "/")[1]
        assert _http(base + "/static/app.js")[0] == 200
        assert _http(base + "/static/..%2Fmonitor.py")[0] == 404 and _http(base + "/static/index.html")[0] == 404
        for body, words in ((b"not json", "Expecting value"), (b"[1, 2]", "JSON object"),
                            (b'{"action": "hold", "system_id": "1"}', "system_id must be an integer"),
                            (b'{"action": "hold", "system_id": 1}', "no vehicle with system id 1"),
                            (b'{"action": "goal", "id": "ownship-0", "goal_ned_m": [0, 0, -5]}', "no Zenoh session"),
                            (b'{"action": "selfdestruct"}', "unknown action"),
                            (b'{"action": "hold", "extra": 1}', "unknown fields"),
                            (b"{" + b" " * 5000 + b"}", "too large")):
            code, text = _http(base + "/api/action", body)
            assert code in (400, 413) and (code == 413 or words in json.loads(text)["error"]), (body[:40], code, text)
        snap = json.loads(_http(base + "/api/snapshot")[1])
        assert snap["counters"]["http"]["bad_requests"] >= 7 and snap["vehicles"] == []
        # another web page in the operator's browser may neither act nor read
        hold = b'{"action": "hold", "system_id": 1}'
        assert _http(base + "/api/action", hold, {"Content-Type": "text/plain"})[0] == 403
        assert _http(base + "/api/action", hold, {"Origin": "http://evil.example"})[0] == 403
        assert _http(base + "/api/snapshot", None, {"Host": f"evil.example:{http}"})[0] == 403  # DNS rebinding
        assert _http(base + "/ws", None, {"Origin": "http://evil.example", "Upgrade": "websocket",
                                          "Connection": "Upgrade", "Sec-WebSocket-Version": "13",
                                          "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="})[0] == 403
        assert _http(base + "/api/action", hold, {"Origin": base})[0] == 400  # the page itself: only no vehicle
    assert proc.returncode == 0, proc.stderr_text
    assert "this machine only" in proc.stderr_text and "Traceback" not in proc.stderr_text


def test_operator_actions_need_the_token_the_views_do_not(tmp_path):
    """With a token (the one the monitor prints off the loopback, or --token-file's) an action
    without it, or with another, is refused; the page, the snapshot and the WebSocket stay open."""
    (port,), http = free_udp_ports(1), free_tcp_port()
    base, secret = f"http://127.0.0.1:{http}", "operator-secret-0123456789"
    (tmp_path / "token").write_text(secret + "\n")
    token = ("--token-file", str(tmp_path / "token"))
    with process(*_monitor_args(port, "--http", f"127.0.0.1:{http}", *token)) as proc:  # SIGTERM at the end
        wait_for(lambda: listening(http), 15.0, "the dashboard")
        hold = b'{"action": "hold", "system_id": 1}'
        code, text = _http(base + "/api/action", hold)
        assert code == 403 and "operator token" in json.loads(text)["error"]
        assert _http(base + "/api/action", hold, {"Authorization": "Bearer not-the-token-at-all"})[0] == 403
        code, text = _http(base + "/api/action", hold, {"Authorization": f"Bearer {secret}"})
        assert code == 400 and "no vehicle with system id 1" in json.loads(text)["error"]  # through to the action
        assert _http(base + "/")[0] == 200 and _http(base + "/api/snapshot")[0] == 200
        assert json.loads(_http(base + "/api/snapshot")[1])["counters"]["http"]["refused"] == 2
    assert proc.returncode == 0, proc.stderr_text
    assert f"/#token={secret}" in proc.stdout_text


def test_the_token_is_new_off_the_loopback_and_a_bad_file_is_refused(tmp_path):
    from ground.monitor.dashboard import operator_token

    assert operator_token("127.0.0.1", None) is None and operator_token("localhost", None) is None
    a, b = operator_token("192.0.2.7", None), operator_token("0.0.0.0", None)  # not bound: only the token
    assert a != b and len(a) >= 16
    short = tmp_path / "short"
    short.write_text("abc")
    with pytest.raises(ValueError, match="at least 16"):
        operator_token("127.0.0.1", str(short))
    with pytest.raises(ValueError, match="missing"):
        operator_token("127.0.0.1", str(tmp_path / "missing"))


# --- hostile input --------------------------------------------------------------------------------

floats = st.one_of(st.floats(width=32), st.sampled_from([math.nan, math.inf, -math.inf, 1e38, -1e38]))


@st.composite
def hostile_frame(draw, mav):
    """A valid frame of a message the monitor interprets, with absurd fields, maybe mutated or cut."""
    kind = draw(st.sampled_from(["heartbeat", "position", "sys_status", "battery", "statustext", "ext", "ack"]))
    if kind == "heartbeat":
        msg = mavlink.MAVLink_heartbeat_message(draw(st.integers(0, 255)), draw(st.integers(0, 255)),
                                                draw(st.integers(0, 255)), draw(st.integers(0, 2**32 - 1)),
                                                draw(st.integers(0, 255)), 3)
    elif kind == "position":
        msg = mavlink.MAVLink_local_position_ned_message(0, *draw(st.lists(floats, min_size=6, max_size=6)))
    elif kind == "sys_status":
        msg = mavlink.MAVLink_sys_status_message(0, 0, 0, 0, draw(st.integers(0, 65535)), -1,
                                                 draw(st.integers(-128, 127)), 0, 0, 0, 0, 0, 0)
    elif kind == "battery":
        msg = mavlink.MAVLink_battery_status_message(0, 0, 0, 0, [65535] * 10, -1, -1, -1,
                                                     draw(st.integers(-128, 127)))
    elif kind == "statustext":
        msg = mavlink.MAVLink_statustext_message(draw(st.integers(0, 255)), draw(st.binary(max_size=50)))
    elif kind == "ext":
        msg = mavlink.MAVLink_extended_sys_state_message(draw(st.integers(0, 255)), draw(st.integers(0, 255)))
    else:
        msg = mavlink.MAVLink_command_ack_message(draw(st.integers(0, 65535)), draw(st.integers(0, 255)))
    frame = bytearray(msg.pack(mav))
    for _ in range(draw(st.integers(0, 3))):  # flip some bytes, then maybe cut it short
        frame[draw(st.integers(0, len(frame) - 1))] = draw(st.integers(0, 255))
    return bytes(frame[:draw(st.integers(1, len(frame)))] if draw(st.booleans()) else frame)


HOSTILE_VALUES = (st.none() | st.booleans() | st.integers() | st.sampled_from([10**400, -10**400, 2**63])
                  | floats | st.text(max_size=8) | st.lists(floats | st.integers(), max_size=4)
                  | st.lists(st.lists(floats, min_size=3, max_size=3), max_size=3))


@st.composite
def hostile_payload(draw):
    """A valid traffic report or plan with one field made hostile (or dropped, or one added)."""
    t_us = int(time.time() * 1e6)
    good = draw(st.sampled_from([
        _traffic("intr-1", [4, 0, -10], [-1, 0, 0], t_us, Origin.load()).to_dict(),
        wire.PlanMessage("ownship-0", t_us, "optimal", None, 3.5, (0, 0, 0.25), (2, 2, -10), 4.0,
                         (("nominal", ((0, 0, -10), (0.1, 0.1, -10))),)).to_dict()]))
    key = draw(st.sampled_from(sorted(good) + ["extra"]))
    if draw(st.booleans()) and key in good:
        del good[key]
    else:
        good[key] = draw(HOSTILE_VALUES)
    return json.dumps(good).encode()


def test_hostile_mavlink_and_zenoh_input_never_crash_or_poison_the_picture(link):
    """MAVLink frames with absurd fields, mutated, cut or random; Zenoh payloads of random bytes and
    JSON: the link keeps serving, every snapshot stays valid JSON (no NaN/inf for the page)."""
    v = FakeVehicle(1, link.port)
    mon = Monitor(CFG, Origin.load(), link)
    v.mav.robust_parsing = True
    sent = {"n": 0}

    @settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(frames=st.lists(hostile_frame(v.mav) | st.binary(min_size=1, max_size=300), min_size=1, max_size=5),
           payload=st.binary(max_size=200) | hostile_payload())
    def throw(frames, payload):
        for f in frames:
            v.sock.sendto(f, v.dest)
            sent["n"] += 1
        mon.on_traffic("ns/traffic/intr-1/state", payload)
        mon.on_plan("ns/fc/ownship-0/plan", payload)
        json.dumps(mon.snapshot(), allow_nan=False)

    try:
        throw()
        time.sleep(0.3)
        json.dumps(mon.snapshot(), allow_nan=False)
        # still a working link: a clean heartbeat and position are taken as they come
        fresh = FakeVehicle(42, link.port)
        fresh.heartbeat()
        fresh.mav.local_position_ned_send(0, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)
        vs = wait_for(lambda: [x for x in link.snapshot()[0] if x["system_id"] == 42 and x["pos_ned_m"]], 3.0,
                      "a clean vehicle after the garbage")
        assert vs[0]["pos_ned_m"] == pytest.approx([1, 2, -3])
        fresh.close()
    finally:
        v.close()
    counters = link.snapshot()[1]
    assert counters.get("bad_data", 0) > 0 and sent["n"] > 400
    reasons = {k.split(":")[1] for k in mon.rejected}
    assert {"type", "range", "missing-field", "extra-field", "not-json"} <= reasons, mon.rejected


def test_the_most_threatened_ownship_sets_the_alert_and_frozen_positions_judge_nothing():
    (port,) = free_udp_ports(1)
    mon = Monitor(CFG, Origin.load(), GcsLink(f"udpin:127.0.0.1:{port}"))
    try:
        now, origin = time.time(), Origin.load()
        # ownship A: 1.5 m from the intruder, both still (caution); ownship B: 3 m away, head-on at
        # 2 m/s, closest approach 0 m in 1.5 s (warning): the row and the alert must name B
        mon.tracks["own-a"] = monitor_track("own-a", [1.5, 0, -10], [0, 0, 0], now, origin)
        mon.tracks["own-b"] = monitor_track("own-b", [0, 3, -10], [0, -2, 0], now, origin)
        for oid in ("own-a", "own-b"):
            mon.plans[oid] = (wire.PlanMessage(oid, int(now * 1e6), "optimal", None, 1.0, (0, 0, 0.25), (0, 0, -10),
                                               None, ()), now)
        mon.tracks["intr"] = monitor_track("intr", [0, 0, -10], [0, 0, 0], now, origin)
        snap = mon.snapshot(now)
        row = next(t for t in snap["traffic"] if t["id"] == "intr")
        assert row["nearest_own"] == "own-b" and row["level"] == "warning" and snap["alerts"][0]["ownship"] == "own-b"
        # B's position stops (its broadcast goes stale): only A judges, caution
        mon.tracks["own-b"].rx = now - CFG.stale_s - 1
        row = next(t for t in mon.snapshot(now)["traffic"] if t["id"] == "intr")
        assert row["nearest_own"] == "own-a" and row["level"] == "caution"
    finally:
        mon.link.sock.close()


def monitor_track(aircraft_id, ned, vel, now, origin):
    from ground.monitor.app import TrafficTrack

    state = _traffic(aircraft_id, ned, vel, int(now * 1e6), origin)
    return TrafficTrack(state, np.array(ned, float), np.array(vel, float), now)


def test_out_of_order_reports_are_refused_until_the_track_is_stale():
    (port,) = free_udp_ports(1)
    mon = Monitor(CFG, Origin.load(), GcsLink(f"udpin:127.0.0.1:{port}"))
    try:
        origin, t_us = Origin.load(), int(time.time() * 1e6)
        key = "ns/traffic/i1/state"
        mon.on_traffic(key, _traffic("i1", [1, 0, -10], [0, 0, 0], t_us, origin).encode())
        mon.on_traffic(key, _traffic("i1", [2, 0, -10], [0, 0, 0], t_us - 1, origin).encode())
        assert mon.rejected["traffic:out-of-order"] == 1 and mon.tracks["i1"].pos[0] == pytest.approx(1, abs=1e-6)
        mon.tracks["i1"].rx -= CFG.stale_s + 0.1  # the sender restarted with an earlier clock
        mon.on_traffic(key, _traffic("i1", [3, 0, -10], [0, 0, 0], 1_000_000, origin).encode())
        assert mon.tracks["i1"].pos[0] == pytest.approx(3, abs=1e-6)
    finally:
        mon.link.sock.close()


def test_tracks_are_bounded_and_forgotten():
    from ground.monitor import app as monitor_module

    (port,) = free_udp_ports(1)
    mon = Monitor(CFG, Origin.load(), GcsLink(f"udpin:127.0.0.1:{port}"))
    try:
        t_us, origin = int(time.time() * 1e6), Origin.load()
        for k in range(monitor_module.MAX_AIRCRAFT + 5):
            mon.on_traffic(f"ns/traffic/i{k}/state", _traffic(f"i{k}", [k, 0, -10], [0, 0, 0], t_us, origin).encode())
        assert len(mon.tracks) == monitor_module.MAX_AIRCRAFT and mon.rejected["traffic:too-many"] == 5
        # long unheard ones make room even when nobody looks at the picture
        for tr in mon.tracks.values():
            tr.rx -= monitor_module.FORGET_S + 1
        mon.on_traffic("ns/traffic/new/state", _traffic("new", [0, 0, -10], [0, 0, 0], t_us, origin).encode())
        assert list(mon.tracks) == ["new"]
        assert len(mon.snapshot(time.time() + monitor_module.FORGET_S + 1)["traffic"]) == 0 and not mon.tracks
    finally:
        mon.link.sock.close()


def test_adsb_heard_by_the_vehicle_shows_as_traffic_and_a_spoof_is_refused():
    """A vehicle with `--adsb` relays an intruder to the GCS link: the monitor (no Zenoh of its own)
    shows it, marked ADS-B, with its alerts; a teleporting ADSB_VEHICLE is refused and counted."""
    from broadcast import adsb
    from tests.fc.test_fc_adsb import adsb_vehicle

    ns = unique_ns()
    with router() as (ep, _), sitl_process("--adsb", "--adsb-rate", "5", "--zenoh-connect", ep, "--ns", ns) as v:
        mon = Monitor(CFG, Origin.load(), GcsLink(f"udpin:127.0.0.1:{v.gcs}")).open()
        try:
            with subprocess.Popen([*CMPC, "traffic", "--id", "intruder-1", "--behavior", "hold", "--at", "1.5,0,-10",
                                   "--rate", "10", "--zenoh-connect", ep, "--ns", ns, "--duration", "20"],
                                  stderr=subprocess.DEVNULL) as traffic:
                try:
                    name = adsb.bridged_id(adsb.icao_address("intruder-1"))  # ADS-B alone does not know our ids
                    row = wait_for(lambda: next((t for t in mon.snapshot()["traffic"] if t["id"] == name), None),
                                   20, "the ADS-B track")
                    assert row["source"] == "adsb" and row["pos_ned_m"] == pytest.approx([1.5, 0, -10], abs=0.02)
                    wait_for(lambda: mon.snapshot()["alerts"], 5, "an alert: 1.5 m from the vehicle")
                    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as spoofer:
                        spoofer.bind(("127.0.0.1", 0))
                        assert 1 in mon.link.vehicles  # ADS-B from a known vehicle counts
                        for _ in range(3):
                            spoofer.sendto(adsb_vehicle("intruder-1", (400.0, 0.0, -10.0), 0), ("127.0.0.1", v.gcs))
                            time.sleep(0.05)
                    wait_for(lambda: mon.snapshot()["counters"]["adsb_rejected"].get("jump", 0) >= 3, 5, "refusals")
                    row = next(t for t in mon.snapshot()["traffic"] if t["id"] == name)
                    assert row["pos_ned_m"][0] == pytest.approx(1.5, abs=0.02)
                finally:
                    traffic.terminate()
        finally:
            mon.close()


def test_remote_id_relayed_by_the_vehicle_shows_as_traffic_named_by_its_basic_id():
    """OPEN_DRONE_ID_* as the vehicle relays them (pymavlink's messages, the GCS link's form): the
    location places the aircraft, marked Remote ID, under the id its basic ID names; one without a
    position is refused and counted."""
    from broadcast import remote_id

    (port,) = free_udp_ports(1)
    origin, now = Origin.load(), time.time()
    mon = Monitor(CFG, origin, GcsLink(f"udpin:127.0.0.1:{port}"))
    try:
        s = _traffic("intruder-1", [4.0, -2.0, -10.0], [1.0, 0.0, 0.0], int(now * 1e6), origin)
        mon.on_remote_id(mavlink.MAVLink_open_drone_id_basic_id_message(**remote_id.basic_id_fields(s)), now)
        mon.on_remote_id(mavlink.MAVLink_open_drone_id_location_message(**remote_id.location_fields(s)), now + 0.05)
        row = next(t for t in mon.snapshot(now + 0.1)["traffic"] if t["id"] == "intruder-1")
        assert row["source"] == "remote-id" and row["pos_ned_m"] == pytest.approx([4.0, -2.0, -10.0], abs=0.02)
        lost = remote_id.location_fields(s) | {"altitude_geodetic": remote_id.UNKNOWN_ALTITUDE_M}
        mon.on_remote_id(mavlink.MAVLink_open_drone_id_location_message(**lost), now + 0.2)
        assert mon.snapshot(now + 0.2)["counters"]["remote_id_rejected"] == {"no-altitude": 1}
    finally:
        mon.link.sock.close()
