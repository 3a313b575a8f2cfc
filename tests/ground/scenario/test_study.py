"""`cmpc scenario study`: profiles from axes, verdicts counted over seeds, resuming, and the same
records with one worker or two."""

import dataclasses
import json
import signal
import subprocess

import pytest

from fc.cmpc.config import ConfigError, load_cmpc_config, parse_overrides
from ground.scenario import spec, study
from ground.scenario.study import Study, StudyError
from tests.zenoh_procs import CMPC, stop_batch_after

BASE = load_cmpc_config()


def small_study(seeds=2, axes=None) -> Study:
    return Study(("headon",), axes or {"solver": ("fast", "exact")}, seeds, dataclasses.asdict(BASE))


def test_set_and_axis_values_are_checked_as_the_file_is():
    assert parse_overrides(["gamma_time=steps", "obstacles.safety_margin_m=0", "state_weights=[1,1,1,1,1,1,2,2]"]) \
        == {"gamma_time": "steps", "safety_margin_m": 0, "state_weights": [1, 1, 1, 1, 1, 1, 2, 2]}
    assert BASE.replace(parse_overrides(["safety_margin_m=0"])).safety_margin_m == 0.0
    for bad, says in (("gamma", "KEY=VALUE"), ("gamma_s=1.1", "unknown key"), ("model.gamma=1.1", "[obstacles]")):
        with pytest.raises(ConfigError) as e:
            parse_overrides([bad])
        assert says in str(e.value)
    with pytest.raises(ConfigError, match=r"\[obstacles\] clearance: expected one of euclidean, l1"):
        BASE.replace(parse_overrides(["clearance=l2"]), "--set")
    assert study.parse_axes(["safety_margin_m=0,0.15", "gamma_time=seconds,steps"], BASE) == \
        {"safety_margin_m": (0.0, 0.15), "gamma_time": ("seconds", "steps")}
    for bad in ("gamma=1.1,3", "gamma=", "gamma=1.1,1.1", "nope=1,2"):
        with pytest.raises((StudyError, ConfigError)):
            study.parse_axes([bad], BASE)
    with pytest.raises(StudyError, match="given twice"):
        study.parse_axes(["gamma=1.1", "gamma=1.2"], BASE)


def test_profile_names_are_unique_and_scenarios_are_named_once():
    close = Study(("headon",), {"safety_margin_m": (0.1000001, 0.1000002)}, 1, dataclasses.asdict(BASE))
    assert len(close.profiles) == 2  # values that print alike get their exact names
    paper_base = dataclasses.asdict(BASE.replace(study.PAPER_PROFILE))
    alike = Study(("headon",), {"gamma": (1.1, 1.2)}, 1, paper_base)
    assert len(alike.profiles) == 2 and "paper" not in alike.profiles  # both read the paper: neither is "the" one
    assert study.scenario_names("headon, hold-line,headon") == ["headon", "hold-line"]
    for bad, says in (("headon,", "an empty name"), ("/tmp/mine.toml", "not a scenario of configs/scenarios/")):
        with pytest.raises(StudyError, match=says):
            study.scenario_names(bad)
    with pytest.raises(StudyError, match="list-valued key"):
        study.parse_axes(["state_weights=1,2"], BASE)


def test_profiles_are_every_combination_with_the_paper_and_ours_named():
    s = Study(("headon",), study.default_axes(BASE), 1, dataclasses.asdict(BASE))
    profiles = s.profiles
    assert len(profiles) == 16 and len({tuple(p.values()) for p in profiles.values()}) == 16
    assert profiles["paper"] == study.PAPER_PROFILE
    assert all(profiles["ours"][k] == getattr(BASE, k) for k in study.DEFAULT_AXES)
    assert s.config("paper").clearance == "l1" and s.config("paper").gamma_time == "steps"
    assert len(s.tasks([spec.load("headon")])) == 16 * 2
    assert Study.from_json(json.loads(json.dumps(s.to_json()))) == s  # plan.json reads back as the same study


def _metrics(ttg, path, collided=False):
    return {"time_to_goal_s": ttg, "path_length_m": path, "collided": collided}


