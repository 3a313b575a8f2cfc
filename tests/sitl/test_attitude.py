"""The attitude loop: step response specification and the identified time constant."""

import math

import numpy as np
import pytest

from sitl import quat
from sitl.attitude_control import attitude_rate_setpoint, gain_vector
from sitl.identify import roll_step
from sitl.vehicle import Vehicle


def test_roll_step_settles_fast_without_much_overshoot(cfg):
    r = roll_step(cfg, step_deg=10.0)
    assert r.settling_time_s(0.1) < 0.5
    assert r.overshoot <= 0.2


def test_first_order_model_fits_the_step_response(cfg):
    tau, rms = roll_step(cfg, step_deg=10.0).first_order_fit()
    # The controller models this response as first order; the fit must be good enough to mean it.
    assert 0.05 < tau < 0.4
    assert rms < 0.1 * math.radians(10.0)
    # ...and the same constant describes small and large steps (linear about hover).
    tau_20, _ = roll_step(cfg, step_deg=20.0).first_order_fit()
    assert tau_20 == pytest.approx(tau, rel=0.05)


def test_attitude_error_gives_rate_setpoint_of_the_right_sign(cfg):
    g = gain_vector(cfg.px4)
    level = np.array([1.0, 0.0, 0.0, 0.0])
    for axis, angles in enumerate([(0.1, 0, 0), (0, 0.1, 0), (0, 0, 0.1)]):
        rate = attitude_rate_setpoint(level, quat.from_euler(*angles), g)
        assert rate[axis] > 0.0
        assert np.delete(np.abs(rate), axis).max() < 1e-9
    # Roll and pitch come before yaw: a pure yaw error is steered at MC_YAW_WEIGHT of its P.
    rate = attitude_rate_setpoint(level, quat.from_euler(0.0, 0.0, 0.1), g)
    assert rate[2] == pytest.approx(cfg.px4["MC_YAW_P"] * 0.1 * cfg.px4["MC_YAW_WEIGHT"], rel=0.01)
    # Rate limits bind on a large error.
    rate = attitude_rate_setpoint(level, quat.from_euler(2.5, 0.0, 0.0), g)
    assert rate[0] == pytest.approx(math.radians(cfg.px4["MC_ROLLRATE_MAX"]))


def test_yaw_step_is_reached(cfg):
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    v.set_attitude_target(quat.from_euler(0.0, 0.0, math.radians(90.0)), 0.25)
    v.step(400 * 6)  # effective yaw P is MC_YAW_P * MC_YAW_WEIGHT ~ 1.1/s, as in PX4
    assert math.degrees(v.euler[2]) == pytest.approx(90.0, abs=1.0)
    assert abs(v.velocity).max() < 0.05
