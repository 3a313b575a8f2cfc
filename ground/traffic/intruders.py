"""Simulated intruder aircraft: a kinematic model, behaviours, and how their broadcasts are shaped.

Pure (time passed in, seeded randomness), so the `cmpc traffic` process and the lockstep scenario
runner fly exactly the same intruders. Positions are local NED metres about the field origin.

The kinematic model is a point mass whose velocity follows the behaviour's desired velocity with
at most ``max_accel_m_s2`` (a quadrotor-like intruder) and never exceeds ``max_speed_m_s``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

ARRIVE_M = 0.05  # within this of a point, it counts as reached


def _limit(v: np.ndarray, norm: float) -> np.ndarray:
    x, y, z = v.tolist()
    n = math.sqrt(x * x + y * y + z * z)
    return v if n <= norm or n == 0.0 else v * (norm / n)


def toward(pos, target, speed: float, max_accel: float) -> np.ndarray:
    """Velocity toward ``target`` at ``speed``, slowing so as to stop there with ``max_accel``."""
    (px, py, pz), (tx, ty, tz) = np.asarray(pos, float).tolist(), np.asarray(target, float).tolist()
    x, y, z = tx - px, ty - py, tz - pz
    dist = math.sqrt(x * x + y * y + z * z)  # scalar arithmetic: this runs 50 times a second per aircraft
    if dist < 1e-9:
        return np.zeros(3)
    k = min(speed, math.sqrt(2.0 * max_accel * dist)) / dist
    return np.array([x * k, y * k, z * k])


class Line:
    """From ``start`` to ``end`` at ``speed`` after ``start_delay_s``; stops at the end."""

    name = "line"

    def __init__(self, start, end, speed: float, start_delay_s: float = 0.0):
        self.start, self.end = np.asarray(start, float), np.asarray(end, float)
        self.speed, self.start_delay_s = speed, start_delay_s

    def desired_velocity(self, t_s: float, pos, target, max_accel: float) -> np.ndarray:
        if t_s < self.start_delay_s:
            return toward(pos, self.start, self.speed, max_accel)
        return toward(pos, self.end, self.speed, max_accel)


class Divert(Line):
    """A line until ``divert_at_s``, then toward ``divert_to`` (the paper's diverting intruder)."""

    name = "divert"

    def __init__(self, start, end, speed: float, divert_at_s: float, divert_to, start_delay_s: float = 0.0):
        super().__init__(start, end, speed, start_delay_s)
        self.divert_at_s, self.divert_to = divert_at_s, np.asarray(divert_to, float)

    def desired_velocity(self, t_s, pos, target, max_accel):
        if t_s >= self.divert_at_s:
            return toward(pos, self.divert_to, self.speed, max_accel)
        return super().desired_velocity(t_s, pos, target, max_accel)


class Pursuit:
    """Pure pursuit in 3-D at ``max_speed`` toward the target's latest broadcast position (the
    paper's ballistic adversary); holds its start point until the first target report."""

    name = "pursuit"

    def __init__(self, target_id: str, start, max_speed: float):
        self.target_id, self.start, self.speed = target_id, np.asarray(start, float), max_speed

    def desired_velocity(self, t_s, pos, target, max_accel):
        if target is None:
            return toward(pos, self.start, self.speed, max_accel)
        (tx, ty, tz), (px, py, pz) = np.asarray(target, float).tolist(), pos.tolist()
        x, y, z = tx - px, ty - py, tz - pz
        dist = math.sqrt(x * x + y * y + z * z)
        return np.zeros(3) if dist < 1e-9 else np.array([x, y, z]) * (self.speed / dist)


class Hold:
    name = "hold"

    def __init__(self, at, speed: float = 1.0):
        self.at, self.speed = np.asarray(at, float), speed

    def desired_velocity(self, t_s, pos, target, max_accel):
        return toward(pos, self.at, self.speed, max_accel)


class Waypoints:
    """Through ``points`` in order, each at its own speed; stops at the last."""

    name = "waypoints"

    def __init__(self, points: list[tuple[np.ndarray, float]]):
        if not points:
            raise ValueError("waypoints: at least one point is needed")
        self.points = [(np.asarray(p, float), float(s)) for p, s in points]
        self.index = 0

    def desired_velocity(self, t_s, pos, target, max_accel):
        point, speed = self.points[self.index]
        if np.linalg.norm(point - pos) < ARRIVE_M * 4 and self.index < len(self.points) - 1:
            self.index += 1
            point, speed = self.points[self.index]
        if self.index < len(self.points) - 1:  # pass through, do not stop
            offset = point - pos
            dist = float(np.linalg.norm(offset))
            return np.zeros(3) if dist < 1e-9 else offset / dist * speed
        return toward(pos, point, speed, max_accel)


class Replay:
    """A recorded track, ``(t_s, pos, vel)`` rows, played back by interpolation (no kinematics)."""

    name = "replay"

    def __init__(self, rows: list[tuple[float, np.ndarray, np.ndarray]]):
        if len(rows) < 1:
            raise ValueError("replay: the recording is empty")
        rows = sorted(rows, key=lambda r: r[0])
        self.t = np.array([r[0] for r in rows]) - rows[0][0]
        self.pos = np.array([r[1] for r in rows], float)
        self.vel = np.array([r[2] for r in rows], float)

    def state_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        pos = np.array([np.interp(t_s, self.t, self.pos[:, i]) for i in range(3)])
        vel = np.array([np.interp(t_s, self.t, self.vel[:, i]) for i in range(3)])
        return pos, vel

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])


