"""The oracle: the CMPC handed the truth (true states and futures) instead of its reports."""

from pathlib import Path

import numpy as np
import pytest

from fc.cmpc.config import load_cmpc_config
from ground.scenario.lockstep import run_fast
from ground.scenario.spec import OWN_ID, Scenario, Variant
from ground.traffic.sim import STEP_S, TrafficSim
from ground.traffic.spec import aircraft_from_scenario

CFG = load_cmpc_config()
START, GOAL = np.array([0.0, 0.0, -10.0]), np.array([6.0, 0.0, -10.0])
CMPC = Variant("cmpc", "cmpc", "constant-velocity")
ORACLE = Variant("oracle", "cmpc", "truth")


def _scenario(intruder: dict, duration_s: float = 10.0) -> Scenario:
    return Scenario(Path("oracle-test"), "oracle-test", "", "", "loops", START, START, GOAL, duration_s, None,
                    duration_s, (CMPC, ORACLE), {"intruders": [intruder]})


def _closest(variant: Variant, scn: Scenario, oracle: bool) -> float:
    t = run_fast(scn, variant, cmpc_cfg=CFG, oracle=oracle).trajectory
    return float(np.nanmin(np.linalg.norm(t.intruder_pos[:, 0] - t.own_pos, axis=1)))


def test_the_oracle_avoids_an_intruder_whose_reports_lie():
    """Head-on, its reports 2 s late: the CMPC flying on them collides, the oracle keeps clear."""
    liar = {"id": "liar", "behavior": "line", "from": [6.0, 0.05, -10.0], "to": [-6.0, 0.05, -10.0],
            "speed_m_s": 1.5, "radius_m": 0.3, "rate_hz": 10.0, "latency_s": 2.0}
    scn = _scenario(liar)
    assert _closest(CMPC, scn, oracle=False) < 0.6   # an NMAC: the radii sum to 0.6 m
    assert _closest(ORACLE, scn, oracle=True) > 0.6


def test_the_oracle_keeps_clear_of_a_pursuer_slower_than_it_can_fly():
    chaser = {"id": "chaser", "behavior": "pursuit", "target": OWN_ID, "from": [5.0, 2.0, -10.0],
              "max_speed_m_s": 1.2, "radius_m": 0.3, "rate_hz": 2.0, "latency_s": 0.2, "max_accel_m_s2": 4.0}
    scn = _scenario(chaser, 15.0)
    assert _closest(CMPC, scn, oracle=False) < 0.6
    assert _closest(ORACLE, scn, oracle=True) > 0.6


def test_a_future_is_the_flight_to_come():
    """The traffic flown forward on copies is where the traffic then flies, the sim unchanged by it."""
    doc = {"intruders": [
        {"id": "line", "behavior": "line", "from": [5.0, 1.0, -10.0], "to": [-5.0, 1.0, -10.0], "speed_m_s": 1.5},
        {"id": "divert", "behavior": "divert", "from": [0.0, 5.0, -10.0], "to": [0.0, -5.0, -10.0],
         "speed_m_s": 1.0, "divert_at_s": 1.3, "divert_to": [4.0, 0.0, -10.0]},
        {"id": "chaser", "behavior": "pursuit", "target": OWN_ID, "from": [3.0, 3.0, -10.0], "max_speed_m_s": 1.0}]}
    sim = TrafficSim(aircraft_from_scenario(Path("t"), doc))
    target = np.array([1.0, -1.0, -10.0])
    t = 0.0
    for _ in range(25):  # half a second in, moving
        sim.step(t, {OWN_ID: target})
        t += STEP_S
    futures = sim.futures(t, 30, 0.1, np.repeat(target[None, :], 2, axis=0))
    flown = [np.empty((31, 3)) for _ in futures]
    for i in range(31):
        for f, a in zip(flown, sim.aircraft, strict=True):
            f[i] = a.intruder.pos
        for _ in range(5):
            sim.step(t, {OWN_ID: target})
            t += STEP_S
    for f, g in zip(futures, flown, strict=True):
        assert f == pytest.approx(g, abs=1e-9)
