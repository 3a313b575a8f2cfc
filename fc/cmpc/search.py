"""The search over facet choices: incumbents by settling, then best-first branch and bound.

A plan picks, for every (obstacle horizon k, intruder j, step t), one facet of the L1 ball it stays
outside of; with the facets fixed the problem is one convex QP (:class:`fc.cmpc.condensed.TickQp`).

* **Settling** (one loop for every caller): solve with a facet set, re-derive each step's facet
  from the solved path (the facet it lies deepest in, which keeps that path feasible, so the cost
  never rises), repeat until the facets settle. Each start gives a feasible plan: an incumbent.
* **Branch and bound** (:mod:`fc.cmpc.tree`, compiled): a node fixes some facets and leaves the
  others free; its QP value is a lower bound for every completion. A node whose free steps all keep
  out is a feasible plan; else it branches at a violated free step into its 8 facets, each child's
  bound raised by the dual step on its facet's row. Lowest bound first, each node from its parent's
  working set; a dive until the first plan, and every few branchings the node's path rounded to a
  plan.
* **Anytime**: a :class:`Budget` (nodes, and an optional clock read only after ``min_nodes``)
  cuts the search; the result carries the best plan and the proven gap to the lowest open bound,
  and is certified when that gap is at most the configured one.

Pure: arrays in, :class:`SearchResult` out; the clock is read only through the budget.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from fc.cmpc import dualqp
from fc.cmpc import tree as tree_mod
from fc.cmpc.condensed import CondensedLayout, TickQp, obstacle_bounds

FEASIBILITY_TOL_M = 1e-6  # a free step counts as outside its region within this (the QP rows are exact)
CLOCK_EVERY = 4          # with a deadline, the clock is read every this many nodes
NODE_MAX_ITER = 2000      # dual active-set iterations per node (a few are typical)


@dataclass
class Budget:
    """What one search may spend: QP solves (deterministic) and, optionally, wall time.

    Args:
        max_nodes: QP solves at most (None: no limit).
        deadline: ``time.perf_counter()`` time after which the search stops at its next clock
            check, every :data:`CLOCK_EVERY` nodes (None: no clock) ...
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
        """Relative optimality gap proven; None without a plan or without a finite lower bound."""
        if self.v is None or not math.isfinite(self.lower):
            return None
        if self.cost - self.lower <= tree_mod.ABS_GAP:
            return 0.0
        return (self.cost - self.lower) / max(abs(self.cost), tree_mod.ABS_GAP)

    def within(self, gap: float) -> bool:
        """The plan is proven within relative ``gap`` of the optimum (the search prunes at exactly
        that level, so the test allows its rounding)."""
        slack = max(gap * abs(self.cost), tree_mod.ABS_GAP) * (1.0 + 1e-9)
        return self.v is not None and math.isfinite(self.lower) and self.cost - self.lower <= slack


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
        status, value, _ = ws.solve(lay.G, tick.d, self.lo, self.hi, rel, NODE_MAX_ITER, tick.dense_end)
        if status == dualqp.ITERATION_LIMIT and warm is not None:  # once more from scratch
            ws.clear()
            status, value, _ = ws.solve(lay.G, tick.d, self.lo, self.hi, rel, NODE_MAX_ITER, tick.dense_end)
        return status, value + tick.j_star + tick.const

    def plan(self, tick: TickQp) -> np.ndarray:
        """The inputs v at the last solve's working set."""
        ws = self.ws
        dualqp.primal(tick.x_star, self.layout.hi_at, ws.W, ws.lam, ws.n_active, self.x)
        return self.x.copy()

    def positions(self, tick: TickQp) -> np.ndarray:
        """(K_obs * N * 3,) obstacle-horizon positions at the last solve's working set."""
        ws = self.ws
        k = ws.n_active
        return tick.p_star - self.layout.pos_of_row[ws.W[:k]].T @ ws.lam[:k]


