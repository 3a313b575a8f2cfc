"""Intruder predictors: where an intruder will be at each step of the horizon, under a hypothesis.

Each is a pure function of the intruder's track, the ownship's position and the horizon timing,
returning positions for t = 0..N (shape (N+1, 3), NED metres). They satisfy :class:`Predictor`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Intruder:
    """An intruder as the controller sees it: NED position (m) and velocity (m/s), radius (m) and
    the maximum speed assumed by the ballistic hypothesis (m/s)."""

    id: str
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    radius_m: float
    max_speed_m_s: float


class Predictor(Protocol):
    name: str

    def __call__(self, intruder: Intruder, own_pos_ned_m: np.ndarray, steps: int, dt: float) -> np.ndarray:
        """Predicted positions for t = 0..steps, shape (steps + 1, 3)."""
        ...


class ConstantVelocity:
    """The intruder keeps its current velocity (the paper's constant-velocity contingency)."""

    name = "constant-velocity"

    def __call__(self, intruder, own_pos_ned_m, steps, dt):
        t = np.arange(steps + 1)[:, None] * dt
        return intruder.pos_ned_m[None, :] + t * intruder.vel_ned_m_s[None, :]


class Ballistic:
    """The intruder flies straight at its maximum speed toward the ownship's current position and
    stops there (the paper's adversary). One already at the ownship's position stays where it is."""

    name = "ballistic"

    def __call__(self, intruder, own_pos_ned_m, steps, dt):
        offset = np.asarray(own_pos_ned_m, float) - intruder.pos_ned_m
        dist = float(np.linalg.norm(offset))
        t = np.arange(steps + 1) * dt
        if dist < 1e-9:
            return np.repeat(intruder.pos_ned_m[None, :], steps + 1, axis=0)
        travelled = np.minimum(intruder.max_speed_m_s * t, dist)
        return intruder.pos_ned_m[None, :] + travelled[:, None] * (offset / dist)[None, :]


PREDICTORS: dict[str, Predictor] = {p.name: p for p in (ConstantVelocity(), Ballistic())}
