"""The branch-and-bound tree over facet choices, compiled: its storage and its loop.

A node fixes some (obstacle horizon k, intruder j, step t) to a facet and leaves the others free;
it is stored as its parent and the one facet it adds, and starts its QP from the working set its
parent ended with. Nodes wait in a heap, lowest bound first (then deepest, then oldest). When a
node's solution keeps out of every region at its free steps it is a plan; else it branches at the
most decisive violated step (:func:`_branch`) into 8 children, each with the bound its facet's
dual step proves. The loop runs until the heap is empty or a node count is reached (the caller
reads the clock between such slices), and pauses when the storage is full (the caller grows it).
Pure: arrays in, arrays out.
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit

from fc.cmpc import dualqp
from fc.cmpc.condensed import obstacle_bounds

DONE, PAUSED, FULL = 0, 1, 2
# counts[...]: nodes solved, pushes so far (the heap's tie-break), heap size, nodes stored,
# working sets stored, pool entries used, 1 once there is a plan, dual active-set iterations, the
# node a dive takes next (-1: none), the stored working set the workspace's factorization is of
# (-1: none) -- kept here so that a loop paused (a clock check, a storage grown) goes on the same
NODES, SEQ, HEAP, STORED, SETS, POOL, HAS_PLAN, ITERS, DIVE, HELD = range(10)
# values[...]: the plan's cost, the lowest bound of a node that could not be solved reliably, the
# lowest bound of a node given up within the gap (its bound above the pruning level, below the cost)
COST, UNRESOLVED, DISCARDED = range(3)
ABS_GAP = 1e-9  # costs this close are equal (a zero-cost plan is optimal at any relative gap)
SHORTLIST = 4  # violated steps whose children get the tighter bound when choosing a branch
ROUND_EVERY = 4  # every this many branchings, the node's path rounded to facets is solved: a plan


class Tree:
    """The tree's arrays for one layout; :meth:`grow` doubles whatever is full."""

    def __init__(self, n_vars: int, facet_shape: tuple[int, int, int], nodes: int = 4096):
        self.n_vars, self.facet_shape = n_vars, facet_shape
        self.heap_bound, self.heap_depth = np.empty(nodes), np.empty(nodes, np.int64)
        self.heap_seq, self.heap_node = np.empty(nodes, np.int64), np.empty(nodes, np.int64)
        self.parent, self.depth = np.empty(nodes, np.int64), np.empty(nodes, np.int64)
        self.change = np.empty((nodes, 4), np.int64)  # k, j, t, facet
        self.node_set = np.empty(nodes, np.int64)     # the parent's working set (-1: none)
        self.node_bound = np.empty(nodes)
        self.node_done = np.zeros(nodes, np.bool_)    # solved already (a dive takes a node before the heap)
        self.set_start, self.set_len = np.empty(nodes, np.int64), np.empty(nodes, np.int64)
        pool = nodes * 16
        self.pool_W, self.pool_sign, self.pool_lam = np.empty(pool, np.int64), np.empty(pool, np.int64), np.empty(pool)
        self.facets = np.full(facet_shape, -1, np.int64)  # scratch: the node being solved
        self.best_facets = np.full(facet_shape, -1, np.int64)
        self.best_v = np.empty(n_vars)
        self.counts = np.zeros(10, np.int64)
        self.values = np.zeros(3)

    def start(self, cost: float, v, facets) -> None:
        """An empty tree with the root (nothing fixed) in its heap; the incumbent, if any."""
        c = self.counts
        c[:] = 0
        self.values[COST], self.values[UNRESOLVED], self.values[DISCARDED] = cost, np.inf, np.inf
        if v is not None:
            self.best_v[:], self.best_facets[...] = v, facets
            c[HAS_PLAN] = 1
        self.parent[0], self.depth[0], self.node_set[0], self.node_bound[0] = -1, 0, -1, -np.inf
        self.node_done[0] = False
        self.change[0] = -1
        self.heap_bound[0], self.heap_depth[0], self.heap_seq[0], self.heap_node[0] = -np.inf, 0, 0, 0
        c[HEAP], c[STORED], c[SEQ] = 1, 1, 1
        c[DIVE], c[HELD] = -1, -1

    def open_bound(self) -> float:
        """The lowest bound of a node still open (inf when none): in the heap and not solved by a dive."""
        h = self.counts[HEAP]
        open_ = ~self.node_done[self.heap_node[:h]]
        return float(self.heap_bound[:h][open_].min()) if open_.any() else np.inf

    def grow(self) -> None:
        for name in ("heap_bound", "heap_depth", "heap_seq", "heap_node", "parent", "depth", "change", "node_set",
                     "node_bound", "node_done", "set_start", "set_len", "pool_W", "pool_sign", "pool_lam"):
            old = getattr(self, name)
            new = np.empty((2 * old.shape[0],) + old.shape[1:], old.dtype)
            new[:old.shape[0]] = old
            setattr(self, name, new)


