"""Intruder predictors: where an intruder will be at each step of the horizon, under a hypothesis.

Each is a pure function of the intruder's track, the ownship's position (and, for the pursuit
hypothesis, the ownship's last plan) and the horizon timing, returning positions for t = 0..N
(shape (N+1, 3), NED metres), or None where the horizon does not hold the intruder at all. They
satisfy :class:`Predictor`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class PublishedPlan:
    """Another aircraft's own nominal plan, as it published it: positions NED (m) at ``t0 + k dt_s``
    (k = 0..M), seen ``lead_s`` after t0 (our horizon's t = 0 is ``t0 + lead_s``). ``cooperative``:
    its controller flies around our plan too; ``yields``: it gives way to us (the priority rule,
    :mod:`fc.core`), so our nominal horizon need not hold it."""

    pos_ned_m: np.ndarray
    dt_s: float
    lead_s: float
    yields: bool = False
    cooperative: bool = False

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """Positions at times ``t_s`` after t0: interpolated, and past its end along its last step."""
        pts = self.pos_ned_m
        u = np.asarray(t_s, float) / self.dt_s
        k = np.clip(np.floor(u).astype(int), 0, len(pts) - 2)
        w = (u - k)[:, None]
        return pts[k] + w * (pts[k + 1] - pts[k])


@dataclass(frozen=True)
class Intruder:
    """An intruder as the controller sees it: NED position (m) and velocity (m/s), radius (m), the
    maximum speed assumed by the ballistic hypothesis (m/s), if it publishes one, its plan,
    where the truth is known (the oracle of a lockstep run) its future, and with a tracker the
    covariance of its state."""

    id: str
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    radius_m: float
    max_speed_m_s: float
    plan: PublishedPlan | None = None
    future: np.ndarray | None = None  # (M+1, 3) its true positions at the horizon's steps, where known
    cov: np.ndarray | None = None     # (3, 2, 2) a tracker's covariance of position and velocity per axis, now


def vertical_sense(intruder: Intruder) -> int:
    """The side we pass a cooperative aircraft on, by the priority rule (as TCAS coordinates its
    climb and descend advisories): +1 above it (it yields to us), -1 below it, 0 for an aircraft
    that does not cooperate. The solver shifts the aircraft's region by
    ``vertical_sense_m * sense`` down and grows it by as much: a superset of the region, larger
    only on the other side."""
    plan = intruder.plan
    if plan is None or not plan.cooperative:
        return 0
    return 1 if plan.yields else -1


class Predictor(Protocol):
    name: str

    def __call__(self, intruder: Intruder, own_pos_ned_m: np.ndarray, steps: int, dt: float,
                 own_path: np.ndarray | None = None) -> np.ndarray | None:
        """Predicted positions for t = 0..steps, shape (steps + 1, 3); None: not held. ``own_path``:
        where the ownship's last plan has it at those steps (None: no plan of the last tick)."""
        ...


class ConstantVelocity:
    """The intruder keeps its current velocity (the paper's constant-velocity contingency)."""

    name = "constant-velocity"

    def __call__(self, intruder, own_pos_ned_m, steps, dt, own_path=None):
        t = np.arange(steps + 1)[:, None] * dt
        return intruder.pos_ned_m[None, :] + t * intruder.vel_ned_m_s[None, :]


class Ballistic:
    """The intruder flies straight at its maximum speed toward the ownship's current position and
    stops there (the paper's adversary). One already at the ownship's position stays where it is."""

    name = "ballistic"

    def __call__(self, intruder, own_pos_ned_m, steps, dt, own_path=None):
        offset = np.asarray(own_pos_ned_m, float) - intruder.pos_ned_m
        dist = float(np.linalg.norm(offset))
        t = np.arange(steps + 1) * dt
        if dist < 1e-9:
            return np.repeat(intruder.pos_ned_m[None, :], steps + 1, axis=0)
        travelled = np.minimum(intruder.max_speed_m_s * t, dist)
        return intruder.pos_ned_m[None, :] + travelled[:, None] * (offset / dist)[None, :]


class Pursuit:
    """The intruder chases us: from its state now, at the hypothesis' maximum speed, turning at most
    ``max_accel_m_s2``, toward where the ownship's last plan has it at each step (where it is now,
    without one) -- pure pursuit of the ownship's broadcast position, the guidance the campaign's
    pursuers fly. The ownship's plan changes as it flees, so each tick predicts against the last
    tick's plan: a fixed point the ticks iterate on."""

    name = "pursuit"
    SUBSTEPS = 5  # integration steps per horizon step

    def __init__(self, max_accel_m_s2: float = 4.0):
        self.max_accel_m_s2 = max_accel_m_s2

    def __call__(self, intruder, own_pos_ned_m, steps, dt, own_path=None):
        pos, vel = np.array(intruder.pos_ned_m, float), np.array(intruder.vel_ned_m_s, float)
        speed, h = intruder.max_speed_m_s, dt / self.SUBSTEPS
        dv_max = self.max_accel_m_s2 * h
        out = np.empty((steps + 1, 3))
        out[0] = pos
        for i in range(steps):
            target = np.asarray(own_pos_ned_m, float) if own_path is None else own_path[min(i, len(own_path) - 1)]
            for _ in range(self.SUBSTEPS):
                offset = target - pos
                dist = float(np.linalg.norm(offset))
                want = offset * (speed / dist) if dist > 1e-9 else np.zeros(3)
                change = want - vel
                size = float(np.linalg.norm(change))
                if size > dv_max:
                    change *= dv_max / size
                new = vel + change
                pos = pos + 0.5 * (vel + new) * h
                vel = new
            out[i + 1] = pos
        return out


class Truth:
    """The intruder's true future, where the caller knows it (``Intruder.future``: the oracle of a
    lockstep run, which flies the traffic forward); past its end, or without one, constant velocity
    from its last known step."""

    name = "truth"

    def __call__(self, intruder, own_pos_ned_m, steps, dt, own_path=None):
        future = intruder.future
        if future is None or len(future) == 0:
            return ConstantVelocity()(intruder, own_pos_ned_m, steps, dt)
        out = np.empty((steps + 1, 3))
        known = min(len(future), steps + 1)
        out[:known] = future[:known]
        if known < steps + 1:
            last_vel = (future[-1] - future[-2]) / dt if len(future) > 1 else intruder.vel_ned_m_s
            out[known:] = future[-1] + np.arange(1, steps + 2 - known)[:, None] * dt * last_vel
        return out


class FollowsPlan:
    """The cooperative hypothesis: an aircraft that publishes a plan flies it. Its nominal plan is
    re-timed to our horizon by its time stamp; one that yields to us is not held. The plan is not
    trusted, and the aircraft is held at constant velocity, when it is older than ``max_age_s``,
    when the aircraft is off it by more than ``tolerance_m``, or when it has none."""

    name = "plan"

    def __init__(self, max_age_s: float = 0.5, tolerance_m: float = 0.3):
        self.max_age_s, self.tolerance_m = max_age_s, tolerance_m
        self._fallback = ConstantVelocity()

    def usable(self, intruder: Intruder) -> bool:
        plan = intruder.plan
        if plan is None or len(plan.pos_ned_m) < 2 or not 0.0 <= plan.lead_s <= self.max_age_s:
            return False
        now = plan.at(np.array([plan.lead_s]))[0]
        return float(np.linalg.norm(now - intruder.pos_ned_m)) <= self.tolerance_m

    def __call__(self, intruder, own_pos_ned_m, steps, dt, own_path=None):
        if not self.usable(intruder):
            return self._fallback(intruder, own_pos_ned_m, steps, dt)
        if intruder.plan.yields:
            return None
        return intruder.plan.at(intruder.plan.lead_s + np.arange(steps + 1) * dt)


# the contingencies a controller may be given by name
PREDICTORS: dict[str, Predictor] = {p.name: p for p in (ConstantVelocity(), Ballistic(), Pursuit())}
TRUTH = Truth()  # the oracle's: only a lockstep run knows the future it reads
FOLLOWS_PLAN = FollowsPlan()  # the cooperative controller's nominal hypothesis


def contingency_names(text: str) -> str:
    """A command line's hypotheses: one name of :data:`PREDICTORS`, or several joined by commas (one
    contingency horizon each), each once; normalized (``"constant-velocity,ballistic"``)."""
    names = [n.strip() for n in str(text).split(",")]
    bad = [n for n in names if n not in PREDICTORS]
    if bad or len(set(names)) != len(names):
        raise ValueError(f"expected one or more of {', '.join(sorted(PREDICTORS))}, joined by commas, each once; "
                         f"got {text!r}")
    return ",".join(names)


def position_sigma_along(cov: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """(len(t_s),) the 1-sigma of a track's position ``t_s`` ahead, summed over its axes (the L1 norm
    of the regions: an error of sigma_i on each axis moves the L1 distance by at most their sum):
    per axis var = P_pp + 2 t P_pv + t^2 P_vv, the state's uncertainty carried at constant velocity.
    What the intruder may do beyond its velocity is the hypotheses' to say, not this spread's."""
    t = np.asarray(t_s, float)[:, None]
    var = cov[None, :, 0, 0] + 2.0 * t * cov[None, :, 0, 1] + t * t * cov[None, :, 1, 1]
    return np.sqrt(np.maximum(var, 0.0)).sum(axis=1)
