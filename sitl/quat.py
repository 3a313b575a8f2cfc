"""Quaternion helpers, ``[w, x, y, z]`` rotating body (FRD) to world (NED), as PX4 and MAVSDK use.

Compiled with numba so that the physics and inner-loop kernels can call them; they work on plain
NumPy arrays from Python too.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def mul(p, q):
    """Hamilton product p * q."""
    return np.array([
        p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3],
        p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2],
        p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1],
        p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0],
    ])


@njit(cache=True)
def conj(q):
    return np.array([q[0], -q[1], -q[2], -q[3]])


@njit(cache=True)
def to_dcm(q):
    """Rotation matrix R (body -> world) of a unit quaternion."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@njit(cache=True)
def dcm_z(q):
    """Third column of R: the body z axis (thrust points along its negative) in world axes."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


@njit(cache=True)
def from_euler(roll, pitch, yaw):
    """Quaternion of 3-2-1 (yaw, pitch, roll) Euler angles in radians."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


@njit(cache=True)
def to_euler(q):
    """3-2-1 Euler angles (roll, pitch, yaw) in radians of a unit quaternion."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(min(1.0, max(-1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


@njit(cache=True)
def between(src, dst):
    """Shortest rotation taking unit vector ``src`` onto unit vector ``dst``."""
    cr = np.cross(src, dst)
    dot = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2) < 1e-5 and dot < 0:
        # Opposite vectors: rotate half a turn about any axis orthogonal to src.
        a = np.abs(src)
        axis = np.zeros(3)
        axis[np.argmin(a)] = 1.0
        cr = np.cross(src, axis)
        q = np.array([0.0, cr[0], cr[1], cr[2]])
    else:
        q = np.array([dot + 1.0, cr[0], cr[1], cr[2]])
    return q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)


@njit(cache=True)
def from_dcm(r):
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method, numerically robust)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = np.array([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s])
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = np.array([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = np.array([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s])
    return q if q[0] >= 0.0 else -q
