"""Several ownships: the scenario files, the lockstep runner of them all, the cooperative
controller's priority rule, and the metrics of a run as a whole."""

import dataclasses
import json
import subprocess

import numpy as np
import pytest

from fc.cmpc.config import load_cmpc_config
from fc.core import ControlCore, HeardPlan
from fc.tracks import Track
from ground.scenario import metrics
from ground.scenario import spec as scenario
from ground.scenario.lockstep import run_fast
from ground.scenario.metrics import Trajectory
from ground.scenario.spec import ScenarioError
from tests.zenoh_procs import CMPC, run_watching_dashboard

CFG = load_cmpc_config()


def test_the_fleet_scenarios_load_and_fly_the_cooperative_cmpc_by_default():
    for name, n in (("swap-2", 2), ("swap-4", 4), ("swap-8", 8)):
        s = scenario.load(name)
        assert s.fleet and len(s.ownships) == n and s.variant().controller == "cmpc-cooperative"
        starts = np.array([o.start_ned_m for o in s.ownships])
        goals = np.array([o.goal_ned_m for o in s.ownships])
        assert goals == pytest.approx(2 * s.base_ned_m - starts)  # each to the opposite point
    for name in ("crossing-4", "mixed-4"):
        s = scenario.load(name)
        assert len(s.ownships) == 4 and s.variant().controller == "cmpc-cooperative"
    assert [a.intruder.id for a in scenario.load("mixed-4").aircraft()] == ["pursuer"]  # one that does not cooperate
    assert not any(s.fleet for s in scenario.load_many())  # the paper's runs are the single-ownship ones


@pytest.mark.parametrize(("change", "message"), [
    (lambda t: t.replace('id = "ownship-1"', 'id = "ownship-0"'), "two with the same id"),
    (lambda t: t[:t.index("[[ownships]]", t.index("[[ownships]]") + 1)] + t[t.index("[[controllers]]"):],
     "two or more"),
    (lambda t: t.replace("goal = [-2.0, 0.0, 0.0]", "goal = [-2.0, 0.0, 12.0]"), "must be in the air"),
])
def test_bad_fleet_files_are_refused_naming_the_key(tmp_path, change, message):
    path = tmp_path / "bad.toml"
    path.write_text(change(scenario.resolve("swap-2").read_text()))
    with pytest.raises(ScenarioError, match=message):
        scenario.load(str(path))


def test_a_fleet_scenario_carries_its_controller_settings_under_the_command_line(tmp_path):
    import argparse

    from ground.scenario.options import controller_config

    s = scenario.load("swap-8")
    assert s.controller == {"max_speed_m_s": 2.5} and s.controller_config().max_speed_m_s == 2.5
    assert CFG.max_speed_m_s == 0.0  # configs/cmpc.toml itself has no limit

    def args(*sets, config=None, preset=None):
        return argparse.Namespace(config=config, preset=preset, overrides=list(sets))

    assert controller_config(args(), s).max_speed_m_s == 2.5
    assert controller_config(args("max_speed_m_s=0"), s).max_speed_m_s == 0.0  # --set has the last word
    other = tmp_path / "cmpc.toml"
    other.write_text(CFG.replace({"max_speed_m_s": 4.0, "safety_margin_m": 0.2}).to_toml())
    mine = controller_config(args(config=str(other)), s)
    assert (mine.max_speed_m_s, mine.safety_margin_m) == (2.5, 0.2)  # the scenario's over the file's
    assert controller_config(args(), scenario.load("headon")) == CFG
    robust = controller_config(args("disturbance_gain=0.1", preset="robust"), s)  # the preset under the rest
    assert (robust.tracker, robust.uncertainty_sigmas, robust.disturbance_gain, robust.max_speed_m_s) == \
        ("kalman", 1.0, 0.1, 2.5)


@pytest.mark.parametrize(("section", "message"), [
    ("[controller]\nmax_speed = 2.5\n", "\\[controller\\] max_speed: unknown key"),
    ("[controller]\nmax_speed_m_s = -1.0\n", "\\[controller\\] max_speed_m_s: .*0"),
    ("[controller]\nclearance = \"l2\"\n", "\\[controller\\] clearance"),
])
def test_bad_controller_settings_are_refused_naming_the_key(tmp_path, section, message):
    text = scenario.resolve("swap-2").read_text()
    start = text.index("[controller]")
    text = text[:start] + section + text[text.index("[[ownships]]"):]
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(ScenarioError, match=message):
        scenario.load(str(tmp_path / "bad.toml"))
    single = scenario.resolve("headon").read_text() + "\n[controller]\nmax_speed_m_s = 2.5\n"
    (tmp_path / "single.toml").write_text(single)
    with pytest.raises(ScenarioError, match="controller: unknown section"):  # the paper's runs fly its tuning
        scenario.load(str(tmp_path / "single.toml"))


