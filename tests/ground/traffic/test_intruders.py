"""Simulated intruders: kinematic limits, each behaviour, and seeded broadcast shaping."""

import json

import numpy as np
import pytest

from ground.traffic.intruders import (
    Broadcast,
    Divert,
    Hold,
    Line,
    Pursuit,
    Replay,
    Shaping,
    SimulatedIntruder,
    Waypoints,
)
from ground.traffic.spec import TrafficError, aircraft_from_scenario, intruder_from_spec

DT = 0.02


def fly(intruder, seconds, target=None, t0=0.0):
    speeds, accels = [], []
    for k in range(int(round(seconds / DT))):
        v0 = intruder.vel.copy()
        tgt = target(t0 + k * DT) if callable(target) else target
        intruder.step(t0 + k * DT, DT, tgt)
        speeds.append(np.linalg.norm(intruder.vel))
        accels.append(np.linalg.norm(intruder.vel - v0) / DT)
    return np.array(speeds), np.array(accels)


def test_line_respects_speed_and_acceleration_and_stops_at_the_end():
    i = SimulatedIntruder("i", Line([2, 2, 0], [0, 0, 0], 1.0), np.array([2.0, 2.0, 0.0]), max_speed_m_s=2.0,
                 max_accel_m_s2=3.0)
    speeds, accels = fly(i, 6.0)
    assert speeds.max() <= 1.0 + 1e-9 and accels.max() <= 3.0 + 1e-9
    assert i.pos == pytest.approx([0, 0, 0], abs=0.02) and np.linalg.norm(i.vel) < 0.05
    assert speeds[int(1.0 / DT)] == pytest.approx(1.0)  # cruising after spin-up


def test_start_delay_holds_at_the_start():
    i = SimulatedIntruder("i", Line([1, 0, 0], [0, 0, 0], 1.0, start_delay_s=1.0), np.array([1.0, 0.0, 0.0]))
    fly(i, 0.9)
    assert i.pos == pytest.approx([1, 0, 0])


def test_divert_changes_target_at_its_time():
    i = SimulatedIntruder("i", Divert([2, 2, 0], [0, 0, 0], 1.0, 1.0, [0, 0, -1]), np.array([2.0, 2.0, 0.0]))
    fly(i, 1.0)
    before = i.pos.copy()
    fly(i, 8.0, t0=1.0)
    assert before[0] < 2.0 and i.pos == pytest.approx([0, 0, -1], abs=0.02)


def test_pursuit_turns_toward_a_moving_target_and_holds_before_the_first_report():
    i = SimulatedIntruder("p", Pursuit("own", [0, 0, 0], 2.0), np.zeros(3), max_speed_m_s=2.0)
    fly(i, 1.0)
    assert i.pos == pytest.approx([0, 0, 0])
    fly(i, 1.0, target=np.array([10.0, 0.0, 0.0]))
    assert i.vel[0] > 1.5
    fly(i, 1.5, target=np.array([i.pos[0], 10.0, 0.0]))  # the target moved east of it
    assert i.vel[1] > 1.5 and abs(i.vel[0]) < 0.3


def test_hold_waypoints_and_replay():
    i = SimulatedIntruder("h", Hold([1, 1, 1]), np.zeros(3))
    fly(i, 4.0)
    assert i.pos == pytest.approx([1, 1, 1], abs=0.02)
    w = SimulatedIntruder("w", Waypoints([([1, 0, 0], 1.0), ([1, 1, 0], 1.0)]), np.zeros(3))
    fly(w, 5.0)
    assert w.pos == pytest.approx([1, 1, 0], abs=0.03)
    r = SimulatedIntruder("r", Replay([(0.0, np.zeros(3), np.array([1.0, 0, 0])), (2.0, np.array([2.0, 0, 0]),
                                                                          np.array([1.0, 0, 0]))]), np.zeros(3))
    fly(r, 1.0)
    assert r.pos == pytest.approx([1.0, 0, 0]) and r.vel == pytest.approx([1.0, 0, 0])


