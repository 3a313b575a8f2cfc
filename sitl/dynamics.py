"""Nonlinear quadrotor rigid-body dynamics on a flat state vector, integrated with fixed-step RK4.

Frames: world NED, body FRD, quaternion ``[w, x, y, z]`` body -> world. SI units.

State ``x`` (length 17)::

    0:3   position NED (m)          3:6   velocity NED (m/s)
    6:10  attitude quaternion       10:13 body rates FRD (rad/s)
    13:17 rotor speeds (rad/s), rotors in PX4 quad-X order

Rotors (PX4 "Quadrotor X"): 1 front right CCW, 2 rear left CCW, 3 front left CW, 4 rear right CW.
Each rotor makes thrust ``k w^2`` along body -z and a reaction torque ``s (b w^2 + I_r dw/dt)``
about body z, with ``s = +1`` for a CCW rotor (seen from above). Motors follow their command
with a first-order lag. Translational drag is linear in the airspeed, ``-A (v - wind)`` (Luukkonen
2011, eq. 12; the wind is a parameter the caller updates, see :mod:`sitl.wind`).

Pure: arrays in, arrays out; no clocks, no I/O. Compiled with numba.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl import quat
from sitl.config import VehicleConfig

# State layout.
POS, VEL, QUAT, RATE, ROTOR = 0, 3, 6, 10, 13
STATE_SIZE = 17

# Rotor geometry in units of the lever arm d = l / sqrt(2), and spin sign (+1 = CCW from above).
ROTOR_X = np.array([1.0, -1.0, 1.0, -1.0])
ROTOR_Y = np.array([1.0, -1.0, -1.0, 1.0])
ROTOR_SPIN = np.array([1.0, 1.0, -1.0, -1.0])

# Layout of the flat parameter vector the kernels take.
(P_MASS, P_G, P_K, P_B, P_IXX, P_IYY, P_IZZ, P_IR, P_AX, P_AY, P_AZ, P_TAU_MOTOR, P_W_MIN, P_W_MAX,
 P_GROUND, P_LEVER, P_WIND_N, P_WIND_E, P_WIND_D, P_MOTOR_OK) = range(20)
PARAM_SIZE = 23  # P_MOTOR_OK.. +4: 1.0 a working motor, 0.0 one failed (it makes no thrust)


def param_vector(cfg: VehicleConfig) -> np.ndarray:
    """The kernels' flat parameter vector for a configuration."""
    a, m = cfg.airframe, cfg.motors
    p = np.zeros(PARAM_SIZE)
    p[P_MASS] = a.mass_kg
    p[P_G] = cfg.simulation.gravity_m_s2
    p[P_K] = a.thrust_coefficient_n_s2
    p[P_B] = a.drag_torque_coefficient_n_m_s2
    p[P_IXX], p[P_IYY], p[P_IZZ] = a.inertia_kg_m2
    p[P_IR] = a.rotor_inertia_kg_m2
    p[P_AX], p[P_AY], p[P_AZ] = a.linear_drag_kg_s
    p[P_TAU_MOTOR] = m.time_constant_s
    p[P_W_MIN] = m.rotor_speed_min_rad_s
    p[P_W_MAX] = cfg.rotor_speed_max_rad_s
    p[P_GROUND] = cfg.simulation.ground_down_m
    p[P_LEVER] = a.arm_length_m / math.sqrt(2.0)
    p[P_MOTOR_OK:P_MOTOR_OK + 4] = 1.0
    return p


def initial_state(pos_ned_m, yaw_rad: float = 0.0, rotor_speed_rad_s: float = 0.0) -> np.ndarray:
    """A state at rest at ``pos_ned_m`` with the given heading and equal rotor speeds."""
    x = np.zeros(STATE_SIZE)
    x[POS:POS + 3] = pos_ned_m
    x[QUAT:QUAT + 4] = quat.from_euler(0.0, 0.0, yaw_rad)
    x[ROTOR:ROTOR + 4] = rotor_speed_rad_s
    return x


