"""Solving the CMPC: ``fast`` facet choice for the 10 Hz loop, ``exact`` branch and bound.

Both solve QPs over the same layout (:mod:`fc.cmpc.qp`) with every obstacle row's facet fixed or
free; they differ in how they choose facets:

* ``fast``: facets from the previous plan shifted by one step, from the current geometry, and a
  few alternative sides (one axis of one intruder flipped); one OSQP solve each, best feasible
  kept. A plan with no obstacle row active is the optimum of the problem without obstacles, hence
  certified optimal; otherwise it is "feasible".
* ``exact``: best-first branch and bound over facet choices. A node fixes some facets and leaves
  the others free (relaxed); its QP value is a lower bound. Branching happens only at a step whose
  relaxed solution violates the L1 constraint, into its 8 facets. The fast plan is the first
  incumbent. The result is certified optimal within ``exact_gap`` unless the time limit ran out.

Pure: arrays in, :class:`Plan` out. Time is measured (solve time) but never read as an input.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from fc.cmpc.config import CmpcConfig
from fc.cmpc.model import NX, POS, LinearModel, build_model
from fc.cmpc.predictors import Intruder, Predictor
from fc.cmpc.qp import FACETS, N_FACETS, QpLayout, QpResult, QpSolver, SoftQpLayout, facet_of

EXACT_NODE_EPS = 1e-5     # OSQP tolerance of branch-and-bound nodes (the winner is re-solved, polished)
FEASIBILITY_TOL_M = 1e-3  # an obstacle row counts as met within this (OSQP's accuracy, in metres)
ACTIVE_TOL_M = 1e-3       # ...and as active (binding) within this
FAST_TIGHTEN_M = FEASIBILITY_TOL_M  # fast QPs ask for this much more clearance, so that OSQP's error
                          # (~1 mm at these magnitudes) still passes the check: without it, plans along a
                          # boundary missed it by 1.0-1.5 mm (all 291 misses of a hold-line run): recoveries
RECOVERY_PENALTY = (1e3, 1e2)  # recovery QP: cost per metre and per metre^2 of intrusion into a region
RECOVERY_MAX_QPS = 4
RECOVERY_ITER_FACTOR = 2  # recovery QPs may take 2 x max_iter (4 x let one take 55 ms to fail)
MIN_QP_ITERS = 50         # fast: no QP starts with fewer iterations left (OSQP checks convergence every 25)
TIE_TOLERANCE = 0.01      # fast: plans within 1 % of the best cost tie; the higher one wins (see _better)


def reachability_margin(model: LinearModel) -> float:
    """Width, along the worst facet normal, of the positions one step of any input can reach: the
    paper's III-C check keeps that whole set outside the avoidance region (added to the margin)."""
    bp = model.B[POS]
    span = model.u_max - model.u_min
    return float(max(np.abs(a @ bp) @ span for a in FACETS))


@dataclass(frozen=True)
class HorizonSpec:
    """One horizon: its name, cost weight and the intruder hypothesis (None: no intruders)."""

    name: str
    weight: float
    predictor: Predictor | None


@dataclass(frozen=True)
class Problem:
    """One solve's data: measured state (NX), goal position (NED m) and intruders."""

    x0: np.ndarray
    goal_ned_m: np.ndarray
    intruders: tuple[Intruder, ...] = ()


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


@dataclass
class Plan:
    status: str                  # optimal | feasible | infeasible | fallback
    mode: str                    # fast | exact
    cost: float                  # sum of weight x horizon cost
    u0: np.ndarray
    solve_ms: float
    nodes: int                   # QPs solved
    gap: float | None            # relative optimality gap (exact), 0 when certified
    x_ref: np.ndarray
    u_ref: np.ndarray
    horizons: list[HorizonPlan]
    fallback: str | None = None  # "previous-contingency" | "hover" when status is fallback
    facets: np.ndarray | None = None  # (K_obs, n, N) facet indices chosen
    intruder_ids: tuple[str, ...] = ()
    qp_solution: tuple[np.ndarray, np.ndarray] | None = None  # (z, y) of the QP, for the next warm start
    intrusion_m: float = 0.0     # recovery plans: the deepest planned intrusion into an avoidance region

    @property
    def found(self) -> bool:
        return self.status in ("optimal", "feasible")


