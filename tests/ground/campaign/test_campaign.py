"""`cmpc campaign`: the encounter model and its sampler, the intervals, and campaigns that give the
same records on one worker, two, or Ray, and after a SIGTERM and --resume."""

import dataclasses
import json
import math
import signal
import subprocess

import numpy as np
import pytest
from scipy import stats

from ground.campaign import report
from ground.campaign.model import ModelError, load_model, sample, straight_path
from ground.campaign.run import TIMING_KEYS
from tests.zenoh_procs import CMPC, stop_batch_after

MODEL = load_model()


def test_an_encounter_is_a_function_of_model_seed_and_index():
    a, b = sample(MODEL, 7, 42), sample(MODEL, 7, 42)
    assert a.params == b.params and a.intruders == b.intruders and a.wind == b.wind
    assert np.array_equal(a.goal_ned_m, b.goal_ned_m)
    assert sample(MODEL, 7, 43).params != a.params and sample(MODEL, 8, 42).params != a.params
    for _ in range(5):  # what was drawn before does not matter
        sample(MODEL, 7, 1)
    assert sample(MODEL, 7, 42).params == a.params


def test_the_sampler_matches_its_distributions():
    draws = [sample(MODEL, 3, k) for k in range(3000)]
    count = np.array([e.params["intruders"] for e in draws])
    expected = np.array([0.6, 0.25, 0.1, 0.05]) * len(draws)
    observed = np.array([(count == c).sum() for c in (1, 2, 3, 4)])
    assert stats.chisquare(observed, expected).pvalue > 1e-3
    task = np.array([e.params["task"] == "transit" for e in draws])
    assert abs(task.mean() - 0.7) < 4 * math.sqrt(0.21 / len(draws))
    speed = [e.params["i1_speed_m_s"] for e in draws]
    assert stats.kstest(speed, stats.uniform(loc=0.5, scale=1.5).cdf).pvalue > 1e-3
    hmd = [e.params["i1_hmd_m"] for e in draws if e.params["i1_hmd_m"] is not None]  # pursuers have none
    assert stats.kstest(hmd, stats.uniform(loc=0.0, scale=1.5).cdf).pvalue > 1e-3
    vmd = np.array([e.params["i1_vmd_m"] for e in draws if e.params["i1_vmd_m"] is not None])  # N(0, 0.3) in [-1, 1]
    truncated = stats.truncnorm(-1 / 0.3, 1 / 0.3, loc=0.0, scale=0.3)
    assert vmd.min() >= -1 and vmd.max() <= 1 and stats.kstest(vmd, truncated.cdf).pvalue > 1e-3
    behaviors = [e.params["i1_behavior"] for e in draws]
    observed = np.array([behaviors.count(b) for b in ("line", "divert", "pursuit")])
    assert stats.chisquare(observed, np.array([0.65, 0.25, 0.1]) * len(draws)).pvalue > 1e-3
    wind = [e.wind["speed_m_s"] for e in draws]
    assert stats.kstest(wind, stats.uniform(loc=0.0, scale=3.0).cdf).pvalue > 1e-3


def test_a_surveillance_profile_changes_the_reports_and_nothing_else():
    from ground.campaign.model import load_profiles, profile_dists

    profiles = load_profiles()
    assert set(profiles) == {"zenoh", "adsb", "remote-id"}
    rid = profile_dists(profiles["remote-id"], "remote-id")
    for k in range(200):
        a, b = sample(MODEL, 5, k), sample(MODEL, 5, k, surveillance=rid)
        same = {n: v for n, v in a.params.items() if not n.startswith("surveillance_")}
        assert same == {n: v for n, v in b.params.items() if not n.startswith("surveillance_")}
        assert a.wind == b.wind and np.array_equal(a.goal_ned_m, b.goal_ned_m)
        strip = ("rate_hz", "latency_s", "pos_noise_m", "vel_noise_m_s", "drop_probability")
        assert [{n: v for n, v in i.items() if n not in strip} for i in a.intruders] == \
            [{n: v for n, v in i.items() if n not in strip} for i in b.intruders]
        p = b.params
        assert p["surveillance_rate_hz"] == 1.0 and 0 <= p["surveillance_latency_s"] <= 1.0
        assert 0 <= p["surveillance_position_noise_m"] <= 0.5 and 0 <= p["surveillance_drop_probability"] <= 0.3
        assert all(i["rate_hz"] == 1.0 and i["pos_noise_m"] == p["surveillance_position_noise_m"] for i in b.intruders)