# What the compiled loop takes, in records (one edit adds a field): the tree's storage, the layout's
# rows, the tick's data, and the search's scratch bounds and limits; the QP workspace is
# dualqp.WorkArrays.
Storage = namedtuple("Storage", "hb hd hs hn parent depth change node_set node_bound node_done set_start set_len "
                                "pool_W pool_sign pool_lam facets best_facets best_v counts values")
LayoutRows = namedtuple("LayoutRows", "G scale row_obs pos_of_row hi_at")
TickData = namedtuple("TickData", "d lo0 hi0 rhs_v rhs predictions radii implied p_star x_star offset dense_end")
Limits = namedtuple("Limits", "lo hi gap tol stop_at max_iter round_every")


def run(tree: Tree, node_solver, tick, gap: float, tol: float, stop_at: int, max_iter: int) -> int:
    """Branch and bound until the heap is empty or ``stop_at`` nodes are solved (DONE or PAUSED;
    a node that may take two QPs waits for a slice with room for both), growing the storage
    whenever it fills."""
    lay = node_solver.layout
    rows = LayoutRows(lay.G, lay.scale, lay.row_obs, lay.pos_of_row, lay.hi_at)
    data = TickData(tick.d, tick.lo, tick.hi, tick.rhs_v, tick.rhs, tick.predictions, tick.radii, tick.implied,
                    tick.p_star, tick.x_star, tick.j_star + tick.const, tick.dense_end)
    limits = Limits(node_solver.lo, node_solver.hi, gap, tol, stop_at, max_iter, ROUND_EVERY)
    while True:
        t = tree  # the storage as it is now: grow() replaces its arrays
        storage = Storage(t.heap_bound, t.heap_depth, t.heap_seq, t.heap_node, t.parent, t.depth, t.change,
                          t.node_set, t.node_bound, t.node_done, t.set_start, t.set_len, t.pool_W, t.pool_sign,
                          t.pool_lam, t.facets, t.best_facets, t.best_v, t.counts, t.values)
        code = _run(storage, rows, data, node_solver.ws.arrays, limits)
        if code != FULL:
            return code
        tree.grow()


@njit(cache=True)
def _prune_level(cost, gap, abs_gap):
    if cost == np.inf:
        return np.inf
    return cost - max(gap * abs(cost), abs_gap)


@njit(cache=True)
def _less(hb, hd, hs, a, b):
    if hb[a] != hb[b]:
        return hb[a] < hb[b]
    if hd[a] != hd[b]:
        return hd[a] < hd[b]
    return hs[a] < hs[b]


@njit(cache=True)
def _swap(hb, hd, hs, hn, a, b):
    hb[a], hb[b] = hb[b], hb[a]
    hd[a], hd[b] = hd[b], hd[a]
    hs[a], hs[b] = hs[b], hs[a]
    hn[a], hn[b] = hn[b], hn[a]


@njit(cache=True)
def _heap_push(hb, hd, hs, hn, size, bound, depth, seq, node):
    i = size
    hb[i], hd[i], hs[i], hn[i] = bound, depth, seq, node
    while i > 0:
        p = (i - 1) // 2
        if not _less(hb, hd, hs, i, p):
            break
        _swap(hb, hd, hs, hn, i, p)
        i = p
    return size + 1


@njit(cache=True)
def _heap_pop(hb, hd, hs, hn, size):
    """Moves the top to index ``size - 1`` (read it there) and restores the heap on the rest."""
    last = size - 1
    _swap(hb, hd, hs, hn, 0, last)
    i = 0
    while True:
        a, b, best = 2 * i + 1, 2 * i + 2, i
        if a < last and _less(hb, hd, hs, a, best):
            best = a
        if b < last and _less(hb, hd, hs, b, best):
            best = b
        if best == i:
            break
        _swap(hb, hd, hs, hn, i, best)
        i = best
    return last