def test_verdicts_count_seeds_and_say_what_a_claim_depends_on():
    s = small_study(seeds=3)
    records = []
    for profile, cmpc_ttg in (("fast", 4.0), ("ours", 5.0)):  # fast: the CMPC earlier and shorter; exact: never
        for seed in range(3):
            records.append({"scenario": "headon", "controller": "mpc", "contingency": "constant-velocity",
                            "profile": profile, "seed": seed, "metrics": _metrics(4.5, 3.2)})
            if seed < 2 or profile == "ours":  # one fast seed without its CMPC run: not counted
                records.append({"scenario": "headon", "controller": "cmpc", "contingency": "constant-velocity",
                                "profile": profile, "seed": seed,
                                "metrics": _metrics(cmpc_ttg + 0.01 * seed, 3.0 if profile == "fast" else 3.6)})
    rows = {r["profile"]: r for r in study.verdicts(s, records)}
    assert (rows["fast"]["supported"], rows["fast"]["n"]) == (2, 2)
    assert (rows["ours"]["not_supported"], rows["ours"]["n"]) == (3, 3)
    assert rows["fast"]["evidence"]["time_to_goal_diff_s"]["median"] == pytest.approx(-0.495)
    assert rows["ours"]["evidence"]["time_to_goal_diff_s"]["max"] == pytest.approx(0.52)
    assert study.depends(s, list(rows.values())) == \
        "best with solver=fast (supported in 2 of 2); elsewhere supported in 0 of 3"
    assert study.depends(s, [rows["ours"]]) == "holds in no profile and no seed"
    two = Study(("headon",), {"solver": ("fast", "exact"), "gamma": (1.1, 1.2)}, 1, dataclasses.asdict(BASE))
    row = {"scenario": "headon", "claim": "less-perturbed", "n": 1, "collided_first": 0, "collided_second": 0}
    verdict_of = {"fast-1.1": (1, 0, 0), "fast-1.2": (0, 0, 1), "ours": (1, 0, 0), "exact-1.2": (0, 0, 1)}
    rows2 = [row | {"profile": p, "supported": a, "partly": b, "not_supported": c}
             for p, (a, b, c) in verdict_of.items()]
    rows2[1]["collided_second"] = 1
    assert study.depends(two, rows2) == ("best with gamma=1.1 (supported in 2 of 2); elsewhere supported in 0 of 2; "
                                         "`solver` changes no verdict; 1 runs collided, in profile fast-1.2")


