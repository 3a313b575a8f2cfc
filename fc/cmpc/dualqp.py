"""A dual active-set QP solver whose iterations touch only a precomputed Gram matrix.

The problem of every branch-and-bound node of one controller structure is

    minimize  1/2 x'Hx + f'x   subject to   lo_i <= a_i'x <= hi_i,   i = 0..m-1

with the same H (positive definite) and the same rows a_i; only f (per tick) and the bounds (per
node) change. With x* = -H^-1 f, d = A x* and the Gram matrix G = A H^-1 A' (computed once), a
working set W of rows held at a bound (sign s_k = +1 at the upper, -1 at the lower bound) gives

    x = x* - H^-1 A_W' lam,     G_WW lam = d_W - b_W,     value = J* + 1/2 lam' G_WW lam,

dual feasible when s_k lam_k >= 0. The method is the classic dual active set (Goldfarb-Idnani, as
DAQP runs it): add the most violated row, step the multipliers toward the working set's solution,
drop a row whose multiplier would change sign, until no row is violated. An LDL' factorization of
G_WW is updated by one row at a time, so an iteration costs O(|W|^2) plus the primal check,
O(m |W|): nothing of the size of x. The dual value only grows, so a node whose value passes the
incumbent's is given up early (``PRUNED``). A node starts from its parent's working set: the child
adds one bound, and the parent's multipliers are dual feasible for it, so it takes a few iterations.

Rows are scaled so that G_ii = 1 (the caller scales d and the bounds the same way). Pure, compiled
with numba; every array is passed in (no allocation in the loop).
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit

OPTIMAL, INFEASIBLE, PRUNED, ITERATION_LIMIT = 0, 1, 2, 3
PRIMAL_TOL = 1e-9    # a row is met within this (scaled units: G_ii = 1)
DUAL_TOL = 1e-12     # a multiplier of the wrong sign by less than this is zero
SINGULAR_TOL = 1e-10  # a pivot of G_WW below this: the new row depends on the working set
DIVERGED = 1e12      # a dual value beyond this: the rows contradict each other (the dual is unbounded
                     # in exact arithmetic; rounding can hide the dependent row that proves it)


WorkArrays = namedtuple("WorkArrays", "W sign lam L D lam_star tmp active rows live")
WorkArrays.__doc__ = """A workspace's arrays as the compiled code takes them: the working set (rows, bound
signs, multipliers), its LDL' factorization, scratch, and per row whether it is active, its value
a_i'x and the rows with a finite bound."""


