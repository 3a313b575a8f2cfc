"""Solving the CMPC of one tick: its QP, the search over facet choices, the plan.

    problem -> TickQp (condensed, relative to the ownship) -> starts (the previous plan a step on,
    the sides of each intruder) -> settled into incumbents -> branch and bound -> Plan

``fast`` and ``exact`` are one search with two budgets (:data:`SOLVERS`): ``fast`` stops after
``fast_max_nodes`` QPs (deterministic: the same plan on any machine); ``exact`` goes on until the
plan is certified optimal within ``exact_gap``, until its node budget (in the loop
``solve_budget_nodes``, else ``exact_max_nodes``) or its deadline -- but never stops before the
fast search would, so it is never worse. Every plan carries its proven optimality gap.

When no plan keeps out of the avoidance regions (the vehicle is already inside one, say),
:meth:`CmpcSolver.solve_recovery` gives the one that intrudes least (:mod:`fc.cmpc.recovery`).
Pure: arrays in, :class:`Plan` out; the clock is read only through the deadline.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from fc.cmpc.condensed import FACETS, CondensedLayout, TickQp, facet_of, radii, reachability_margin
from fc.cmpc.config import CmpcConfig
from fc.cmpc.model import NX, POS, LinearModel, build_model
from fc.cmpc.predictors import FollowsPlan, Intruder, Predictor, position_sigma_along, vertical_sense
from fc.cmpc.recovery import Recovery
from fc.cmpc.search import Budget, Search, SearchResult

SOLVERS = ("fast", "exact")
# A horizon that does not hold an intruder keeps its rows (the layout is fixed), the intruder out of
# reach: 10 km above the ownship, where its constraint cannot bind.
UNHELD_OFFSET_M = np.array([0.0, 0.0, -1e4])
ALTERNATIVE_ROUNDS = 2  # settling rounds of each alternative side (the previous plan gets settle_rounds)


@dataclass(frozen=True)
class HorizonSpec:
    """One horizon: its name, cost weight and the intruder hypothesis (None: no intruders)."""

    name: str
    weight: float
    predictor: Predictor | None


@dataclass(frozen=True)
class Problem:
    """One solve's data: measured state (NX), goal position (NED m) and intruders; ``own_paths``: per
    horizon, where the last tick's plan has the ownship at this tick's steps (None: no such plan),
    for a hypothesis that depends on where we go (pursuit); ``disturbance``: an estimated
    acceleration held over the horizon (offset-free prediction; None: the model as it is);
    ``u_prev``: the input in force before the plan's first (a model with a thrust delay; None: hover);
    ``own_error_m``: how far (L1, RMS) the vehicle lands from the model's prediction a tick ahead."""

    x0: np.ndarray
    goal_ned_m: np.ndarray
    intruders: tuple[Intruder, ...] = ()
    own_paths: tuple[np.ndarray, ...] | None = None
    disturbance: np.ndarray | None = None  # (3,) the acceleration the vehicle feels beyond the model (m/s^2)
    u_prev: np.ndarray | None = None
    own_error_m: float = 0.0


@dataclass
class ObstaclePlan:
    id: str
    predicted_ned_m: np.ndarray  # (N+1, 3), t = 0..N
    radii_m: np.ndarray          # (N+1,), the whole right-hand side R_t = r0 gamma^t + s
    facets: list                 # (N+1,) sign vectors, None at t = 0
    r0_m: float
    safety_margin_m: float


@dataclass
class HorizonPlan:
    name: str
    weight: float
    cost: float                  # unweighted
    x: np.ndarray                # (N+1, NX), x[0] = x0
    u: np.ndarray                # (N, NU), u[0] shared
    obstacles: list[ObstaclePlan] = field(default_factory=list)


@dataclass(frozen=True, kw_only=True)
class SolveStats:
    """How a plan was found, for logs, the dashboard and metrics."""

    solver: str                  # fast | exact
    solve_ms: float
    nodes: int                   # QPs solved
    gap: float | None            # proven relative optimality gap; None without a plan or a bound


@dataclass(frozen=True)
class WarmStart:
    """What the next tick's search starts from: the facets a plan chose, for these intruders."""

    intruder_ids: tuple[str, ...]
    facets: np.ndarray           # (K_obs, n, N) facet indices

    def shifted(self) -> np.ndarray:
        """The facets a step on: the next tick's horizon starts one step later; its last step repeats."""
        return np.concatenate([self.facets[:, :, 1:], self.facets[:, :, -1:]], axis=2)


