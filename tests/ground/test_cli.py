"""The `cmpc` command as a user runs it: a real process."""

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

CMPC = [sys.executable, "-m", "ground.cli"]


def run(*args, timeout=120):
    return subprocess.run([*CMPC, *args], capture_output=True, text=True, timeout=timeout)


def test_help_lists_the_commands():
    r = run("--help")
    assert r.returncode == 0
    assert "identify" in r.stdout and "bench" in r.stdout


def test_version_is_the_installed_package_s():
    from importlib.metadata import version

    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"cmpc {version('cmpc-sitl')}"


def test_a_command_imports_only_its_own_module():
    """The stack's processes start fast: `cmpc traffic` loads neither matplotlib (the scenarios' figures)
    nor the controller's numba kernels; a slow start puts the encounter out of phase."""
    code = ("import sys; from ground.cli import main; "
            "sys.argv = ['cmpc', 'traffic', '--help']\n"
            "try: main()\nexcept SystemExit: pass\n"
            "print(sorted(m for m in ('matplotlib', 'numba', 'mavsdk', 'fc.cmpc.solver') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "--scenario" in r.stdout  # its own options are there
    assert r.stdout.strip().splitlines()[-1] == "[]"


def test_every_command_has_its_help():
    from ground.cli import COMMANDS, build_parser

    parser = build_parser()  # every command's options at once, as for documentation
    for name in COMMANDS:
        r = run(name, "--help")
        assert r.returncode == 0 and r.stdout.startswith(f"usage: cmpc {name}"), (name, r.stderr)
    assert parser.parse_args(["router", "--listen", "tcp/127.0.0.1:7447"]).func


def test_identify_prints_the_time_constant():
    r = run("identify")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert 0.05 < out["tau_s"] < 0.4 and out["overshoot"] <= 0.2
    assert 0.005 < out["thrust_tau_s"] < out["tau_s"]


def test_bad_vehicle_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "v.toml"
    bad.write_text("[airframe]\n")
    r = run("identify", "--vehicle", str(bad))
    assert r.returncode == 2
    assert str(bad) in r.stderr and "unknown" not in r.stderr and "missing section" in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_argument_is_refused_without_traceback():
    r = run("identify", "--step-deg", "90")
    assert r.returncode != 0 and "--step-deg" in r.stderr and "Traceback" not in r.stderr