def test_the_cooperative_controller_needs_others_that_publish_plans(tmp_path):
    text = scenario.resolve("headon").read_text().replace('controller = "cmpc"\n', 'controller = "cmpc-cooperative"\n')
    (tmp_path / "single.toml").write_text(text)
    with pytest.raises(ScenarioError, match="needs \\[\\[ownships\\]\\]"):
        scenario.load(str(tmp_path / "single.toml"))


def test_priority_by_id_decides_who_yields():
    core = ControlCore(CFG, "cmpc-cooperative", ("constant-velocity",), deadline_ms=None, own_id="ownship-1")
    plan = HeardPlan(1_000_000, 0.1, np.array([[0.0, 0.1 * k, -10.0] for k in range(31)]), cooperative=True)
    tracks = [Track(i, 1_000_000, 1_000_000, np.array([0.0, 0.0, -10.0]), np.array([0.0, 1.0, 0.0]), 0.3, None)
              for i in ("ownship-0", "ownship-2")]
    tick = core.tick(np.array([3.0, 0, -10, 0, 0, 0, 0, 0]), np.array([3.0, 0, -10]), tracks, at_us=1_100_000,
                     plans={"ownship-0": plan, "ownship-2": plan})
    by_id = {i.id: i.plan for i in tick.intruders}
    assert not by_id["ownship-0"].yields and by_id["ownship-2"].yields  # the greater id gives way
    assert by_id["ownship-0"].lead_s == pytest.approx(0.1)
    nominal = next(h for h in tick.decision.plan.horizons if h.name == "nominal")
    assert [o.id for o in nominal.obstacles] == ["ownship-0"]  # who yields is not held by our nominal horizon
    contingency = next(h for h in tick.decision.plan.horizons if h.name == "constant-velocity")
    assert sorted(o.id for o in contingency.obstacles) == ["ownship-0", "ownship-2"]  # every one, as intruders
    # an aircraft whose controller does not cooperate does not yield, whatever its id
    alone = dataclasses.replace(plan, cooperative=False)
    tick = core.tick(np.array([3.0, 0, -10, 0, 0, 0, 0, 0]), np.array([3.0, 0, -10]), tracks, at_us=1_100_000,
                     plans={"ownship-0": plan, "ownship-2": alone})
    assert not {i.id: i.plan for i in tick.intruders}["ownship-2"].yields


def _head_on(me: str, other: str, x: float, v: float, cfg):
    """``me`` at north ``x`` flying ``v`` m/s toward ``other`` (mirrored, level, its plan straight on)."""
    core = ControlCore(cfg, "cmpc-cooperative", ("constant-velocity",), deadline_ms=None, own_id=me)
    plan = HeardPlan(1_000_000, 0.1, np.array([[-x - v * 0.1 * k, 0.0, -10.0] for k in range(31)]), cooperative=True)
    track = Track(other, 1_000_000, 1_000_000, np.array([-x, 0.0, -10.0]), np.array([-v, 0.0, 0.0]), 0.3, None)
    tick = core.tick(np.array([x, 0, -10, v, 0, 0, 0, 0]), np.array([-x, 0, -10]), [track], at_us=1_000_000,
                     plans={other: plan})
    assert tick.decision.fallback is None
    return {h.name: h.x[:, :3] for h in tick.decision.plan.horizons}, tick.decision.plan


