"""The X mixer: exact inverse when unsaturated, PX4's priorities when saturated."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl import dynamics
from sitl.mixer import allocation, mix


@pytest.fixture(scope="module")
def p(cfg):
    return dynamics.param_vector(cfg)


@settings(max_examples=200, deadline=None)
@given(c=st.floats(0.3, 0.7), r=st.floats(-0.2, 0.2), pi=st.floats(-0.2, 0.2), y=st.floats(-0.1, 0.1))
def test_mixer_inverts_the_allocation_when_unsaturated(cfg, c, r, pi, y):
    p = dynamics.param_vector(cfg)
    sat = np.zeros(6)
    w = mix(c, np.array([r, pi, y]), p, sat)
    c2, torque = allocation(w, p)
    assert c2 == pytest.approx(c, abs=1e-12)
    assert torque == pytest.approx([r, pi, y], abs=1e-12)
    assert not sat.any()


def test_physical_thrust_and_torque_match_the_normalized_request(cfg, p):
    sat = np.zeros(6)
    w = mix(0.4, np.array([0.1, -0.05, 0.02]), p, sat)
    k, lever = cfg.airframe.thrust_coefficient_n_s2, cfg.airframe.arm_length_m / np.sqrt(2)
    t = k * w**2
    t_max = cfg.max_thrust_n / 4
    assert t.sum() == pytest.approx(0.4 * cfg.max_thrust_n)
    roll_torque = -(lever * dynamics.ROTOR_Y * t).sum()
    assert roll_torque == pytest.approx(0.1 * 2 * lever * t_max)


def test_roll_pitch_keep_authority_when_collective_saturates(p):
    sat = np.zeros(6)
    c, torque = allocation(mix(0.95, np.array([0.3, 0.0, 0.0]), p, sat), p)
    assert torque[0] == pytest.approx(0.3)
    assert c == pytest.approx(0.85)  # collective gives way
    c, torque = allocation(mix(0.0, np.array([0.0, -0.2, 0.0]), p, sat), p)
    assert torque[1] == pytest.approx(-0.2) and c == pytest.approx(0.1)


def test_roll_pitch_before_yaw(p):
    sat = np.zeros(6)
    c, torque = allocation(mix(0.5, np.array([0.6, 0.0, 0.8]), p, sat), p)
    assert torque[0] == pytest.approx(0.6)
    assert 0.0 <= torque[2] < 0.8
    assert sat[2] == 1.0 and sat[0] == 0.0  # yaw+ saturated, roll not


def test_roll_alone_too_large_is_scaled_and_flagged(p):
    sat = np.zeros(6)
    w = mix(0.5, np.array([-3.0, 0.0, 0.0]), p, sat)
    c, torque = allocation(w, p)
    assert torque[0] == pytest.approx(-1.0)
    assert sat[3] == 1.0  # roll- saturated
    assert np.all(w <= p[dynamics.P_W_MAX] + 1e-9) and np.all(w >= 0.0)
