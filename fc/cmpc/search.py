"""The search over facet choices: incumbents by settling, then best-first branch and bound.

A plan picks, for every (obstacle horizon k, intruder j, step t), one facet of the L1 ball it stays
outside of; with the facets fixed the problem is one convex QP (:class:`fc.cmpc.condensed.TickQp`).

* **Settling** (one loop for every caller): solve with a facet set, re-derive each step's facet
  from the solved path (the facet it lies deepest in, which keeps that path feasible, so the cost
  never rises), repeat until the facets settle. Each start gives a feasible plan: an incumbent.
* **Branch and bound**: a node fixes some facets and leaves the others free; its QP value is a
  lower bound for every completion. A node whose free steps all keep out is a feasible plan. Else
  it branches at one violated free step into its 8 facets, with the bound of each child raised by
  the least its violated facet can cost (``deficit^2 / (2 a'H^-1 a)``, the dual step on that
  row alone). Nodes are taken lowest bound first; each starts from its parent's working set.
* **Anytime**: a :class:`Budget` (nodes, and an optional clock read only after ``min_nodes``)
  cuts the search; the result carries the best plan and the proven gap to the lowest open bound,
  and is certified when that gap is at most the configured one.

Pure: arrays in, :class:`SearchResult` out; the clock is read only through the budget.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from fc.cmpc import dualqp
from fc.cmpc.condensed import FACETS, CondensedLayout, TickQp, obstacle_bounds

FEASIBILITY_TOL_M = 1e-6  # a free step counts as outside its region within this (the QP rows are exact)
ABS_GAP = 1e-9            # costs this close are equal (a zero-cost plan is optimal at any relative gap)
SELECT_BY_CURVATURE = False
NODE_MAX_ITER = 2000      # dual active-set iterations per node (a few are typical)


@dataclass
class Budget:
    """What one search may spend: QP solves (deterministic) and, optionally, wall time.

    Args:
        max_nodes: QP solves at most (None: no limit).
        deadline: ``time.perf_counter()`` time after which no new QP starts (None: no clock) ...
        min_nodes: ... once this many have been solved: a deadline never cuts the search shorter
            than a search of ``min_nodes`` would be (so it is never worse than one).
    """

    max_nodes: int | None = None
    deadline: float | None = None
    min_nodes: int = 0

    def exhausted(self, nodes: int) -> bool:
        if self.max_nodes is not None and nodes >= self.max_nodes:
            return True
        return self.deadline is not None and nodes >= self.min_nodes and time.perf_counter() > self.deadline


@dataclass
class SearchResult:
    status: str              # optimal | feasible | infeasible (proved) | unsolved (cut before a plan)
    cost: float              # the plan's cost (inf if none)
    v: np.ndarray | None     # the plan's inputs (condensed variables)
    facets: np.ndarray | None  # (K_obs, n, N) a facet for every step
    lower: float             # proven lower bound on the optimum
    nodes: int               # QPs solved
    incumbent_nodes: int     # ...of which settling the starts

    @property
    def gap(self) -> float | None:
        """Relative optimality gap proven; None without a plan."""
        if self.v is None:
            return None
        if self.cost - self.lower <= ABS_GAP:
            return 0.0
        return (self.cost - self.lower) / max(abs(self.cost), ABS_GAP)


class NodeSolver:
    """The dual active-set solver for one layout, with its scratch arrays."""

    def __init__(self, layout: CondensedLayout):
        self.layout = layout
        self.ws = dualqp.Workspace(layout.m, layout.n)
        self.lo = np.empty(layout.m)
        self.hi = np.empty(layout.m)
        self.x = np.empty(layout.n)

    def solve(self, tick: TickQp, facets: np.ndarray, warm=None, bound: float = math.inf) -> tuple[int, float]:
        """(status, value) of the QP with ``facets`` fixed, from the working set ``warm`` (or
        empty); ``value`` is the QP's cost. ``bound``: stop (PRUNED) once the value is above it."""
        lay = self.layout
        obstacle_bounds(tick.lo, tick.hi, lay.scale, facets, tick.rhs_v, lay.row_obs, self.lo, self.hi)
        ws = self.ws
        if warm is None:
            ws.clear()
        else:
            ws.load(*warm)
        rel = bound - tick.j_star - tick.const if math.isfinite(bound) else math.inf
        status, value, _ = ws.solve(lay.G, tick.d, self.lo, self.hi, rel, NODE_MAX_ITER)
        if status == dualqp.ITERATION_LIMIT and warm is not None:  # once more from scratch
            ws.clear()
            status, value, _ = ws.solve(lay.G, tick.d, self.lo, self.hi, rel, NODE_MAX_ITER)
        return status, value + tick.j_star + tick.const

    def plan(self, tick: TickQp) -> np.ndarray:
        """The inputs v at the last solve's working set."""
        ws = self.ws
        dualqp.primal(tick.x_star, self.layout.hi_at, ws.W, ws.lam, ws.n_active, self.x)
        return self.x.copy()

    def positions(self, tick: TickQp) -> np.ndarray:
        """(K_obs * N * 3,) obstacle-horizon positions at the last solve's working set."""
        ws = self.ws
        out = tick.p_star.copy()
        _positions(self.layout.pos_of_row, ws.W, ws.lam, ws.n_active, out)
        return out


