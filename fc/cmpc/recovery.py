"""The recovery plan: the least intrusion into the avoidance regions, for when no plan keeps out.

Inside an avoidance region (tracking error, a late report) every facet choice can be infeasible.
Rather than fly old inputs toward the intruder, the controller flies the plan that intrudes least
over the horizon -- so it gets out as fast as it can -- and costs least after. Each obstacle step
(k, t) gets a slack s_kt >= 0 that every facet row of that step may use,

    a_f . p_{k,t} + s_kt >= a_f . o_{j,t} + R_{j,t}   for each intruder j on its facet f,

costing ``penalty s + quadratic s^2`` (nearly an exact penalty: no slack where the rows can be met;
where they cannot, s is the step's deepest intrusion). With the facets fixed this is one convex QP
over the condensed inputs and the slacks (:class:`SoftLayout`), always feasible, solved exactly by
the search's dual active-set solver on its own Gram matrix (computed once per controller
structure); facets come from the search's starts and its settling loop.
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np
import scipy.linalg as sla

from fc.cmpc import dualqp
from fc.cmpc.condensed import FACET_ROW, N_FACETS, CondensedLayout
from fc.cmpc.search import NODE_MAX_ITER, settle

PENALTY = (1e3, 1e2)  # cost per metre and per metre^2 of intrusion into a region
MAX_QPS = 12          # soft QPs a recovery solves at most (each a fraction of a millisecond)
ROUNDS = 2            # settling rounds of each start


class SoftLayout:
    """The condensed QP of one controller structure with its obstacle steps softened.

    Variables z = (v, s): the condensed inputs v (:class:`fc.cmpc.condensed.CondensedLayout`) and one
    slack per obstacle horizon and step. Rows, in order: the box of v, ``s >= 0``, the state rows
    (as the hard layout's), then 8 rows per obstacle step, row f = ``a_f . p + s`` (a lower bound for
    every facet f: the hard layout shares opposite facets' rows, here the slack must enter each
    facet's row with the sign that relaxes it). Rows are scaled to a unit Gram diagonal.
    """

    def __init__(self, base: CondensedLayout, penalty: float, quadratic: float):
        k_obs, N, n = len(base.obstacle_horizons), base.N, base.n
        self.base, self.N, self.k_obs = base, N, k_obs
        self.n, self.ns = n, k_obs * N
        nv = n + self.ns
        self.row_states = n + self.ns
        n_states = base.row_obs - base.row_states
        self.row_obs = self.row_states + n_states
        self.m = self.row_obs + self.ns * N_FACETS
        a = np.zeros((self.m, nv))
        a[:n, :n] = np.eye(n)
        a[n:self.row_states, n:] = np.eye(self.ns)
        a[self.row_states:self.row_obs, :n] = base.A[base.row_states:base.row_obs]
        hard = base.A[base.row_obs:].reshape(self.ns, 4, n)           # (step, shared row, n)
        signs = np.where(np.arange(N_FACETS) < 4, 1.0, -1.0)         # facet f is +-(its shared row)
        a[self.row_obs:, :n] = (signs[None, :, None] * hard[:, FACET_ROW, :]).reshape(-1, n)
        a[self.row_obs:, n:] = np.repeat(np.eye(self.ns), N_FACETS, axis=0)
        self.A = a
        self.quadratic, self.penalty = quadratic, penalty
        # H~ = blockdiag(H, 2 quadratic I): its inverse applied to the rows, then the Gram matrix
        hi_a = np.empty_like(a)
        hi_a[:, :n] = sla.cho_solve(base._chol, a[:, :n].T).T
        hi_a[:, n:] = a[:, n:] / (2.0 * quadratic)
        gram = hi_a @ a.T
        self.scale = 1.0 / np.sqrt(np.diag(gram))
        self.G = np.ascontiguousarray(gram * self.scale[:, None] * self.scale[None, :])
        self.hi_at = np.ascontiguousarray(hi_a * self.scale[:, None])
        spos = np.hstack([base.spos, np.zeros((base.spos.shape[0], self.ns))])
        self.pos_of_row = np.ascontiguousarray(self.hi_at @ spos.T)
        self.s_star = -penalty / (2.0 * quadratic)  # the slacks' unconstrained optimum (their bound holds them at 0)

    def tick(self, tick) -> SoftTick:
        """This tick's data: the unconstrained optimum, its row values, the bounds without facets."""
        base, n = self.base, self.n
        x_star = np.concatenate([tick.x_star, np.full(self.ns, self.s_star)])
        lo, hi = np.full(self.m, -np.inf), np.full(self.m, np.inf)
        lo[:n], hi[:n] = tick.lo[:n] / base.scale[:n], tick.hi[:n] / base.scale[:n]
        lo[n:self.row_states] = 0.0
        states = slice(base.row_states, base.row_obs)
        lo[self.row_states:self.row_obs] = tick.lo[states] / base.scale[states]
        hi[self.row_states:self.row_obs] = tick.hi[states] / base.scale[states]
        j_star = tick.j_star + self.ns * (self.quadratic * self.s_star ** 2 + self.penalty * self.s_star)
        return SoftTick(x_star, (self.A @ x_star) * self.scale, lo * self.scale, hi * self.scale,
                        tick.rhs_v, j_star + tick.const, tick.p_star)

    def bounds(self, st: SoftTick, facets: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """Scaled (lo, hi) of the soft QP with ``facets`` (complete) switched on, written in place:
        facet f of an intruder at step (k, t) bounds row (k, t, f) below by its right-hand side."""
        lo[:], hi[:] = st.lo, st.hi
        k, j, t = np.nonzero(facets >= 0)
        f = facets[k, j, t]
        rows = self.row_obs + ((k * self.N + t) * N_FACETS + f)
        np.maximum.at(lo, rows, st.rhs_v[k, j, t, f] * self.scale[rows])


class SoftTick:
    """One tick's soft QP: x~* (v*, s*), its scaled row values, bounds without facets, the facets'
    right-hand sides (``rhs_v``, as the hard tick's), the value offset and the positions at v*."""

    __slots__ = ("x_star", "d", "lo", "hi", "rhs_v", "offset", "p_star")

    def __init__(self, x_star, d, lo, hi, rhs_v, offset, p_star):
        self.x_star, self.d, self.lo, self.hi = x_star, d, lo, hi
        self.rhs_v, self.offset, self.p_star = rhs_v, offset, p_star


@functools.lru_cache(maxsize=32)
def soft_layout(base: CondensedLayout) -> SoftLayout:
    """The soft layout of ``base``, built once per process (shared and never written, as ``base``)."""
    return SoftLayout(base, *PENALTY)


class Recovery:
    """The recovery of one :class:`fc.cmpc.solver.CmpcSolver`: its soft layout (shared, read only)
    and its own solver workspace."""

    def __init__(self, solver):
        self.solver = solver
        self.tried = 0  # QPs the last solve took
        self._ws = self._lo = self._hi = None

    def warm_up(self) -> None:
        """Build the soft layout and the workspace now, not in the first tick that needs them."""
        self._workspace()

    def _workspace(self) -> SoftLayout:
        soft = soft_layout(self.solver.layout)
        if self._ws is None:
            self._ws = dualqp.Workspace(soft.m, soft.n + soft.ns)
            self._lo, self._hi = np.empty(soft.m), np.empty(soft.m)
        return soft

    def _solve(self, soft: SoftLayout, st: SoftTick, facets: np.ndarray, warm=None):
        """(cost, positions (K_obs, N, 3), z, working set) of the soft QP with ``facets``, or None if the
        solver gives up; a warm start that runs out of iterations is tried once more from scratch."""
        lo, hi, ws = self._lo, self._hi, self._ws
        soft.bounds(st, facets, lo, hi)
        for start in (warm, None) if warm is not None else (None,):
            if start is None:
                ws.clear()
            else:
                ws.load(*start)
            status, value, _ = ws.solve(soft.G, st.d, lo, hi, math.inf, NODE_MAX_ITER, soft.m)
            if status != dualqp.ITERATION_LIMIT:
                break
        if status != dualqp.OPTIMAL:
            return None
        k = ws.n_active
        z = np.empty(soft.n + soft.ns)
        dualqp.primal(st.x_star, soft.hi_at, ws.W, ws.lam, k, z)
        pos = st.p_star - soft.pos_of_row[ws.W[:k]].T @ ws.lam[:k]
        return value + st.offset, pos.reshape(soft.k_obs, soft.N, 3), z, ws.working_set()

    def solve(self, tick, starts: list[np.ndarray], deadline: float | None = None, until: float | None = None):
        """(inputs v, facets, deepest intrusion m) of the best candidate, or None. After ``deadline``
        (``time.perf_counter()``) no new QP starts once one has been solved, and none after ``until``."""
        soft = self._workspace()
        st = soft.tick(tick)

        def exhausted(tried: int) -> bool:
            now = time.perf_counter()
            return tried >= MAX_QPS or (tried > 0 and deadline is not None and now > deadline) or (
                until is not None and now >= until)

        found, self.tried = settle([(f, ROUNDS) for f in starts], lambda f, warm: self._solve(soft, st, f, warm),
                                   tick.settled_facets, exhausted)
        if found is None:
            return None
        _, facets, z = found
        return z[:soft.n].copy(), facets, float(max(z[soft.n:].max(), 0.0)) if soft.ns else 0.0


__all__ = ["Recovery", "SoftLayout", "PENALTY"]
