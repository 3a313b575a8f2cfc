"""`cmpc soak`'s pure parts: the fault schedule, the traffic it flies, and how outcomes are read."""

import json
import math
import types
from pathlib import Path

import pytest

from ground.soak import run as soak
from ground.soak.run import KINDS, OFFBOARD, Fault, Observer, encounter, markdown, report, schedule

HOLD = (4 << 16) | (3 << 24)


def test_the_schedule_is_seeded_and_holds_every_class_once_before_repeating():
    a, b = schedule(1800, 0), schedule(1800, 0)
    assert a == b and a != schedule(1800, 1)
    assert {f.kind for f in a[:len(KINDS)]} == set(KINDS)
    assert len(a) == int((1800 - soak.WARM_UP_S - soak.SLOT_S / 2) // soak.SLOT_S)
    for i, f in enumerate(a):
        assert soak.WARM_UP_S + i * soak.SLOT_S <= f.t_s <= soak.WARM_UP_S + (i + 0.2) * soak.SLOT_S
        assert f.duration_s == soak.DURATIONS_S[f.kind] and f.target == soak.TARGETS[f.kind]
        assert f.t_s + f.duration_s < 1800
    assert [f.kind for f in schedule(200, 4, ("fc-kill",))] == ["fc-kill"] * 5


def test_each_intruder_crosses_the_hold_point_and_is_seeded():
    iid, a, b, speed = encounter(3, 0)
    assert iid == "intruder-3" and encounter(3, 0) == (iid, a, b, speed) and encounter(4, 0)[1] != a
    assert 0.8 <= speed <= 1.5
    mid = [(x + y) / 2 for x, y in zip(a, b, strict=True)]
    assert mid == pytest.approx(list(soak.HOLD_NED), abs=1e-3)
    assert math.dist(a, soak.HOLD_NED) == pytest.approx(soak.ENCOUNTER_M, abs=1e-2)


def stack_with(modes, t0=100.0, collisions=()):
    obs = Observer(origin=None)
    obs.modes = list(modes)
    obs.collisions = list(collisions)
    return types.SimpleNamespace(observer=obs, t0=t0, crashes=[], runs={}, out=Path("/nonexistent"))


def test_a_fault_that_cuts_the_setpoints_reads_as_left_offboard_then_recovered():
    stack = stack_with([(90.0, OFFBOARD), (111.0, HOLD), (113.4, OFFBOARD)])
    done = [{"fault": Fault(10.0, "link-loss", "offboard link", 2.0), "began": 110.0, "ended": 112.0},
            {"fault": Fault(40.0, "cpu-load", "machine", 8.0), "began": 140.0, "ended": 148.0}]
    r = report(stack, done, {}, [], 200.0, 0)
    assert r["failsafes_late"] == []
    assert r["faults"][0] == {"t_s": 10.0, "kind": "link-loss", "target": "offboard link", "duration_s": 2.0,
                              "outcome": "left offboard: Hold after 1.00 s", "recovered_s": 1.4}
    assert r["faults"][1]["outcome"] == "flew on" and r["faults"][1]["recovered_s"] == 0.0
    assert "| link-loss | 1 | 1 | 1.00 | 1.40 |" in markdown(r)
    json.dumps(r)  # the contract is JSON


def test_a_vehicle_that_never_comes_back_is_said_so():
    stack = stack_with([(90.0, OFFBOARD), (111.0, HOLD)])
    done = [{"fault": Fault(10.0, "fc-kill", "fc", 1.0), "began": 110.0, "ended": 111.0}]
    r = report(stack, done, {}, ["fc"], 200.0, 0)
    assert r["faults"][0]["recovered_s"] is None and r["unresponsive"] == ["fc"]
    assert "(1 never)" in markdown(r)


def test_only_collisions_after_the_cmpc_flew_undisturbed_count_as_controllable():
    obs = Observer(origin=None)
    obs.mode, obs.offboard_since, obs.calm_since = OFFBOARD, 10.0, 11.0
    assert obs._controllable(13.5) and not obs._controllable(12.5)
    obs.calm_since = None  # a fault is active
    assert not obs._controllable(100.0)
    stack = stack_with([], collisions=[{"t": 120.0, "intruder": "intruder-20", "controllable": False}])
    r = report(stack, [], {}, [], 200.0, 0)
    assert r["collisions"] == 1 and r["collisions_controllable"] == 0


def test_bad_options_are_refused_with_their_name(tmp_path):
    args = types.SimpleNamespace(duration=60.0, seed=0, faults="link-loss", out=str(tmp_path))
    with pytest.raises(soak.SoakError, match="--duration"):
        soak.main(args)
    args.duration, args.faults = 300.0, "link-loss,meteor"
    with pytest.raises(soak.SoakError, match="meteor"):
        soak.main(args)
    (tmp_path / "soak.json").write_text("{}")
    args.faults = "link-loss"
    with pytest.raises(soak.SoakError, match="earlier soak"):
        soak.main(args)


@pytest.mark.parametrize("answer", ["second", "deny", "never"])
def test_a_failure_injection_is_sent_again_until_answered_and_one_not_accepted_is_reported(answer):
    """The vehicle's COMMAND_ACK comes back through the GCS tap (here: handed to the observer as the tap
    would): the injection is sent again while unanswered, and a refusal or silence is kept."""
    import socket
    import threading
    import time

    from pymavlink.dialects.v20 import common as mav

    from ground.ports import free_udp_ports

    (port,) = free_udp_ports(1)
    obs = Observer(None)
    stack = types.SimpleNamespace(observer=obs, t0=time.monotonic(), gcs_bind=port)
    vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle_sock.bind(("127.0.0.1", port))
    vehicle_sock.settimeout(0.1)
    vehicle = mav.MAVLink(None, 1, 1)
    parser = mav.MAVLink(None, 1, 1)
    commands, stop = [], threading.Event()

    def serve():
        while not stop.is_set():
            try:
                data = vehicle_sock.recv(1024)
            except TimeoutError:
                continue
            for m in parser.parse_buffer(data) or []:
                if m.get_type() != "COMMAND_LONG":
                    continue
                commands.append(m)
                result = {"second": None if len(commands) == 1 else mav.MAV_RESULT_ACCEPTED,
                          "deny": mav.MAV_RESULT_DENIED, "never": None}[answer]
                if result is not None:
                    obs.on_vehicle(vehicle.command_ack_encode(m.command, result).pack(vehicle))

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    runner = soak.FaultRunner(stack, 0)
    try:
        runner._inject(mav.FAILURE_TYPE_OFF)
    finally:
        stop.set()
        server.join(timeout=2)
        vehicle_sock.close()
        runner.close()
    assert all(c.command == mav.MAV_CMD_INJECT_FAILURE and c.param2 == mav.FAILURE_TYPE_OFF for c in commands)
    assert len(commands) == {"second": 2, "deny": 1, "never": 3}[answer]
    kept = {"second": [], "deny": [mav.MAV_RESULT_DENIED], "never": [None]}[answer]
    assert [u["result"] for u in runner.unacked] == kept


def test_growth_is_read_from_the_least_of_the_first_and_last_minutes_after_warm_up(tmp_path):
    stack = stack_with([])
    start = 100.0
    # a router whose descriptors blink with passing connections, and whose memory climbs steadily
    router = [(start + t, 50_000 + 10 * t, 20 + (k % 3 == 0)) for k, t in enumerate(range(0, 600, 5))]
    # a monitor that holds steady but for a flood's burst in its last sample
    monitor = [(start + t, 60_000 + (9_000 if t == 595 else 0), 30) for t in range(0, 600, 5)]
    stack.runs = {"router": [{"pid": 1, "start": start, "samples": router}],
                  "monitor": [{"pid": 2, "start": start, "samples": [(start, 1, 1)]},
                              {"pid": 3, "start": start, "samples": monitor}]}
    r = report(stack, [], {}, [], 600.0, 0)
    assert r["fd_growth"] == {"router": 0, "monitor": 0}
    # the least of 60..115 s is 50,600 KiB, of 540..595 s 55,400
    assert r["memory_growth_pct"] == {"router": pytest.approx(100 * 4_800 / 50_600, abs=0.05), "monitor": 0.0}
    # two minutes after warm-up: the least of its last quarter (150..175 s) against its first (60..85 s)
    stack.runs = {"fc": [{"pid": 4, "start": start, "samples": [(start + t, 1000 + t, 30) for t in range(0, 180, 5)]}]}
    assert report(stack, [], {}, [], 180.0, 0)["memory_growth_pct"] == {"fc": pytest.approx(100 * 90 / 1060, abs=0.05)}
    soak.write_samples(types.SimpleNamespace(runs=stack.runs, t0=100.0), tmp_path / "samples.csv")
    lines = (tmp_path / "samples.csv").read_text().splitlines()
    assert lines[0] == "t_s,process,run,pid,rss_kib,fds" and lines[1] == "0.0,fc,1,4,1000,30" and len(lines) == 37
