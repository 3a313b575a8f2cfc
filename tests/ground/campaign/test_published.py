"""The paper's controllers fly as the first records of the published campaign say they flew: those
records (docs/campaign/, flown before the robust CMPC's pieces existed) are flown again by `cmpc
campaign replay`, every piece switched off, and must agree in every field but wall time. (In the
campaign's own process, as the campaign flew them: one BLAS thread, set by `cmpc` before numpy
loads; more threads sum in another order and move the last bits.)"""

import gzip
import itertools
import json
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.zenoh_procs import CMPC

pytestmark = [pytest.mark.integration, pytest.mark.batch]  # a cmpc process, lockstep

PUBLISHED = Path(__file__).resolve().parents[3] / "docs" / "campaign"
FIRST = 6  # the first records written: encounter 1, the six controllers the campaign began with


def test_the_first_published_records_are_flown_again_the_same(tmp_path):
    shutil.copy(PUBLISHED / "plan.json", tmp_path / "plan.json")
    with gzip.open(PUBLISHED / "runs.jsonl.gz", "rt") as f:
        first = list(itertools.islice(f, FIRST))
    (tmp_path / "runs.jsonl").write_text("".join(first))
    for index in sorted({json.loads(line)["encounter"] for line in first}):
        out = subprocess.run([*CMPC, "campaign", "replay", str(tmp_path), str(index), "--out", str(tmp_path / "r")],
                             capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr
        verdicts = [line for line in out.stdout.splitlines() if "min separation" in line]
        recorded = [line for line in verdicts if "not recorded" not in line]
        assert len(recorded) == 6 and all(line.endswith("same as recorded") for line in recorded), out.stdout