@dataclass(kw_only=True)
class Plan:
    """One tick's plan: the solution, how it was found (``stats``) and what the next tick starts from."""

    status: str                  # optimal | feasible | infeasible | unsolved | fallback
    cost: float                  # sum of weight x horizon cost
    u0: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    horizons: list[HorizonPlan]
    stats: SolveStats
    warm_start: WarmStart | None = None
    fallback: str | None = None  # "recovery" | "previous-contingency" | "hover" when status is fallback
    intrusion_m: float = 0.0     # recovery plans: the deepest planned intrusion into an avoidance region

    def __post_init__(self) -> None:
        if (self.status == "fallback") != (self.fallback is not None):
            raise ValueError(f"a plan is a fallback exactly when it names one: {self.status!r}, {self.fallback!r}")

    @property
    def found(self) -> bool:
        return self.status in ("optimal", "feasible")

    @property
    def certified(self) -> bool:
        return self.status == "optimal"


class CmpcSolver:
    """The QP of one controller structure (its horizons), built once, and its search.

    Args:
        cfg: controller configuration.
        horizons: the horizons, nominal first; all share x0 and u0.
    """

    def __init__(self, cfg: CmpcConfig, horizons: list[HorizonSpec]):
        if not horizons:
            raise ValueError("at least one horizon is needed")
        self.cfg = cfg
        self.horizons = list(horizons)
        self.obstacle_horizons = tuple(h for h, spec in enumerate(horizons) if spec.predictor is not None)
        self.layout = _layout(cfg, len(horizons), self.obstacle_horizons, tuple(h.weight for h in horizons))
        self.model: LinearModel = self.layout.model
        self.search = Search(self.layout, cfg.exact_gap)
        self.reach_margin_m = reachability_margin(self.model) if cfg.reachability_margin else 0.0
        # the vertical sense between cooperative aircraft: only a controller that flies around plans
        self.sense_m = cfg.vertical_sense_m if any(isinstance(h.predictor, FollowsPlan) for h in horizons) else 0.0
        self.recovery = Recovery(self)  # its soft layout and workspace: built when first needed (or by warm_up)
        self._q_diag, self._r_diag = np.asarray(cfg.state_weights, float), np.asarray(cfg.input_weights, float)

    def warm_up(self) -> None:
        """Compile the search's kernels and build the recovery's layout and workspace now, not in the
        first ticks that need them."""
        x0 = np.zeros(NX)
        ahead = Intruder("warm-up", np.array([1.0, 1.0, 0.0]), np.zeros(3), 0.3, 1.0)
        self.solve(Problem(x0, np.array([2.0, 2.0, 0.0]), (ahead,) if self.obstacle_horizons else ()))
        if self.obstacle_horizons:
            self.recovery.warm_up()

    # --- one tick's QP --------------------------------------------------------------------

    def tick_qp(self, problem: Problem) -> TickQp:
        """The QP of ``problem`` in a frame centred on the ownship (positions relative to where it
        is now). Relative to the ownship the same encounter solves the same at any altitude."""
        c, m = self.cfg, self.model
        n = len(problem.intruders) if self.obstacle_horizons else 0
        N = c.horizon_steps
        origin = np.array(problem.x0[POS], float)
        x0 = np.array(problem.x0, float)
        x0[POS] = 0.0
        k_obs = len(self.obstacle_horizons)
        # +1: we pass above this cooperative aircraft (its region moves down and grows), -1: below, 0: neither
        sense = np.array([vertical_sense(i) for i in problem.intruders[:n]], float)
        shift = np.zeros(3)
        preds = np.zeros((k_obs, n, N + 1, 3))
        for k, h in enumerate(self.obstacle_horizons):
            for j, intr in enumerate(problem.intruders[:n]):
                p = self.horizons[h].predictor(intr, origin, N, c.dt_s,
                                               problem.own_paths[h] if problem.own_paths else None)
                shift[2] = self.sense_m * sense[j]
                preds[k, j] = UNHELD_OFFSET_M if p is None else p - origin + shift
        r0 = np.array([c.ownship_radius_m + i.radius_m for i in problem.intruders[:n]])
        margin = c.safety_margin_m + self.reach_margin_m + self.sense_m * np.abs(sense) + (
            (math.sqrt(3.0) - 1.0) * r0 if c.clearance == "euclidean" else np.zeros(n))
        rad = radii(r0, margin, c.gamma, c.dt_s if c.gamma_time == "seconds" else 1.0, N)
        if c.uncertainty_sigmas > 0.0:  # each region grows by k sigma of where its intruder may be, step by step
            t = np.arange(N + 1) * c.dt_s
            for j, intr in enumerate(problem.intruders[:n]):
                if intr.cov is not None:
                    rad[j] += c.uncertainty_sigmas * position_sigma_along(intr.cov, t)
        if c.ownship_error_sigmas > 0.0 and problem.own_error_m > 0.0:
            # and by k times our own prediction error, a tick's worth for each step ahead: within a
            # manoeuvre the model errs the same way tick after tick (docs/decisions.md)
            rad += c.ownship_error_sigmas * problem.own_error_m * np.arange(N + 1)[None, :]
        # the floor, from here; a vehicle below it already may climb back but not sink (LinearModel.state_max)
        floor = max(float(m.x_max[2]), float(problem.x0[2])) - origin[2]
        x_ref, u_ref = m.reference(problem.goal_ned_m - origin, problem.disturbance)
        return self.layout.tick(x0, x_ref, u_ref, floor, preds, rad,
                                origin=origin, r0=r0, margin=np.broadcast_to(margin, (n,)).astype(float),
                                disturbance=problem.disturbance, u_prev=problem.u_prev)

    # --- the search -----------------------------------------------------------------------

    def solve(self, problem: Problem, previous: Plan | None = None, solver: str = "exact",
              deadline: float | None = None, max_nodes: int | None = None) -> Plan:
        """The best plan the ``solver``'s budget finds (see the module), from ``previous`` a step on.

        Args:
            previous: the last plan: its facets moved a step are the first start.
            solver: ``fast`` or ``exact``.
            deadline: ``exact`` only: a ``time.perf_counter()`` time after which the search stops
                at its next clock check (every few QPs, once past fast's share; None: no clock).
            max_nodes: ``exact`` only: QPs at most (the loop's ``solve_budget_nodes``; None: until
                certified or ``exact_max_nodes``).
        """
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        t0 = time.perf_counter()
        tick = self.tick_qp(problem)
        fast = self.cfg.fast_max_nodes
        limit = self.cfg.exact_max_nodes if max_nodes is None else max(fast, min(max_nodes, self.cfg.exact_max_nodes))
        budget = Budget(max_nodes=fast) if solver == "fast" else \
            Budget(max_nodes=limit, deadline=deadline, min_nodes=fast)
        result = self.search.run(tick, self.starts(tick, problem, previous), budget)
        return self._plan(problem, tick, result, solver, t0)

    def starts(self, tick: TickQp, problem: Problem, previous: Plan | None) -> list[tuple[np.ndarray, int]]:
        """(complete facet set, settling rounds) to start from: the previous plan moved a step (if it
        is for the same intruders), then every step on the side the obstacle-free path is on, then
        each intruder passed on both sides along the axis the path passes it closest on (over and
        under a level head-on intruder). The branch and bound finds the rest; more starts here
        cost QPs that it spends better (measured on the paper's scenarios)."""
        k_obs, n, N = len(self.obstacle_horizons), tick.n_intruders, self.layout.N
        out = []
        if k_obs == 0 or n == 0:
            return out
        ids = tuple(i.id for i in problem.intruders[:n])
        warm = previous.warm_start if previous is not None and previous.found else None
        if warm is not None and warm.facets.shape == (k_obs, n, N) and warm.intruder_ids == ids:
            out.append((warm.shifted(), self.cfg.settle_rounds))
        offset = tick.p_star.reshape(k_obs, 1, N, 3) - tick.predictions[:, :, 1:]
        signs = np.where(offset < 0, -1.0, 1.0)  # (K_obs, n, N, 3)
        out.append((facet_of(signs), ALTERNATIVE_ROUNDS))
        for j in range(n):
            axis = int(np.argmin(np.abs(offset[:, j]).mean(axis=(0, 1))))
            for side in (1.0, -1.0):
                alt = signs.copy()
                alt[:, j, :, axis] = side
                out.append((facet_of(alt), ALTERNATIVE_ROUNDS))
        return out

    def solve_recovery(self, problem: Problem, previous: Plan | None = None, deadline: float | None = None,
                       solver: str = "exact", until: float | None = None) -> Plan:
        """The plan that intrudes least into the avoidance regions (summed over the horizon), then
        costs least: for when no plan keeps out of them (see :mod:`fc.cmpc.recovery`). ``solver``
        only names the mode the plan reports."""
        t0 = time.perf_counter()
        tick = self.tick_qp(problem)
        if not tick.n_intruders:
            return self.solve(problem, previous, solver, deadline)
        found = self.recovery.solve(tick, [f for f, _ in self.starts(tick, problem, previous)], deadline, until)
        if found is None:
            return self._empty(problem, tick, "infeasible", solver, t0, self.recovery.tried)
        v, facets, intrusion = found
        plan = self._build(problem, tick, v, facets, "feasible", solver, t0, self.recovery.tried, None)
        return replace(plan, intrusion_m=intrusion)

    # --- results ----------------------------------------------------------------------------

    def _plan(self, problem: Problem, tick: TickQp, result: SearchResult, mode: str, t0: float) -> Plan:
        if result.v is None:
            return self._empty(problem, tick, result.status, mode, t0, result.nodes)
        return self._build(problem, tick, result.v, result.facets, result.status, mode, t0, result.nodes,
                           result.gap)

    def _build(self, problem, tick: TickQp, v, facets, status, mode, t0, nodes, gap) -> Plan:
        lay = self.layout
        xs, us = lay.trajectories(v, tick.x0, tick.disturbance, tick.u_prev)
        xs[..., POS] += tick.origin  # NED from here on
        x_ref, _ = self.model.reference(problem.goal_ned_m, tick.disturbance)
        horizons = []
        q, r = self._q_diag, self._r_diag
        for h, spec in enumerate(self.horizons):
            dx = xs[h, 1:] - x_ref
            du = us[h] - tick.u_ref
            cost = float(((dx * dx) @ q).sum() + ((du * du) @ r).sum())
            horizons.append(HorizonPlan(spec.name, spec.weight, cost, xs[h], us[h]))
        for k, h in enumerate(self.obstacle_horizons):
            for j, intr in enumerate(problem.intruders[:tick.n_intruders]):
                if np.array_equal(tick.predictions[k, j, 0], UNHELD_OFFSET_M):
                    continue  # not held by this horizon
                chosen = [None] + FACETS[facets[k, j]].astype(int).tolist()
                horizons[h].obstacles.append(ObstaclePlan(intr.id, tick.predictions[k, j] + tick.origin,
                                                          tick.radii[j], chosen, float(tick.r0[j]),
                                                          float(tick.margin[j])))
        total = float(sum(hp.weight * hp.cost for hp in horizons))
        ids = tuple(i.id for i in problem.intruders[:tick.n_intruders])
        return Plan(status=status, cost=total, u0=us[0, 0].copy(), x_ref=x_ref, u_ref=tick.u_ref, horizons=horizons,
                    stats=SolveStats(solver=mode, solve_ms=_ms(t0), nodes=nodes, gap=gap),
                    warm_start=WarmStart(ids, facets) if facets is not None and facets.size else None)

    def _empty(self, problem, tick: TickQp, status, mode, t0, nodes) -> Plan:
        return Plan(status=status, cost=math.inf, u0=tick.u_ref.copy(),
                    x_ref=self.model.reference(problem.goal_ned_m, tick.disturbance)[0],
                    u_ref=tick.u_ref, horizons=[],
                    stats=SolveStats(solver=mode, solve_ms=_ms(t0), nodes=nodes, gap=None))


@functools.lru_cache(maxsize=32)
def _layout(cfg: CmpcConfig, n_horizons: int, obstacle_horizons: tuple[int, ...],
            weights: tuple[float, ...]) -> CondensedLayout:
    """The constant QP of one controller structure, built once per process (~20 ms: a batch of
    lockstep runs builds its controllers anew for every run); nothing writes to a layout."""
    return CondensedLayout(build_model(cfg), n_horizons, cfg.horizon_steps, obstacle_horizons, weights,
                           cfg.state_weights, cfg.input_weights)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


__all__ = ["CmpcSolver", "HorizonSpec", "Problem", "Plan", "SolveStats", "WarmStart",
           "HorizonPlan", "ObstaclePlan", "SOLVERS", "Budget"]