def test_a_bad_surveillance_profile_is_refused_with_its_name_and_key(tmp_path):
    from fc.cmpc.config import CmpcConfig
    from ground.campaign.model import load_profiles
    from ground.campaign.run import CampaignError, new_campaign

    bad = tmp_path / "s.toml"
    bad.write_text('[fast]\nrate_hz = {dist = "const", value = 100.0}\n')
    with pytest.raises(ModelError, match=r"\[fast\]: a profile gives rate_hz, latency_s"):
        load_profiles(bad)
    full = "".join(f'{k} = {{dist = "const", value = 0.1}}\n' for k in
                   ("latency_s", "position_noise_m", "velocity_noise_m_s", "drop_probability"))
    bad.write_text('[fast]\nrate_hz = {dist = "const", value = 100.0}\n' + full)
    with pytest.raises(ModelError, match=r"\[fast\]\.rate_hz: values must be within \[0.5, 50\]"):
        load_profiles(bad)
    with pytest.raises(CampaignError, match="--surveillance: expected one of zenoh, adsb, remote-id"):
        new_campaign(None, 0, 3, ("none",), "constant-velocity", CmpcConfig(), "sonar")
    c = new_campaign(None, 0, 3, ("none",), "constant-velocity", CmpcConfig(), "adsb")
    from ground.campaign.run import Campaign
    back = Campaign.from_json(json.loads(json.dumps(c.to_json())))
    assert back == c and back.surveillance["name"] == "adsb" and back.profile["rate_hz"].sample(None) == 2.0


def _flown_at(entry: dict, t: float) -> np.ndarray:
    """Where the traffic simulation has the intruder of ``entry`` at ``t`` (it starts at rest)."""
    from ground.traffic.sim import STEP_S
    from ground.traffic.spec import intruder_from_spec

    intruder = intruder_from_spec(entry, "test").intruder
    steps = int(round(t / STEP_S))
    for k in range(steps):
        intruder.step(k * STEP_S, STEP_S)
    before = intruder.pos.copy()
    intruder.step(steps * STEP_S, STEP_S)
    return before + (intruder.pos - before) * (t - steps * STEP_S) / STEP_S


def test_the_geometry_meets_its_miss_distances_on_the_nominal_paths():
    for k in range(120):
        e = sample(MODEL, 11, k)  # the default nominal path: straight at nominal_speed_m_s, then at rest
        p = e.params
        path = straight_path(e.start_ned_m, e.goal_ned_m, 1.0, e.duration_s)
        for j, intr in enumerate(e.intruders, 1):
            if intr["behavior"] == "pursuit":
                assert p[f"i{j}_hmd_m"] is None and p[f"i{j}_nominal_min_m"] is None
                continue
            t = p[f"i{j}_time_to_cpa_s"]
            at = _flown_at(intr, t) - path.at(t)[0]  # as the simulated intruder flies, accelerating
            assert math.hypot(at[0], at[1]) == pytest.approx(p[f"i{j}_hmd_m"], abs=1e-6)
            assert -at[2] == pytest.approx(p[f"i{j}_vmd_m"], abs=1e-6)
            if intr["behavior"] == "line":  # the closest approach over the flight is at most the CPA's
                assert p[f"i{j}_nominal_min_m"] <= math.hypot(p[f"i{j}_hmd_m"], p[f"i{j}_vmd_m"]) + 1e-6
        if p["task"] == "hold":
            assert p["transit_distance_m"] is None and np.array_equal(e.goal_ned_m, e.start_ned_m)