@njit(cache=True)
def _mark(facets, parent, change, node, value):
    """Set (value = the facets) or clear (value = -1) the facets a node and its ancestors fix."""
    x = node
    while x > 0:
        facets[change[x, 0], change[x, 1], change[x, 2]] = change[x, 3] if value >= 0 else -1
        x = parent[x]


@njit(cache=True)
def _run(storage, layout_rows, data, ws, limits):
    hb, hd, hs, hn, parent, depth, change, node_set, node_bound, node_done, set_start, set_len, pool_W, \
        pool_sign, pool_lam, facets, best_facets, best_v, counts, values = storage
    G, scale, row_obs, pos_of_row, hi_at = layout_rows
    d, lo0, hi0, rhs_v, rhs, predictions, radii, implied, p_star, x_star, offset, dense_end = data
    W, sign, lam, L, D, active = ws.W, ws.sign, ws.lam, ws.L, ws.D, ws.active
    lo, hi, gap, tol, stop_at, max_iter, round_every = limits
    rounded = np.empty_like(facets)
    cap_W = D.shape[0]
    child_bounds = np.empty(8)
    pos = np.empty(p_star.shape[0])
    z = np.empty(2 * cap_W)
    dive = counts[DIVE]  # until there is a plan, the best child of the last branching goes next
    held = counts[HELD]  # the stored working set whose factorization the workspace still holds
    while counts[HEAP] > 0 or dive >= 0:
        counts[DIVE], counts[HELD] = dive, held
        if counts[NODES] >= stop_at:
            return PAUSED
        if round_every > 0 and counts[SETS] % round_every == 0 and counts[NODES] + 2 > stop_at:
            return PAUSED  # this node may branch and round (2 QPs): whole in the next slice, whatever the pauses
        if counts[STORED] + 8 > parent.shape[0] or counts[HEAP] + 8 > hb.shape[0] \
                or counts[SETS] + 1 > set_start.shape[0] or counts[POOL] + cap_W > pool_W.shape[0]:
            return FULL
        if dive >= 0:
            node, dive = dive, -1
        else:
            top = _heap_pop(hb, hd, hs, hn, counts[HEAP])
            counts[HEAP] -= 1
            node = hn[top]
            if node_done[node]:
                continue
        bound = node_bound[node]
        node_done[node] = True
        level = _prune_level(values[COST], gap, ABS_GAP)
        if bound >= level:
            values[DISCARDED] = min(values[DISCARDED], bound)
            continue
        _mark(facets, parent, change, node, 1)
        obstacle_bounds(lo0, hi0, scale, facets, rhs_v, row_obs, lo, hi)
        e = node_set[node]
        n_act = 0
        if e >= 0:
            n_act = set_len[e]
            s0 = set_start[e]
            for r in range(n_act):
                W[r], sign[r], lam[r] = pool_W[s0 + r], pool_sign[s0 + r], pool_lam[s0 + r]
        rel = level - offset
        status, k_act, value, iters = dualqp.solve(G, d, lo, hi, ws, n_act, rel, max_iter, e >= 0 and e == held,
                                                   dense_end)
        held = -1
        counts[ITERS] += iters
        if status == dualqp.ITERATION_LIMIT and n_act > 0:  # once more from scratch
            status, k_act, value, iters = dualqp.solve(G, d, lo, hi, ws, 0, rel, max_iter, False, dense_end)
            counts[ITERS] += iters
        counts[NODES] += 1
        cost = value + offset
        if status == dualqp.ITERATION_LIMIT:
            values[UNRESOLVED] = min(values[UNRESOLVED], bound)
        elif status != dualqp.INFEASIBLE and not (status == dualqp.OPTIMAL and cost < level):
            values[DISCARDED] = min(values[DISCARDED], cost)  # the dual value reached bounds the node
        elif status == dualqp.OPTIMAL:
            for i in range(pos.shape[0]):
                pos[i] = p_star[i]
            for r in range(k_act):
                row = pos_of_row[W[r]]
                for i in range(pos.shape[0]):
                    pos[i] -= row[i] * lam[r]
            k, j, t = _branch(pos, predictions, radii, rhs, facets, implied, scale, row_obs, tol, cost, child_bounds,
                              G, W, sign, lam, k_act, L, D, active, z, SHORTLIST)
            if k < 0:  # every free step keeps out: a plan
                values[COST] = cost
                counts[HAS_PLAN] = 1
                dualqp.primal(x_star, hi_at, W, lam, k_act, best_v)
                _completed(facets, pos, predictions, best_facets)
            else:
                e = counts[SETS]
                s0 = counts[POOL]
                set_start[e], set_len[e] = s0, k_act
                for r in range(k_act):
                    pool_W[s0 + r], pool_sign[s0 + r], pool_lam[s0 + r] = W[r], sign[r], lam[r]
                counts[SETS] += 1
                counts[POOL] += k_act
                held = e
                if round_every > 0 and e % round_every == 0:
                    _completed(facets, pos, predictions, rounded)  # a plan nearby: the path's facets
                    obstacle_bounds(lo0, hi0, scale, rounded, rhs_v, row_obs, lo, hi)
                    status2, k2, value2, iters = dualqp.solve(G, d, lo, hi, ws, k_act, values[COST] - offset,
                                                              max_iter, False, dense_end)
                    counts[NODES] += 1
                    counts[ITERS] += iters
                    held = -1
                    if status2 == dualqp.OPTIMAL and value2 + offset < values[COST]:
                        values[COST] = value2 + offset
                        counts[HAS_PLAN] = 1
                        dualqp.primal(x_star, hi_at, W, lam, k2, best_v)
                        best_facets[...] = rounded
                level = _prune_level(values[COST], gap, ABS_GAP)
                for f in np.argsort(child_bounds):
                    if child_bounds[f] >= level:
                        values[DISCARDED] = min(values[DISCARDED], child_bounds[f])
                        continue
                    c = counts[STORED]
                    parent[c], depth[c], node_set[c] = node, depth[node] + 1, e
                    node_bound[c], node_done[c] = child_bounds[f], False
                    change[c, 0], change[c, 1], change[c, 2], change[c, 3] = k, j, t, f
                    if dive < 0 and counts[HAS_PLAN] == 0:
                        dive = c
                    counts[STORED] += 1
                    counts[HEAP] = _heap_push(hb, hd, hs, hn, counts[HEAP], child_bounds[f], -depth[c],
                                              counts[SEQ], c)
                    counts[SEQ] += 1
        _mark(facets, parent, change, node, -1)
    counts[DIVE], counts[HELD] = -1, held
    return DONE


