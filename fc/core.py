"""One tick of the flight controller, without I/O.

`cmpc fc` runs :meth:`ControlCore.tick` every 0.1 s on telemetry from MAVSDK; the lockstep scenario
runner runs the same tick on the simulated vehicle's state, so both fly the same controller:

    measured state -> disturbance estimate (if on) -> latency compensation -> intruders from the
    track table -> CMPC (stops at its
    node budget, or within a few QPs of its time budget) -> deadline check (late: the plan's next
    input instead of its first) -> attitude command

Cooperation (``cmpc-cooperative``): the plans other aircraft publish reach the tick with the
tracks; each becomes the track's :class:`fc.cmpc.predictors.PublishedPlan`, re-timed to the tick.
Who gives way is decided by one deterministic rule, so that two aircraft never wait for each other
nor mirror each other's avoidance: priority by id (the smaller id, as strings, goes first). An
aircraft of lower priority yields: our nominal horizon does not hold it, and it holds our plan in
its own. Every contingency horizon holds every aircraft, cooperative or not.

Pure apart from timing its own solve (wall time, for the deadline); time is passed in.
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass

import numpy as np

from broadcast import wire
from fc.cmpc.config import CmpcConfig
from fc.cmpc.controller import Controller, Decision
from fc.cmpc.disturbance import DisturbanceObserver
from fc.cmpc.model import predict
from fc.cmpc.predictors import Intruder, PublishedPlan
from fc.frames import euler_to_quat

DEADLINE_MS = 90.0       # a solve later than this is not flown as is: its plan's next input is
STEP_SLACK_MS = 15.0     # a recovery QP still running this long before the deadline is stopped (the rest:
                         # choosing the fallback), so a slow recovery gives the fallback, on time
MAX_PREDICTION_S = 0.1   # never extrapolate the measured state further than one control step
MAX_TRACK_PREDICTION_S = 0.5  # ...nor a track further than a few of its reports (10 Hz senders)


@dataclass(frozen=True)
class HeardPlan:
    """Another aircraft's published nominal horizon: positions NED (m) at ``t0_us + k dt_s``;
    ``cooperative``: its controller flies around our plan too (so the priority rule applies)."""

    t0_us: int
    dt_s: float
    pos_ned_m: np.ndarray
    cooperative: bool = False

    @classmethod
    def from_message(cls, msg: wire.PlanMessage) -> HeardPlan | None:
        """What a cooperative controller takes of a published plan (None: nothing to fly around: no
        nominal horizon, or a fallback that is not a plan made this tick -- the previous plan's
        contingency or hover; a recovery plan is one, made from the state as every plan is)."""
        nominal = msg.horizon("nominal")
        if nominal is None or len(nominal) < 2 or msg.dt_s is None or msg.fallback not in (None, "recovery"):
            return None
        return cls(msg.plan_t_us or msg.t_us, msg.dt_s, np.array(nominal, float), msg.controller == COOPERATIVE)


def plan_message(aircraft_id: str, now_us: int, plan_at_us: int, tick: Tick, dt_s: float,
                 controller: str) -> wire.PlanMessage:
    """The plan and health a controller publishes after a tick (``plan_at_us``: the time of the
    horizons' first positions)."""
    decision, plan = tick.decision, tick.decision.plan
    horizons = tuple((h.name, tuple(tuple(float(v) for v in p) for p in h.x[:, :3])) for h in plan.horizons)
    return wire.PlanMessage(aircraft_id, now_us, plan.status, decision.fallback, float(plan.stats.solve_ms),
                            tuple(float(v) for v in decision.u), tuple(float(v) for v in tick.goal_ned_m),
                            tick.nearest_m, horizons, plan.stats.solver, plan.stats.gap, int(plan.stats.nodes),
                            plan_at_us, dt_s, controller)


COOPERATIVE = "cmpc-cooperative"


def yields_to(other_id: str, own_id: str | None) -> bool:
    """The priority rule between cooperative aircraft: the one with the greater id gives way."""
    return own_id is not None and other_id > own_id


def measured_state(pos_ned_m, vel_ned_m_s, euler_rad) -> np.ndarray:
    """The state the controller plans from (pos NED, vel NED, roll, pitch) out of a measurement."""
    return np.concatenate([pos_ned_m, vel_ned_m_s, euler_rad[:2]])


@dataclass(frozen=True)
class AttitudeCommand:
    """What the vehicle is told: an attitude (degrees, as MAVSDK's Attitude takes it) and a thrust
    normalized to the vehicle's hover thrust (:func:`attitude_command`)."""

    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    thrust: float

    def quaternion(self) -> np.ndarray:
        """[w, x, y, z], body FRD to NED (the simulator's setpoint)."""
        return euler_to_quat(math.radians(self.roll_deg), math.radians(self.pitch_deg), math.radians(self.yaw_deg))


@dataclass(frozen=True)
class Tick:
    x0: np.ndarray                   # the state planned from (measured, predicted over the delay)
    intruders: tuple[Intruder, ...]  # as the controller saw them
    decision: Decision
    step_ms: float                   # wall time of the controller's step (solve and fallback choice)
    overrun: bool                    # the step missed the deadline: decision is the fallback
    nearest_m: float | None          # centre distance to the nearest intruder
    goal_ned_m: np.ndarray           # the goal it planned to
    command: AttitudeCommand         # u as the vehicle is told it
    disturbance: np.ndarray | None = None  # the acceleration estimate it planned with (None: no estimate)

    @property
    def u(self) -> np.ndarray:
        return self.decision.u


class SolveTimes:
    """A run's solve times in constant memory (an fc may fly for days): the last few, whose median is
    the typical one, and a histogram of all of them in bins 1 % wide from 1 us to 100 s (below and
    beyond in the end bins; NaN in the top one), whose nearest-rank percentiles are the run's within
    0.5 %."""

    LOW_MS, HIGH_MS, RATIO = 1e-3, 1e5, 1.01
    RECENT = 20

    def __init__(self):
        self._bins = np.zeros(int(math.ceil(math.log(self.HIGH_MS / self.LOW_MS, self.RATIO))) + 1, np.int64)
        self._recent: collections.deque = collections.deque(maxlen=self.RECENT)
        self.count = 0

    def add(self, ms: float) -> None:
        if math.isfinite(ms):
            self._recent.append(ms)
        ms = min(max(ms, self.LOW_MS), self.HIGH_MS) if math.isfinite(ms) else self.HIGH_MS
        self._bins[int(math.log(ms / self.LOW_MS, self.RATIO))] += 1
        self.count += 1

    def typical_ms(self) -> float:
        """The median of the last few (0 before the first)."""
        return float(np.median(self._recent)) if self._recent else 0.0

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile of every solve so far, as its bin's geometric middle (0 before the first)."""
        if not self.count:
            return 0.0
        k = int(np.searchsorted(np.cumsum(self._bins), max(1, math.ceil(q / 100.0 * self.count))))
        return self.LOW_MS * self.RATIO ** (k + 0.5)


class ControlCore:
    """The controller and what it needs between ticks (the input in force, solve times, counters).

    Args:
        cfg: controller configuration.
        controller: ``none``, ``mpc`` or ``cmpc``.
        contingencies: predictor names of the contingency horizons.
        deadline_ms: a step slower than this is replaced by the fallback, and the search stops
            within a few QPs of ``solve_budget_ms``; ``None``: neither (lockstep runs, which must not depend
            on the machine's load). Either way the search solves ``solve_budget_nodes`` QPs at most,
            so lockstep flies the plans the processes fly on a machine that keeps up.
        solver: ``exact`` or ``fast`` (default: the configuration's).
        own_id: our aircraft id, for the priority rule of the cooperative controller.
        vehicle_hover_thrust: the vehicle's ``MPC_THR_HOVER``, which the command's thrust is
            normalized to (default: the model's; an adapter that reads the vehicle's sets it).
    """

    def __init__(self, cfg: CmpcConfig, controller: str, contingencies: tuple[str, ...],
                 deadline_ms: float | None = DEADLINE_MS, solver: str | None = None, own_id: str | None = None,
                 vehicle_hover_thrust: float | None = None):
        self.cfg = cfg
        self.vehicle_hover_thrust = cfg.hover_thrust if vehicle_hover_thrust is None else vehicle_hover_thrust
        self.own_id = own_id
        self.controller = Controller(cfg, controller, contingencies, solver)
        self.model = self.controller.model
        self.deadline_ms = deadline_ms
        self.u_applied = self.model.u_hover.copy()
        watch = cfg.disturbance_gain > 0.0 or cfg.ownship_error_sigmas > 0.0
        self.observer = DisturbanceObserver(cfg) if watch else None
        self._measured_at_s: float | None = None
        self.solve_ms = SolveTimes()
        self.overruns = 0
        self.ticks = 0

    def delay_s(self, telemetry_age_s: float, time_rate: float = 1.0) -> float:
        """How far ahead of the measurement this tick's command lands, in vehicle seconds: the
        measurement's age plus a typical solve time."""
        typical_solve_s = self.solve_ms.typical_ms() * 1e-3
        return min((telemetry_age_s + typical_solve_s) * time_rate, MAX_PREDICTION_S)

    def tick(self, measured: np.ndarray, goal_ned_m, tracks, delay_s: float = 0.0, at_us: int | None = None,
             plans=None, measured_at_s: float | None = None) -> Tick:
        """Plan from ``measured`` (pos NED, vel NED, roll, pitch) as it will be ``delay_s`` later
        under the input in force, avoiding ``tracks`` (:class:`fc.tracks.Track`) as they will be
        then: each moved at its reported velocity from its reception to ``at_us`` (the same
        instant, on the tracks' clock; None: as reported). So a report's age does not matter: a
        tick that just missed a 50 Hz report sees the same intruder as one that just got it.
        ``plans``: id -> :class:`HeardPlan`, the plans the tracks' aircraft published.
        ``measured_at_s``: when ``measured`` was taken, in vehicle seconds from any origin, for the
        disturbance estimate (None: ``at_us`` less the delay)."""
        measured = np.asarray(measured, float)
        d = self._disturbance(measured, delay_s, at_us, measured_at_s)
        x0 = predict(self.cfg, measured, self.u_applied, delay_s, d)
        intruders = self._intruders(tracks, at_us, plans or {})
        t0 = time.perf_counter()
        budget = None if self.deadline_ms is None else t0 + self.cfg.solve_budget_ms * 1e-3
        until = None if self.deadline_ms is None else t0 + (self.deadline_ms - STEP_SLACK_MS) * 1e-3
        decision = self.controller.step(x0, goal_ned_m, intruders, budget, until, self.cfg.solve_budget_nodes or None,
                                        d, self.u_applied, self._own_error_m())
        step_ms = (time.perf_counter() - t0) * 1e3
        overrun = self.deadline_ms is not None and step_ms > self.deadline_ms
        if overrun:  # fly the next input of the last plan (made this tick, but late), counted once
            self.overruns += 1
            decision = self.controller.fallback(count=decision.fallback is None)
        self.solve_ms.add(decision.plan.stats.solve_ms)
        if self.observer is not None and self._measured_at_s is not None:
            self.observer.commanded(measured, self._measured_at_s, self.u_applied, delay_s, decision.u)
        self.u_applied = decision.u
        self.ticks += 1
        nearest = min((float(np.linalg.norm(i.pos_ned_m - x0[:3])) for i in intruders), default=None)
        return Tick(x0, intruders, decision, step_ms, overrun, nearest, np.asarray(goal_ned_m, float),
                    self.command(decision.u), None if d is None else d.copy())

    def command(self, u: np.ndarray) -> AttitudeCommand:
        """The input ``u`` as the vehicle is told it."""
        return AttitudeCommand(*attitude_command(u, self.cfg.hover_thrust, self.vehicle_hover_thrust))

    def _own_error_m(self) -> float:
        return self.observer.error_m if self.observer is not None and self.cfg.ownship_error_sigmas > 0.0 else 0.0

    def _disturbance(self, measured: np.ndarray, delay_s: float, at_us: int | None,
                     measured_at_s: float | None) -> np.ndarray | None:
        """The disturbance estimate after this measurement (None: none asked for). The observer
        also watches our prediction error, for the regions, with or without the estimate."""
        if self.observer is None:
            return None
        d = self._observe(measured, delay_s, at_us, measured_at_s)
        return d if self.cfg.disturbance_gain > 0.0 else None

    def _observe(self, measured, delay_s, at_us, measured_at_s) -> np.ndarray:
        if measured_at_s is None and at_us is not None:
            measured_at_s = at_us * 1e-6 - delay_s
        if measured_at_s is None or not (np.isfinite(measured).all() and np.isfinite(measured_at_s)):
            self._measured_at_s = None  # nothing to compare the next one with
            self.observer.forget()
            return self.observer.estimate.copy()
        self._measured_at_s = measured_at_s
        return self.observer.observe(measured, measured_at_s).copy()

    def trial(self, measured: np.ndarray, goal_ned_m, tracks, delay_s: float = 0.0, at_us: int | None = None):
        """The plan :meth:`tick` would search for now, without other aircraft's published plans
        (:meth:`fc.cmpc.controller.Controller.trial`), changing nothing."""
        d = self.observer.estimate.copy() if self.observer is not None and self.cfg.disturbance_gain > 0.0 else None
        x0 = predict(self.cfg, np.asarray(measured, float), self.u_applied, delay_s, d)
        return self.controller.trial(x0, goal_ned_m, self._intruders(tracks, at_us, {}),
                                     self.cfg.solve_budget_nodes or None, d, self.u_applied, self._own_error_m())

    def _intruders(self, tracks, at_us: int | None, plans: dict) -> tuple[Intruder, ...]:
        return tuple(Intruder(t.id, _predicted(t, at_us), t.vel_ned_m_s, t.radius_m, self.cfg.ballistic_max_speed_m_s,
                              self._published(plans.get(t.id), t.id, at_us), t.future, t.cov)
                     for t in tracks)

    def _published(self, plan: HeardPlan | None, aircraft_id: str, at_us: int | None) -> PublishedPlan | None:
        if plan is None:
            return None
        lead_s = 0.0 if at_us is None else (at_us - plan.t0_us) * 1e-6
        return PublishedPlan(plan.pos_ned_m, plan.dt_s, lead_s,
                             plan.cooperative and yields_to(aircraft_id, self.own_id), plan.cooperative)


def _predicted(track, at_us: int | None) -> np.ndarray:
    if at_us is None:
        return track.pos_ned_m
    lead_s = min(max((at_us - track.received_us) * 1e-6, 0.0), MAX_TRACK_PREDICTION_S)
    return track.pos_ned_m + track.vel_ned_m_s * lead_s


MAX_VEHICLE_TILT_RAD = math.radians(45.0)  # force matching never tilts the vehicle further than this


def attitude_command(u: np.ndarray, model_hover_thrust: float, vehicle_hover_thrust: float):
    """(roll_deg, pitch_deg, yaw_deg, thrust 0..1) for the vehicle that produce the specific force
    the linear model assumes for ``u``.

    The model is linearized about hover: roll_cmd and pitch_cmd tilt a hover-sized thrust (lateral
    force g * angle) and the thrust only acts vertically. The vehicle's force scales with its thrust
    and turns with its tilt, so flying the model's angles at 4x hover thrust would push four times
    harder sideways than planned. Instead, the model's force vector (per unit mass, NED)
    ``f = (-g pitch_cmd, g roll_cmd, -g thrust / hover)`` is flown as a thrust ``|f|`` along a tilt
    that points it along ``f`` (as PX4 turns a thrust vector into an attitude), the tilt capped at
    MAX_VEHICLE_TILT_RAD. About hover this is the identity to first order. Thrust is normalized to
    the vehicle's ``MPC_THR_HOVER``.
    """
    fn, fe, fd = -float(u[1]), float(u[0]), -float(u[2]) / model_hover_thrust  # in units of g
    up = max(-fd, 1e-3)                                  # the vertical part must lift
    horizontal = math.hypot(fn, fe)
    max_horizontal = up * math.tan(MAX_VEHICLE_TILT_RAD)
    if horizontal > max_horizontal:                      # keep the direction, cap the tilt
        fn, fe = fn * max_horizontal / horizontal, fe * max_horizontal / horizontal
    total = math.sqrt(fn * fn + fe * fe + up * up)
    roll = math.asin(fe / total)
    pitch = math.asin(max(-1.0, min(1.0, -fn / (total * math.cos(roll)))))
    thrust = float(np.clip(total * vehicle_hover_thrust, 0.0, 1.0))
    return math.degrees(roll), math.degrees(pitch), 0.0, thrust