class Search:
    """Incumbents and branch and bound over one tick's QP."""

    def __init__(self, layout: CondensedLayout, gap: float, tree_nodes: int = 4096):
        self.layout = layout
        self.gap = gap
        self.tree_nodes = tree_nodes  # the trees' first capacity (they grow as they need)
        self.node = NodeSolver(layout)
        self._trees: dict[tuple[int, int, int], tree_mod.Tree] = {}  # one per facet shape (intruder count)

    def tree(self, shape: tuple[int, int, int]) -> tree_mod.Tree:
        if shape not in self._trees:
            self._trees[shape] = tree_mod.Tree(self.layout.n, shape, self.tree_nodes)
        return self._trees[shape]

    def run(self, tick: TickQp, starts: list[tuple[np.ndarray, int]], budget: Budget) -> SearchResult:
        """Settle each of ``starts`` ((complete facet set, rounds), in order), then branch and bound."""
        lay, node = self.layout, self.node
        k_obs, n, N = len(lay.obstacle_horizons), tick.n_intruders, lay.N

        def solve(facets, warm):
            status, cost = node.solve(tick, facets, warm)
            if status != dualqp.OPTIMAL:
                return None
            return cost, node.positions(tick).reshape(k_obs, N, 3), node.plan(tick), node.ws.working_set()

        found, nodes = settle(starts, solve, tick.settled_facets, budget.exhausted)
        incumbent_nodes = nodes
        tree = self.tree((k_obs, n, N))
        if found is None:
            tree.start(math.inf, None, None)
        else:
            tree.start(found[0], found[2], found[1])
        tree.counts[tree_mod.NODES] = nodes
        limit = budget.max_nodes if budget.max_nodes is not None else 1 << 62
        stop_at = limit if budget.deadline is None else min(limit, max(budget.min_nodes, nodes))
        while True:
            before = nodes
            code = tree_mod.run(tree, node, tick, self.gap, FEASIBILITY_TOL_M, stop_at, NODE_MAX_ITER)
            nodes = int(tree.counts[tree_mod.NODES])
            if code == tree_mod.DONE or nodes >= limit or budget.exhausted(nodes) \
                    or (nodes == before and stop_at >= limit):  # the next node needs more than is left
                break
            stop_at = min(limit, nodes + CLOCK_EVERY)
        plan = bool(tree.counts[tree_mod.HAS_PLAN])
        cost = float(tree.values[tree_mod.COST])
        lower = min(tree.open_bound(), cost, float(tree.values[tree_mod.UNRESOLVED]),
                    float(tree.values[tree_mod.DISCARDED]))
        result = SearchResult("feasible", cost, tree.best_v.copy() if plan else None,
                              tree.best_facets.copy() if plan else None, lower, nodes, incumbent_nodes)
        if not plan:  # proved infeasible only when nothing is left open
            result.status = "infeasible" if math.isinf(lower) else "unsolved"
        elif result.within(self.gap):
            result.status = "optimal"
        return result


def settle(starts, solve, settled_of, exhausted):
    """Each start, then the facets its solved path lies in, until they settle (or for its rounds):
    the best (cost, facets, payload) found, or None, and how many solves it took.

    ``solve(facets, chain)`` returns (cost, positions, payload, chain) or None (no plan); ``chain``
    carries a warm start along the rounds of one start. A facet set is solved once per call.
    """
    best, tried, seen = None, 0, set()
    for start, rounds in starts:
        facets, chain = np.asarray(start, np.int64), None
        for _ in range(rounds):
            key = facets.tobytes()
            if key in seen or exhausted(tried):
                break
            seen.add(key)
            out = solve(facets, chain)
            tried += 1
            if out is None:
                break
            cost, positions, payload, chain = out
            if best is None or cost < best[0]:
                best = (cost, facets, payload)
            settled = settled_of(positions)
            if np.array_equal(settled, facets):
                break
            facets = settled
    return best, tried
