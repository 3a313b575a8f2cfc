"""Debian's chromium driven by Playwright: installed by the test set-up when missing."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(os.environ.get("CMPC_TEST_ARTIFACTS", Path(__file__).resolve().parents[1] / "test-artifacts"))


def ensure_chromium() -> Path:
    """The browser, installed with apt-get when missing (CI runs as root on a fresh machine).
    Without it: a failure in CI, a skip elsewhere (a developer without root)."""
    if CHROMIUM.exists():
        return CHROMIUM
    why = "no /usr/bin/chromium"
    if shutil.which("apt-get") and os.geteuid() == 0:
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        for cmd in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", "chromium"]):
            r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
            if r.returncode != 0:
                why = f"{' '.join(cmd)} failed: {r.stderr.strip()[-500:]}"
                break
        if CHROMIUM.exists():
            return CHROMIUM
    if os.environ.get("CI"):
        pytest.fail(f"the dashboard tests need Debian's chromium: {why}")
    pytest.skip(f"the dashboard tests need Debian's chromium: {why}")


@pytest.fixture(scope="session")
def chromium() -> Path:
    """Ask for this before starting what the page will show: an install takes a while."""
    return ensure_chromium()


def launch(playwright, executable: Path):
    return playwright.chromium.launch(executable_path=str(executable),
                                      args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"])
