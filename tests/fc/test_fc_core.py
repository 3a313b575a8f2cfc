"""The fc's tick without I/O: intruders are planned against where they are when the command lands."""

import math

import numpy as np
import pytest

from fc.cmpc.config import load_cmpc_config
from fc.core import MAX_TRACK_PREDICTION_S, ControlCore, SolveTimes
from fc.tracks import Track

HOVER = np.zeros(8)
GOAL = np.array([2.0, 0.0, 0.0])


def track(received_us, pos=(1.0, 1.0, 0.0), vel=(1.0, -0.5, 0.0)):
    return Track("i1", received_us, received_us, np.array(pos), np.array(vel), 0.3, 0)


@pytest.fixture(scope="module")
def core():
    return ControlCore(load_cmpc_config(), "cmpc", ("constant-velocity",), deadline_ms=None)


def test_tracks_are_moved_at_their_velocity_to_the_plans_instant(core):
    (seen,) = core.tick(HOVER, GOAL, [track(1_000_000)], at_us=1_020_000).intruders
    assert seen.pos_ned_m == pytest.approx([1.02, 0.99, 0.0])
    assert seen.vel_ned_m_s == pytest.approx([1.0, -0.5, 0.0])
    # a tick that just got a 50 Hz report and one that just missed it see the same intruder
    (fresh,) = core.tick(HOVER, GOAL, [track(1_100_000, pos=(1.1, 0.95, 0.0))], at_us=1_100_000).intruders
    (late,) = core.tick(HOVER, GOAL, [track(1_080_000, pos=(1.08, 0.96, 0.0))], at_us=1_100_000).intruders
    assert fresh.pos_ned_m == pytest.approx(late.pos_ned_m, abs=1e-12)


def test_tracks_are_never_moved_back_nor_far(core):
    (ahead,) = core.tick(HOVER, GOAL, [track(1_000_000)], at_us=990_000).intruders  # clocks a little apart
    assert ahead.pos_ned_m == pytest.approx([1.0, 1.0, 0.0])
    (old,) = core.tick(HOVER, GOAL, [track(1_000_000)], at_us=3_000_000).intruders
    assert old.pos_ned_m == pytest.approx(np.array([1.0, 1.0, 0.0]) + MAX_TRACK_PREDICTION_S * np.array([1, -0.5, 0]))
    (asis,) = core.tick(HOVER, GOAL, [track(1_000_000)]).intruders  # no instant given: as reported
    assert asis.pos_ned_m == pytest.approx([1.0, 1.0, 0.0])


def test_a_tick_with_a_deadline_gives_the_recovery_its_time_limit(monkeypatch):
    """The search stops near the solve budget, the recovery's QPs STEP_SLACK_MS before the deadline;
    lockstep ticks (no deadline) have neither. Both have the node budget."""
    import time

    from fc.core import STEP_SLACK_MS

    cfg = load_cmpc_config()
    seen = []
    for deadline_ms in (90.0, None):
        c = ControlCore(cfg, "cmpc", ("constant-velocity",), deadline_ms=deadline_ms)
        step = c.controller.step

        def spy(*args, step=step):
            seen.append((time.perf_counter(), *args[3:6]))  # deadline, until, max_nodes
            return step(*args)

        monkeypatch.setattr(c.controller, "step", spy)
        c.tick(HOVER, GOAL, [track(1_000_000)], at_us=1_000_000)
    (t, budget, until, nodes), (_, no_budget, no_until, lockstep_nodes) = seen
    assert budget - t == pytest.approx(cfg.solve_budget_ms * 1e-3, abs=5e-3)
    assert until - t == pytest.approx((90.0 - STEP_SLACK_MS) * 1e-3, abs=5e-3)
    assert no_budget is None and no_until is None
    assert nodes == lockstep_nodes == cfg.solve_budget_nodes > 0


def test_solve_times_keep_the_run_s_percentiles_in_constant_memory():
    rng = np.random.default_rng(0)
    times = np.exp(rng.normal(1.5, 0.8, 20_000))  # ms, a long tail as a B&B's
    s = SolveTimes()
    assert s.percentile(99) == 0.0 and s.typical_ms() == 0.0
    for t in times:
        s.add(float(t))
    assert s.count == len(times) and len(s._recent) == SolveTimes.RECENT
    for q in (50, 90, 99):
        assert s.percentile(q) == pytest.approx(np.percentile(times, q), rel=0.011)
    assert s.typical_ms() == pytest.approx(np.median(times[-SolveTimes.RECENT:]))
    s.add(math.nan)  # counted in the top bin, not in the typical one
    assert s.percentile(100) == pytest.approx(SolveTimes.HIGH_MS, rel=0.011)
    assert s.typical_ms() == pytest.approx(np.median(times[-SolveTimes.RECENT:]))


def test_solve_times_at_their_ends():
    s = SolveTimes()
    for ms in (0.0, 3.0, 3.0, 1e9):  # a fallback's 0 ms, two solves, one beyond the top bin
        s.add(ms)
    assert s.percentile(0) == pytest.approx(SolveTimes.LOW_MS, rel=0.006)
    assert s.percentile(50) == pytest.approx(3.0, rel=0.006)  # nearest rank: the 2nd of 4
    assert s.percentile(99) == pytest.approx(SolveTimes.HIGH_MS, rel=0.006)
