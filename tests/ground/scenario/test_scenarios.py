"""`cmpc scenario`: scenario files, metrics, the lockstep fast mode, and one run over the real stack."""

import json
import math
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from fc.cmpc.config import load_cmpc_config
from ground.ports import free_tcp_port
from ground.scenario import metrics
from ground.scenario import spec as scenario
from ground.scenario.lockstep import run_fast
from ground.scenario.metrics import Trajectory
from ground.scenario.spec import ScenarioError
from tests.zenoh_procs import CMPC, run_watching_dashboard

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

PAPER = ("headon", "headon-divert", "hold-pass", "hold-ballistic", "hold-line")
OWN_RADIUS = load_cmpc_config().ownship_radius_m


def test_every_paper_scenario_is_there_and_valid():
    names = {p.stem for p in scenario.available()}
    assert set(PAPER) <= names
    for name in PAPER:
        s = scenario.load(name)
        assert len(s.variants) == 2 and s.aircraft()
    headon = scenario.load("headon")  # paper (x, y, z) -> N, E, D offsets from the airborne base point
    assert headon.start_ned_m.tolist() == [0.0, 0.0, -10.0] and headon.goal_ned_m.tolist() == [2.0, 2.0, -10.0]
    assert headon.aircraft()[0].intruder.pos.tolist() == [2.0, 2.0, -10.0]
    divert = scenario.load("headon-divert").aircraft()[0].intruder.behavior
    assert divert.divert_at_s == 1.0 and divert.divert_to.tolist() == [0.0, 0.0, -11.0]


@pytest.mark.parametrize("name", PAPER)
def test_the_cmpc_never_collides_in_fast_mode(name):
    s = scenario.load(name)
    for v in s.variants:
        if v.controller != "cmpc":
            continue
        run = run_fast(s, v)
        m = metrics.compute(run.trajectory, OWN_RADIUS, scenario=name, controller=v.slug, mode="fast",
                            solver="exact")
        assert not m["collided"], (v.slug, m)
        # lockstep flies the paper's method: every tick with a plan of its own is certified optimal
        flown = [k for k in np.flatnonzero(run.trajectory.tick) if not run.trajectory.fallback[k]]
        assert all(run.trajectory.status[k] == "optimal" for k in flown)
        assert m["solver"] == "exact" and m["gap_max"] <= 1e-4 and m["nodes_p99"] >= 1
        assert m["certified_fraction"] == pytest.approx(len(flown) / m["ticks"])
        assert m["min_separation_m"] > 0.6
        assert m["duration_s"] <= s.duration_s + 1e-9
        if s.stop_when_goal_held_s is not None:  # head-on: reaches and holds its goal
            assert m["time_to_goal_s"] is not None and m["time_to_goal_s"] < s.duration_s


def test_fast_mode_is_deterministic():
    s = scenario.load("headon-divert")
    a, b = (run_fast(s, s.variant("cmpc")).trajectory for _ in range(2))
    assert len(a) == len(b)
    np.testing.assert_array_equal(a.own_pos, b.own_pos)
    np.testing.assert_array_equal(a.u, b.u)


def _hand_made() -> Trajectory:
    # Ownship: (0,0,0) -> (3,0,0) -> (3,4,0) at t = 0, 1, 2; goal (3,4,0); intruder still at (3,1,0), r 0.3.
    own = np.array([[0.0, 0, 0], [3, 0, 0], [3, 4, 0]])
    intr = np.array([[[3.0, 1, 0]]] * 3)
    return Trajectory(t_s=np.array([0.0, 1, 2]), own_pos=own, own_vel=np.zeros((3, 3)),
                      goal=np.tile([3.0, 4, 0], (3, 1)), intruder_ids=["x"], intruder_radius_m=np.array([0.3]),
                      intruder_pos=intr, intruder_vel=np.zeros((3, 1, 3)), tick=np.array([True, False, True]),
                      u=np.zeros((3, 3)), solve_ms=np.array([2.0, math.nan, 4.0]),
                      status=["optimal", "", "fallback"], fallback=["", "", "hover"], mode=["OFFBOARD"] * 3)


