"""The controllers of the paper, and the safety net around their solves.

* ``none``: one horizon tracking the goal, no intruder.
* ``mpc``: one horizon that assumes every intruder behaves as the hypothesis predicts (the
  paper's vanilla MPC).
* ``cmpc``: a nominal horizon without intruders plus one contingency horizon per hypothesis, each
  holding every intruder; all share x0 and u0 (the paper's CMPC; more than one contingency as its
  conclusion proposes).
* ``cmpc-cooperative``: the CMPC whose nominal horizon holds the other aircraft along the plans
  they publish (:class:`fc.cmpc.predictors.FollowsPlan`: those that yield to us not at all, those
  without a usable plan at constant velocity), its contingencies holding every one as
  non-cooperative (the paper's next step: cooperative multi-agent systems).

:class:`Controller` solves each tick (``exact`` or ``fast``, see :mod:`fc.cmpc.solver`) and never
hands out an unchecked input: when no plan is found it flies a recovery plan (the least intrusion
into the avoidance regions over the horizon: out as fast as it can); failing that (or when the
caller says the solve was late) it flies the previous plan's next contingency input, then a level
hover command, and says which. No I/O; the one clock is the caller's deadline for the step.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np

from fc.cmpc.config import CmpcConfig
from fc.cmpc.model import NU
from fc.cmpc.predictors import FOLLOWS_PLAN, PREDICTORS, TRUTH, Intruder
from fc.cmpc.solver import SOLVERS, CmpcSolver, HorizonSpec, Plan, Problem, SolveStats

CONTROLLERS = ("none", "mpc", "cmpc", "cmpc-cooperative")


def horizons_for(controller: str, contingencies: tuple[str, ...], cfg: CmpcConfig) -> list[HorizonSpec]:
    """The horizons of a controller; ``contingencies`` name predictors (see :data:`PREDICTORS`)."""
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    known = PREDICTORS | {TRUTH.name: TRUTH}  # the truth: where the caller hands each intruder its future
    unknown = [c for c in contingencies if c not in known]
    if unknown:
        raise ValueError(f"unknown contingency {unknown[0]!r}: expected one of {', '.join(PREDICTORS)} (or "
                         f"{TRUTH.name}, where the caller hands each intruder its future)")
    if controller == "none":
        return [HorizonSpec("nominal", cfg.nominal_weight, None)]
    if not contingencies:
        raise ValueError(f"controller {controller!r} needs at least one contingency hypothesis")
    if controller == "mpc":
        return [HorizonSpec(contingencies[0], cfg.nominal_weight, known[contingencies[0]])]
    nominal = FOLLOWS_PLAN if controller == "cmpc-cooperative" else None
    return [HorizonSpec("nominal", cfg.nominal_weight, nominal)] + [
        HorizonSpec(c, cfg.contingency_weight, known[c]) for c in contingencies]


@dataclass(frozen=True)
class Decision:
    """What to fly this tick: ``u`` (roll_cmd rad, pitch_cmd rad, normalized thrust), always finite
    and within bounds, with the plan it came from and, if it is a fallback, which one."""

    u: np.ndarray
    plan: Plan

    @property
    def fallback(self) -> str | None:
        """None | "recovery" | "previous-contingency" | "hover" (the plan's own record of it)."""
        return self.plan.fallback


class Controller:
    """One controller structure, stepped at the control rate.

    Args:
        cfg: controller configuration.
        controller: ``none``, ``mpc`` or ``cmpc``.
        contingencies: hypotheses, e.g. ``("constant-velocity",)`` or ``("ballistic",)``.
        solver: ``exact`` or ``fast`` (default: the configuration's ``solver``).
    """

    def __init__(self, cfg: CmpcConfig, controller: str = "cmpc",
                 contingencies: tuple[str, ...] = ("constant-velocity",), solver: str | None = None):
        solver = cfg.solver if solver is None else solver
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.cfg = cfg
        self.name = controller
        self.solver_name = solver
        self.solver = CmpcSolver(cfg, horizons_for(controller, tuple(contingencies), cfg))
        self.model = self.solver.model
        self.fallbacks = 0
        self.rejected = Counter()           # inputs that are not numbers, by kind: state, goal, intruder, estimate
        self._previous: Plan | None = None  # the last plan that was found
        self._since_previous = 0            # ticks since that plan was made
        # the horizon a fallback flies on: the first contingency (the nominal holds no intruder, or,
        # cooperative, trusts the others' plans); for the MPC its one horizon
        specs = self.solver.horizons
        self._contingency = next((h for h in self.solver.obstacle_horizons if specs[h].name != "nominal"), 0)

    def warm_up(self) -> None:
        """Compile the kernels and build the QP workspaces now (:meth:`CmpcSolver.warm_up`)."""
        self.solver.warm_up()

    def step(self, x0: np.ndarray, goal_ned_m, intruders: tuple[Intruder, ...] = (),
             deadline: float | None = None, until: float | None = None, max_nodes: int | None = None,
             disturbance: np.ndarray | None = None, u_prev: np.ndarray | None = None,
             own_error_m: float = 0.0) -> Decision:
        """Plan from the measured state and decide the input. Intruders beyond ``max_intruders``
        are dropped, farthest first. ``deadline`` (``time.perf_counter()`` time; None: none): the
        exact search stops within a few QPs of it (once past fast's share), the recovery starts no
        new QP after it; ``until`` (same clock): the recovery's QPs stop then, solved or not;
        ``max_nodes``: the exact search's QPs at most (None: ``exact_max_nodes``); ``disturbance``:
        an estimated acceleration the plans expect (None: none); ``u_prev``: the input in force
        (for a model with a thrust delay); ``own_error_m``: our own prediction error a tick ahead. A
        state or goal that is not finite gets the fallback; an intruder that is not finite is left
        out, as is an estimate (the model planned as it is) (each counted in :attr:`rejected`): no NaN
        reaches the solver."""
        x0, goal = np.asarray(x0, float), np.asarray(goal_ned_m, float)
        for kind, value in (("state", x0), ("goal", goal)):
            if not np.all(np.isfinite(value)):
                self.rejected[kind] += 1
                return self.fallback()
        disturbance, u_prev, own_error_m = self._estimates(disturbance, u_prev, own_error_m)
        intruders = tuple(intruders)
        finite = tuple(i for i in intruders if _finite(i))
        if len(finite) < len(intruders):
            self.rejected["intruder"] += len(intruders) - len(finite)
        intruders = self._nearest(x0, finite)
        prev = self._previous if self._since_previous == 0 else None
        problem = Problem(x0, goal, intruders, _own_paths(prev), disturbance, u_prev, own_error_m)
        t0 = time.perf_counter()
        plan = self.solver.solve(problem, prev, self.solver_name, deadline, max_nodes)
        if plan.found and self._valid(plan.u0):
            self._previous, self._since_previous = plan, 0
            return Decision(self._clip(plan.u0), plan)
        recovery = self._recover(problem, deadline, until)
        if recovery is not None:  # its solve time: the failed plan's and its own
            stats = replace(recovery.plan.stats, solve_ms=(time.perf_counter() - t0) * 1e3)
            return replace(recovery, plan=replace(recovery.plan, stats=stats))
        return self.fallback(plan)

    def trial(self, x0: np.ndarray, goal_ned_m, intruders: tuple[Intruder, ...] = (),
              max_nodes: int | None = None, disturbance: np.ndarray | None = None,
              u_prev: np.ndarray | None = None, own_error_m: float = 0.0) -> Plan:
        """The plan :meth:`step` would search for, changing nothing: no fallback, no counters, the
        next tick starts as if this had not run (the oracle refines a pursuer's predicted path on it)."""
        x0 = np.asarray(x0, float)
        finite = tuple(i for i in intruders if _finite(i))
        disturbance, u_prev, own_error_m = self._estimates(disturbance, u_prev, own_error_m, count=False)
        prev = self._previous if self._since_previous == 0 else None
        problem = Problem(x0, np.asarray(goal_ned_m, float), self._nearest(x0, finite), _own_paths(prev),
                          disturbance, u_prev, own_error_m)
        return self.solver.solve(problem, prev, self.solver_name, None, max_nodes)

    def _estimates(self, disturbance, u_prev, own_error_m: float, count: bool = True):
        """The estimates as given, each that is not finite (or not 3 numbers) left out."""
        out = []
        for value, absent in ((disturbance, None), (u_prev, None)):
            if value is not None:
                value = np.asarray(value, float)
                if value.shape != (3,) or not np.all(np.isfinite(value)):
                    if count:
                        self.rejected["estimate"] += 1
                    value = absent
            out.append(value)
        if not (math.isfinite(own_error_m) and own_error_m >= 0.0):
            if count:
                self.rejected["estimate"] += 1
            own_error_m = 0.0
        return out[0], out[1], float(own_error_m)

    def _recover(self, problem: Problem, deadline: float | None = None, until: float | None = None) -> Decision | None:
        """Inside an avoidance region (tracking error, a late report) the problem can be infeasible
        whatever the facets. Rather than fly old inputs toward the intruder, fly the plan that
        intrudes least over the horizon (so it gets out as fast as it can) and costs least after."""
        plan = self.solver.solve_recovery(problem, self._previous, deadline, self.solver_name, until)
        if not (plan.found and self._valid(plan.u0)):
            return None
        self.fallbacks += 1
        self._previous, self._since_previous = plan, 0
        return Decision(self._clip(plan.u0), replace(plan, status="fallback", fallback="recovery"))

    def fallback(self, plan: Plan | None = None, count: bool = True) -> Decision:
        """The safe input when there is no new plan (infeasible, or late: then pass ``plan=None``);
        ``count=False`` when this tick's fallback was already counted."""
        self.fallbacks += count
        self._since_previous += 1
        prev = self._previous
        k = self._since_previous
        if prev is not None and prev.horizons and k < len(prev.horizons[self._contingency].u):
            u = prev.horizons[self._contingency].u[k]
            if self._valid(u):
                return Decision(self._clip(u), self._mark(plan or prev, "previous-contingency"))
        hover = self.model.u_hover.copy()
        return Decision(hover, self._mark(plan or prev, "hover"))

    def _mark(self, plan: Plan | None, kind: str) -> Plan:
        if plan is None:
            m = self.model
            return Plan(status="fallback", cost=float("inf"), u0=m.u_hover.copy(), x_ref=np.zeros(8),
                        u_ref=m.u_hover.copy(), horizons=[], fallback=kind,
                        stats=SolveStats(solver=self.solver_name, solve_ms=0.0, nodes=0, gap=None))
        return replace(plan, status="fallback", fallback=kind)

    def _clip(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.model.u_min, self.model.u_max)

    def _valid(self, u: np.ndarray) -> bool:
        m = self.model
        return u.shape == (NU,) and bool(np.all(np.isfinite(u))) and bool(
            np.all(u >= m.u_min - 1e-3) and np.all(u <= m.u_max + 1e-3))

    def _nearest(self, x0, intruders) -> tuple[Intruder, ...]:
        intruders = tuple(intruders)
        if len(intruders) <= self.cfg.max_intruders:
            return intruders
        own = np.asarray(x0, float)[:3]
        ranked = sorted(intruders, key=lambda i: float(np.linalg.norm(i.pos_ned_m - own)))
        return tuple(ranked[:self.cfg.max_intruders])


def _own_paths(previous: Plan | None) -> tuple[np.ndarray, ...] | None:
    """Where the last tick's plan has the ownship at this tick's steps, per horizon: its positions a
    step on (its last held); None without a plan of the last tick."""
    if previous is None or not previous.horizons:
        return None
    return tuple(np.vstack([h.x[1:, :3], h.x[-1:, :3]]) for h in previous.horizons)


def _finite(i: Intruder) -> bool:
    return bool(np.all(np.isfinite(i.pos_ned_m)) and np.all(np.isfinite(i.vel_ned_m_s))
                and np.isfinite(i.radius_m) and np.isfinite(i.max_speed_m_s)
                and (i.future is None or np.all(np.isfinite(i.future)))
                and (i.cov is None or (i.cov.shape == (3, 2, 2) and np.all(np.isfinite(i.cov)))))
