"""The rigid-body model against closed-form physics."""

import math

import numpy as np
import pytest

from sitl import dynamics, quat
from sitl.dynamics import POS, QUAT, RATE, ROTOR, VEL
from sitl.vehicle import Vehicle


def steady_rotors(cfg, thrust_n):
    return math.sqrt(thrust_n / 4 / cfg.airframe.thrust_coefficient_n_s2)


def test_hover_at_quarter_thrust_holds_altitude_within_1cm_for_10s(cfg):
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    v.set_attitude_target([1.0, 0.0, 0.0, 0.0], 0.25)
    worst = 0.0
    for _ in range(100):
        v.step(40)
        worst = max(worst, float(np.abs(v.position - [0.0, 0.0, -10.0]).max()))
    assert worst < 0.01
    assert v.clock.t_us == 10_000_000


def test_free_fall_matches_gravity_with_linear_drag(cfg):
    p = dynamics.param_vector(cfg)
    x = dynamics.initial_state([0.0, 0.0, -100.0])
    m, a, g = cfg.airframe.mass_kg, cfg.airframe.linear_drag_kg_s[2], cfg.simulation.gravity_m_s2
    dt, n = cfg.physics_dt_s, 800
    for _ in range(n):
        x, landed = dynamics.rk4_step(x, np.zeros(4), p, dt)
        assert not landed
    t = n * dt
    v_terminal = m * g / a
    v_expected = v_terminal * (1 - math.exp(-a * t / m))
    d_expected = v_terminal * (t - m / a * (1 - math.exp(-a * t / m)))
    assert x[VEL + 2] == pytest.approx(v_expected, rel=1e-9)
    assert x[POS + 2] - (-100.0) == pytest.approx(d_expected, rel=1e-9)
    assert np.allclose(x[[POS, POS + 1, VEL, VEL + 1]], 0.0)


@pytest.mark.parametrize("roll_deg", [-20.0, 5.0, 10.0, 30.0])
def test_held_roll_accelerates_east_at_g_tan_roll(cfg, roll_deg):
    roll = math.radians(roll_deg)
    p = dynamics.param_vector(cfg)
    x = dynamics.initial_state([0.0, 0.0, -10.0])
    x[QUAT:QUAT + 4] = quat.from_euler(roll, 0.0, 0.0)
    w = steady_rotors(cfg, cfg.weight_n / math.cos(roll))
    x[ROTOR:ROTOR + 4] = w
    dx = dynamics.derivative(x, np.full(4, w), p)
    g = cfg.simulation.gravity_m_s2
    assert dx[VEL + 1] == pytest.approx(g * math.tan(roll), rel=1e-12)
    assert dx[VEL] == pytest.approx(0.0, abs=1e-12)
    assert dx[VEL + 2] == pytest.approx(0.0, abs=1e-12)
    assert np.allclose(dx[RATE:RATE + 3], 0.0, atol=1e-9)


def test_closed_loop_roll_hold_gives_g_tan_roll_less_drag(cfg):
    roll = math.radians(10.0)
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    v.set_attitude_target(quat.from_euler(roll, 0.0, 0.0), 0.25 / math.cos(roll))
    v.step(400)  # attitude settled
    v0 = v.velocity
    v.step(4)
    accel = (v.velocity - v0) / (4 * cfg.physics_dt_s)
    m, a = cfg.airframe.mass_kg, cfg.airframe.linear_drag_kg_s[1]
    expected = cfg.simulation.gravity_m_s2 * math.tan(roll) - a / m * v0[1]
    assert accel[1] == pytest.approx(expected, rel=0.01)
    assert abs(v.velocity[2]) < 0.05


def test_yaw_torque_spins_the_vehicle_the_right_way(cfg):
    p = dynamics.param_vector(cfg)
    x = dynamics.initial_state([0.0, 0.0, -10.0])
    w = steady_rotors(cfg, cfg.weight_n)
    # Faster CCW rotors (1, 2) -> reaction torque clockwise from above -> positive yaw rate (FRD).
    x[ROTOR:ROTOR + 4] = [w * 1.05, w * 1.05, w * 0.95, w * 0.95]
    dx = dynamics.derivative(x, x[ROTOR:ROTOR + 4].copy(), p)
    assert dx[RATE + 2] > 0.0
    assert abs(dx[RATE]) < 1e-9 and abs(dx[RATE + 1]) < 1e-9


def test_front_rotors_pitch_nose_up_and_right_rotors_roll_left(cfg):
    p = dynamics.param_vector(cfg)
    x = dynamics.initial_state([0.0, 0.0, -10.0])
    w = steady_rotors(cfg, cfg.weight_n)
    x[ROTOR:ROTOR + 4] = [w * 1.05, w, w * 1.05, w]  # front right, front left faster
    assert dynamics.derivative(x, x[ROTOR:ROTOR + 4].copy(), p)[RATE + 1] > 0.0
    x[ROTOR:ROTOR + 4] = [w * 1.05, w, w, w * 1.05]  # front right, rear right faster
    assert dynamics.derivative(x, x[ROTOR:ROTOR + 4].copy(), p)[RATE] < 0.0


def test_motors_follow_commands_with_their_time_constant(cfg):
    p = dynamics.param_vector(cfg)
    x = dynamics.initial_state([0.0, 0.0, -100.0])
    tau = cfg.motors.time_constant_s
    steps = int(round(tau / cfg.physics_dt_s))
    for _ in range(steps):
        x, _ = dynamics.rk4_step(x, np.full(4, 1000.0), p, cfg.physics_dt_s)
    assert x[ROTOR] == pytest.approx(1000.0 * (1 - math.exp(-1)), rel=1e-5)  # RK4 error


def test_ground_contact_rests_and_never_sinks(cfg):
    v = Vehicle(cfg, spawn_ned_m=(3.0, 4.0, 0.0))
    assert v.landed and not v.armed
    v.step(400)
    assert v.position.tolist() == [3.0, 4.0, 0.0]
    # Dropped unpowered from 2 m: it lands, stops and stays on the ground plane.
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -2.0), airborne=True)
    v.disarm()
    lowest = -2.0
    for _ in range(200):
        v.step(4)
        lowest = max(lowest, v.position[2])
    assert lowest == 0.0
    assert v.landed and np.allclose(v.velocity, 0.0) and np.allclose(v.euler[:2], 0.0)


def test_armed_on_ground_lifts_off_only_above_hover(cfg):
    v = Vehicle(cfg)
    v.arm()
    v.set_attitude_target([1.0, 0.0, 0.0, 0.0], 0.2)
    v.step(400)
    assert v.landed and v.position[2] == 0.0
    v.set_attitude_target([1.0, 0.0, 0.0, 0.0], 0.3)
    v.step(400)
    assert not v.landed and v.position[2] < -0.1