def test_metrics_on_a_hand_made_trajectory():
    m = metrics.compute(_hand_made(), 0.3, scenario="s", controller="c", mode="fast")
    assert m["collided"] is False                      # nearest: 1 m at t = 1 (> 0.6)
    assert m["min_separation_m"] == pytest.approx(1.0)
    assert m["min_clearance_m"] == pytest.approx(0.4)
    assert m["time_to_goal_s"] == pytest.approx(1.0 + (4.0 - 0.1) / 4.0)  # 0.1 m crossed between t = 1 and 2
    assert m["mean_goal_deviation_m"] == pytest.approx((5.0 + 4.0 + 0.0) / 3)
    assert m["max_goal_deviation_m"] == pytest.approx(5.0)
    assert m["path_length_m"] == pytest.approx(7.0)
    assert m["solve_ms_p50"] == pytest.approx(3.0) and m["fallbacks"] == 1 and m["ticks"] == 2
    assert m["duration_s"] == 2.0
    close = _hand_made()
    close.own_pos[1] = [3.0, 0.5, 0.0]                 # 0.5 m from the intruder: a collision
    assert metrics.compute(close, 0.3, scenario="s", controller="c", mode="fast")["collided"] is True


def test_trajectory_csv_round_trip(tmp_path):
    t = _hand_made()
    t.write_csv(tmp_path / "t.csv")
    back = Trajectory.read_csv(tmp_path / "t.csv", {"x": 0.3})
    np.testing.assert_allclose(back.own_pos, t.own_pos)
    np.testing.assert_allclose(back.intruder_pos, t.intruder_pos)
    assert back.fallback == t.fallback and back.tick.tolist() == t.tick.tolist()


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.replace('duration_s = 10.0', 'duration_s = "ten"'), "[scenario] duration_s: expected a number"),
    (lambda d: d.replace('[ownship]', '[ownship]\nspeed = 3'), "[ownship] speed: unknown key"),
    (lambda d: d.replace('goal = [2.0, 2.0, 0.0]', 'goal = [2.0, 2.0]'), "[ownship] goal: expected a list of 3"),
    (lambda d: d.replace('controller = "mpc"', 'controller = "pid"'), "[controllers[0]] controller: expected one of"),
    (lambda d: d.replace('speed_m_s = 1.0 ', 'speed_m_s = -1.0 '), "[intruders[0]] speed_m_s: must be within"),
    (lambda d: d.replace('claim = "less-perturbed"', 'claim = "better"'), "[scenario] claim: expected one of"),
    (lambda d: d.replace('name = "headon"', 'name = "../elsewhere"'), "[scenario] name: expected a string matching"),
    (lambda d: d.replace('id = "intruder-1"', 'id = "ownship-0"'), "intruder id 'ownship-0' is reserved"),
    (lambda d: d.replace('base_ned_m = [0.0, 0.0, -10.0]', 'base_ned_m = [0.0, 0.0, 1.0]'),
     "[ownship] start: must be in the air"),
])
def test_bad_scenario_files_are_refused_naming_the_key(tmp_path, edit, message):
    text = edit(scenario.resolve("headon").read_text())
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=message.replace("[", r"\[").replace("]", r"\]")):
        scenario.load(str(path))