@pytest.mark.integration
def test_a_flown_unmitigated_encounter_meets_its_nominal_closest_approach():
    from fc.cmpc.config import load_cmpc_config
    from ground.campaign import run as campaign

    c = campaign.new_campaign(None, 4, 10, ("none",), "constant-velocity", load_cmpc_config())
    checked = 0
    for k in range(10):
        enc = campaign.encounter(c, k)
        if enc.params["wind_speed_m_s"] > 0 or enc.params["wind_turbulence_w20_m_s"] > 0:
            enc = dataclasses.replace(enc, wind={"speed_m_s": 0.0, "direction_deg": 0.0, "turbulence_w20_m_s": 0.0,
                                                 "seed": 0})
        lines = [j for j, i in enumerate(enc.intruders, 1) if i["behavior"] == "line"]
        if not lines:
            continue
        rec, traj = campaign.fly_encounter(c, enc, "none")
        seps = traj.separations()
        for j in lines:
            assert np.nanmin(seps[:, j - 1]) == pytest.approx(enc.params[f"i{j}_nominal_min_m"], abs=0.03)
        checked += 1
    assert checked >= 3


def test_a_closest_approach_between_samples_counts():
    from ground.campaign.run import closest_approach

    rel = np.array([[[-1.0, 0.1, 0.0]], [[1.0, 0.1, 0.0]], [[np.nan, np.nan, np.nan]]])  # passes 0.1 m off
    assert closest_approach(rel)[0] == pytest.approx(0.1)
    assert np.isnan(closest_approach(np.full((3, 1, 3), np.nan))[0])


def test_a_bad_model_is_refused_with_its_file_section_and_key(tmp_path):
    text = MODEL.path.read_text()
    for old, new, says in (
            ('hmd_m = {dist = "uniform", lo = 0.0, hi = 1.5}', 'hmd_m = {dist = "uniform", lo = 2.0, hi = 1.5}',
             "[intruders] hmd_m: lo must be below hi"),
            ('hmd_m = {dist = "uniform", lo = 0.0, hi = 1.5}', 'hmd_m = {dist = "gamma", k = 2}',
             "[intruders] hmd_m: dist: expected one of"),
            ('hmd_m = {dist = "uniform", lo = 0.0, hi = 1.5}', 'hmd = {dist = "uniform", lo = 0.0, hi = 1.5}',
             "[intruders] hmd: unknown key"),
            ('values = [1, 2, 3, 4]', 'values = [1, 2, 3, 9]', "[intruders] count: values must be within [1, 4]"),
            ('values = ["line", "divert", "pursuit"]', 'values = ["line", "spiral", "pursuit"]',
             "[intruders] behavior: values must be among"),
            ("duration_s = 15.0", "duration_s = -1.0", "[encounter] duration_s")):
        assert old in text
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace(old, new, 1))
        with pytest.raises(ModelError) as e:
            load_model(bad)
        assert str(bad) in str(e.value) and says in str(e.value), str(e.value)


def test_the_intervals_cover_a_known_rate_and_a_known_ratio():
    rng = np.random.default_rng(5)
    n, p, hits = 300, 0.05, 0
    for _ in range(2000):
        lo, hi = report.wilson(int(rng.binomial(n, p)), n)
        hits += lo <= p <= hi
    assert 0.93 <= hits / 2000 <= 0.97
    true_ratio, hits, reps = 0.4, 0, 200  # paired: an event with the logic only where there is one without it
    for _ in range(reps):
        b = rng.uniform(size=400) < 0.3
        a = b & (rng.uniform(size=400) < true_ratio)
        r = report.risk_ratio(a.astype(float), b.astype(float), rng, resamples=1000)
        hits += r["ci95"][0] <= true_ratio <= r["ci95"][1]
    assert hits / reps >= 0.9
    none = report.risk_ratio(np.zeros(50), np.zeros(50), rng)
    assert none["ratio"] is None and "undefined" in none["note"]
    zero = report.risk_ratio(np.zeros(100), (np.arange(100) < 20).astype(float), rng)
    bound = report.wilson(0, 100)[1] / report.wilson(20, 100)[0]
    assert zero["ratio"] == 0.0 and zero["ci95"][1] == pytest.approx(bound)


