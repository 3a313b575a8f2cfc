"""A two-minute `cmpc soak` over the real processes: one fc kill, read from what the vehicle said."""

import csv
import json
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.soak]  # real processes on the wall clock

PROCESSES = {"router", "sitl", "fc", "traffic", "monitor"}


def test_a_two_minute_soak_fails_safe_on_an_fc_kill_and_takes_the_vehicle_back(tmp_path):
    out = tmp_path / "soak"
    proc = subprocess.run([sys.executable, "-m", "ground.cli", "soak", "--duration", "120", "--seed", "3",
                           "--faults", "fc-kill", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads((out / "soak.json").read_text())
    assert r["duration_s"] == 120 and r["seed"] == 3
    assert r["crashes"] == 0 and r["unresponsive"] == [] and r["failsafes_late"] == []
    assert r["exit_codes"] == {name: 0 for name in PROCESSES}
    (fault,) = r["faults"]
    assert fault["kind"] == "fc-kill" and 60 <= fault["t_s"] <= 66
    # the vehicle failed safe to Hold (COM_OF_LOSS_T is 1 s) and the restarted fc took it back
    assert fault["outcome"].startswith("left offboard: Hold after ") and fault["recovered_s"] is not None
    assert r["records_lost_s"] is not None and r["records_lost_s"] <= 1.0
    # growth is read after a minute's warm-up: the processes that lived that long (not a killed fc's runs)
    assert set(r["memory_growth_pct"]) == set(r["fd_growth"]) >= PROCESSES - {"fc"}
    with open(out / "samples.csv") as f:
        rows = list(csv.DictReader(f))
    assert {row["process"] for row in rows} == PROCESSES
    assert {row["run"] for row in rows if row["process"] == "fc"} == {"1", "2"}  # killed once, started again
    assert "| fc-kill | 1 | 1 |" in (out / "soak.md").read_text()
    for name in ("fc-1.jsonl", "fc-2.jsonl", "recording-1/flight.tlog", "sitl.log"):
        assert (out / name).stat().st_size > 0, name
