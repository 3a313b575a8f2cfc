"""The paper's claims judged on a pair of runs' metrics (pure)."""

import pytest

from ground.scenario import claims


def test_verdicts_follow_the_numbers():
    mpc = {"time_to_goal_s": 4.6, "path_length_m": 3.4, "collided": False}
    v = claims.verdict
    assert v("less-perturbed", mpc, {"time_to_goal_s": 4.0, "path_length_m": 3.0, "collided": False})[0] == \
        "supported"
    assert v("less-perturbed", mpc, {"time_to_goal_s": 4.0, "path_length_m": 3.9, "collided": False})[0] == \
        "partly supported"
    assert v("less-perturbed", mpc, {"time_to_goal_s": None, "path_length_m": 3.9, "collided": False})[0] == \
        "not supported"
    assert v("less-perturbed", mpc, {"time_to_goal_s": 4.0, "path_length_m": 3.0, "collided": True})[0] == \
        "not supported"
    hold = {"mean_goal_deviation_m": 0.5, "goal_crossings": 1, "collided": False}
    assert v("smaller-goal-deviation", hold, hold | {"mean_goal_deviation_m": 0.3})[0] == "supported"
    assert v("smaller-goal-deviation", hold, hold)[0] == "not supported"  # equal is not smaller
    rest, loop = {"mean_speed_second_half_m_s": 0.04, "collided": False}, {"mean_speed_second_half_m_s": 0.9,
                                                                          "collided": False}
    assert v("loops", rest, loop)[0] == "supported"
    assert v("loops", rest | {"mean_speed_second_half_m_s": 0.09}, loop)[0] == "partly supported"
    assert v("loops", loop, rest)[0] == "not supported"
    with pytest.raises(ValueError):
        v("faster", mpc, mpc)


def test_the_evidence_is_second_minus_first():
    mpc = {"time_to_goal_s": 4.5, "path_length_m": 3.0}
    e = claims.evidence("less-perturbed", mpc, {"time_to_goal_s": 4.0, "path_length_m": 3.5})
    assert e == pytest.approx({"time_to_goal_diff_s": -0.5, "path_length_diff_m": 0.5})
    assert claims.evidence("less-perturbed", mpc, {"time_to_goal_s": None, "path_length_m": 3.5})[
        "time_to_goal_diff_s"] is None  # never arrived: no difference
    assert set(claims.evidence("loops", {"mean_speed_second_half_m_s": 0.1}, {"mean_speed_second_half_m_s": 1.0})) \
        == {k for k, _ in claims.EVIDENCE["loops"]}
