"""The package installs and runs away from its checkout: `python -m build`'s wheel (built from its
sdist, so the sdist holds everything), installed into a fresh virtual environment outside the
checkout, flies the head-on from a temporary directory, its configs and scenarios read from the
installed package. The fresh environment borrows the test environment's dependencies (numpy, numba,
MAVSDK, Zenoh: a path, not a copy) so that the test installs only what it builds; the wheel itself
is installed with --no-deps."""

import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.batch]  # a build, a venv and a lockstep flight in processes

ROOT = Path(__file__).resolve().parents[1]


def run(*cmd, cwd=None, timeout=900):
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd}: {r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    return r.stdout


def test_the_wheel_installs_into_a_fresh_environment_and_flies_from_anywhere(tmp_path):
    run(sys.executable, "-m", "build", "--outdir", tmp_path / "dist", ROOT)  # the sdist, then the wheel from it
    wheel = next((tmp_path / "dist").glob("cmpc_sitl-*.whl"))
    assert next((tmp_path / "dist").glob("cmpc_sitl-*.tar.gz"))
    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", "--without-pip", venv)
    python = venv / "bin" / "python"
    site = Path(run(python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").strip())
    (site / "borrowed.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")  # the dependencies, after ours
    run(sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps", wheel)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = run(python, "-c", "import ground, configschema; print(ground.__file__); print(configschema.CONFIG_DIR)",
                cwd=elsewhere).split()
    assert all(Path(w).is_relative_to(site) for w in where), where  # the installed copy, not the checkout
    cmpc = venv / "bin" / "cmpc"
    assert "headon" in run(cmpc, "scenario", "list", cwd=elsewhere)
    run(cmpc, "scenario", "run", "headon", "--mode", "fast", "--out", "out", cwd=elsewhere)
    assert (elsewhere / "out" / "metrics.json").exists() and (elsewhere / "out" / "trajectory.png").exists()