@pytest.mark.integration
def test_list_shows_the_shipped_scenarios_and_your_own_and_says_why_one_does_not_load(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "crossing.toml").write_text(scenario.resolve("headon").read_text().replace('name = "headon"',
                                                                                       'name = "my-crossing"'))
    (mine / "broken.toml").write_text("[scenario\n")
    r = subprocess.run([*CMPC, "scenario", "list", str(mine)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    shipped, yours = r.stdout.split("yours:")
    assert "  headon " in shipped and "  swap-8 " in shipped and "mine" not in shipped
    assert f"{mine / 'crossing.toml'}" in yours and f"{mine / 'broken.toml'}: does not load" in yours


def test_cli_run_writes_the_outputs_and_rejects_unknown_names(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([*CMPC, "scenario", "run", "hold-pass", "--out", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    keys = {"scenario", "controller", "mode", "collided", "min_separation_m", "time_to_goal_s",
            "mean_goal_deviation_m", "max_goal_deviation_m", "path_length_m", "solve_ms_p50", "solve_ms_p99",
            "fallbacks", "duration_s"}
    assert keys <= set(m) and m["scenario"] == "hold-pass" and m["controller"] == "cmpc-ballistic"
    assert m["solver"] == "exact" and m["certified_fraction"] == 1.0 and m["gap_max"] <= 1e-4  # the default
    assert (out / "trajectory.png").stat().st_size > 10_000
    assert (out / "trajectory.csv").read_text().count("\n") == 1002  # header + t = 0 + 20 s at 50 Hz
    bad = subprocess.run([*CMPC, "scenario", "run", "nowhere"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no scenario named 'nowhere'" in bad.stderr
    bad = subprocess.run([*CMPC, "scenario", "run", "headon", "--solver", "best"], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "invalid choice: 'best'" in bad.stderr
    for args, words in ((["--monitor", "127.0.0.1:8080"], "--monitor needs --mode sitl"),
                        (["--mode", "sitl", "--monitor", "8080"], "--monitor: expected HOST:PORT")):
        bad = subprocess.run([*CMPC, "scenario", "run", "headon", *args], capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and words in bad.stderr, bad.stderr


def test_cli_run_flies_the_comparators_in_fast_mode_only(tmp_path):
    """The oracle and an autopilot's own avoidance as named controllers of `cmpc scenario run`."""
    out = tmp_path / "px4"
    r = subprocess.run([*CMPC, "scenario", "run", "headon", "--controller", "px4-land", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["label"] == "px4-land" and not m["collided"] and m["ticks"] == 0  # no offboard controller ticked
    bad = subprocess.run([*CMPC, "scenario", "run", "headon", "--controller", "oracle", "--mode", "sitl"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "fast mode only" in bad.stderr


def test_paper_report_states_each_claim(tmp_path):
    out = tmp_path / "paper"
    r = subprocess.run([*CMPC, "scenario", "paper", "--only", "hold-pass", "--solver", "fast", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    report = (out / "report.md").read_text()
    assert "solver `fast`" in report
    assert all(m["solver"] == "fast" for m in json.loads((out / "metrics.json").read_text()))
    assert "| hold-pass | MPC (ballistic) |" in report and "| hold-pass | CMPC {no intruder, ballistic} |" in report
    assert "smaller mean deviation from its hold point" in report
    assert any(f"**{v}** by this run" in report for v in ("supported", "partly supported", "not supported"))
    assert (out / "hold-pass.png").stat().st_size > 10_000 and "![hold-pass](hold-pass.png)" in report
    assert r.stderr.count("done") == 2  # one progress line per run


def test_unwritable_output_is_a_clear_error():
    r = subprocess.run([*CMPC, "scenario", "run", "hold-pass", "--out", "/proc/no-such-dir"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 1 and "cmpc scenario: /proc/no-such-dir" in r.stderr and "Traceback" not in r.stderr


def test_headon_over_the_real_stack_heard_over_zenoh_adsb_or_remote_id(tmp_path):
    """`--mode sitl`: router, sitl, fc and traffic as processes; a clean run and its outputs; the
    monitor's dashboard (--monitor) shows the vehicle, the intruder and the CMPC's plans meanwhile;
    the same heard only over ADS-B, or only over Remote ID, keeps its separation."""
    out, http = tmp_path / "sitl", free_tcp_port()
    code, err, seen = run_watching_dashboard(
        ["scenario", "run", "headon", "--mode", "sitl", "--out", str(out), "--monitor", f"127.0.0.1:{http}"], http, {
            "vehicle": lambda snap: any(v["mode"] == "Offboard" for v in snap["vehicles"]),
            "intruder": lambda snap: any(t["id"] == "intruder-1" and t["distance_m"] is not None
                                         for t in snap["traffic"]),
            "plan": lambda snap: any(len(p["horizons"]) == 2 for p in snap["plans"]),  # nominal + one contingency
        }, timeout_s=120)
    assert code == 0, err[-3000:]
    assert seen == {"vehicle", "intruder", "plan"}, seen
    m = json.loads((out / "metrics.json").read_text())
    assert m["mode"] == "sitl" and m["time_to_goal_s"] is not None
    assert not m["collided"], m
    assert m["start_skew_s"] < 0.1  # the intruder began at t = 0, with the ownship
    # the same encounter in lockstep agrees with the real stack
    s = scenario.load("headon")
    fast = metrics.compute(run_fast(s, s.variant("cmpc")).trajectory, OWN_RADIUS, scenario="headon",
                           controller="cmpc", mode="fast")
    assert abs(m["min_separation_m"] - fast["min_separation_m"]) <= 0.15, (m, fast)
    # Time to goal only in real time: a starved run (a stalled machine: ticks 1.8 s apart once) flies
    # late inputs and is no image of lockstep; the run says so (metrics.json "starved", a warning).
    assert m["max_tick_gap_s"] >= 0.09 and 0.0 <= m["max_telemetry_age_s"] < 10.0  # ticks are 0.1 s apart
    assert fast["time_to_goal_s"] is not None, fast
    if not m["starved"]:
        assert abs(m["time_to_goal_s"] - fast["time_to_goal_s"]) <= 0.5, (m, fast)
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(out / "flight.tlog"))
    types = set()
    while (msg := tlog.recv_match()) is not None:
        types.add(msg.get_type())
    assert {"HEARTBEAT", "LOCAL_POSITION_NED"} <= types
    for name in ("router", "sitl", "fc", "traffic"):
        assert (out / "logs" / f"{name}.log").exists()
    assert not _processes_mentioning(str(out)), "processes left behind"
    # heard only through the vehicle's ADS-B receiver, or only its Remote ID relays (10 Hz each: MAVSDK's
    # Transponder and MAVLink-direct plugins), it keeps the separation of this run over Zenoh (50 Hz)
    for source, kind, tolerance in (("mavlink", "adsb", 0.05), ("remote-id", "remote-id", 0.1)):
        heard = tmp_path / source
        proc = subprocess.run([*CMPC, "scenario", "run", "headon", "--mode", "sitl", "--traffic-source", source,
                               "--out", str(heard)], capture_output=True, text=True, timeout=240)
        assert proc.returncode == 0, proc.stderr[-3000:]
        a = json.loads((heard / "metrics.json").read_text())
        assert not a["collided"] and a["traffic_source"] == source
        fc_summary = json.loads((heard / "logs" / "fc.log").read_text().strip().splitlines()[-1])
        assert set(fc_summary["traffic_by_source"]) == {kind}
        if not (m["starved"] or a["starved"]):  # a stalled machine flies late inputs (metrics.json says so)
            assert abs(a["min_separation_m"] - m["min_separation_m"]) <= tolerance, (source, a, m)


def test_a_terminated_sitl_run_stops_every_process_it_started(tmp_path):
    """SIGTERM to `cmpc scenario run --mode sitl` (a CI timeout, a supervisor): nothing is left behind."""
    out = tmp_path / "term"
    proc = subprocess.Popen([*CMPC, "scenario", "run", "headon", "--mode", "sitl", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    children: set[int] = set()
    try:
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline and len(children) < 3:  # router, sitl, fc
            children |= _children(proc.pid)
            time.sleep(0.2)
        assert len(children) >= 3, children
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 143  # 128 + SIGTERM, as a shell reports it
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(Path(f"/proc/{pid}").exists() for pid in children):
        time.sleep(0.1)
    assert not [pid for pid in children if Path(f"/proc/{pid}").exists()], "processes left behind"


def _children(pid: int) -> set[int]:
    try:
        return {int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()}
    except OSError:
        return set()


def _processes_mentioning(text: str) -> list[str]:
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue  # gone meanwhile
        if text in args and "pytest" not in args:
            found.append(args)
    return found


def test_a_part_that_fails_stops_the_run_and_names_its_log(tmp_path):
    import time

    from ground.launch import ProcessError, Supervisor

    class NoId:  # a description whose command line lacks --id: cmpc traffic exits 2 at once
        def argv(self):
            return ["traffic", "--behavior", "line"]

    procs = Supervisor(tmp_path)
    procs.start("traffic", NoId())
    with pytest.raises(ProcessError, match=r"cmpc traffic exited early with code 2; see .*traffic\.log"):
        for _ in range(400):
            procs.check_alive()
            time.sleep(0.05)
    assert procs.stop_all() == {"traffic": 2}
    assert "give --id and --behavior" in (tmp_path / "traffic.log").read_text()


def test_a_run_says_what_its_seed_changes(tmp_path):
    """The shipped scenarios have no noise: any seed flies them the same, and a run says so; a noisy
    intruder or a noisy vehicle file is what a seed moves."""
    import dataclasses

    from sitl.config import load_vehicle_config

    vcfg = load_vehicle_config()
    assert scenario.load("headon").seeded(vcfg) == []
    noisy = tmp_path / "noisy.toml"
    noisy.write_text(scenario.resolve("headon").read_text().replace(
        "speed_m_s = 1.0 ", "pos_noise_m = 0.1\nspeed_m_s = 1.0 ", 1))
    assert scenario.load(str(noisy)).seeded(vcfg) == ["intruder-1's report noise and drops"]
    shaky = dataclasses.replace(vcfg, noise=dataclasses.replace(vcfg.noise, position_m=0.01))
    assert scenario.load("headon").seeded(shaky) == ["the vehicle's measurement noise"]
