"""The worker pool of studies and campaigns: leaving a batch early lets the process exit."""

import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.integration  # real processes

SCRIPT = """
import time
from ground import pool

def slow(item):
    time.sleep(0.2)
    return len(item)

if __name__ == "__main__":
    for k, result in pool.imap(slow, ["x" * 20_000] * 200, 2):  # 4 MB of items: more than a pipe holds
        print(k, result, flush=True)
        break
"""


def test_leaving_a_batch_with_many_items_left_does_not_hang_the_exit(tmp_path):
    script = tmp_path / "batch.py"
    script.write_text(SCRIPT)
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split()[1] == "20000" and time.monotonic() - t0 < 30