@njit(cache=True)
def _completed(facets, pos, predictions, out):
    """out = ``facets`` with every free step on the facet the path ``pos`` lies deepest in."""
    k_obs, n, N = facets.shape
    for k in range(k_obs):
        for t in range(N):
            b = (k * N + t) * 3
            for j in range(n):
                f = facets[k, j, t]
                if f < 0:
                    o = predictions[k, j, t + 1]
                    f = (4 if pos[b] < o[0] else 0) + (2 if pos[b + 1] < o[1] else 0) + (1 if pos[b + 2] < o[2] else 0)
                out[k, j, t] = f


@njit(cache=True)
def _facet_sign(f, axis):
    """Component ``axis`` of FACETS[f] (product order: north bit 4, east bit 2, down bit 1)."""
    return 1.0 if (f >> (2 - axis)) & 1 == 0 else -1.0


@njit(cache=True)
def _row_step(G, W, sign, lam, k_act, L, D, row, z, out):
    """The dual step on a row outside the working set, the set's multipliers following it
    (G_WW w = g): ``out`` = (curvature S = 1 - g'w, the step at which a multiplier of the set
    reaches zero moving the row's multiplier down, ... moving it up)."""
    for r in range(k_act):  # z = L^-1 g
        acc = G[W[r], row]
        for c in range(r):
            acc -= L[r, c] * z[c]
        z[r] = acc
    sq = 1.0
    for r in range(k_act):
        sq -= z[r] * z[r] / D[r]
    out[0] = max(sq, 1e-12)
    for r in range(k_act):  # w = L'^-1 D^-1 z, kept after z (backward by rows of L: contiguous)
        z[r + k_act] = z[r] / D[r]
    for c in range(k_act - 1, -1, -1):
        wc = z[c + k_act]
        for r in range(c):
            z[r + k_act] -= L[c, r] * wc
    for side in range(2):  # 0: a lower bound (lam_p moves down), 1: an upper bound (up)
        sigma = -1.0 if side == 0 else 1.0
        tb = np.inf
        for r in range(k_act):
            wr = sigma * z[r + k_act]
            if sign[r] * wr > 0.0:
                tb = min(tb, lam[r] / wr)
        out[1 + side] = tb