class Workspace:
    """Scratch arrays for :func:`solve` on a problem with ``m`` rows and ``n`` variables; the
    working set (``W``, ``sign``, ``lam``, ``n_active``) is the input (warm start) and the output."""

    def __init__(self, m: int, n: int):
        cap = min(m, n) + 1  # rows with a nonsingular G_WW are independent: at most n, plus one being added
        self.cap = cap
        self.arrays = WorkArrays(W=np.zeros(cap, np.int64), sign=np.zeros(cap, np.int64), lam=np.zeros(cap),
                                 L=np.zeros((cap, cap)), D=np.zeros(cap), lam_star=np.zeros(cap),
                                 tmp=np.zeros(cap), active=np.zeros(m, np.bool_), rows=np.zeros(m),
                                 live=np.zeros(m, np.int64))
        a = self.arrays
        self.W, self.sign, self.lam, self.L, self.D = a.W, a.sign, a.lam, a.L, a.D
        self.active = a.active
        self.n_active = 0

    def clear(self) -> None:
        self.n_active = 0

    def load(self, W: np.ndarray, sign: np.ndarray, lam: np.ndarray) -> None:
        k = len(W)
        self.W[:k], self.sign[:k], self.lam[:k] = W, sign, lam
        self.n_active = k

    def working_set(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = self.n_active
        return self.W[:k].copy(), self.sign[:k].copy(), self.lam[:k].copy()

    def solve(self, G, d, lo, hi, bound: float = np.inf, max_iter: int = 1000,
              dense_end: int | None = None) -> tuple[int, float, int]:
        """(status, value - J*, iterations); see :func:`solve` (``dense_end`` None: every row)."""
        status, n_active, value, iters = solve(G, d, lo, hi, self.arrays, self.n_active, float(bound), int(max_iter),
                                               False, int(d.shape[0] if dense_end is None else dense_end))
        self.n_active = n_active
        return status, value, iters


@njit(cache=True)
def _ldl_append(G, W, k, L, D, tmp) -> float:
    """Extend the factorization of G_WW (k rows) by row W[k]; returns the new pivot."""
    i = W[k]
    for r in range(k):  # forward: L y = g, kept in tmp
        s = G[W[r], i]
        for c in range(r):
            s -= L[r, c] * tmp[c]
        tmp[r] = s
    piv = G[i, i]
    for r in range(k):
        lr = tmp[r] / D[r]
        L[k, r] = lr
        piv -= lr * tmp[r]
    L[k, k] = 1.0
    D[k] = piv
    return piv


@njit(cache=True)
def _ldl_remove(k, r, W, sign, lam, L, D, tmp) -> None:
    """Remove entry r of the working set (k entries) from the factorization and the arrays."""
    # the trailing block absorbs the removed row: L33 D3 L33' + d2 l32 l32' (a rank-one update)
    a = D[r]
    n_tail = k - r - 1
    for q in range(n_tail):
        tmp[q] = L[r + 1 + q, r]
    for j in range(n_tail):
        jj = r + 1 + j
        p = tmp[j]
        if p == 0.0:
            continue
        dj = D[jj] + a * p * p
        b = p * a / dj
        a = D[jj] * a / dj
        D[jj] = dj
        for q in range(j + 1, n_tail):
            qq = r + 1 + q
            tmp[q] -= p * L[qq, jj]
            L[qq, jj] += b * tmp[q]
    # close the gap: rows and columns after r move up and left by one
    for row in range(r, k - 1):
        W[row] = W[row + 1]
        sign[row] = sign[row + 1]
        lam[row] = lam[row + 1]
        D[row] = D[row + 1]
        for col in range(r):
            L[row, col] = L[row + 1, col]
        for col in range(r, row + 1):
            L[row, col] = L[row + 1, col + 1]


@njit(cache=True)
def _solve_kkt(G, d, lo, hi, W, sign, k, L, D, out, tmp) -> None:
    """out = lam* with G_WW lam* = d_W - b_W (forward, diagonal, backward)."""
    for r in range(k):
        i = W[r]
        s = d[i] - (hi[i] if sign[r] > 0 else lo[i])
        for c in range(r):
            s -= L[r, c] * tmp[c]
        tmp[r] = s
    for r in range(k):
        tmp[r] /= D[r]
    for c in range(k - 1, -1, -1):  # backward by rows of L (contiguous): out_c, then out of the rest
        oc = tmp[c]
        out[c] = oc
        for r in range(c):
            tmp[r] -= L[c, r] * oc


@njit(cache=True)
def solve(G, d, lo, hi, ws, n_active, bound, max_iter, factored, dense_end):
    """Solve from the working set ``ws.W[:n_active]`` (signs, multipliers: a dual feasible start;
    ``ws``: :class:`WorkArrays`).

    Entries whose bound is infinite, whose multiplier has the wrong sign or that depend on the
    ones before them are dropped first. ``factored``: ``L`` and ``D`` already hold the
    factorization of exactly this working set (the last solve's, its bounds since tightened).
    ``bound``: give up (PRUNED) once the value J - J* passes it. The rows before ``dense_end`` are
    evaluated as one contiguous block (it vectorizes), the bounded ones after it one by one.
    Returns (status, n_active, J - J*, iterations); the working set is updated in place.
    """
    W, sign, lam, L, D, lam_star, tmp, active, rows, live = ws
    m = d.shape[0]
    cap = D.shape[0]
    n_live = 0
    n_sparse = 0  # live rows at or after dense_end: live[first_sparse:]
    for i in range(m):
        active[i] = False
        if lo[i] > hi[i] + PRIMAL_TOL:
            return INFEASIBLE, 0, 0.0, 0
        if lo[i] > -np.inf or hi[i] < np.inf:  # only these can be violated
            live[n_live] = i
            n_live += 1
            if i >= dense_end:
                n_sparse += 1
    first_sparse = n_live - n_sparse
    k = 0
    if factored:  # W, L and D hold the factorization of this working set already (the parent's)
        for r in range(n_active):
            i = W[r]
            if not np.isfinite(hi[i] if sign[r] > 0 else lo[i]):
                factored = False
                break
    if factored:
        for r in range(n_active):
            active[W[r]] = True
        k = n_active
    for r in range(0 if factored else n_active):  # else rebuild the factorization of the warm start
        i = W[r]
        b = hi[i] if sign[r] > 0 else lo[i]
        if not np.isfinite(b) or sign[r] * lam[r] < 0.0 or active[i]:
            continue
        W[k], sign[k], lam[k] = i, sign[r], lam[r]
        if _ldl_append(G, W, k, L, D, tmp) < SINGULAR_TOL:
            continue
        active[i] = True
        k += 1
    singular = False
    value = 0.0
    for it in range(max_iter):
        if not singular:
            _solve_kkt(G, d, lo, hi, W, sign, k, L, D, lam_star, tmp)
            alpha, rm = np.inf, -1
            for r in range(k):  # a multiplier that would change sign blocks the step
                if sign[r] * lam_star[r] < -DUAL_TOL:
                    a = lam[r] / (lam[r] - lam_star[r])
                    if a < alpha:
                        alpha, rm = a, r
            if rm >= 0:
                for r in range(k):
                    lam[r] += alpha * (lam_star[r] - lam[r])
                active[W[rm]] = False
                _ldl_remove(k, rm, W, sign, lam, L, D, tmp)
                k -= 1
                continue
            value = 0.0
            for r in range(k):
                lam[r] = lam_star[r]
                i = W[r]
                value += lam[r] * (d[i] - (hi[i] if sign[r] > 0 else lo[i]))
            value *= 0.5
            if value > bound:
                return PRUNED, k, value, it + 1
            if value > DIVERGED:
                return INFEASIBLE, k, value, it + 1
            for i in range(dense_end):  # the rows' values at the working set's point: d - G_:W lam
                rows[i] = d[i]
            for q in range(first_sparse, n_live):
                rows[live[q]] = d[live[q]]
            for r in range(k):
                gr = G[W[r]]
                lr = lam[r]
                for i in range(dense_end):
                    rows[i] -= gr[i] * lr
                for q in range(first_sparse, n_live):
                    i = live[q]
                    rows[i] -= gr[i] * lr
            worst, add, add_sign = PRIMAL_TOL, -1, 0
            for q in range(n_live):  # the most violated row
                i = live[q]
                if active[i]:
                    continue
                lo_i, hi_i = lo[i], hi[i]
                c = rows[i]
                if c - hi_i > worst:
                    worst, add, add_sign = c - hi_i, i, 1
                elif lo_i - c > worst:
                    worst, add, add_sign = lo_i - c, i, -1
            if add < 0:
                return OPTIMAL, k, value, it + 1
            if k >= cap:
                return ITERATION_LIMIT, k, value, it + 1
            W[k], sign[k], lam[k] = add, add_sign, 0.0
            active[add] = True
            piv = _ldl_append(G, W, k, L, D, tmp)
            k += 1
            if piv < SINGULAR_TOL:
                D[k - 1] = 0.0
                singular = True
        else:
            # The new row depends on the working set: move the multipliers along the null
            # direction of G_WW (the primal point stays) until one reaches zero; none: infeasible.
            s = k - 1
            lam_star[s] = 1.0
            for r in range(s - 1, -1, -1):
                v = -L[s, r]
                for c in range(r + 1, s):
                    v -= L[c, r] * lam_star[c]
                lam_star[r] = v
            if sign[s] < 0:
                for r in range(k):
                    lam_star[r] = -lam_star[r]
            alpha, rm = np.inf, -1
            for r in range(s):
                if sign[r] * lam_star[r] < -DUAL_TOL:
                    a = -lam[r] / lam_star[r]
                    if a < alpha:
                        alpha, rm = a, r
            if rm < 0:
                return INFEASIBLE, k, value, it + 1
            for r in range(k):
                lam[r] += alpha * lam_star[r]
            active[W[rm]] = False
            _ldl_remove(k, rm, W, sign, lam, L, D, tmp)
            k -= 1
            singular = D[k - 1] < SINGULAR_TOL
            if singular:
                D[k - 1] = 0.0
    return ITERATION_LIMIT, k, value, max_iter


@njit(cache=True)
def primal(x_star, HiAt, W, lam, k, out) -> None:
    """x = x* - H^-1 A_W' lam (``HiAt`` = (H^-1 A')' scaled as the rows: m x n)."""
    n = x_star.shape[0]
    for j in range(n):
        out[j] = x_star[j]
    for r in range(k):
        i = W[r]
        lr = lam[r]
        for j in range(n):
            out[j] -= HiAt[i, j] * lr
