"""X-quadrotor mixer: normalized collective thrust and body torques -> rotor speed commands.

Normalized units (as PX4's control allocation): collective thrust ``c`` in [0, 1] maps linearly to
total thrust in [0, max_thrust]; each rotor's normalized thrust ``t_i`` in [t_min, 1] is its
thrust over its maximum; a torque of 1 on roll or pitch is the largest differential the rotors can
make (a span of 1 in ``t_i``), and likewise on yaw. The allocation is

    t_i = c + (-y_i * roll + x_i * pitch + s_i * yaw) / 2

with rotor positions ``(x_i, y_i)`` in units of the lever arm and spin ``s_i`` (see
:mod:`sitl.dynamics`). Saturation keeps roll/pitch authority first: roll/pitch are scaled only if
they alone do not fit, then the collective is shifted to fit them, then yaw is scaled into what
headroom is left -- the priority of PX4's multirotor mixer.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl.dynamics import P_W_MAX, P_W_MIN, ROTOR_SPIN, ROTOR_X, ROTOR_Y

# Saturation flags, as PX4's rate controller reads them for anti-windup: positive and negative.
SAT_POS, SAT_NEG = 0, 3  # flags[SAT_POS + axis], flags[SAT_NEG + axis]


@njit(cache=True)
def mix(collective, torque, p, sat):
    """Rotor speed commands (rad/s) for normalized ``collective`` and ``torque`` (roll, pitch, yaw).

    ``sat`` (length 6) is overwritten with the axes whose request could not be met, as
    [roll+, pitch+, yaw+, roll-, pitch-, yaw-] flags (1.0 = saturated in that direction).
    """
    sat[:] = 0.0
    t_min = (p[P_W_MIN] / p[P_W_MAX]) ** 2
    rp = np.empty(4)
    for i in range(4):
        rp[i] = 0.5 * (-ROTOR_Y[i] * torque[0] + ROTOR_X[i] * torque[1])
    lo, hi = rp.min(), rp.max()
    room = 1.0 - t_min
    if hi - lo > room:
        rp *= room / (hi - lo)
        _flag(sat, 0, torque[0])
        _flag(sat, 1, torque[1])
        lo, hi = rp.min(), rp.max()
    c = min(max(collective, t_min - lo), 1.0 - hi)

    alpha = 1.0
    for i in range(4):
        y_i = 0.5 * ROTOR_SPIN[i] * torque[2]
        base = c + rp[i]
        if y_i > 0.0:
            alpha = min(alpha, (1.0 - base) / y_i)
        elif y_i < 0.0:
            alpha = min(alpha, (t_min - base) / y_i)
    alpha = max(alpha, 0.0)
    if alpha < 1.0:
        _flag(sat, 2, torque[2])

    w = np.empty(4)
    for i in range(4):
        t_i = min(max(c + rp[i] + alpha * 0.5 * ROTOR_SPIN[i] * torque[2], t_min), 1.0)
        w[i] = p[P_W_MAX] * math.sqrt(t_i)
    return w


@njit(cache=True)
def _flag(sat, axis, request):
    if request > 0.0:
        sat[SAT_POS + axis] = 1.0
    elif request < 0.0:
        sat[SAT_NEG + axis] = 1.0


@njit(cache=True)
def allocation(w, p):
    """Inverse of :func:`mix` when unsaturated: rotor speeds -> normalized (collective, torque)."""
    t = (w / p[P_W_MAX]) ** 2
    c = t.mean()
    roll = -(ROTOR_Y * t).sum() / 2.0
    pitch = (ROTOR_X * t).sum() / 2.0
    yaw = (ROTOR_SPIN * t).sum() / 2.0
    return c, np.array([roll, pitch, yaw])

