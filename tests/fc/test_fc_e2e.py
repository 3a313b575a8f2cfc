"""`cmpc fc` flying `cmpc sitl` end to end: real processes, MAVSDK, Zenoh through `cmpc router`.

Head-on avoidance over the real process stack is tested through the scenario runner
(tests/ground/scenario/test_scenarios.py::test_headon_over_the_real_stack), which starts the same processes.
"""

import contextlib
import json
import signal
import subprocess
import time

import numpy as np
import pytest

from broadcast import wire
from broadcast.bus import ZenohBus
from ground.launch import Fc
from tests.gcs import GroundStation
from tests.sitl_process import sitl_process
from tests.zenoh_procs import CMPC, process, router, unique_ns, wait_for

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

OFFBOARD = 6 << 16
HOLD = (4 << 16) | (3 << 24)
GOAL = np.array([2.0, 2.0, -10.0])


def fc_process(sitl, endpoint, ns, log, *extra, goal="2,2,-10"):
    what = Fc(sitl.offboard, [float(v) for v in goal.split(",")], ns=ns, zenoh_connect=endpoint, log=log, extra=extra)
    return subprocess.Popen([*CMPC, *what.argv()], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@contextlib.contextmanager
def flying_offboard(tmp_path):
    """Router, an airborne vehicle, a GCS and `cmpc fc` flying it in OFFBOARD for a second."""
    ns, log = unique_ns(), tmp_path / "fc.jsonl"
    with router() as (ep, _), sitl_process() as sitl, GroundStation(sitl.gcs) as gcs:
        fc = fc_process(sitl, ep, ns, log)
        try:
            gcs.wait_mode(6, 0, timeout_s=30)
            time.sleep(1.0)
            yield sitl, gcs, fc
        finally:
            fc.result = stop(fc)


def stop(proc, sig=signal.SIGTERM, timeout=10):
    if proc.poll() is None:
        proc.send_signal(sig)
    out, err = proc.communicate(timeout=timeout)
    return out, err


def ticks(log):
    return [json.loads(line) for line in log.read_text().splitlines() if line.strip()]


def test_flies_to_the_goal_and_holds_it_seen_from_the_gcs(tmp_path):
    ns, log = unique_ns(), tmp_path / "fc.jsonl"
    with router() as (ep, _), sitl_process() as sitl, GroundStation(sitl.gcs) as gcs:
        gcs.wait_heartbeat()
        fc = fc_process(sitl, ep, ns, log)
        try:
            gcs.wait_mode(6, 0, timeout_s=30)  # OFFBOARD
            at_goal = gcs.wait_type("LOCAL_POSITION_NED", 20,
                                    lambda m: np.linalg.norm([m.x - 2, m.y - 2, m.z + 10]) < 0.1)
            t0 = at_goal.received_at
            time.sleep(3.0)
            held = [m for m in gcs.received if m.get_type() == "LOCAL_POSITION_NED" and m.received_at > t0]
            assert max(np.linalg.norm([m.x - 2, m.y - 2, m.z + 10]) for m in held) < 0.1
            assert gcs.wait_type("HEARTBEAT", 3.0, since=time.monotonic()).custom_mode == OFFBOARD
        finally:
            out, err = stop(fc)
        assert fc.returncode == 0, err[-2000:]
        gcs.wait_mode(4, 3, timeout_s=5)  # SIGTERM: the controller put it in Hold
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["ticks"] > 50 and summary["traffic_accepted"] == 0
    # No traffic: never infeasible. A tick late on a busy machine is a fallback too, and is counted apart.
    assert summary["fallbacks"] == summary["overruns"]
    rows = ticks(log)
    assert rows[-1]["mode"] == "OFFBOARD" and rows[-1]["status"] == "optimal"
    assert {"read", "tracks", "solve", "send", "publish"} <= set(rows[-1]["stages_ms"])


def test_killing_the_controller_puts_the_vehicle_in_hold(tmp_path):
    with flying_offboard(tmp_path) as (_, gcs, fc):
        killed = time.monotonic()
        fc.kill()  # no goodbye: the vehicle's offboard-loss failsafe must act
        hb = gcs.wait_mode(4, 3, timeout_s=5, since=killed)
        assert hb.received_at - killed < 1.0 + 0.5
        assert any("offboard control lost" in t for t in gcs.statustexts)


def test_the_contingency_disappears_when_the_traffic_stops(tmp_path):
    ns, log = unique_ns(), tmp_path / "fc.jsonl"
    plans = []
    with router() as (ep, _), sitl_process() as sitl:
        bus = ZenohBus(ns, connect=[ep]).open()
        bus.subscribe(wire.plan_selector(ns), lambda k, p: plans.append((time.monotonic(), wire.decode_plan(p))))
        fc = fc_process(sitl, ep, ns, log)
        try:
            wait_for(lambda: plans, 30, "a published plan")
            with process("traffic", "--id", "far-1", "--behavior", "hold", "--at", "8,8,-10", "--rate", "10",
                         "--zenoh-connect", ep, "--ns", ns) as traffic:
                wait_for(lambda: plans[-1][1].nearest_intruder_m is not None, 15, "the intruder in the plan")
                stopped = time.monotonic()
                traffic.send_signal(signal.SIGTERM)
                traffic.wait(5)
            wait_for(lambda: plans[-1][1].nearest_intruder_m is None, 10, "the contingency to disappear")
            gone = next(t for t, p in plans if t > stopped and p.nearest_intruder_m is None)
            assert 1.0 < gone - stopped < 1.5 + 0.5  # the track table's staleness timeout
            assert all(isinstance(p, wire.PlanMessage) for _, p in plans)
        finally:
            stop(fc)
            bus.close()


def test_bad_options_fail_clearly():
    r = subprocess.run([*CMPC, "fc", "--goal", "1,2"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--goal" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([*CMPC, "fc", "--id", "not ok"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "aircraft id" in r.stderr


def test_no_vehicle_is_a_clear_error():
    from ground.ports import free_udp_ports

    (port,) = free_udp_ports(1)
    with router() as (ep, _):
        r = subprocess.run([*CMPC, "fc", "--mavlink", f"udpin://127.0.0.1:{port}", "--zenoh-connect", ep,
                            "--ns", unique_ns(), "--connect-timeout", "3"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no vehicle" in r.stderr and "Traceback" not in r.stderr


def test_takes_off_when_landed_and_takes_new_goals_over_zenoh(tmp_path):
    ns, log = unique_ns(), tmp_path / "fc.jsonl"
    with router() as (ep, _), sitl_process(airborne=False, spawn="0,0,0") as sitl, \
            GroundStation(sitl.gcs) as gcs:
        bus = ZenohBus(ns, connect=[ep]).open()
        fc = fc_process(sitl, ep, ns, log, goal="0,0,-3")
        try:
            gcs.wait_mode(6, 0, timeout_s=45)  # armed, took off, then OFFBOARD
            gcs.wait_type("LOCAL_POSITION_NED", 20, lambda m: np.linalg.norm([m.x, m.y, m.z + 3]) < 0.1)
            key = wire.goal_key(ns, "ownship-0")
            bus.put(key, b'{"v": 1, "id": "ownship-0", "t_us": 1, "goal_ned_m": [1.0, NaN, -3.0]}')  # refused
            bus.put(key, wire.GoalMessage("ownship-0", 2, (1.0, -1.0, -4.0)).encode())
            gcs.wait_type("LOCAL_POSITION_NED", 20, lambda m: np.linalg.norm([m.x - 1, m.y + 1, m.z + 4]) < 0.1)
        finally:
            out, err = stop(fc)
            bus.close()
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["goals_rejected"] == 1 and fc.returncode == 0
    assert ticks(log)[-1]["goal_ned_m"] == [1.0, -1.0, -4.0]


def test_ticks_on_the_vehicles_clock(tmp_path):
    ns, log = unique_ns(), tmp_path / "fc.jsonl"
    with router() as (ep, _), sitl_process("--speed", "2") as sitl:
        fc = fc_process(sitl, ep, ns, log, "--duration", "6")
        out, err = fc.communicate(timeout=60)
    assert fc.returncode == 0, err[-2000:]
    rows = ticks(log)[10:]
    vehicle_dt = np.diff([r["vehicle_time_us"] for r in rows]) / 1e3
    wall_dt = np.diff([r["t_us"] for r in rows]) / 1e3
    assert np.median(vehicle_dt) == pytest.approx(100.0, abs=5.0)  # 10 Hz of the vehicle's time...
    assert np.median(wall_dt) == pytest.approx(50.0, abs=10.0)     # ...which runs twice as fast here
    assert np.linalg.norm(np.array(rows[-1]["pos_ned_m"]) - GOAL) < 0.2


def test_takes_control_again_after_a_telemetry_outage(tmp_path):
    with flying_offboard(tmp_path) as (sitl, gcs, fc):
        sitl.proc.send_signal(signal.SIGSTOP)  # the link goes silent (the vehicle's clock stops too)
        time.sleep(2.5)
        resumed = time.monotonic()
        sitl.proc.send_signal(signal.SIGCONT)
        gcs.wait_mode(6, 0, timeout_s=15, since=resumed + 0.5)  # offboard again, restarted by fc
    out, err = fc.result
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["stale_ticks"] >= 2, summary  # stale after 0.5 s, then every 0.2 s while it lasts
    assert "telemetry stale" in err and "restarting offboard" in err