def test_cooperative_aircraft_pass_on_the_vertical_sides_their_priority_gives_them():
    from fc.cmpc.predictors import Intruder, PublishedPlan, vertical_sense

    def intruder(plan):
        return Intruder("x", np.zeros(3), np.zeros(3), 0.3, 2.0, plan)

    pts = np.zeros((31, 3))
    assert vertical_sense(intruder(None)) == 0
    assert vertical_sense(intruder(PublishedPlan(pts, 0.1, 0.0))) == 0  # does not cooperate: no agreed side
    assert vertical_sense(intruder(PublishedPlan(pts, 0.1, 0.0, yields=True, cooperative=True))) == 1  # above it
    assert vertical_sense(intruder(PublishedPlan(pts, 0.1, 0.0, cooperative=True))) == -1  # below the one first

    # a symmetric head-on: without the rule both choose the same way out (the mirror); with it the
    # one with priority keeps above and the other below, every horizon
    passing = slice(8, 13)
    for sense_m in (0.0, 1.0):
        cfg = CFG.replace({"vertical_sense_m": sense_m})
        first, plan0 = _head_on("ownship-0", "ownship-1", -3.0, 2.0, cfg)
        second, _ = _head_on("ownship-1", "ownship-0", 3.0, -2.0, cfg)
        gap = min(float(np.linalg.norm(a - b, axis=1).min()) for a in (p[passing] for p in first.values())
                  for b in (q[passing] for q in second.values()))
        if sense_m == 0.0:
            assert gap < 2 * CFG.ownship_radius_m  # each planned where the other planned too
            continue
        assert gap > 2 * CFG.ownship_radius_m
        assert max(p[passing, 2].max() for p in first.values()) < min(q[passing, 2].min() for q in second.values())
        region = next(o for h in plan0.horizons for o in h.obstacles if h.name != "nominal")
        assert region.safety_margin_m == pytest.approx(CFG.safety_margin_m + 1.0
                                                + (np.sqrt(3) - 1) * 0.6)  # grown by the sense ...
        assert region.predicted_ned_m[0, 2] == pytest.approx(-10.0 + 1.0)  # ... about a centre moved down by as much


@pytest.mark.parametrize("controller", ["mpc", "cmpc", "cmpc-cooperative"])
def test_a_fallback_flies_a_horizon_that_holds_every_intruder(controller):
    from fc.cmpc.controller import Controller

    c = Controller(CFG, controller, ("constant-velocity",))
    spec = c.solver.horizons[c._contingency]  # noqa: SLF001 - the choice under test
    assert spec.predictor is not None and (spec.name != "nominal" or controller == "mpc")


def test_swap_4_in_lockstep_without_collision_or_deadlock():
    s = scenario.load("swap-4")
    run = run_fast(s, s.variant())
    per = {oid: metrics.compute(t, CFG.ownship_radius_m, scenario="swap-4", controller="c", mode="fast")
           for oid, t in run.trajectories.items()}
    m = metrics.fleet(per, run.trajectories, CFG.ownship_radius_m, scenario="swap-4", controller="c", mode="fast")
    assert not m["collided"] and m["nmac_count"] == 0 and not m["deadlock"], m
    assert m["time_to_all_goals_s"] is not None and m["min_separation_m"] > 2 * CFG.ownship_radius_m
    assert 1.0 <= m["path_ratio_mean"] < 1.3 and [o["id"] for o in m["ownships"]] == [o.id for o in s.ownships]
    first = run.trajectories["ownship-0"]  # the others, in the first one's view
    assert first.intruder_ids == ["ownship-1", "ownship-2", "ownship-3"]


