"""Independent models of the CMPC as a mixed-integer QP (big-M over the 8 facets): SCIP and CPLEX.

Written from the problem statement, not from our QP layout: states and inputs are solver
variables, the dynamics are equalities, and each (horizon, intruder, step) picks one facet
through 8 binaries. Only the problem data (model matrices, predictions, radii) is shared. Used by
the tests (SCIP) and by ``cmpc bench`` (SCIP and CPLEX Community Edition).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

FACETS = list(itertools.product((1, -1), repeat=3))
POS_BOX_M = 50.0               # positions boxed to +-50 m (never binding here) so big-M is valid
BIG_M = 4 * POS_BOX_M          # no facet row can need more


@dataclass(frozen=True)
class _Data:
    N: int
    A: np.ndarray
    B: np.ndarray
    B1: np.ndarray      # the previous input's share of a step (a thrust delay; zeros without)
    u_prev: np.ndarray  # the input in force before u_0
    c: np.ndarray       # with the disturbance the problem expects
    x0: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    q: np.ndarray
    r: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    weights: list[float]
    obstacles: list[list[tuple[np.ndarray, np.ndarray]]]  # per horizon: (predictions (N+1,3), radii (N+1,))


def _data(solver, problem) -> _Data:
    cfg, m = solver.cfg, solver.model
    tick = solver.tick_qp(problem)
    obstacles = []
    for h in range(len(solver.horizons)):
        if h in solver.obstacle_horizons:
            k = solver.obstacle_horizons.index(h)
            obstacles.append([(tick.predictions[k, j] + tick.origin, tick.radii[j])  # NED, as x0
                              for j in range(len(problem.intruders))])
        else:
            obstacles.append([])
    box = lambda v, s: np.where(np.isfinite(v), v, s * POS_BOX_M)  # noqa: E731
    c = m.c if problem.disturbance is None else m.c + m.Bd @ problem.disturbance
    u_prev = m.u_hover if problem.u_prev is None else np.asarray(problem.u_prev, float)
    x_ref, u_ref = m.reference(problem.goal_ned_m, problem.disturbance)
    return _Data(cfg.horizon_steps, m.A, m.B, m.B1, u_prev, c, problem.x0, box(m.x_min, -1),
                 box(m.state_max(problem.x0), 1), m.u_min, m.u_max, np.array(cfg.state_weights),
                 np.array(cfg.input_weights), x_ref, u_ref,
                 [h.weight for h in solver.horizons], obstacles)


def scip_optimum(solver, problem, time_limit_s: float = 60.0) -> tuple[float, str]:
    """(best cost, SCIP status) of the problem ``solver`` solves; status "optimal"/"gaplimit" = proved;
    the cost NaN when the time limit comes before a first solution."""
    from pyscipopt import Model, quicksum

    d = _data(solver, problem)
    md = Model()
    md.hideOutput()
    md.setParam("limits/time", time_limit_s)
    md.setParam("limits/gap", 1e-6)
    u0 = [md.addVar(lb=d.u_lo[i], ub=d.u_hi[i]) for i in range(3)]
    terms = []
    for h, w in enumerate(d.weights):
        xs = [list(d.x0)]
        us = [u0] + [[md.addVar(lb=d.u_lo[i], ub=d.u_hi[i]) for i in range(3)] for _ in range(d.N - 1)]
        for t in range(d.N):
            nxt = [md.addVar(lb=d.x_lo[i], ub=d.x_hi[i]) for i in range(8)]
            for i in range(8):
                prev = us[t - 1] if t else d.u_prev
                md.addCons(nxt[i] == quicksum(d.A[i, k] * xs[t][k] for k in range(8))
                           + quicksum(d.B[i, k] * us[t][k] + d.B1[i, k] * prev[k] for k in range(3)) + d.c[i])
            xs.append(nxt)
        for pred, radii in d.obstacles[h]:
            for t in range(1, d.N + 1):
                b = [md.addVar(vtype="B") for _ in FACETS]
                md.addCons(quicksum(b) == 1)
                for f, a in enumerate(FACETS):
                    lhs = quicksum(a[i] * (xs[t][i] - pred[t, i]) for i in range(3))
                    md.addCons(lhs >= radii[t] - BIG_M * (1 - b[f]))
        terms.append(w * quicksum(d.q[i] * (xs[t][i] - d.x_ref[i]) ** 2 for t in range(1, d.N + 1) for i in range(8)))
        terms.append(w * quicksum(d.r[i] * (us[t][i] - d.u_ref[i]) ** 2 for t in range(d.N) for i in range(3)))
    epi = md.addVar(lb=0.0)
    md.addCons(epi >= quicksum(terms))
    md.setObjective(epi, "minimize")
    md.optimize()
    if md.getNSols() == 0:  # its time limit before a first solution
        return float("nan"), md.getStatus()
    return float(md.getObjVal()), md.getStatus()


def cplex_optimum(solver, problem, time_limit_s: float = 60.0) -> tuple[float, str, int, float]:
    """(best cost, status, nodes, wall seconds) from CPLEX's MIQP branch and bound (the paper's solver)."""
    import cplex

    d = _data(solver, problem)
    cp = cplex.Cplex()
    for stream in (cp.set_log_stream, cp.set_results_stream, cp.set_warning_stream, cp.set_error_stream):
        stream(None)
    cp.parameters.timelimit.set(time_limit_s)
    cp.parameters.mip.tolerances.mipgap.set(1e-6)
    names = []

    def var(lo, hi, kind="C"):
        names.append(len(names))
        cp.variables.add(lb=[float(lo)], ub=[float(hi)], types=kind)
        return len(names) - 1

    obj_const = 0.0
    quad = {}
    lin = {}

    def add_square(v, weight, ref):  # weight (v - ref)^2
        nonlocal obj_const
        quad[v] = quad.get(v, 0.0) + 2.0 * weight  # CPLEX minimizes 1/2 x'Qx + c'x
        lin[v] = lin.get(v, 0.0) - 2.0 * weight * ref
        obj_const += weight * ref * ref

    u0 = [var(d.u_lo[i], d.u_hi[i]) for i in range(3)]
    rows = []
    for h, w in enumerate(d.weights):
        xs = [None]
        us = [u0] + [[var(d.u_lo[i], d.u_hi[i]) for i in range(3)] for _ in range(d.N - 1)]
        for t in range(d.N):
            nxt = [var(d.x_lo[i], d.x_hi[i]) for i in range(8)]
            for i in range(8):
                ind, val, rhs = [nxt[i]], [1.0], float(d.c[i])
                for k in range(8):
                    if d.A[i, k] != 0.0:
                        if t == 0:
                            rhs += d.A[i, k] * d.x0[k]
                        else:
                            ind.append(xs[t][k])
                            val.append(-d.A[i, k])
                for k in range(3):
                    if d.B[i, k] != 0.0:
                        ind.append(us[t][k])
                        val.append(-d.B[i, k])
                    if d.B1[i, k] != 0.0:  # the previous input's delayed share
                        if t == 0:
                            rhs += d.B1[i, k] * d.u_prev[k]
                        else:
                            ind.append(us[t - 1][k])
                            val.append(-d.B1[i, k])
                rows.append((ind, val, "E", rhs))
            xs.append(nxt)
        for pred, radii in d.obstacles[h]:
            for t in range(1, d.N + 1):
                b = [var(0, 1, "B") for _ in FACETS]
                rows.append((b, [1.0] * 8, "E", 1.0))
                for f, a in enumerate(FACETS):
                    rhs = float(radii[t] - BIG_M + sum(a[i] * pred[t, i] for i in range(3)))
                    rows.append(([xs[t][0], xs[t][1], xs[t][2], b[f]], [a[0], a[1], a[2], -BIG_M], "G", rhs))
        for t in range(1, d.N + 1):
            for i in range(8):
                add_square(xs[t][i], w * d.q[i], d.x_ref[i])
        for t in range(d.N):
            for i in range(3):
                add_square(us[t][i], w * d.r[i], d.u_ref[i])
    cp.linear_constraints.add(lin_expr=[cplex.SparsePair(i, v) for i, v, _, _ in rows],
                              senses="".join(s for _, _, s, _ in rows), rhs=[r for _, _, _, r in rows])
    cp.objective.set_linear([(k, v) for k, v in lin.items()])
    cp.objective.set_quadratic_coefficients([(k, k, v) for k, v in quad.items()])
    cp.objective.set_sense(cp.objective.sense.minimize)
    t0 = time.perf_counter()
    cp.solve()
    wall = time.perf_counter() - t0
    status = cp.solution.get_status_string()
    value = cp.solution.get_objective_value() + obj_const if cp.solution.is_primal_feasible() else float("inf")
    return float(value), status, int(cp.solution.progress.get_num_nodes_processed()), wall