@njit(cache=True)
def _branch(pos, predictions, radii, rhs, facets, implied, scale, row_obs, tol, value, child_bounds,
            G, W, sign, lam, k_act, L, D, active, z, shortlist):
    """Where to branch: among the free steps inside a region (by more than ``tol``; a region inside
    another's is left to that one), the one whose cheapest child is dearest (the most decisive).
    Fills ``child_bounds`` (8) for it; returns (k, j, t), or (-1, -1, -1) when every free step
    keeps out.

    A child's bound is the node's value raised by the dual step on its facet's row: first with the
    row's multiplier alone (``viol^2 / 2``, cheap), which ranks every violated step; then, for the
    ``shortlist`` best of them, with the working set's multipliers following (tighter: the row's
    curvature on the working set, until one of those multipliers reaches zero). Both are valid
    bounds; the larger is kept."""
    k_obs, n, N = facets.shape
    n_cand = 0
    cap = k_obs * n * N
    cand_score = np.empty(cap)
    cand_idx = np.empty((cap, 3), np.int64)
    for k in range(k_obs):
        for t in range(N):
            base = (k * N + t) * 3
            for j in range(n):
                if facets[k, j, t] >= 0 or implied[k, j, t]:
                    continue
                o = predictions[k, j, t + 1]
                l1 = abs(pos[base] - o[0]) + abs(pos[base + 1] - o[1]) + abs(pos[base + 2] - o[2])
                if radii[j, t + 1] - l1 <= tol:
                    continue
                lowest = np.inf
                for f in range(8):
                    deficit = rhs[k, j, t, f]
                    for axis in range(3):
                        deficit -= _facet_sign(f, axis) * pos[base + axis]
                    viol = max(deficit, 0.0) * scale[row_obs + (k * N + t) * 4 + min(f, 7 - f)]
                    lowest = min(lowest, 0.5 * viol * viol)
                cand_score[n_cand] = lowest
                cand_idx[n_cand, 0], cand_idx[n_cand, 1], cand_idx[n_cand, 2] = k, j, t
                n_cand += 1
    if n_cand == 0:
        return -1, -1, -1
    order = np.argsort(-cand_score[:n_cand])
    steps = np.empty((k_obs * N, 4, 3))  # the dual step of each row, computed once: intruders share rows
    done = np.zeros(k_obs * N, np.bool_)
    bounds = np.empty(8)
    best_min, best = -np.inf, 0
    for q in range(min(shortlist, n_cand)):
        c = order[q]
        k, j, t = cand_idx[c, 0], cand_idx[c, 1], cand_idx[c, 2]
        kt = k * N + t
        step = steps[kt]
        if not done[kt]:
            done[kt] = True
            for r4 in range(4):
                row = row_obs + kt * 4 + r4
                if active[row]:
                    step[r4, 0], step[r4, 1], step[r4, 2] = 1.0, np.inf, np.inf
                else:
                    _row_step(G, W, sign, lam, k_act, L, D, row, z, step[r4])
        base = (k * N + t) * 3
        lowest = np.inf
        for f in range(8):
            deficit = rhs[k, j, t, f]
            for axis in range(3):
                deficit -= _facet_sign(f, axis) * pos[base + axis]
            r4 = min(f, 7 - f)
            inc = 0.0
            if deficit > 0.0:
                viol = deficit * scale[row_obs + (k * N + t) * 4 + r4]
                sq = step[r4, 0]
                ts = min(viol / sq, step[r4, 1] if f < 4 else step[r4, 2])
                inc = max(viol * ts - 0.5 * sq * ts * ts, 0.5 * viol * viol)
            bounds[f] = value + inc
            lowest = min(lowest, bounds[f])
        if lowest > best_min:
            best_min, best = lowest, c
            for f in range(8):
                child_bounds[f] = bounds[f]
    return cand_idx[best, 0], cand_idx[best, 1], cand_idx[best, 2]
