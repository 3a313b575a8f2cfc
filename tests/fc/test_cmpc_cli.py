"""`cmpc model --json` and `cmpc solve` as an outside tool uses them: real processes, JSON contract."""

import json
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

CMPC = [sys.executable, "-m", "ground.cli"]
HEADON = {"x0": {"pos_ned_m": [0, 0, 0], "vel_ned_m_s": [0, 0, 0], "roll_rad": 0.0, "pitch_rad": 0.0},
          "goal": {"pos_ned_m": [2, 2, 0]}, "controller": "cmpc", "contingency": "constant-velocity",
          "intruders": [{"id": "i1", "pos_ned_m": [2, 2, 0], "vel_ned_m_s": [-0.7, -0.7, 0], "radius_m": 0.3,
                         "max_speed_m_s": 2.0}]}


def run(*args, stdin=None):
    return subprocess.run([*CMPC, *args], capture_output=True, text=True, input=stdin, timeout=120)


def solve(instance, *args):
    r = run("solve", "-", *args, stdin=json.dumps(instance))
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_model_json_is_complete_and_consistent():
    r = run("model", "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["dt"] == 0.1 and m["N"] == 30 and m["state_names"][0] == "pos_n" and m["input_names"][2] == "thrust"
    A, B, c = np.array(m["A"]), np.array(m["B"]), np.array(m["c"])
    x_ref = np.array([1.0, 2.0, -3.0, 0, 0, 0, 0, 0])
    assert A @ x_ref + B @ np.array(m["u_ref"]) + c == pytest.approx(x_ref)
    assert m["x_min"][0] is None and m["u_max"][2] == 1.0
    for key in ("Q", "R", "tau", "gamma", "r0", "safety_margin", "x_ref", "u_ref"):
        assert key in m


def test_solve_output_follows_the_contract():
    out = solve(HEADON)
    assert out["status"] in ("optimal", "feasible") and out["mode"] == "fast"
    names = [h["name"] for h in out["horizons"]]
    assert names == ["nominal", "constant-velocity"]
    for h in out["horizons"]:
        assert len(h["x"]) == 31 and len(h["u"]) == 30 and h["u"][0] == out["u0"]
    assert out["cost"] == pytest.approx(sum(h["weight"] * h["cost"] for h in out["horizons"]))
    obs = out["horizons"][1]["obstacles"][0]
    assert obs["id"] == "i1" and len(obs["predicted_ned_m"]) == 31 and len(obs["radii_m"]) == 31
    assert obs["facets"][0] is None and all(set(map(abs, f)) == {1} for f in obs["facets"][1:])
    assert out["horizons"][0]["obstacles"] == []


def test_exact_mode_certifies_and_beats_or_equals_fast():
    fast, exact = solve(HEADON), solve(HEADON, "--mode", "exact")
    assert exact["status"] == "optimal" and exact["gap"] <= 1e-4 and exact["nodes"] >= 1
    assert exact["cost"] <= fast["cost"] * (1 + 1e-6)


def test_config_overrides_apply():
    inst = dict(HEADON, controller="mpc", contingency="ballistic", config={"horizon_steps": 12, "gamma": 1.0})
    out = solve(inst)
    assert len(out["horizons"]) == 1 and out["horizons"][0]["name"] == "ballistic"
    assert len(out["horizons"][0]["x"]) == 13


def test_infeasible_instance_exits_0_with_status():
    inst = dict(HEADON, intruders=[dict(HEADON["intruders"][0], pos_ned_m=[0.1, 0, 0], vel_ned_m_s=[0, 0, 0])])
    out = solve(inst)
    assert out["status"] == "infeasible" and out["cost"] is None


@pytest.mark.parametrize(("mutate", "field"), [
    (lambda d: d.pop("goal"), "goal: missing field"),
    (lambda d: d["x0"].update(pos_ned_m=[0, 0]), "x0.pos_ned_m: expected a list of 3"),
    (lambda d: d["intruders"][0].update(radius_m="big"), "intruders[0].radius_m: expected a finite number"),
    (lambda d: d.update(controller="pid"), "controller: expected one of"),
    (lambda d: d.update(contingency="psychic"), "contingency: expected one of"),
    (lambda d: d.update(config={"gamma": 7}), "gamma: must be within"),
    (lambda d: d.update(extra=1), "extra: unknown field"),
])
def test_bad_instances_name_the_field_and_exit_2(mutate, field):
    inst = json.loads(json.dumps(HEADON))
    mutate(inst)
    r = run("solve", "-", stdin=json.dumps(inst))
    assert r.returncode == 2 and field in r.stderr and "Traceback" not in r.stderr


def test_unreadable_instance_files(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    r = run("solve", str(bad))
    assert r.returncode == 2 and "not valid JSON" in r.stderr
    r = run("solve", str(tmp_path / "missing.json"))
    assert r.returncode == 2 and "missing.json" in r.stderr


def test_several_instances_one_line_each_the_kernels_loaded_before_the_first(tmp_path):
    """solve_ms is the solve alone: the compiled kernels load (warmup_ms) before the first instance
    of its kind, not inside its solve; a bad instance is named and skipped, the exit code says so."""
    a, b, bad = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "bad.json"
    a.write_text(json.dumps(HEADON))
    b.write_text(json.dumps(dict(HEADON, goal={"pos_ned_m": [3, 1, 0]})))
    bad.write_text("{not json")
    r = run("solve", str(a), str(bad), str(b), "--mode", "exact")
    assert r.returncode == 2 and "bad.json: not valid JSON" in r.stderr
    lines = [json.loads(line) for line in r.stdout.splitlines()]
    assert [d["instance"] for d in lines] == [str(a), str(b)]
    first, second = lines
    assert first["warmup_ms"] > 10 * first["solve_ms"] and second["warmup_ms"] == 0.0
    assert first["status"] == second["status"] == "optimal" and first["u0"] != second["u0"]