@dataclass
class _Search:
    """The best plan found so far in one fast solve, and how many QPs it took."""

    best: tuple[float, np.ndarray, QpResult] | None = None
    tried: int = 0
    budget_end: float = math.inf  # perf_counter time after which no new QP starts (once one was tried)
    min_cost: float = math.inf    # the cheapest plan seen (ties are judged against it, so they cannot drift)
    solved: dict = field(default_factory=dict)  # facets.tobytes() -> QpResult: one QP, solved once per tick

    iters_left: int = 1 << 62     # OSQP iterations: each QP may take at most these (deterministic)

    def out_of_budget(self, max_qps: int) -> bool:
        return self.tried >= max_qps or self.iters_left < MIN_QP_ITERS or (
            self.tried > 0 and time.perf_counter() > self.budget_end)

    def spend(self, res: QpResult) -> QpResult:
        self.iters_left -= res.iters
        return res


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


@dataclass
class _Prepared:
    layout: QpLayout
    q: np.ndarray
    const: float
    lo: np.ndarray
    hi: np.ndarray
    predictions: np.ndarray      # (K_obs, n, N+1, 3), in the QP's frame
    radii: np.ndarray            # (n, N+1)
    rhs: np.ndarray              # (K_obs, n, N, 8), in the QP's frame
    r0: np.ndarray               # (n,)
    margin: np.ndarray           # (n,) effective safety margin
    x_ref: np.ndarray            # NED, as every output
    u_ref: np.ndarray
    origin: np.ndarray           # (3,) NED position of the QP frame's origin: the ownship at x0

    def bounds(self, facets: np.ndarray, tighten_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the QP with ``facets`` switched on, each asking ``tighten_m`` more clearance."""
        lo, hi = self.lo.copy(), self.hi.copy()
        if self.layout.n_obs_rows:
            self.layout.obstacle_bounds(lo, hi, facets, self.rhs + tighten_m if tighten_m else self.rhs)
        return lo, hi


class CmpcSolver:
    """The QPs of one controller structure (its horizons), built once per intruder count.

    Args:
        cfg: controller configuration.
        horizons: the horizons, nominal first; all share x0 and u0.
    """

    def __init__(self, cfg: CmpcConfig, horizons: list[HorizonSpec]):
        if not horizons:
            raise ValueError("at least one horizon is needed")
        self.cfg = cfg
        self.model: LinearModel = build_model(cfg)
        self.horizons = list(horizons)
        self.obstacle_horizons = tuple(h for h, spec in enumerate(horizons) if spec.predictor is not None)
        self._fast: dict[int, QpSolver] = {}
        self._exact: dict[int, QpSolver] = {}
        self._polish: dict[int, QpSolver] = {}
        self._soft: dict[int, tuple[SoftQpLayout, QpSolver]] = {}
        self._layouts: dict[int, QpLayout] = {}
        self.reach_margin_m = reachability_margin(self.model) if cfg.reachability_margin else 0.0

    # --- set-up, once per intruder count ----------------------------------------------------

    def warm_up(self, max_intruders: int) -> None:
        """Build every workspace for 0..max_intruders now, not in the first ticks that need them."""
        for n in range(max_intruders + 1 if self.obstacle_horizons else 1):
            self._solver("fast", n)
            if n:
                self._soft_solver(n)

    def layout(self, n_intruders: int) -> QpLayout:
        n = n_intruders if self.obstacle_horizons else 0
        if n not in self._layouts:
            c = self.cfg
            self._layouts[n] = QpLayout(self.model, len(self.horizons), c.horizon_steps, self.obstacle_horizons, n,
                                        tuple(h.weight for h in self.horizons), c.state_weights, c.input_weights)
        return self._layouts[n]

    def _solver(self, kind: str, n: int) -> QpSolver:
        """The workspace of one accuracy: "fast" (loop), "node" (branch and bound), "polish" (final)."""
        cache = {"fast": self._fast, "node": self._exact, "polish": self._polish}[kind]
        key = n if self.obstacle_horizons else 0
        if key not in cache:
            c, lay = self.cfg, self.layout(n)
            rho = (c.osqp_rho, c.osqp_rho_tolerance)
            if kind == "fast":
                cache[key] = QpSolver(lay, c.eps_abs, c.eps_rel, c.max_iter, False, *rho)
            elif kind == "node":
                cache[key] = QpSolver(lay, EXACT_NODE_EPS, EXACT_NODE_EPS, 20000, False, *rho)
            else:
                cache[key] = QpSolver(lay, 1e-8, 1e-8, 50000, True, *rho)
        return cache[key]

    # --- per-solve data ---------------------------------------------------------------------

    def prepare(self, problem: Problem) -> _Prepared:
        """The QP's data, in a frame centred on the ownship: positions are relative to where it is
        now. OSQP's convergence test is relative to the size of the iterate, so in NED coordinates
        its accuracy followed the altitude (at 50 m, hold-line fell back to recovery 28 times in
        20 s, at 10 m never); relative to the ownship the same encounter solves the same anywhere.
        (The dynamics keep their form: positions integrate, so a shift of every position is a
        shift of the first step's right-hand side only.)"""
        c, m = self.cfg, self.model
        n = len(problem.intruders) if self.obstacle_horizons else 0
        lay = self.layout(n)
        origin = np.array(problem.x0[POS], float)
        x0 = np.array(problem.x0, float)
        x0[POS] = 0.0
        u_ref = m.u_hover.copy()
        q, const = lay.linear_cost(m.x_ref(problem.goal_ned_m - origin), u_ref)
        lo, hi = lay.l0.copy(), lay.u0.copy()
        lay.dynamics_bounds(lo, hi, x0)
        # the floor, from here; a vehicle below it already may climb back but not sink (LinearModel.state_max)
        lay.state_upper(hi, 2, max(float(m.x_max[2]), float(problem.x0[2])) - origin[2])
        N = c.horizon_steps
        k_obs = len(self.obstacle_horizons)
        preds = np.zeros((k_obs, n, N + 1, 3))
        for k, h in enumerate(self.obstacle_horizons):
            for j, intr in enumerate(problem.intruders[:n]):
                preds[k, j] = self.horizons[h].predictor(intr, origin, N, c.dt_s) - origin
        r0 = np.array([c.ownship_radius_m + i.radius_m for i in problem.intruders[:n]])
        margin = c.safety_margin_m + self.reach_margin_m + (
            (math.sqrt(3.0) - 1.0) * r0 if c.clearance == "euclidean" else np.zeros(n))
        t = np.arange(N + 1) * (c.dt_s if c.gamma_time == "seconds" else 1.0)
        radii = r0[:, None] * c.gamma ** t[None, :] + np.asarray(margin)[:, None]
        # rhs[k, j, t-1, f] = a_f . o_{k,j,t} + R_{j,t}
        rhs = np.einsum("kjtd,fd->kjtf", preds[:, :, 1:], FACETS) + radii[None, :, 1:, None]
        return _Prepared(lay, q, const, lo, hi, preds, radii, rhs, r0, np.asarray(margin, float),
                         m.x_ref(problem.goal_ned_m), u_ref, origin)

    # --- fast -------------------------------------------------------------------------------

    def solve_fast(self, problem: Problem, previous: Plan | None = None, explore: str | int = "all",
                   deadline: float | None = None) -> Plan:
        """Best plan over a few facet assignments, each refined by re-deriving every step's facet
        from the solved path (which never increases the cost).

        Args:
            previous: the last plan, shifted one step as the first guess and warm start.
            explore: which alternative sides to try besides the shifted plan: ``"all"`` (first
                tick, a new intruder set, or when the shifted plan fails), ``"none"``, or an index
                into the list of alternatives (one per call, round robin, to keep every tick short).
        """
        t0 = time.perf_counter()
        prep = self.prepare(problem)
        solver = self._solver("fast", prep.layout.n_intruders)
        budget_end = time.perf_counter() + self.cfg.fast_time_budget_ms * 1e-3  # after any set-up
        if deadline is not None:
            budget_end = min(budget_end, deadline)
        search = _Search(budget_end=budget_end, iters_left=self.cfg.fast_max_iters)
        warm = self.warm_start(previous, prep)
        k_obs, n = len(self.obstacle_horizons), prep.layout.n_intruders
        free = np.full((k_obs, n, self.cfg.horizon_steps), -1, int)
        base_z = None
        if k_obs == 0 or n == 0 or previous is None or previous.status == "optimal":
            # Last time no obstacle bound: perhaps none binds now either (then this is the optimum).
            relaxed = search.spend(self._solve_with(solver, prep, free, warm, max_iter=search.iters_left))
            search.tried += 1
            warm = None
            if relaxed.solved and self._violations(prep, relaxed.x, free) is None:
                pos = self._positions(prep.layout, relaxed.x)
                facets = facet_of(pos[:, None, :, :] - prep.predictions[:, :, 1:])
                return self._plan(problem, prep, relaxed.x, facets, "optimal", "fast", _ms(t0), search.tried, 0.0,
                                  relaxed.y)
            base_z = relaxed.x if relaxed.solved else None
        if previous is not None and previous.facets is not None and previous.facets.shape == free.shape \
                and previous.intruder_ids == tuple(i.id for i in problem.intruders[:n]):
            shifted = np.concatenate([previous.facets[:, :, 1:], previous.facets[:, :, -1:]], axis=2)
            self._refine(solver, prep, shifted, warm, search)
        if search.best is None:
            explore = "all"
        if explore != "none":
            if search.best is not None:
                base_z = search.best[2].x
            alternatives = list(self._alternatives(prep, base_z))
            chosen = alternatives if explore == "all" else [alternatives[int(explore) % len(alternatives)]]
            for facets in chosen:
                if search.out_of_budget(self.cfg.fast_max_qps):
                    break
                self._refine(solver, prep, facets, None, search, max_rounds=min(2, self.cfg.fast_refine_rounds))
        if search.best is None:
            return self._infeasible(problem, prep, "fast", _ms(t0), search.tried)
        _, facets, res = search.best
        margins = self._margins(prep, res.x, facets)
        status = "optimal" if not margins.size or margins.min() > ACTIVE_TOL_M else "feasible"
        return self._plan(problem, prep, res.x, facets, status, "fast", _ms(t0), search.tried,
                          0.0 if status == "optimal" else None, res.y)

    def _refine(self, solver: QpSolver, prep: _Prepared, facets: np.ndarray, warm, search: _Search,
                max_rounds: int | None = None) -> None:
        """Solve with ``facets``, then with the facets the solution lies in, until they settle."""
        for _ in range(self.cfg.fast_refine_rounds if max_rounds is None else max_rounds):
            if search.out_of_budget(self.cfg.fast_max_qps):
                return
            # Alternatives and refinements often repeat a facet set: reuse its result, but count it
            # as tried so the search (and its QP cap) goes as if it had been solved again.
            key = facets.tobytes()
            res = search.solved.get(key)
            if res is None:
                res = search.solved[key] = search.spend(self._solve_with(solver, prep, facets, warm, FAST_TIGHTEN_M,
                                                                         search.iters_left))
            search.tried += 1
            warm = None
            if not res.solved:
                return
            margins = self._margins(prep, res.x, facets)
            if margins.size and margins.min() < -FEASIBILITY_TOL_M:
                return
            cost = res.obj + prep.const
            if self._better(prep, cost, res.x, search):
                search.best = (cost, facets, res)
            search.min_cost = min(search.min_cost, cost)
            pos = self._positions(prep.layout, res.x)
            settled = facet_of(pos[:, None, :, :] - prep.predictions[:, :, 1:])
            if np.array_equal(settled, facets):
                return
            facets = settled

    def solve_recovery(self, problem: Problem, previous: Plan | None = None, deadline: float | None = None) -> Plan:
        """The plan that intrudes least into the avoidance regions (summed over the horizon), then
        costs least: for when no plan keeps out of them (the vehicle is already inside, or cannot
        get out in one step). Facets as in :meth:`solve_fast`; every candidate QP is feasible. After
        ``deadline`` (perf_counter) no new QP starts once one has been solved."""
        t0 = time.perf_counter()
        prep = self.prepare(problem)
        n = prep.layout.n_intruders
        if not n:
            return self.solve_fast(problem, previous, "all")
        lay, solver = self._soft_solver(n)
        q0 = np.concatenate([prep.q, np.zeros(lay.n_slack)])
        lo0 = np.concatenate([prep.lo, np.zeros(lay.n_slack)])
        hi0 = np.concatenate([prep.hi, np.full(lay.n_slack, np.inf)])
        candidates = []
        if previous is not None and previous.facets is not None and previous.facets.shape[1] == n \
                and previous.intruder_ids == tuple(i.id for i in problem.intruders[:n]):
            candidates.append(np.concatenate([previous.facets[:, :, 1:], previous.facets[:, :, -1:]], axis=2))
        candidates.extend(self._alternatives(prep, None))
        best, tried, solved = None, 0, {}
        for facets in candidates:
            if facets.tobytes() in solved:  # the same start as an earlier candidate: nothing new
                continue
            for _ in range(min(2, self.cfg.fast_refine_rounds)):
                if tried >= RECOVERY_MAX_QPS or (tried and deadline is not None and time.perf_counter() > deadline):
                    break
                key = facets.tobytes()  # repeated facet sets: solved once (see _refine)
                if key not in solved:
                    q, lo, hi = q0.copy(), lo0.copy(), hi0.copy()
                    lay.obstacle_bounds(lo, hi, facets, prep.rhs)
                    lay.slack_cost(q, facets)
                    solved[key] = solver.solve(q, lo, hi)
                res = solved[key]
                tried += 1
                if not res.solved:
                    break
                cost = res.obj + prep.const
                if best is None or cost < best[0]:
                    best = (cost, facets, res)
                settled = facet_of(self._positions(prep.layout, res.x)[:, None, :, :] - prep.predictions[:, :, 1:])
                if np.array_equal(settled, facets):
                    break
                facets = settled
        if best is None:
            return self._infeasible(problem, prep, "fast", _ms(t0), tried)
        _, facets, res = best
        plan = self._plan(problem, prep, res.x[:lay.hard_n_var], facets, "feasible", "fast", _ms(t0), tried, None)
        return replace(plan, intrusion_m=float(lay.slacks(res.x).max()))

    def _soft_solver(self, n: int) -> tuple[SoftQpLayout, QpSolver]:
        if n not in self._soft:
            c = self.cfg
            lay = SoftQpLayout(self.model, len(self.horizons), c.horizon_steps, self.obstacle_horizons, n,
                               tuple(h.weight for h in self.horizons), c.state_weights, c.input_weights,
                               penalty=RECOVERY_PENALTY[0], quadratic=RECOVERY_PENALTY[1])
            # The recovery must not fail where the plan did: it is always feasible, so give it the
            # iterations to converge (it runs only on ticks that need it).
            self._soft[n] = (lay, QpSolver(lay, c.eps_abs, c.eps_rel, RECOVERY_ITER_FACTOR * c.max_iter, False,
                                           c.osqp_rho, c.osqp_rho_tolerance))
        return self._soft[n]

    def _better(self, prep: _Prepared, cost: float, z: np.ndarray, search: _Search) -> bool:
        """Lower cost wins; near-equal costs (a symmetric encounter: over or under, left or right
        cost the same in the linear model) go to the plan that climbs more, so that the choice is
        a fixed convention, not numerical noise -- and the same in every run of an encounter."""
        best = search.best
        if best is None:
            return True
        tol = TIE_TOLERANCE * max(abs(search.min_cost), 1e-9)
        if cost > search.min_cost + tol or abs(cost - best[0]) > tol:
            return cost < best[0] and cost <= search.min_cost + tol
        lay = prep.layout

        def height(zz):  # mean altitude (-down) of the obstacle horizons' paths
            return -float(self._positions(lay, zz)[..., 2].mean())

        return height(z) > height(best[2].x) + 1e-3

    def _alternatives(self, prep: _Prepared, base_z):
        """Facet assignments from a path (each step on the side the path is on: the best plan so
        far, else the obstacle-free one), then with each intruder passed on each side of each axis,
        the axes along which the path passes closest to it first."""
        lay = prep.layout
        if base_z is not None:
            path = self._positions(lay, base_z)[:, None, :, :]
        else:  # where the ownship is now: the frame's origin
            path = np.zeros((len(self.obstacle_horizons), 1, lay.N, 3))
        offset = path - prep.predictions[:, :, 1:]
        signs = np.where(offset < 0, -1.0, 1.0)  # (K_obs, n, N, 3)
        yield facet_of(signs)
        for j in range(lay.n_intruders):
            # nearest first: the sides a short search (out of iterations) must not miss, such as
            # over or under a level head-on intruder
            for axis in np.argsort(np.abs(offset[:, j]).mean(axis=(0, 1)), kind="stable"):
                for side in (1.0, -1.0):
                    alt = signs.copy()
                    alt[:, j, :, axis] = side
                    yield facet_of(alt)

    def warm_start(self, previous: Plan | None, prep: _Prepared):
        """The previous plan's QP solution shifted one step, as (z, y) in this QP's frame, if it
        fits the layout (:attr:`Plan.qp_solution` holds NED positions)."""
        lay = prep.layout
        if previous is None or previous.qp_solution is None:
            return None
        z, y = previous.qp_solution
        if z.shape != (lay.n_var,) or y.shape != (lay.n_con,):
            return None
        zs, ys = lay.shift(z, y)
        return lay.translated(zs, -prep.origin), ys

    def _solve_with(self, solver: QpSolver, prep: _Prepared, facets: np.ndarray, warm=None,
                    tighten_m: float = 0.0, max_iter: int | None = None) -> QpResult:
        lo, hi = prep.bounds(facets, tighten_m)
        wx, wy = warm if warm is not None else (None, None)
        return solver.solve(prep.q, lo, hi, warm_x=wx, warm_y=wy, max_iter=max_iter)

    def _margins(self, prep: _Prepared, z: np.ndarray, facets: np.ndarray) -> np.ndarray:
        """a_f . p - (a_f . o + R) for every fixed facet (metres; >= 0 means met)."""
        lay = prep.layout
        if not lay.n_obs_rows:
            return np.zeros(0)
        pos = self._positions(lay, z)  # (K_obs, N, 3)
        on = facets >= 0
        k, j, t = np.nonzero(on)
        f = facets[on]
        return np.einsum("id,id->i", FACETS[f], pos[k, t]) - prep.rhs[k, j, t, f]

    def _positions(self, lay: QpLayout, z: np.ndarray) -> np.ndarray:
        out = np.empty((len(self.obstacle_horizons), lay.N, 3))
        for k, h in enumerate(self.obstacle_horizons):
            s = lay.x_index(h, 1)
            out[k] = z[s:s + lay.N * NX].reshape(lay.N, NX)[:, POS]
        return out

    # --- exact ------------------------------------------------------------------------------

    def solve_exact(self, problem: Problem, incumbent: Plan | None = None,
                    time_limit_s: float | None = None) -> Plan:
        """Best-first branch and bound to the certified optimum (relative gap <= ``exact_gap``).

        Nodes are solved at ``EXACT_NODE_EPS`` warm-started from their parent; the winning facet
        assignment is re-solved once at high accuracy with polishing, and that is the plan returned.
        """
        t0 = time.perf_counter()
        limit = self.cfg.exact_time_limit_s if time_limit_s is None else time_limit_s
        if incumbent is None:
            incumbent = self.solve_fast(problem)
        prep = self.prepare(problem)
        lay = prep.layout
        solver = self._solver("node", lay.n_intruders)
        curvature = lay.position_curvature() if lay.n_obs_rows else None
        gap_tol = self.cfg.exact_gap
        k_obs, n, N = len(self.obstacle_horizons), lay.n_intruders, lay.N
        best_cost, best_facets = math.inf, None
        nodes = 0
        if incumbent.found and incumbent.facets is not None and incumbent.facets.shape == (k_obs, n, N):
            res = self._solve_with(solver, prep, incumbent.facets)
            nodes += 1
            if res.solved and self._margins(prep, res.x, incumbent.facets).min(initial=0.0) >= -FEASIBILITY_TOL_M:
                best_cost, best_facets = res.obj + prep.const, incumbent.facets.copy()

        def prune(bound: float) -> bool:
            return bound >= best_cost - gap_tol * abs(best_cost)

        # Heap entries: (parent bound, -depth, tie, facets, parent x, parent y).
        heap = [(-math.inf, 0, 0, np.full((k_obs, n, N), -1, int), None, None)]
        counter = 1
        timed_out = False
        while heap:
            if time.perf_counter() - t0 > limit:
                timed_out = True
                break
            bound, neg_depth, _, facets, wx, wy = heapq.heappop(heap)
            if prune(bound):
                continue
            res = solver.solve(prep.q, *prep.bounds(facets), warm_x=wx, warm_y=wy)
            nodes += 1
            if res.status != "solved":
                continue  # infeasible (or unreliable): pruned
            cost = res.obj + prep.const
            if prune(cost):
                continue
            branch = self._branch(prep, res.x, facets, cost, curvature)
            if branch is None:
                completed = facets.copy()
                free = completed < 0
                pos = self._positions(lay, res.x)
                completed[free] = facet_of(pos[:, None, :, :] - prep.predictions[:, :, 1:])[free]
                best_cost, best_facets = cost, completed
                continue
            (k, j, t), child_bounds = branch
            for f in np.argsort(child_bounds):
                if prune(child_bounds[f]):
                    continue  # proved no better without solving it
                child = facets.copy()
                child[k, j, t] = f
                heapq.heappush(heap, (child_bounds[f], neg_depth - 1, counter, child, res.x, res.y))
                counter += 1
        if best_facets is None:
            plan = self._infeasible(problem, prep, "exact", _ms(t0), nodes)
            return plan
        final = self._solve_with(self._solver("polish", n), prep, best_facets)
        nodes += 1
        if not final.solved:
            final = self._solve_with(solver, prep, best_facets)
        lower = min([e[0] for e in heap] + [best_cost]) if timed_out else best_cost
        gap = max(0.0, (best_cost - lower) / max(abs(best_cost), 1e-12)) if math.isfinite(lower) else None
        status = "optimal" if gap is not None and gap <= gap_tol else "feasible"
        return self._plan(problem, prep, final.x, best_facets, status, "exact", _ms(t0), nodes, gap)

    def _branch(self, prep: _Prepared, z: np.ndarray, facets: np.ndarray, cost: float, curvature):
        """Where to branch and the 8 children's lower bounds, or None if no free step is violated.

        Among the violated free steps, the one whose weakest child bound is largest (the most
        decisive branch); bounds are ``cost + d_f^2 / (2 a_f' M a_f)`` (see
        :meth:`QpLayout.position_curvature`), or ``cost`` when that is unavailable."""
        lay = prep.layout
        pos = self._positions(lay, z)                                  # (K_obs, N, 3)
        offset = pos[:, None, :, :] - prep.predictions[:, :, 1:]       # (K_obs, n, N, 3)
        short = prep.radii[None, :, 1:] - np.abs(offset).sum(axis=-1)  # > 0: violated
        short[facets >= 0] = -np.inf
        violated = np.argwhere(short > FEASIBILITY_TOL_M)
        if violated.size == 0:
            return None
        if curvature is None:
            k, j, t = violated[np.argmax(short[tuple(violated.T)])]
            return (k, j, t), np.full(N_FACETS, cost) - 1e-9 * (FACETS @ offset[k, j, t])
        best = None
        for k, j, t in violated:
            h = self.obstacle_horizons[k]
            deficit = prep.rhs[k, j, t] - FACETS @ pos[k, t]            # (8,) > 0
            spread = np.einsum("fi,ij,fj->f", FACETS, curvature[h, t], FACETS)
            bounds = cost + np.maximum(deficit, 0.0) ** 2 / (2.0 * spread)
            if best is None or bounds.min() > best[1].min():
                best = ((k, j, t), bounds)
        return best

    def _violations(self, prep: _Prepared, z: np.ndarray, facets: np.ndarray):
        """The most violated free (k, j, t) as (k, j, t_index, offset p - o), or None if all met."""
        lay = prep.layout
        if not lay.n_obs_rows:
            return None
        pos = self._positions(lay, z)                                  # (K_obs, N, 3)
        offset = pos[:, None, :, :] - prep.predictions[:, :, 1:]       # (K_obs, n, N, 3)
        short = prep.radii[None, :, 1:] - np.abs(offset).sum(axis=-1)  # > 0: violated
        short[facets >= 0] = -np.inf
        idx = np.unravel_index(np.argmax(short), short.shape)
        if short[idx] <= FEASIBILITY_TOL_M:
            return None
        return (*idx, offset[idx])

    # --- results ----------------------------------------------------------------------------

    def _plan(self, problem, prep, z, facets, status, mode, elapsed_ms, nodes, gap, y=None) -> Plan:
        lay = prep.layout
        xs, us = lay.trajectories(lay.translated(z, prep.origin), problem.x0)  # NED from here on
        horizons = []
        for h, spec in enumerate(self.horizons):
            dx = xs[h, 1:] - prep.x_ref
            du = us[h] - prep.u_ref
            cost = float(np.einsum("ti,ij,tj->", dx, lay.Q, dx) + np.einsum("ti,ij,tj->", du, lay.R, du))
            horizons.append(HorizonPlan(spec.name, spec.weight, cost, xs[h], us[h]))
        for k, h in enumerate(self.obstacle_horizons):
            for j, intr in enumerate(problem.intruders[:lay.n_intruders]):
                chosen = [None] + [FACETS[f].astype(int).tolist() for f in facets[k, j]]
                horizons[h].obstacles.append(ObstaclePlan(intr.id, prep.predictions[k, j] + prep.origin,
                                                          prep.radii[j], chosen,
                                                          float(prep.r0[j]), float(prep.margin[j])))
        total = float(sum(hp.weight * hp.cost for hp in horizons))
        return Plan(status, mode, total, us[0, 0].copy(), elapsed_ms, nodes, gap, prep.x_ref, prep.u_ref, horizons,
                    facets=facets, intruder_ids=tuple(i.id for i in problem.intruders[:lay.n_intruders]),
                    qp_solution=(lay.translated(z, prep.origin), y) if y is not None else None)

    def _infeasible(self, problem, prep, mode, elapsed_ms, nodes) -> Plan:
        return Plan("infeasible", mode, math.inf, prep.u_ref.copy(), elapsed_ms, nodes, None, prep.x_ref, prep.u_ref,
                    [], intruder_ids=tuple(i.id for i in problem.intruders))


__all__ = ["CmpcSolver", "HorizonSpec", "Problem", "Plan", "HorizonPlan", "ObstaclePlan", "N_FACETS"]
