"""Intruder predictors against hand-computed cases, and their common contract."""

import numpy as np
import pytest

from fc.cmpc.predictors import PREDICTORS, Ballistic, ConstantVelocity, Intruder


def intruder(pos, vel=(0, 0, 0), speed=2.0):
    return Intruder("x", np.array(pos, float), np.array(vel, float), 0.3, speed)


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_every_predictor_keeps_the_contract(name):
    pred = PREDICTORS[name]
    out = pred(intruder([1.0, 2.0, -3.0], [0.5, 0, 0]), np.zeros(3), 30, 0.1)
    assert out.shape == (31, 3) and np.all(np.isfinite(out))
    assert out[0] == pytest.approx([1.0, 2.0, -3.0])  # t = 0 is where it is now
    assert pred.name == name


def test_constant_velocity():
    out = ConstantVelocity()(intruder([2, 2, 0], [-0.7, -0.7, 0.1]), np.zeros(3), 10, 0.1)
    assert out[10] == pytest.approx([1.3, 1.3, 0.1])
    assert out[3] == pytest.approx([2 - 0.21, 2 - 0.21, 0.03])


def test_ballistic_flies_at_max_speed_toward_the_ownship_and_stops_there():
    own = np.array([0.0, 3.0, -4.0])  # 5 m away from the origin
    out = Ballistic()(intruder([0, 0, 0], [9, 9, 9], speed=2.0), own, 30, 0.1)
    assert out[10] == pytest.approx([0.0, 1.2, -1.6])  # 2 m along the line after 1 s
    assert out[25] == pytest.approx(own) and out[30] == pytest.approx(own)  # reached at 2.5 s, then stays
    assert np.all(np.diff(np.linalg.norm(out - own, axis=1)) <= 1e-12)


def test_ballistic_intruder_at_the_ownship_stays():
    out = Ballistic()(intruder([1, 1, 1]), np.array([1.0, 1.0, 1.0]), 5, 0.1)
    assert np.all(out == 1.0)


def planned(pos, vel=(0, 0, 0), lead_s=0.2, pts=None, yields=False, dt=0.1):
    from fc.cmpc.predictors import PublishedPlan

    if pts is None:  # a plan from (0, 0, -10) east at 1 m/s, 31 points
        pts = np.array([[0.0, 0.1 * k, -10.0] for k in range(31)])
    return Intruder("other", np.array(pos, float), np.array(vel, float), 0.3, 2.0,
                    PublishedPlan(np.asarray(pts, float), dt, lead_s, yields))


def test_a_fresh_plan_is_retimed_to_our_horizon_and_extended_past_its_end():
    from fc.cmpc.predictors import FollowsPlan

    pred = FollowsPlan(max_age_s=0.5, tolerance_m=0.3)
    out = pred(planned([0.0, 0.2, -10.0], lead_s=0.2), np.zeros(3), 30, 0.1)
    assert out[0] == pytest.approx([0.0, 0.2, -10.0])   # 0.2 s into its plan
    assert out[10] == pytest.approx([0.0, 1.2, -10.0])
    assert out[30] == pytest.approx([0.0, 3.2, -10.0])  # 0.2 s past its 3 s: along its last step
    half = pred(planned([0.0, 0.25, -10.0], lead_s=0.25), np.zeros(3), 2, 0.1)
    assert half[1] == pytest.approx([0.0, 0.35, -10.0])  # between its points


def test_a_plan_that_turns_is_followed_where_constant_velocity_would_not_be():
    from fc.cmpc.predictors import FollowsPlan

    pts = np.array([[0.0, 0.1 * min(k, 10), -10.0 + 0.1 * max(k - 10, 0)] for k in range(31)])  # east, then down
    out = FollowsPlan()(planned([0.0, 0.0, -10.0], vel=(0, 1, 0), lead_s=0.0, pts=pts), np.zeros(3), 30, 0.1)
    assert out[30] == pytest.approx([0.0, 1.0, -8.0])
    assert ConstantVelocity()(planned([0.0, 0.0, -10.0], vel=(0, 1, 0)), np.zeros(3), 30, 0.1)[30] == \
        pytest.approx([0.0, 3.0, -10.0])


@pytest.mark.parametrize(("why", "kwargs"), [
    ("stale", {"lead_s": 0.6}),                 # older than max_age_s
    ("from the future", {"lead_s": -0.05}),
    ("off its plan", {"pos": [0.5, 0.2, -10.0]}),  # 0.5 m from where its plan says
    ("no plan", {"pts": "none"}),
])
def test_a_plan_not_to_trust_falls_back_to_constant_velocity(why, kwargs):
    from fc.cmpc.predictors import FollowsPlan

    pos = kwargs.pop("pos", [0.0, 0.2, -10.0])
    if kwargs.get("pts") == "none":
        intr = Intruder("other", np.array(pos), np.array([0.0, 1.0, 0.0]), 0.3, 2.0)
    else:
        intr = planned(pos, vel=(0, 1, 0), **kwargs)
    out = FollowsPlan(max_age_s=0.5, tolerance_m=0.3)(intr, np.zeros(3), 30, 0.1)
    assert out == pytest.approx(ConstantVelocity()(intr, np.zeros(3), 30, 0.1)), why


def test_an_aircraft_that_yields_is_not_held_by_the_nominal_horizon():
    from fc.cmpc.predictors import FollowsPlan

    assert FollowsPlan()(planned([0.0, 0.2, -10.0], yields=True), np.zeros(3), 30, 0.1) is None
    # unless its plan cannot be trusted: then it is held as a non-cooperative aircraft
    assert FollowsPlan()(planned([0.0, 0.2, -10.0], lead_s=0.9, yields=True), np.zeros(3), 30, 0.1) is not None


def test_a_pursuer_is_predicted_chasing_the_ownship_s_last_plan_within_its_limits():
    """Against a plan that flees at 3 m/s a 1.5 m/s pursuer falls behind; against one that holds
    it closes in; it never outruns its speed nor turns harder than its acceleration allows."""
    from fc.cmpc.predictors import Pursuit

    p = Pursuit(max_accel_m_s2=4.0)
    chaser = Intruder("p", np.array([0.0, 0.0, -10.0]), np.array([1.5, 0.0, 0.0]), 0.3, 1.5)
    t = np.arange(31) * 0.1
    fleeing = np.stack([3.0 + 3.0 * t, np.zeros(31), np.full(31, -10.0)], axis=1)
    staying = np.repeat([[3.0, 0.0, -10.0]], 31, axis=0)
    away = p(chaser, fleeing[0], 30, 0.1, fleeing)
    near = p(chaser, staying[0], 30, 0.1, staying)
    gap_away = np.linalg.norm(away - fleeing, axis=1)
    assert gap_away[-1] > gap_away[0] + 4.0 and np.linalg.norm(near[-1] - staying[-1]) < 0.5
    step = np.linalg.norm(np.diff(near, axis=0), axis=1) / 0.1
    assert step.max() <= 1.5 + 1e-9
    # without a plan of the last tick: toward where the ownship is now
    assert np.linalg.norm(p(chaser, staying[0], 30, 0.1)[-1] - staying[0]) < 0.5
