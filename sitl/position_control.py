"""PX4-like position/velocity hold: position P -> velocity PID -> thrust vector -> attitude setpoint.

Follows PX4's ``PositionControl`` (``_positionControl``, ``_velocityControl``,
``_accelerationControl``, ``ControlMath::thrustToAttitude``) with PX4's parameter names: the
velocity setpoint is limited by ``MPC_XY_VEL_MAX`` / ``MPC_Z_VEL_MAX_UP`` / ``_DN``, tilt by
``MPC_TILTMAX_AIR``, collective thrust to [``MPC_THR_MIN``, ``MPC_THR_MAX``] with vertical
priority, and the integrators stop winding up at saturation. Hold, takeoff and land modes build on
it. Pure: NumPy in, NumPy out; time step passed in.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from sitl import quat


class PositionControl:
    """Cascaded position and velocity controller; call :meth:`update` at a fixed rate."""

    def __init__(self, px4: Mapping[str, float], gravity_m_s2: float):
        self._px4 = px4
        self._g = gravity_m_s2
        self.reset()

    def reset(self) -> None:
        self._vel_int = np.zeros(3)
        self._prev_vel: np.ndarray | None = None

    def update(self, pos, vel, pos_sp, vel_ff, yaw_sp: float, dt: float) -> tuple[np.ndarray, float]:
        """Attitude setpoint quaternion and normalized thrust for position/velocity setpoints.

        Args:
            pos, vel: measured position (m) and velocity (m/s), NED.
            pos_sp: position setpoint (m, NED); an element that is NaN is not controlled, and then
                ``vel_ff`` alone sets that axis' velocity.
            vel_ff: velocity feed-forward (m/s, NED); NaN counts as 0.
            yaw_sp: heading setpoint (rad).
            dt: time since the last call (s).
        """
        k = self._px4
        p_gain = np.array([k["MPC_XY_P"], k["MPC_XY_P"], k["MPC_Z_P"]])
        pos_err = np.asarray(pos_sp, float) - pos
        vel_ff = np.asarray(vel_ff, float)
        vel_sp = np.where(np.isnan(vel_ff), 0.0, vel_ff) + p_gain * np.where(np.isnan(pos_err), 0.0, pos_err)
        xy = math.hypot(vel_sp[0], vel_sp[1])
        if xy > k["MPC_XY_VEL_MAX"]:
            vel_sp[:2] *= k["MPC_XY_VEL_MAX"] / xy
        vel_sp[2] = min(max(vel_sp[2], -k["MPC_Z_VEL_MAX_UP"]), k["MPC_Z_VEL_MAX_DN"])

        vel_p = np.array([k["MPC_XY_VEL_P_ACC"], k["MPC_XY_VEL_P_ACC"], k["MPC_Z_VEL_P_ACC"]])
        vel_i = np.array([k["MPC_XY_VEL_I_ACC"], k["MPC_XY_VEL_I_ACC"], k["MPC_Z_VEL_I_ACC"]])
        vel_d = np.array([k["MPC_XY_VEL_D_ACC"], k["MPC_XY_VEL_D_ACC"], k["MPC_Z_VEL_D_ACC"]])
        vel_dot = np.zeros(3) if self._prev_vel is None else (vel - self._prev_vel) / dt
        self._prev_vel = np.array(vel, float)
        vel_err = vel_sp - vel
        acc_sp = vel_p * vel_err + self._vel_int - vel_d * vel_dot

        thr_sp = self._acceleration_to_thrust(acc_sp)
        thr_sp, vel_err = self._saturate(thr_sp, acc_sp, vel_err, vel_p[0])
        self._vel_int += vel_i * vel_err * dt
        # The vertical integrator stands for the hover-thrust error: keep it within one g.
        self._vel_int[2] = min(max(self._vel_int[2], -self._g), self._g)
        return thrust_to_attitude(thr_sp, yaw_sp)

    def _acceleration_to_thrust(self, acc_sp: np.ndarray) -> np.ndarray:
        k = self._px4
        body_z = np.array([-acc_sp[0], -acc_sp[1], self._g - acc_sp[2]])
        body_z /= np.linalg.norm(body_z)
        body_z = _limit_tilt(body_z, math.radians(k["MPC_TILTMAX_AIR"]))
        hover = k["MPC_THR_HOVER"]
        thrust_ned_z = acc_sp[2] * (hover / self._g) - hover
        collective = min(thrust_ned_z / body_z[2], -k["MPC_THR_MIN"])
        return body_z * collective

    def _saturate(self, thr_sp, acc_sp, vel_err, vel_p_xy):
        k = self._px4
        thr_min, thr_max = k["MPC_THR_MIN"], k["MPC_THR_MAX"]
        vel_err = vel_err.copy()
        if (thr_sp[2] >= -thr_min and vel_err[2] >= 0.0) or (thr_sp[2] <= -thr_max and vel_err[2] <= 0.0):
            vel_err[2] = 0.0
        # Vertical priority: what is left of the thrust limit goes to the horizontal.
        thr_sp = thr_sp.copy()
        thr_sp[2] = max(thr_sp[2], -thr_max)
        xy_max = math.sqrt(max(thr_max ** 2 - thr_sp[2] ** 2, 0.0))
        xy = math.hypot(thr_sp[0], thr_sp[1])
        if xy > xy_max:
            thr_sp[:2] *= xy_max / xy
        # Tracking anti-windup (Rundqwist 1990), as PX4: unwind by what the thrust could not make.
        acc_produced_xy = thr_sp[:2] * (self._g / k["MPC_THR_HOVER"])
        vel_err[:2] -= (2.0 / vel_p_xy) * (acc_sp[:2] - acc_produced_xy)
        return thr_sp, vel_err


def _limit_tilt(body_z: np.ndarray, max_tilt: float) -> np.ndarray:
    """Tilt unit vector ``body_z`` (the body z axis in NED) toward world down to at most ``max_tilt``."""
    down = np.array([0.0, 0.0, 1.0])
    angle = math.acos(min(max(float(body_z @ down), -1.0), 1.0))
    if angle <= max_tilt:
        return body_z
    rejection = body_z - (body_z @ down) * down
    norm = np.linalg.norm(rejection)
    if norm < 1e-9:
        return down.copy()
    return math.cos(max_tilt) * down + math.sin(max_tilt) * rejection / norm


def thrust_to_attitude(thr_sp: np.ndarray, yaw_sp: float) -> tuple[np.ndarray, float]:
    """Attitude quaternion whose body -z axis points along ``thr_sp``, with heading ``yaw_sp``.

    Returns the quaternion and the normalized thrust ``|thr_sp|``.
    """
    norm = float(np.linalg.norm(thr_sp))
    body_z = -thr_sp / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])
    y_c = np.array([-math.sin(yaw_sp), math.cos(yaw_sp), 0.0])
    body_x = _cross(y_c, body_z)
    if body_z[2] < 0.0:
        body_x = -body_x  # inverted flight keeps the nose on the heading
    if np.linalg.norm(body_x) < 1e-9:
        body_x = np.array([1.0, 0.0, 0.0])
    body_x /= np.linalg.norm(body_x)
    body_y = _cross(body_z, body_x)
    r = np.empty((3, 3))
    r[:, 0], r[:, 1], r[:, 2] = body_x, body_y, body_z
    return quat.from_dcm(r), norm


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (numpy's cross costs ~20 us a call here, at 100 Hz)."""
    (a0, a1, a2), (b0, b1, b2) = a.tolist(), b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
