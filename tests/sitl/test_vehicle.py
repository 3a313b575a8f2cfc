"""The Vehicle facade: validated setpoints, position hold, parameters, clock, noise."""

import math

import numpy as np
import pytest

from sitl.config import load_vehicle_config
from sitl.vehicle import SetpointError, Vehicle

LEVEL = [1.0, 0.0, 0.0, 0.0]


@pytest.fixture
def vehicle(cfg):
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    v.set_attitude_target(LEVEL, 0.3)
    return v


@pytest.mark.parametrize(
    ("q", "thrust", "message"),
    [
        ([math.nan, 0, 0, 0], 0.25, "finite"),
        ([1, 0, math.inf, 0], 0.25, "finite"),
        ([0.5, 0, 0, 0], 0.25, "unit length"),
        ([1, 0, 0], 0.25, "4 elements"),
        (LEVEL, 1.5, r"within \[0, 1\]"),
        (LEVEL, -0.1, r"within \[0, 1\]"),
        (LEVEL, math.nan, r"within \[0, 1\]"),
        (LEVEL, "lots", "a number"),
    ],
)
def test_bad_attitude_setpoints_are_rejected_and_change_nothing(vehicle, q, thrust, message):
    before = vehicle.command
    with pytest.raises(SetpointError, match=message):
        vehicle.set_attitude_target(q, thrust)
    after = vehicle.command
    assert after[0] == before[0] and np.array_equal(after[1], before[1]) and after[2] == before[2]


def test_bad_rate_and_position_setpoints_are_rejected(vehicle):
    with pytest.raises(SetpointError):
        vehicle.set_rate_target([0.0, math.nan, 0.0], 0.25)
    with pytest.raises(SetpointError):
        vehicle.set_position_target([0.0, math.inf, 0.0])
    with pytest.raises(SetpointError):
        vehicle.set_position_target(vel_ned_m_s=[0.0, 0.0])
    with pytest.raises(SetpointError):
        vehicle.set_position_target(yaw_rad=math.nan)
    assert vehicle.command[0] == "attitude"


def test_nearly_unit_quaternions_are_normalized(vehicle):
    vehicle.set_attitude_target([1.001, 0.0, 0.0, 0.0], 0.25)
    assert np.linalg.norm(vehicle.command[1]) == pytest.approx(1.0)


def test_thrust_above_hover_climbs_and_below_descends(cfg):
    for thrust, sign in [(0.3, -1), (0.2, 1)]:
        v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
        v.set_attitude_target(LEVEL, thrust)
        v.step(400)
        assert np.sign(v.velocity[2]) == sign


def test_position_hold_reaches_and_holds_a_point(cfg):
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    v.set_position_target([2.0, -1.0, -12.0], yaw_rad=math.radians(30.0))
    v.step(400 * 15)
    assert np.abs(v.position - [2.0, -1.0, -12.0]).max() < 0.05
    assert np.abs(v.velocity).max() < 0.05
    assert math.degrees(v.euler[2]) == pytest.approx(30.0, abs=1.0)


def test_airborne_spawn_hovers_in_position_hold(cfg):
    v = Vehicle(cfg, spawn_ned_m=(1.0, 2.0, -5.0), airborne=True)
    assert v.armed and not v.landed and v.command[0] == "position"
    v.step(400 * 5)
    assert np.abs(v.position - [1.0, 2.0, -5.0]).max() < 0.01


def test_airborne_spawn_below_ground_is_refused(cfg):
    with pytest.raises(ValueError, match="above the ground"):
        Vehicle(cfg, spawn_ned_m=(0.0, 0.0, 1.0), airborne=True)


def test_velocity_setpoint_with_free_axis(cfg):
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    v.set_position_target([math.nan, 0.0, -10.0], vel_ned_m_s=[1.0, 0.0, 0.0])
    v.step(400 * 8)
    assert v.velocity[0] == pytest.approx(1.0, abs=0.05)
    assert abs(v.position[1]) < 0.05 and abs(v.position[2] + 10.0) < 0.05


def test_parameters_are_validated_and_take_effect(cfg):
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    with pytest.raises(KeyError):
        v.set_param("NOT_A_PARAM", 1.0)
    with pytest.raises(ValueError, match="MC_ROLL_P"):
        v.set_param("MC_ROLL_P", 100.0)
    v.set_param("MC_ROLL_P", 3.0)
    assert v.params["MC_ROLL_P"] == 3.0
    assert cfg.px4["MC_ROLL_P"] == 6.5  # the config itself is untouched


def test_clock_is_exact_and_only_moves_with_step(cfg):
    v = Vehicle(cfg)
    assert v.clock.t_us == 0
    v.step(3)
    v.step(397)
    assert v.clock.t_us == 1_000_000 and v.measure().t_us == 1_000_000


def test_measurement_is_truth_without_noise(cfg):
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    v.step(10)
    m = v.measure()
    assert np.array_equal(m.pos_ned_m, v.position) and np.array_equal(m.q_wxyz, v.attitude)


def test_noise_is_seeded_and_repeatable(tmp_path):
    from sitl.config import DEFAULT_VEHICLE_CONFIG

    text = DEFAULT_VEHICLE_CONFIG.read_text().replace("position_m = 0.0", "position_m = 0.1")
    path = tmp_path / "noisy.toml"
    path.write_text(text)
    noisy = load_vehicle_config(path)
    a = [Vehicle(noisy, spawn_ned_m=(0, 0, -10), airborne=True).measure().pos_ned_m for _ in range(2)]
    assert np.array_equal(a[0], a[1])
    assert 0.0 < np.abs(a[0] - [0.0, 0.0, -10.0]).max() < 1.0