class Search:
    """Incumbents and branch and bound over one tick's QP."""

    def __init__(self, layout: CondensedLayout, gap: float):
        self.layout = layout
        self.gap = gap
        self.node = NodeSolver(layout)
        self.z = np.empty(2 * self.node.ws.cap)
        self.rule = 0

    def run(self, tick: TickQp, starts: list[np.ndarray], budget: Budget, settle_rounds: int = 4) -> SearchResult:
        """Settle each of ``starts`` (complete facet sets, in order), then branch and bound."""
        lay, node = self.layout, self.node
        k_obs, n, N = len(lay.obstacle_horizons), tick.n_intruders, lay.N
        best = _Best()
        nodes = 0
        seen: set[bytes] = set()
        for start in starts:
            facets = np.array(start, np.int64)
            warm = None
            for _ in range(settle_rounds):
                key = facets.tobytes()
                if key in seen or budget.exhausted(nodes):
                    break
                seen.add(key)
                status, cost = node.solve(tick, facets, warm)
                nodes += 1
                if status != dualqp.OPTIMAL:
                    break
                pos = node.positions(tick).reshape(k_obs, N, 3)
                if cost < best.cost:
                    best.set(cost, node.plan(tick), facets)
                warm = node.ws.working_set()
                settled = tick.settled_facets(pos)
                if np.array_equal(settled, facets):
                    break
                facets = settled
        incumbent_nodes = nodes
        # branch and bound from the root (nothing fixed)
        root = np.full((k_obs, n, N), -1, np.int64)
        heap: list = [(-math.inf, 0, 0, root, None, None)]
        counter = 1
        unresolved = math.inf  # the lowest bound of a node that could not be solved reliably
        child_bounds = np.empty(8)
        pos = np.empty(k_obs * N * 3)
        while heap:
            if budget.exhausted(nodes):
                break
            bound, depth, _, parent, change, warm = heapq.heappop(heap)
            if bound >= best.prune_level(self.gap):
                continue
            facets = parent
            if change is not None:
                facets = parent.copy()
                facets[change[0], change[1], change[2]] = change[3]
            status, cost = node.solve(tick, facets, warm, best.prune_level(self.gap))
            nodes += 1
            if status == dualqp.ITERATION_LIMIT:
                unresolved = min(unresolved, bound)
                continue
            if status != dualqp.OPTIMAL or cost >= best.prune_level(self.gap):
                continue
            pos[:] = node.positions(tick)
            ws = node.ws
            k, j, t = _branch(pos, tick.predictions, tick.radii, tick.rhs, facets, lay.scale, lay.row_obs,
                              FEASIBILITY_TOL_M, cost, child_bounds, lay.G, ws.W, ws.sign, ws.lam, ws.n_active,
                              ws.L, ws.D, ws.active, self.z, self.rule)
            if k < 0:  # every free step keeps out: a plan
                completed = facets.copy()
                free = completed < 0
                completed[free] = tick.settled_facets(pos.reshape(k_obs, N, 3))[free]
                best.set(cost, node.plan(tick), completed)
                continue
            ws = node.ws.working_set()
            level = best.prune_level(self.gap)
            for f in np.argsort(child_bounds, kind="stable"):
                if child_bounds[f] < level:
                    heapq.heappush(heap, (float(child_bounds[f]), depth - 1, counter, facets, (k, j, t, int(f)), ws))
                    counter += 1
        lower = min([e[0] for e in heap] + [best.cost, unresolved])
        result = SearchResult("feasible", best.cost, best.v, best.facets, lower, nodes, incumbent_nodes)
        if best.v is None:  # proved infeasible only when nothing is left open
            result.status = "infeasible" if math.isinf(lower) else "unsolved"
        elif result.gap <= self.gap:
            result.status = "optimal"
        return result


@dataclass
class _Best:
    cost: float = math.inf
    v: np.ndarray | None = None
    facets: np.ndarray | None = None

    def set(self, cost: float, v: np.ndarray, facets: np.ndarray) -> None:
        self.cost, self.v, self.facets = cost, v, facets.copy()

    def prune_level(self, gap: float) -> float:
        """Bounds at or above this cannot improve the incumbent by more than the gap."""
        if math.isinf(self.cost):
            return math.inf
        return self.cost - max(gap * abs(self.cost), ABS_GAP)


