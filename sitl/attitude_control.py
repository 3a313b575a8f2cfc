"""PX4-like multicopter inner loop: attitude P controller and body-rate PID with anti-windup.

Follows PX4's ``AttitudeControl::update`` (tilt first, yaw weighted by ``MC_YAW_WEIGHT``) and
``RateControl::update`` (K * (P e + I int e - D rate_dot), integrator frozen in the direction
the mixer saturates and limited by ``MC_*_INT_LIM``), with PX4's parameter names. Outputs are
normalized torques for :func:`sitl.mixer.mix`. Pure, compiled with numba.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from numba import njit

from sitl import quat
from sitl.mixer import SAT_NEG, SAT_POS

# Layout of the gain vector.
G_ATT_P = 0       # 3: MC_ROLL_P, MC_PITCH_P, MC_YAW_P (1/s)
G_YAW_W = 3       # MC_YAW_WEIGHT
G_RATE_MAX = 4    # 3: rad/s
G_RATE_P = 7      # 3: already multiplied by MC_*RATE_K
G_RATE_I = 10     # 3
G_RATE_D = 13     # 3
G_INT_LIM = 16    # 3
GAIN_SIZE = 19

# Layout of the controller's memory.
C_INT = 0         # 3: rate integrators
C_PREV_RATE = 3   # 3: last body rates, for the D term
C_SAT = 6         # 6: mixer saturation flags of the last step
CTRL_SIZE = 12

_AXES = (("ROLL", "RR"), ("PITCH", "PR"), ("YAW", "YR"))


def gain_vector(px4: Mapping[str, float]) -> np.ndarray:
    """The kernels' gain vector from PX4 parameters (PX4 units; rate limits in deg/s)."""
    g = np.zeros(GAIN_SIZE)
    g[G_YAW_W] = px4["MC_YAW_WEIGHT"]
    for i, (axis, short) in enumerate(_AXES):
        k = px4[f"MC_{axis}RATE_K"]
        g[G_ATT_P + i] = px4[f"MC_{axis}_P"]
        g[G_RATE_MAX + i] = math.radians(px4[f"MC_{axis}RATE_MAX"])
        g[G_RATE_P + i] = k * px4[f"MC_{axis}RATE_P"]
        g[G_RATE_I + i] = k * px4[f"MC_{axis}RATE_I"]
        g[G_RATE_D + i] = k * px4[f"MC_{axis}RATE_D"]
        g[G_INT_LIM + i] = px4[f"MC_{short}_INT_LIM"]
    return g


@njit(cache=True)
def attitude_rate_setpoint(q, qd, g):
    """Body rate setpoint (rad/s) steering attitude ``q`` to setpoint ``qd`` (unit quaternions)."""
    e_z = quat.dcm_z(q)
    e_z_d = quat.dcm_z(qd)
    qd_red = quat.between(e_z, e_z_d)
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        qd_red = qd.copy()  # thrust vectors opposite: full attitude control already has no yaw
    else:
        qd_red = quat.mul(qd_red, q)  # world-frame tilt-only setpoint
    q_mix = quat.mul(quat.conj(qd_red), qd)
    if q_mix[0] < 0.0:
        q_mix = -q_mix
    w = g[G_YAW_W]
    c0 = min(max(q_mix[0], -1.0), 1.0)
    c3 = min(max(q_mix[3], -1.0), 1.0)
    qd_mixed = quat.mul(qd_red, np.array([math.cos(w * math.acos(c0)), 0.0, 0.0,
                                          math.sin(w * math.asin(c3))]))
    qe = quat.mul(quat.conj(q), qd_mixed)
    sign = 1.0 if qe[0] >= 0.0 else -1.0
    rate_sp = np.empty(3)
    for i in range(3):
        r = 2.0 * sign * qe[1 + i] * g[G_ATT_P + i]
        rate_sp[i] = min(max(r, -g[G_RATE_MAX + i]), g[G_RATE_MAX + i])
    return rate_sp


@njit(cache=True)
def rate_control(rate_sp, rate, ctrl, g, dt, landed):
    """Normalized body torques from the rate error; updates the integrators in ``ctrl``."""
    torque = np.empty(3)
    for i in range(3):
        err = rate_sp[i] - rate[i]
        rate_dot = (rate[i] - ctrl[C_PREV_RATE + i]) / dt
        torque[i] = g[G_RATE_P + i] * err + ctrl[C_INT + i] - g[G_RATE_D + i] * rate_dot
        ctrl[C_PREV_RATE + i] = rate[i]
        if landed:
            continue  # as PX4: no integration on the ground
        if ctrl[C_SAT + SAT_POS + i] > 0.0:
            err = min(err, 0.0)
        if ctrl[C_SAT + SAT_NEG + i] > 0.0:
            err = max(err, 0.0)
        # PX4 fades the I gain out for large errors (400 deg/s) to limit windup in fast manoeuvres.
        fade = err / math.radians(400.0)
        fade = max(0.0, 1.0 - fade * fade)
        lim = g[G_INT_LIM + i]
        ctrl[C_INT + i] = min(max(ctrl[C_INT + i] + fade * g[G_RATE_I + i] * err * dt, -lim), lim)
    return torque