@dataclass
class SimulatedIntruder:
    """One simulated aircraft: its behaviour and kinematic state."""

    id: str
    behavior: object
    pos: np.ndarray
    radius_m: float = 0.3
    max_speed_m_s: float = 2.0
    max_accel_m_s2: float = 3.0
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def step(self, t_s: float, dt: float, target_pos=None) -> None:
        """Advance by ``dt`` seconds; ``t_s`` is the time since the start at the beginning of the step."""
        if isinstance(self.behavior, Replay):
            self.pos, self.vel = self.behavior.state_at(t_s + dt)
            return
        wx, wy, wz = _limit(self.behavior.desired_velocity(t_s, self.pos, target_pos, self.max_accel_m_s2),
                            self.max_speed_m_s).tolist()
        vx, vy, vz = self.vel.tolist()
        ax, ay, az = wx - vx, wy - vy, wz - vz
        change, most = math.sqrt(ax * ax + ay * ay + az * az), self.max_accel_m_s2 * dt
        if change > most:
            ax, ay, az = ax * (most / change), ay * (most / change), az * (most / change)
        nx, ny, nz = vx + ax, vy + ay, vz + az
        px, py, pz = self.pos.tolist()
        h = 0.5 * dt
        self.pos = np.array([px + (vx + nx) * h, py + (vy + ny) * h, pz + (vz + nz) * h])
        self.vel = np.array([nx, ny, nz])


@dataclass(frozen=True)
class Shaping:
    """How broadcasts are degraded, all off by default: 1-sigma noise, latency, drop probability."""

    pos_noise_m: float = 0.0
    vel_noise_m_s: float = 0.0
    latency_s: float = 0.0
    drop_probability: float = 0.0


class Broadcast:
    """Turns true states into what receivers get, with seeded noise, drops and a latency queue."""

    def __init__(self, shaping: Shaping, seed: int = 0):
        self.shaping = shaping
        self.rng = np.random.default_rng(seed)
        self.queue: deque = deque()
        self.sent = 0
        self.dropped = 0

    def offer(self, t_s: float, pos: np.ndarray, vel: np.ndarray) -> None:
        s = self.shaping
        if s.drop_probability > 0.0 and self.rng.random() < s.drop_probability:
            self.dropped += 1
            return
        if s.pos_noise_m > 0.0:
            pos = pos + self.rng.normal(0.0, s.pos_noise_m, 3)
        if s.vel_noise_m_s > 0.0:
            vel = vel + self.rng.normal(0.0, s.vel_noise_m_s, 3)
        self.queue.append((t_s + s.latency_s, t_s, pos.copy(), vel.copy()))

    def due(self, t_s: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """Reports to send now: (measurement time, pos, vel)."""
        out = []
        while self.queue and self.queue[0][0] <= t_s + 1e-9:
            _, t_meas, pos, vel = self.queue.popleft()
            out.append((t_meas, pos, vel))
        self.sent += len(out)
        return out