@njit(cache=True)
def _positions(pos_of_row, W, lam, k, out):
    for r in range(k):
        row = pos_of_row[W[r]]
        lr = lam[r]
        for i in range(out.shape[0]):
            out[i] -= row[i] * lr


@njit(cache=True)
def _branch(pos, predictions, radii, rhs, facets, scale, row_obs, tol, value, child_bounds, G, W, sign, lam, k_act, L, D, active, z, rule):
    """Where to branch: among the free steps inside a region (by more than ``tol``), the one whose
    cheapest child is dearest (the most decisive). Fills ``child_bounds`` (8) for it; returns
    (k, j, t), or (-1, -1, -1) when every free step keeps out."""
    k_obs, n, N = facets.shape
    best_k, best_j, best_t, best_min = -1, -1, -1, -np.inf
    cand = np.empty(8)
    schur = np.empty(4)
    tblock = np.empty(8)
    for k in range(k_obs):
        for t in range(N):
            base = (k * N + t) * 3
            px, py, pz = pos[base], pos[base + 1], pos[base + 2]
            for j in range(n):
                if facets[k, j, t] >= 0:
                    continue
                o = predictions[k, j, t + 1]
                l1 = abs(px - o[0]) + abs(py - o[1]) + abs(pz - o[2])
                if radii[j, t + 1] - l1 <= tol:
                    continue
                # the dual step on each of the step's 4 rows, the working set's multipliers following
                # (G_WW w = g): curvature S = 1 - g'w, until one of them reaches zero
                for q in range(4):
                    row = row_obs + (k * N + t) * 4 + q
                    if active[row]:
                        schur[q] = 1.0
                        tblock[q] = np.inf
                        tblock[7 - q] = np.inf
                        continue
                    for r in range(k_act):
                        acc = G[W[r], row]
                        for c in range(r):
                            acc -= L[r, c] * z[c]
                        z[r] = acc
                    sq = 1.0
                    for r in range(k_act):
                        sq -= z[r] * z[r] / D[r]
                    schur[q] = max(sq, 1e-12)
                    for r in range(k_act - 1, -1, -1):  # w = L'^-1 D^-1 z
                        acc = z[r] / D[r]
                        for c in range(r + 1, k_act):
                            acc -= L[c, r] * z[c + k_act]
                        z[r + k_act] = acc
                    for side in range(2):  # lower (facet q) moves lam_p down, upper (7 - q) up
                        sigma = -1.0 if side == 0 else 1.0
                        tb = np.inf
                        for r in range(k_act):
                            wr = sigma * z[r + k_act]
                            if sign[r] * wr > 0.0:
                                tb = min(tb, lam[r] / wr)
                        tblock[q if side == 0 else 7 - q] = tb
                lowest = np.inf
                lowest_c = np.inf
                for f in range(8):
                    a0 = 1.0 if f < 4 else -1.0
                    a1 = 1.0 if (f // 2) % 2 == 0 else -1.0
                    a2 = 1.0 if f % 2 == 0 else -1.0
                    deficit = rhs[k, j, t, f] - (a0 * px + a1 * py + a2 * pz)
                    s = scale[row_obs + (k * N + t) * 4 + min(f, 7 - f)]
                    inc = 0.0
                    if deficit > 0.0:
                        viol = deficit * s
                        sq = schur[min(f, 7 - f)]
                        ts = min(viol / sq, tblock[f])
                        inc = max(viol * ts - 0.5 * sq * ts * ts, 0.5 * viol * viol)  # both are dual bounds
                    cand[f] = value + inc
                    lowest = min(lowest, cand[f])
                    lowest_c = min(lowest_c, value + (0.5 * (deficit * s) ** 2 if deficit > 0 else 0.0))
                score = lowest
                if rule == 1:
                    score = lowest_c
                elif rule == 2:
                    score = radii[j, t + 1] - l1
                elif rule == 3:
                    score = -t
                elif rule == 4:
                    score = t
                elif rule == 5:  # second lowest child
                    m1, m2 = np.inf, np.inf
                    for f in range(8):
                        if cand[f] < m1:
                            m2 = m1
                            m1 = cand[f]
                        elif cand[f] < m2:
                            m2 = cand[f]
                    score = m2
                if score > best_min:
                    best_min, best_k, best_j, best_t = score, k, j, t
                    for f in range(8):
                        child_bounds[f] = cand[f]
    return best_k, best_j, best_t


def _check_facets_order() -> None:  # the kernel above spells FACETS out; keep them in step
    for f in range(8):
        a = (1.0 if f < 4 else -1.0, 1.0 if (f // 2) % 2 == 0 else -1.0, 1.0 if f % 2 == 0 else -1.0)
        assert tuple(FACETS[f]) == a


_check_facets_order()