def _records(out):
    recs = []
    for line in (out / "runs.jsonl").read_text().splitlines():
        r = json.loads(line)
        for k in TIMING_KEYS:
            r.pop(k)
        recs.append(r)
    return sorted(recs, key=lambda r: (r["encounter"], r["controller"]))


# the paper's, a contingency variant, the oracle and both autopilots' own avoidance
FLOWN = "none,cmpc,cmpc-3h,oracle,px4-rtl,ap-perpendicular"


def _campaign(out, *extra, timeout=600):
    return subprocess.run([*CMPC, "campaign", "run", "--encounters", "4", "--controllers", FLOWN, "--seed", "3",
                           "--out", str(out), *extra], capture_output=True, text=True, timeout=timeout)


@pytest.mark.integration
@pytest.mark.batch
def test_a_campaign_gives_the_same_records_on_one_worker_two_and_after_a_sigterm(tmp_path):
    one = _campaign(tmp_path / "one", "--workers", "1")
    assert one.returncode == 0, one.stderr
    summary = json.loads((tmp_path / "one" / "summary.json").read_text())
    flown = FLOWN.split(",")
    assert summary["encounters"] == 4 and list(summary["controllers"]) == flown
    assert {"cmpc/none", "cmpc/px4-rtl", "cmpc/ap-perpendicular", "cmpc/oracle", "px4-rtl/none"} <= \
        set(summary["risk_ratios"])
    assert "cmpc/none" in summary["risk_ratios_oracle_avoided"] and summary["encounters_per_core_hour"]["cmpc"] > 0
    assert (tmp_path / "one" / "report.md").read_text().startswith("# Encounter campaign: 4 encounters")

    args = ["campaign", "run", "--encounters", "4", "--controllers", FLOWN, "--seed", "3", "--workers", "2",
            "--out", str(tmp_path / "two")]
    runs = tmp_path / "two" / "runs.jsonl"
    code, err = stop_batch_after(args, runs, 2, signal.SIGTERM)
    assert code == 143, err
    kept = runs.read_text().splitlines()
    assert 2 <= len(kept) < 4 * len(flown) and "--resume" in err
    again = subprocess.run([*CMPC, "campaign", "run", "--resume", "--workers", "2", "--out", str(tmp_path / "two")],
                           capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert runs.read_text().splitlines()[:len(kept)] == kept  # nothing flown twice
    assert _records(tmp_path / "one") == _records(tmp_path / "two")

    printed = subprocess.run([*CMPC, "campaign", "records", str(tmp_path / "two")], capture_output=True, text=True,
                             timeout=60)
    lines = [json.loads(x) for x in printed.stdout.splitlines()]
    assert printed.returncode == 0 and len(lines) == 4 * len(flown)
    assert [(x["encounter"], x["controller"]) for x in lines][:2] == [(0, "none"), (0, "cmpc")]
    oracle = {x["encounter"]: x["nmac"] for x in lines if x["controller"] == "oracle"}
    assert all(x["oracle_nmac"] == oracle[x["encounter"]] for x in lines)  # each record says what the oracle did
    replay = subprocess.run([*CMPC, "campaign", "replay", str(tmp_path / "one"), "2"], capture_output=True,
                            text=True, timeout=300)
    assert replay.returncode == 0, replay.stderr
    assert replay.stdout.count("same as recorded") == len(flown)
    assert (tmp_path / "one" / "replay-2" / "encounter.png").stat().st_size > 10_000


@pytest.mark.integration
@pytest.mark.batch
def test_a_campaign_on_a_local_ray_cluster_gives_the_same_records(tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install '.[cluster]')")
    one = _campaign(tmp_path / "one", "--workers", "1")
    ray = _campaign(tmp_path / "ray", "--ray", "local", "--batch", "3")
    assert one.returncode == 0 and ray.returncode == 0, ray.stderr
    assert _records(tmp_path / "one") == _records(tmp_path / "ray")


def test_the_cached_unmitigated_path_is_the_flight_without_avoidance_wind_or_traffic():
    from fc.cmpc.config import load_cmpc_config
    from ground.campaign import run as campaign
    from ground.scenario.lockstep import run_fast
    from ground.scenario.spec import Scenario, Variant
    from sitl.config import Wind, load_vehicle_config

    c = campaign.new_campaign(None, 4, 3, ("none",), "constant-velocity", load_cmpc_config())
    start, goal = (0.0, 0.0, -10.0), (4.0, -3.0, -10.0)
    cached = campaign._own_path(c.vehicle_text, c.model.duration_s, start, goal, c.cmpc_json)
    assert campaign._own_path(c.vehicle_text, c.model.duration_s, start, goal, c.cmpc_json) is cached  # once
    far = {"id": "far", "behavior": "hold", "at": [1000.0, 0.0, -10.0], "radius_m": 0.3}  # traffic nowhere near
    v = Variant("none", "none", "constant-velocity")
    scn = Scenario(MODEL.path, "p", "", "", "loops", np.array(start), np.array(start), np.array(goal),
                   c.model.duration_s, None, c.model.duration_s, (v,), {"intruders": [far]})
    calm = dataclasses.replace(load_vehicle_config(), wind=Wind())
    flown = run_fast(scn, v, vehicle_cfg=calm, cmpc_cfg=c.controller_config).trajectory
    assert np.array_equal(flown.t_s, cached.t_s) and np.abs(flown.own_pos - cached.pos).max() < 1e-9


def test_the_report_compares_each_with_none_the_cmpc_with_the_others_and_each_with_the_oracle():
    flown = ("none", "mpc", "cmpc", "oracle", "px4-rtl", "ap-vertical")
    assert report.ratios_of(flown) == [
        ("mpc", "none"), ("cmpc", "none"), ("oracle", "none"), ("px4-rtl", "none"), ("ap-vertical", "none"),
        ("cmpc", "mpc"), ("cmpc", "px4-rtl"), ("cmpc", "ap-vertical"),
        ("mpc", "oracle"), ("cmpc", "oracle"), ("px4-rtl", "oracle"), ("ap-vertical", "oracle")]
    # a robust CMPC against the CMPC and every MPC, robust or not
    robust = report.ratios_of(("none", "mpc", "cmpc", "cmpc-robust", "mpc-robust"))
    assert [r for r in robust if r[1] != "none"] == [
        ("cmpc", "mpc"), ("cmpc", "mpc-robust"), ("cmpc-robust", "mpc"), ("cmpc-robust", "cmpc"),
        ("cmpc-robust", "mpc-robust")]
    # 40 encounters: none collides in 20, the cmpc in 8 of them, the oracle in 4 of those
    recs = []
    for k in range(40):
        for c, hit in (("none", k < 20), ("cmpc", k < 8), ("oracle", k < 4)):
            recs.append({"encounter": k, "controller": c, "nmac": hit, "lowc": hit, "wall_s": 0.1,
                         "params": {"task": "hold", "intruders": 1, "i1_behavior": "line"},
                         "mean_goal_deviation_m": 0.0, "time_to_goal_s": None})
    s = report.summarize(recs, ("none", "cmpc", "oracle"))
    assert s["oracle_avoided"] == 36
    assert s["risk_ratios"]["cmpc/none"]["nmac"] == pytest.approx(8 / 20)
    assert s["risk_ratios"]["cmpc/oracle"]["nmac"] == pytest.approx(8 / 4)
    assert s["risk_ratios_oracle_avoided"]["cmpc/none"]["nmac"] == pytest.approx(4 / 16)
    assert s["pursued"]["without_pursuer"]["cmpc"] == 8 and s["cost"]["encounters"] == 20
    alone = report.summarize([r for r in recs if r["controller"] != "none"], ("cmpc", "oracle"))  # no `none` flown
    assert set(alone["risk_ratios"]) == {"cmpc/oracle"} and not alone["risk_ratios_oracle_avoided"]
    # an interval does not move when other controllers join the campaign
    assert alone["risk_ratios"]["cmpc/oracle"] == s["risk_ratios"]["cmpc/oracle"]


def test_the_report_counts_the_nmacs_only_one_side_of_a_pair_has_and_how_close_each_came(tmp_path):
    """cmpc/mpc over 10 encounters: an NMAC under both in 0-1, the cmpc alone in 2-4 (it at 0.5 m,
    the mpc at 0.7), the mpc alone in 5; none/goto/oracle pairs are left out."""
    recs = []
    for k in range(10):
        for c, hit, sep in (("none", True, 0.1), ("mpc", k < 2 or k == 5, 0.7), ("cmpc", k < 5, 0.5),
                            ("oracle", False, 1.0)):
            recs.append({"encounter": k, "controller": c, "nmac": hit, "lowc": hit, "wall_s": 0.1,
                         "min_separation_m": 0.3 if hit and c == "mpc" else sep, "min_clearance_m": sep - 0.6,
                         "params": {"task": "hold", "intruders": 1, "i1_behavior": "line"},
                         "mean_goal_deviation_m": 0.0, "time_to_goal_s": None})
    flown = ("none", "mpc", "cmpc", "oracle")
    s = report.summarize(recs, flown)
    assert s["discordant"] == [{"a": "cmpc", "b": "mpc", "only_a": 3, "only_b": 1,
                                "closest_m_median_where_only_a": {"a": 0.5, "b": 0.7}}]
    text = report.write(tmp_path, recs, flown, {"model_file": "m", "seed": 0, "contingency": "cv"}, None,
                        "`cmpc campaign run`").read_text()
    assert "| cmpc/mpc | 3 | 1 | 0.500 / 0.700 |" in text
    passes = text.split("that `mpc` passes without an NMAC")[1]
    assert [int(row.split("|")[1]) for row in passes.splitlines() if row.startswith("| ") and "**yes**" in row] \
        == [2, 3, 4]  # the cmpc's NMACs where the mpc had none


def test_a_campaign_takes_more_controllers_on_the_encounters_it_holds(tmp_path):
    from fc.cmpc.config import load_cmpc_config
    from ground.campaign import run as campaign
    from ground.campaign.run import CampaignError

    c = campaign.new_campaign(None, 4, 3, ("none", "cmpc"), "constant-velocity", load_cmpc_config())
    campaign.prepare(tmp_path, c, resume=False)
    grown = campaign.add_controllers(tmp_path, c, ("oracle", "cmpc"))
    assert grown.controllers == ("none", "cmpc", "oracle")
    assert campaign.prepare(tmp_path, None, resume=True) == grown
    with pytest.raises(CampaignError, match="--add-controllers"):
        campaign.add_controllers(tmp_path, grown, ("nope",))


def test_the_report_names_every_command_that_made_the_campaign(tmp_path):
    """A profile and the controllers added later are part of what made the records."""
    from ground.cli import main

    out = str(tmp_path / "c")
    assert main(["campaign", "run", "--encounters", "1", "--seed", "5", "--controllers", "none", "--surveillance",
                 "remote-id", "--workers", "1", "--out", out]) == 0
    for _ in range(2):  # the second adds nothing, and says nothing
        assert main(["campaign", "run", "--resume", "--add-controllers", "none,goto", "--workers", "1", "--out",
                     out]) == 0
    made_by = (tmp_path / "c" / "report.md").read_text().splitlines()[2]
    assert made_by.startswith(f"Made by `cmpc campaign run --encounters 1 --seed 5 --controllers none --surveillance "
                              f"remote-id --out {out}`, then `cmpc campaign run --resume --add-controllers goto "
                              f"--out {out}` (model"), made_by
    (tmp_path / "c" / "command.txt").unlink()  # a campaign from elsewhere: its commands unknown
    assert main(["campaign", "run", "--resume", "--add-controllers", "px4-rtl", "--workers", "1", "--out", out]) == 0
    assert (tmp_path / "c" / "report.md").read_text().splitlines()[2].startswith(
        f"Made by `cmpc campaign run --out {out}` (model")


def test_the_time_spent_flying_is_kept_as_records_come_in_and_adds_up_over_resumes(tmp_path):
    from ground.campaign.cli import ClockedProgress

    def _elapsed(path):
        return json.loads((path / "elapsed.json").read_text())["elapsed_s"]

    bar = ClockedProgress(tmp_path / "elapsed.json", before_s=100.0, every_s=0.0)  # a resumed campaign's 100 s
    bar.begin(4, 0)
    bar.step(1)  # a record: written now, as a kill could come next
    first = _elapsed(tmp_path)
    assert 100.0 <= first < 101.0
    bar.step(2)
    assert _elapsed(tmp_path) >= first and not (tmp_path / "elapsed.tmp").exists()
    bar.done("2 of 4 runs", stopped=True)
    rare = ClockedProgress(tmp_path / "other.json", before_s=0.0, every_s=3600.0)
    rare.begin(4, 0)
    rare.step(1)
    assert not (tmp_path / "other.json").exists()  # not every record: once in every_s
    rare.done("1 of 4 runs")


def test_a_check_flies_a_sample_again_and_names_a_record_that_differs(tmp_path, capsys):
    from ground.cli import main

    out = str(tmp_path / "c")
    assert main(["campaign", "run", "--encounters", "2", "--seed", "5", "--controllers", "none,goto", "--workers", "1",
                 "--out", out]) == 0
    check = ["campaign", "check", out, "--encounters", "2", "--workers", "1"]
    assert main(check) == 0
    runs = tmp_path / "c" / "runs.jsonl"
    lines = runs.read_text().splitlines()
    rec = json.loads(lines[1])
    rec["min_separation_m"] += 1e-9  # a last bit's worth: not this build's record any more
    runs.write_text("\n".join([lines[0], json.dumps(rec), *lines[2:]]) + "\n")
    capsys.readouterr()
    assert main(check) == 1
    printed = capsys.readouterr().out
    assert "check: 3 of 4 runs as recorded" in printed
    assert f"DIFFERS: encounter {rec['encounter']}, {rec['controller']}: min_separation_m" in printed
    del rec["min_separation_m"]  # a field the build writes and the record lacks differs too
    runs.write_text("\n".join([lines[0], json.dumps(rec), *lines[2:]]) + "\n")
    assert main(check) == 1
    assert "min_separation_m (only flown)" in capsys.readouterr().out
    assert main([*check[:3], "--encounters", "3"]) == 2  # more than the campaign holds
    assert "within [1, 2]" in capsys.readouterr().err


def test_a_named_controller_s_configuration_travels_with_the_campaign(tmp_path):
    """plan.json holds what each named controller flies over the campaign's configuration, so a
    resume by a build that flies it otherwise is refused, not mixed into the same records."""
    from fc.cmpc.config import load_cmpc_config
    from ground.campaign import run as campaign
    from ground.campaign.run import Campaign, CampaignError
    from ground.scenario.flown import FLOWN

    c = campaign.new_campaign(None, 4, 3, ("none", "cmpc-robust"), "constant-velocity", load_cmpc_config())
    assert c.overlays == {"cmpc-robust": FLOWN["cmpc-robust"].config}
    grown = campaign.add_controllers(tmp_path, c, ("cmpc-offset-free",))
    assert set(grown.overlays) == {"cmpc-robust", "cmpc-offset-free"}
    doc = json.loads(json.dumps(grown.to_json()))
    assert Campaign.from_json(doc) == grown
    doc["overlays"]["cmpc-robust"]["uncertainty_sigmas"] = 2.0  # what an earlier build flew under the name
    with pytest.raises(CampaignError, match="cmpc-robust flew with"):
        Campaign.from_json(doc)
    del doc["overlays"]  # a plan from before the overlays were written down: this build's
    assert Campaign.from_json(doc).overlays == grown.overlays
