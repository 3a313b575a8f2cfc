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
