"""The vehicle's fast loop: attitude -> rate -> mixer -> physics, ``n`` fixed steps in one call.

One compiled call advances the vehicle by many physics steps with the setpoint held, so the
Python around it pays its call overhead once per batch, not once per 2.5 ms step.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sitl.attitude_control import C_INT, C_PREV_RATE, C_SAT, attitude_rate_setpoint, rate_control
from sitl.dynamics import P_MOTOR_OK, QUAT, RATE, rk4_step
from sitl.mixer import mix


@njit(cache=True)
def run(x, ctrl, q_sp, rate_sp_in, use_attitude, thrust, p, g, dt, n, armed, landed):
    """Advance state ``x`` by ``n`` steps of ``dt`` seconds; returns (new x, landed).

    Args:
        x: state vector (see :mod:`sitl.dynamics`); not modified.
        ctrl: controller memory (see :mod:`sitl.attitude_control`); updated in place.
        q_sp: attitude setpoint quaternion, used when ``use_attitude``.
        rate_sp_in: body rate setpoint (rad/s), used when not ``use_attitude``.
        thrust: normalized collective thrust in [0, 1].
        p, g: parameter and gain vectors.
        armed: when False the motors are commanded to stop and the integrators reset.
        landed: whether the vehicle rests on the ground at the start.
    """
    w_stop = np.zeros(4)
    sat = np.zeros(6)
    for _ in range(n):
        if armed:
            q = x[QUAT:QUAT + 4]
            rate = x[RATE:RATE + 3]
            rate_sp = attitude_rate_setpoint(q, q_sp, g) if use_attitude else rate_sp_in
            torque = rate_control(rate_sp, rate, ctrl, g, dt, landed)
            w_cmd = mix(thrust, torque, p, sat) * p[P_MOTOR_OK:P_MOTOR_OK + 4]
            ctrl[C_SAT:C_SAT + 6] = sat
        else:
            w_cmd = w_stop
            ctrl[C_INT:C_INT + 3] = 0.0
            ctrl[C_PREV_RATE:C_PREV_RATE + 3] = x[RATE:RATE + 3]
        x, landed = rk4_step(x, w_cmd, p, dt)
    return x, landed