@njit(cache=True)
def derivative(x, w_cmd, p):
    """dx/dt for state ``x`` and rotor speed commands ``w_cmd`` (rad/s, already within limits)."""
    q = x[QUAT:QUAT + 4]
    v = x[VEL:VEL + 3]
    om = x[RATE:RATE + 3]
    w = x[ROTOR:ROTOR + 4]
    w_dot = (w_cmd - w) / p[P_TAU_MOTOR]

    thrust = 0.0
    tau = np.zeros(3)
    h_rotor_z = 0.0  # rotors' angular momentum about body z
    for i in range(4):
        t_i = p[P_K] * w[i] * w[i]
        thrust += t_i
        # r x F with r = d (x_i, y_i, 0) and F = (0, 0, -t_i)
        tau[0] -= p[P_LEVER] * ROTOR_Y[i] * t_i
        tau[1] += p[P_LEVER] * ROTOR_X[i] * t_i
        tau[2] += ROTOR_SPIN[i] * (p[P_B] * w[i] * w[i] + p[P_IR] * w_dot[i])
        h_rotor_z -= ROTOR_SPIN[i] * p[P_IR] * w[i]

    dx = np.empty(STATE_SIZE)
    dx[POS:POS + 3] = v
    bz = quat.dcm_z(q)
    m = p[P_MASS]
    dx[VEL] = -bz[0] * thrust / m - p[P_AX] * (v[0] - p[P_WIND_N]) / m
    dx[VEL + 1] = -bz[1] * thrust / m - p[P_AY] * (v[1] - p[P_WIND_E]) / m
    dx[VEL + 2] = -bz[2] * thrust / m - p[P_AZ] * (v[2] - p[P_WIND_D]) / m + p[P_G]

    # Quaternion kinematics: q_dot = 0.5 q * (0, omega)
    dx[QUAT:QUAT + 4] = 0.5 * quat.mul(q, np.array([0.0, om[0], om[1], om[2]]))

    # Euler's equation with the rotors' gyroscopic term: I om_dot = tau - om x (I om + h_rotor)
    ix, iy, iz = p[P_IXX], p[P_IYY], p[P_IZZ]
    hx, hy, hz = ix * om[0], iy * om[1], iz * om[2] + h_rotor_z
    dx[RATE] = (tau[0] - (om[1] * hz - om[2] * hy)) / ix
    dx[RATE + 1] = (tau[1] - (om[2] * hx - om[0] * hz)) / iy
    dx[RATE + 2] = (tau[2] - (om[0] * hy - om[1] * hx)) / iz
    dx[ROTOR:ROTOR + 4] = w_dot
    return dx


@njit(cache=True)
def rk4_step(x, w_cmd, p, dt):
    """One RK4 step of length ``dt`` with ``w_cmd`` held; returns the new state and a landed flag.

    The quaternion is renormalized, and the ground plane at ``P_GROUND`` (metres down) is enforced:
    the vehicle cannot go below it, and while its thrust cannot lift it, it rests there level
    (heading kept) with zero velocity and body rates.
    """
    k1 = derivative(x, w_cmd, p)
    k2 = derivative(x + 0.5 * dt * k1, w_cmd, p)
    k3 = derivative(x + 0.5 * dt * k2, w_cmd, p)
    k4 = derivative(x + dt * k3, w_cmd, p)
    xn = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    q = xn[QUAT:QUAT + 4]
    xn[QUAT:QUAT + 4] = q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    return xn, ground_contact(xn, p)


@njit(cache=True)
def ground_contact(x, p):
    """Project ``x`` (in place) onto the ground if it touches it; True while resting on it."""
    if x[POS + 2] < p[P_GROUND]:
        return False
    x[POS + 2] = p[P_GROUND]
    if x[VEL + 2] > 0.0:
        x[VEL + 2] = 0.0
    thrust = 0.0
    for i in range(4):
        thrust += p[P_K] * x[ROTOR + i] ** 2
    lift = thrust * -quat.dcm_z(x[QUAT:QUAT + 4])[2]
    if lift >= p[P_MASS] * p[P_G]:
        return False  # taking off
    x[VEL:VEL + 3] = 0.0
    x[RATE:RATE + 3] = 0.0
    yaw = quat.to_euler(x[QUAT:QUAT + 4])[2]
    x[QUAT:QUAT + 4] = quat.from_euler(0.0, 0.0, yaw)
    return True