def test_a_study_section_replaces_only_its_own_part_of_a_readme(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\nbefore\n{study.README_BEGIN}\nold\n{study.README_END}\nafter\n")
    study.update_readme(readme, f"{study.README_BEGIN}\nnew\n{study.README_END}")
    assert readme.read_text() == f"# x\n\nbefore\n{study.README_BEGIN}\nnew\n{study.README_END}\nafter\n"
    readme.write_text("no markers\n")
    with pytest.raises(StudyError, match="no <!-- study:begin -->"):
        study.update_readme(readme, "x")


def test_an_output_directory_holds_one_study(tmp_path):
    s = small_study()
    held, _ = study.prepare(tmp_path / "a", s, resume=False, command="cmpc scenario study")
    assert held == s and (tmp_path / "a" / study.PLAN_FILE).exists()
    with pytest.raises(StudyError, match="already holds a study"):
        study.prepare(tmp_path / "a", s, resume=False)
    assert study.prepare(tmp_path / "a", None, resume=True) == (s, "cmpc scenario study")
    with pytest.raises(StudyError, match=r"holds another study \(its seeds differ\)"):
        study.prepare(tmp_path / "a", small_study(seeds=3), resume=True)
    plan = json.loads((tmp_path / "a" / study.PLAN_FILE).read_text())
    (tmp_path / "a" / study.PLAN_FILE).write_text(json.dumps(plan | {"inputs": plan["inputs"] | {"vehicle.toml": "0"}}))
    with pytest.raises(StudyError, match="vehicle.toml changed since the study"):
        study.prepare(tmp_path / "a", None, resume=True)
    (tmp_path / "a" / study.PLAN_FILE).write_text(json.dumps(plan | {"base": plan["base"] | {"gamma": "x"}}))
    with pytest.raises(StudyError, match="not a study plan"):
        study.prepare(tmp_path / "a", None, resume=True)
    (tmp_path / "a" / study.PLAN_FILE).write_text(json.dumps(plan))
    with pytest.raises(StudyError, match="holds no study"):
        study.prepare(tmp_path / "b", None, resume=True)
    runs = tmp_path / "a" / study.RUNS_FILE
    good = {"scenario": "headon", "controller": "mpc", "contingency": "constant-velocity", "profile": "fast",
            "seed": 0, "metrics": {}}
    runs.write_text(json.dumps(good) + "\n" + json.dumps(good)[:40])  # killed while writing the second
    assert study.read_runs(runs) == [good]
    runs.write_bytes(runs.read_bytes() + b"\n\xff\xfe\n" + json.dumps(good | {"metrics": None}).encode() + b"\n")
    assert study.read_runs(runs) == [good]  # not UTF-8, or no metrics: not a record


def test_a_resumed_study_appends_after_a_line_cut_short(tmp_path, monkeypatch):
    s = small_study(seeds=1, axes={"solver": ("fast",)})
    study.prepare(tmp_path, s, resume=False)
    first = {"scenario": "headon", "controller": "mpc", "contingency": "constant-velocity", "profile": "fast",
             "seed": 0, "metrics": {"x": 1}}
    (tmp_path / study.RUNS_FILE).write_text(json.dumps(first) + "\n" + json.dumps(first)[:30])
    flown = []

    def fake_fly(doc, task, out):  # the code around the flying: what is kept, appended and resumed
        flown.append(task)
        return {"scenario": task.scenario, "controller": task.controller, "contingency": task.contingency,
                "profile": task.profile, "seed": task.seed, "metrics": {"x": 2}}

    monkeypatch.setattr(study, "fly", fake_fly)
    outcome = study.run(s, tmp_path, workers=1)
    assert [t.controller for t in flown] == ["cmpc"]  # the MPC's run is there already
    assert study.read_runs(tmp_path / study.RUNS_FILE) == outcome.records  # the new record on a line of its own
    assert [r["metrics"]["x"] for r in outcome.records] == [1, 2]


def _records(out):
    """study.json's runs without the wall-clock metrics."""
    runs = json.loads((out / study.STUDY_FILE).read_text())["runs"]
    for r in runs:
        for k in study.TIMING_KEYS:
            r["metrics"].pop(k)
    return runs


@pytest.mark.integration
def test_a_study_resumes_after_ctrl_c_and_gives_the_same_records_with_one_worker_or_two(tmp_path):
    args = ["scenario", "study", "--scenarios", "headon", "--axis", "solver=fast,exact", "--seeds", "2"]
    a, b = tmp_path / "two", tmp_path / "one"
    runs = a / study.RUNS_FILE
    code, err = stop_batch_after([*args, "--workers", "2", "--out", str(a)], runs, 2, signal.SIGINT)
    assert code == 130, err
    assert "--resume" in err and "runs kept" in err
    kept = runs.read_text().splitlines()
    assert 2 <= len(kept) < 8
    assert len(json.loads((a / study.STUDY_FILE).read_text())["runs"]) == len(kept)  # the report of what finished

    r = subprocess.run([*CMPC, "scenario", "study", "--resume", "--workers", "2", "--out", str(a)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    lines = runs.read_text().splitlines()
    assert lines[:len(kept)] == kept and len(lines) == 8  # the finished runs were not flown again
    combos = {(x["controller"], x["profile"], x["seed"]) for x in map(json.loads, lines)}
    assert combos == {(c, p, s) for c in ("mpc", "cmpc") for p in ("fast", "ours") for s in (0, 1)}

    r = subprocess.run([*CMPC, *args, "--workers", "1", "--out", str(b)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert _records(a) == _records(b)
    doc = json.loads((b / study.STUDY_FILE).read_text())
    assert doc["profiles"] == {"fast": {"solver": "fast"}, "ours": {"solver": "exact"}}
    assert {(v["profile"], v["n"]) for v in doc["verdicts"]} == {("fast", 2), ("ours", 2)}
    report = (b / study.REPORT_FILE).read_text()
    assert "Head-on encounter" in report and "figures/headon-ours.png" in report
    assert (b / "figures" / "headon-ours.png").stat().st_size > 10_000

    r = subprocess.run([*CMPC, *args, "--out", str(b)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "already holds a study" in r.stderr  # nothing of it overwritten


@pytest.mark.integration
def test_scenario_run_flies_the_configuration_of_config_and_set(tmp_path):
    own = tmp_path / "mine.toml"
    own.write_text(BASE.replace({"gamma": 1.2}).to_toml())
    r = subprocess.run([*CMPC, "scenario", "run", "headon", "--config", str(own), "--set", "gamma_time=steps",
                        "--set", "obstacles.safety_margin_m=0", "--out", str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    flown = load_cmpc_config(tmp_path / "run" / "cmpc.toml")
    assert (flown.gamma, flown.gamma_time, flown.safety_margin_m) == (1.2, "steps", 0.0)
    assert flown == BASE.replace({"gamma": 1.2, "gamma_time": "steps", "safety_margin_m": 0.0})
    for bad, says in ((["--set", "gamma=7"], "--set: [obstacles] gamma: must be within [1.0, 2.0]"),
                      (["--set", "gama=1.1"], "--set gama: unknown key"),
                      (["--config", str(tmp_path / "none.toml")], "none.toml: no such file")):
        r = subprocess.run([*CMPC, "scenario", "paper", *bad, "--out", str(tmp_path / "bad")], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2 and says in r.stderr, r.stderr
        assert not (tmp_path / "bad").exists()  # refused before anything flew
