"""The `cmpc` command as a user runs it: a real process."""

import json
import subprocess
import sys

CMPC = [sys.executable, "-m", "ground.cli"]


def run(*args, timeout=120):
    return subprocess.run([*CMPC, *args], capture_output=True, text=True, timeout=timeout)


def test_help_lists_the_commands():
    r = run("--help")
    assert r.returncode == 0
    assert "identify" in r.stdout and "bench" in r.stdout


def test_identify_prints_the_time_constant():
    r = run("identify")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert 0.05 < out["tau_s"] < 0.4 and out["overshoot"] <= 0.2


def test_bad_vehicle_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "v.toml"
    bad.write_text("[airframe]\n")
    r = run("identify", "--vehicle", str(bad))
    assert r.returncode == 2
    assert str(bad) in r.stderr and "unknown key" not in r.stderr and "missing key" in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_argument_is_refused_without_traceback():
    r = run("identify", "--step-deg", "90")
    assert r.returncode != 0 and "--step-deg" in r.stderr and "Traceback" not in r.stderr
