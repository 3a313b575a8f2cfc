"""The progress line of long ground work."""

import io
import time

from ground.progress import Progress


def test_the_time_left_is_estimated_only_once_some_work_is_done():
    out = io.StringIO()
    p = Progress("soak", out, lines=100, eta=True)
    p.started = time.monotonic() - 10.0  # ten seconds of start-up before the work
    p(0.00001, "0/69 faults")
    p(0.5, "30/69 faults")
    first, second = out.getvalue().splitlines()
    assert first == "soak: 0% 0/69 faults"
    assert second == "soak: 50%, 10s left 30/69 faults"