@pytest.mark.integration  # `cmpc scenario run` as a process
def test_swap_2_the_cooperative_cmpc_flies_straighter_than_the_cmpc_that_does_not_listen(tmp_path):
    out = {}
    for controller in ("cmpc", "cmpc-cooperative"):
        proc = subprocess.run([*CMPC, "scenario", "run", "swap-2", "--controller", controller,
                               "--out", str(tmp_path / controller)], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        out[controller] = json.loads((tmp_path / controller / "metrics.json").read_text())
        assert load_cmpc_config(tmp_path / controller / "cmpc.toml").max_speed_m_s == 2.5  # the scenario's own
        assert (tmp_path / controller / "trajectory.png").stat().st_size > 10_000
    coop, alone = out["cmpc-cooperative"], out["cmpc"]
    assert not coop["collided"] and not coop["deadlock"]
    assert coop["path_ratio_mean"] < alone["path_ratio_mean"], (coop, alone)  # the two mirror each other alone


def _traj(dist):
    t = np.arange(len(dist)) * 0.1
    pos = np.stack([np.asarray(dist, float), np.zeros(len(dist)), np.full(len(dist), -10.0)], 1)
    n = len(t)
    return Trajectory(t_s=t, own_pos=pos, own_vel=np.zeros((n, 3)), goal=np.tile([0.0, 0.0, -10.0], (n, 1)),
                      intruder_ids=[], intruder_radius_m=np.zeros(0), intruder_pos=np.zeros((n, 0, 3)),
                      intruder_vel=np.zeros((n, 0, 3)), tick=np.zeros(n, bool), u=np.zeros((n, 3)),
                      solve_ms=np.full(n, np.nan), status=[""] * n, fallback=[""] * n, mode=[""] * n)


def test_a_deadlock_is_no_progress_for_5_s_away_from_the_goal():
    assert metrics.deadlocked(_traj([3.0] * 60))                               # 6 s waiting at 3 m
    assert not metrics.deadlocked(_traj([3.0] * 40))                           # 4 s only
    assert not metrics.deadlocked(_traj(np.linspace(3.0, 0.0, 60)))            # on its way
    assert not metrics.deadlocked(_traj([0.05] * 80))                          # at its goal, holding it
    assert metrics.deadlocked(_traj(3.0 + 0.04 * np.sin(np.arange(80))))       # circling without getting closer
    held = 0.05 + 0.07 * (np.arange(80) % 2)                                   # 0.05-0.12 m: at the goal, wobbling
    assert not metrics.deadlocked(_traj(held))
    jittered = _traj([2.0] * 100)                                              # 10 s stuck, ticks not evenly spaced
    jittered.t_s = jittered.t_s + np.random.default_rng(1).uniform(-0.02, 0.02, 100)
    jittered.t_s.sort()
    assert metrics.deadlocked(jittered)


@pytest.mark.integration
def test_swap_2_over_real_processes_seen_by_the_monitor(tmp_path):
    """`--mode sitl`: a router, two `cmpc sitl --instance i`, two `cmpc fc --instance i`; the monitor's
    dashboard shows both vehicles and both plans meanwhile; no collision, no deadlock."""
    from ground.ports import free_tcp_port

    out, http = tmp_path / "sitl", free_tcp_port()
    code, err, seen = run_watching_dashboard(
        ["scenario", "run", "swap-2", "--mode", "sitl", "--out", str(out), "--monitor", f"127.0.0.1:{http}"], http, {
            "vehicles": lambda snap: len([v for v in snap["vehicles"] if v["mode"] == "Offboard"]) == 2,
            "plans": lambda snap: {p["id"] for p in snap["plans"]} == {"ownship-0", "ownship-1"},
        })
    assert code == 0, err[-3000:]
    assert seen == {"vehicles", "plans"}, seen
    m = json.loads((out / "metrics.json").read_text())
    assert m["mode"] == "sitl" and not m["collided"] and not m["deadlock"] and m["time_to_all_goals_s"] is not None
    assert [o["id"] for o in m["ownships"]] == ["ownship-0", "ownship-1"]
    assert set(m["cpu_share"]) >= {"sitl-0", "sitl-1", "fc-0", "fc-1"}
    for name in ("sitl-0", "sitl-1", "fc-0", "fc-1", "router"):
        assert (out / "logs" / f"{name}.log").exists()


def test_a_published_plan_is_flown_around_only_when_it_is_the_aircrafts_own_nominal_plan():
    from broadcast import wire

    pts = tuple((0.0, 0.1 * k, -10.0) for k in range(31))

    def msg(**kw):
        base = dict(id="ownship-0", t_us=5, status="optimal", fallback=None, solve_ms=1.0, u0=(0.0, 0.0, 0.5),
                    goal_ned_m=(0.0, 3.0, -10.0), nearest_intruder_m=None,
                    horizons=(("nominal", pts), ("constant-velocity", pts)), plan_t_us=7, dt_s=0.1,
                    controller="cmpc-cooperative")
        return wire.decode_plan(wire.PlanMessage(**(base | kw)).encode(), "ownship-0")

    heard = HeardPlan.from_message(msg())
    assert heard.t0_us == 7 and heard.dt_s == 0.1 and heard.cooperative and heard.pos_ned_m.shape == (31, 3)
    assert not HeardPlan.from_message(msg(controller="cmpc")).cooperative
    assert HeardPlan.from_message(msg(fallback="previous-contingency", status="fallback")) is None
    assert HeardPlan.from_message(msg(fallback="hover", status="fallback")) is None
    assert HeardPlan.from_message(msg(fallback="recovery", status="fallback")).t0_us == 7  # made this tick
    assert HeardPlan.from_message(msg(horizons=(("constant-velocity", pts),))) is None  # an MPC's
    assert HeardPlan.from_message(msg(dt_s=None)) is None