def test_broadcast_shaping_is_seeded_and_off_by_default():
    clean = Broadcast(Shaping())
    clean.offer(0.0, np.ones(3), np.zeros(3))
    ((t, pos, vel),) = clean.due(0.0)
    assert t == 0.0 and pos == pytest.approx(np.ones(3))

    def run(seed):
        b = Broadcast(Shaping(0.1, 0.05, latency_s=0.2, drop_probability=0.3), seed)
        for k in range(100):
            b.offer(k * 0.1, np.zeros(3), np.zeros(3))
        early = b.due(0.15)
        return b.dropped, [p.tolist() for _, p, _ in b.due(100.0)], early

    d1, p1, early = run(3)
    d2, p2, _ = run(3)
    assert d1 == d2 and p1 == p2 and 15 < d1 < 45 and early == []  # nothing before the latency
    assert run(4)[1] != p1


def test_specs_are_validated_with_the_field_named(tmp_path):
    with pytest.raises(TrafficError, match=r"x to: required by behavior 'line'"):
        intruder_from_spec({"id": "a", "behavior": "line", "from": [0, 0, 0], "speed_m_s": 1}, "x")
    with pytest.raises(TrafficError, match=r"x at: not an option of behavior 'line'"):
        intruder_from_spec({"id": "a", "behavior": "line", "from": [0, 0, 0], "to": [1, 0, 0], "speed_m_s": 1,
                            "at": [0, 0, 0]}, "x")
    with pytest.raises(TrafficError, match=r"x drop_probability: must be within \[0.0, 1.0\], got 2"):
        intruder_from_spec({"id": "a", "behavior": "hold", "at": [0, 0, 0], "drop_probability": 2}, "x")
    scenario = tmp_path / "s.toml"
    wp = tmp_path / "wp.json"
    wp.write_text(json.dumps([[0, 0, 0], [1, 0, 0, 0.5]]))
    scenario.write_text('[[intruders]]\nid = "a"\nbehavior = "waypoints"\nfile = "wp.json"\n'
                        '[[intruders]]\nid = "b"\nbehavior = "hold"\nat = [1, 2, 3]\nrate_hz = 50\n')
    a, b = aircraft_from_scenario(scenario)
    assert a.intruder.behavior.points[1][1] == 0.5 and b.rate_hz == 50
    scenario.write_text('[[intruders]]\nid = "a"\nbehavior = "hold"\nat = [1, 2, 3]\n' * 2)
    with pytest.raises(TrafficError, match="unique"):
        aircraft_from_scenario(scenario)


def test_a_lead_in_reports_the_start_state_and_moves_nothing():
    """Before t = 0 (`cmpc traffic --start-at`) every aircraft is reported where it starts, at its own
    rate, and nothing moves; from t = 0 on the behaviours fly as without a lead-in."""
    from ground.traffic.sim import STEP_S, TrafficSim

    def spec(rate):
        return {"id": f"r{rate}", "behavior": "line", "from": [2, 2, 0], "to": [0, 0, 0], "speed_m_s": 1.0,
                "rate_hz": rate}

    led = TrafficSim([intruder_from_spec(spec(50), "x"), intruder_from_spec(spec(10), "x")])
    plain = TrafficSim([intruder_from_spec(spec(50), "x"), intruder_from_spec(spec(10), "x")])
    before = []
    for k in range(-25, 0):  # 0.5 s
        before += [(k, a.intruder.id, pos, vel) for a, pos, vel, _ in led.step(k * STEP_S, {})]
    assert [k for k, i, *_ in before if i == "r50"] == list(range(-25, 0))
    assert [k for k, i, *_ in before if i == "r10"] == [-25, -20, -15, -10, -5]
    for _, _, pos, vel in before:
        assert pos == pytest.approx([2, 2, 0]) and vel == pytest.approx([0, 0, 0])
    for k in range(0, 100):  # then the same flight, report for report
        a = [(x.intruder.id, p.tolist(), v.tolist()) for x, p, v, _ in led.step(k * STEP_S, {})]
        b = [(x.intruder.id, p.tolist(), v.tolist()) for x, p, v, _ in plain.step(k * STEP_S, {})]
        assert a == b, k
    assert led.aircraft[0].intruder.pos == pytest.approx(plain.aircraft[0].intruder.pos)
    assert np.linalg.norm(led.aircraft[0].intruder.pos - [2, 2, 0]) > 1.0  # it did fly
    # an aircraft already moving at t = 0 (a replay) is reported flying straight into its start
    moving = TrafficSim([intruder_from_spec(spec(50), "x")])
    moving.aircraft[0].intruder.vel = np.array([1.0, 0.0, 0.0])
    ((_, pos, vel, _),) = moving.step(-0.2, {})
    assert pos == pytest.approx([1.8, 2, 0]) and vel == pytest.approx([1, 0, 0])
