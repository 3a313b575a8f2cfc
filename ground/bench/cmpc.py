"""`cmpc bench --only cmpc`: solve times of both solvers along closed-loop encounters, one branch-and-bound
node against DAQP and OSQP, the exact solve against SCIP and CPLEX."""

from __future__ import annotations

import time

import numpy as np

from ground.bench.section import OSQP_RHO, OSQP_RHO_TOLERANCE, Section, Size, converging_intruders
from sitl.config import VehicleConfig


def _closed_loop_solve_times(controller, n_intruders: int, ticks: int) -> tuple[np.ndarray, int]:
    """Solve times (ms) along a closed-loop encounter on the controller's own model, each step with
    the deadline `cmpc fc` gives it (the configuration's solve budget)."""
    m = controller.model
    x = np.zeros(8)
    intruders = converging_intruders(n_intruders)
    times = []
    budget_s = controller.cfg.solve_budget_ms * 1e-3
    for _ in range(ticks):
        d = controller.step(x, np.array([2.0, 2.0, 0.0]), tuple(intruders), time.perf_counter() + budget_s)
        times.append(d.plan.stats.solve_ms)
        x = m.step(x, d.u)
        intruders = [type(i)(i.id, i.pos_ned_m + 0.1 * i.vel_ned_m_s, i.vel_ned_m_s, i.radius_m, i.max_speed_m_s)
                     for i in intruders]
    return np.array(times), controller.fallbacks


def bench_cmpc(cfg: VehicleConfig, size: Size) -> Section:
    """CMPC solve times: both solvers by structure along closed-loop encounters, one branch-and-bound
    node against DAQP and OSQP on the same QP, exact against SCIP and CPLEX."""
    from fc.cmpc.config import load_cmpc_config
    from fc.cmpc.controller import Controller

    s = Section("cmpc: fast and exact along closed-loop encounters (exact with the loop's deadline); one node's QP "
                "against DAQP and OSQP; exact against independent MIQP solvers")
    ccfg = load_cmpc_config()
    ticks = size.pick(60, 40, 5)
    structures = {1: ("mpc", ("constant-velocity",)), 2: ("cmpc", ("constant-velocity",)),
                  3: ("cmpc", ("constant-velocity", "ballistic"))}
    for k, (name, conts) in structures.items():
        for n in size.pick((1, 2, 4), (1, 2, 4), (1,)):
            for solver in ("fast", "exact"):
                ctl = Controller(ccfg.replace({"max_intruders": 4}), name, conts, solver)
                ctl.warm_up()
                times, fallbacks = _closed_loop_solve_times(ctl, n, ticks)
                key = f"{solver}_K{k}_n{n}"
                s.add(f"{key}_p50_ms", f"{solver} K={k} ({name}), {n} intruder(s): p50 / p99 ms, fallbacks",
                      float(np.percentile(times, 50)), "{:.2f}")
                p50, p99 = np.percentile(times, 50), np.percentile(times, 99)
                s.rows[-1] = (s.rows[-1][0], f"{p50:.2f} / {p99:.2f}  ({fallbacks})")
                s.values[f"{key}_p99_ms"] = float(p99)
                s.values[f"{key}_fallbacks"] = fallbacks
    s.rows.append(("target", "K=2, 1 intruder: p50 <= 5 ms, p99 <= 50 ms"))
    _bench_node(s, ccfg, size)

    # Exact against SCIP and CPLEX on N = 30 collision instances.
    from ground.bench.miqp_reference import cplex_optimum, scip_optimum

    instances = _exact_instances()[: size.pick(4, 2, 1)]
    scip_limit = size.pick(60.0, 10.0, 1.0)
    for k, (name, conts) in ((1, structures[1]), (2, structures[2])):
        ours_t, ours_nodes, scip_t, cplex_t, cplex_nodes, agree, gaps = [], [], [], [], [], [], []
        for problem in instances:
            ctl = Controller(ccfg, name, conts)
            ctl.warm_up()
            fast = ctl.solver.solve(problem, solver="fast")
            t0 = time.perf_counter()
            exact = ctl.solver.solve(problem)
            ours_t.append(time.perf_counter() - t0)
            ours_nodes.append(exact.stats.nodes)
            gaps.append((fast.cost - exact.cost) / exact.cost if fast.found else float("nan"))
            t0 = time.perf_counter()
            scip_value, scip_status = scip_optimum(ctl.solver, problem, scip_limit)
            scip_t.append(time.perf_counter() - t0)
            try:
                value, status, nodes, wall = cplex_optimum(ctl.solver, problem, 60.0)
                cplex_t.append(wall)
                cplex_nodes.append(nodes)
                agree.append(abs(value - exact.cost) <= 1e-4 * abs(exact.cost))
            except Exception as e:  # noqa: BLE001 - e.g. the Community Edition's size limit
                s.rows.append((f"cplex K={k}", f"failed: {str(e)[:60]}"))
        s.add(f"exact_K{k}_ours_median_s", f"exact K={k}: ours median s (nodes)", float(np.median(ours_t)), "{:.4f}")
        s.rows[-1] = (s.rows[-1][0], f"{np.median(ours_t):.4f}  ({int(np.median(ours_nodes))})")
        if cplex_t:
            s.add(f"exact_K{k}_cplex_median_s", f"exact K={k}: CPLEX median s (nodes)", float(np.median(cplex_t)),
                  "{:.3f}")
            s.rows[-1] = (s.rows[-1][0], f"{np.median(cplex_t):.3f}  ({int(np.median(cplex_nodes))})")
            s.add(f"exact_K{k}_ratio_cplex_over_ours", f"ratio: CPLEX / ours, K={k}",
                  float(np.median(cplex_t) / np.median(ours_t)), "{:.0f}x")
            s.add(f"exact_K{k}_same_optimum", f"same optimum as CPLEX (within 1e-4), K={k}", float(all(agree)),
                  "{:.0f}")
        s.add(f"exact_K{k}_scip_median_s", f"exact K={k}: SCIP median s (limit {scip_limit:g} s)",
              float(np.median(scip_t)), "{:.2f}")
        s.add(f"fast_K{k}_cost_gap", f"fast cost above exact, K={k}: median / max",
              float(np.nanmedian(gaps)), "{:.4f}")
        s.rows[-1] = (s.rows[-1][0], f"{np.nanmedian(gaps):.4f} / {np.nanmax(gaps):.4f}")
    return s


def _bench_node(s: Section, ccfg, size: Size) -> None:
    """One branch-and-bound node: the head-on's optimal facets less one (the parent), then that
    facet added (the child), solved by our dual active set from the parent's working set, by DAQP
    (C, warm-started from the same working set through its sense flags) and by OSQP on the sparse
    layout (warm-started from the parent's solution), each the same QP."""
    import daqp
    import osqp

    from fc.cmpc.controller import horizons_for
    from fc.cmpc.qp import QpLayout
    from fc.cmpc.solver import CmpcSolver, Problem

    sv = CmpcSolver(ccfg, horizons_for("cmpc", ("constant-velocity",), ccfg))
    sv.warm_up()
    problem = Problem(np.zeros(8), np.array([2.0, 2.0, 0.0]), tuple(converging_intruders(1)))
    plan = sv.solve(problem)
    tick, lay, node = sv.tick_qp(problem), sv.layout, sv.search.node
    child = plan.warm_start.facets
    parent = child.copy()
    path = np.stack([plan.horizons[h].x[1:, :3] - tick.origin for h in sv.obstacle_horizons])
    parent.ravel()[int(np.argmin(tick.margins(path, child)))] = -1  # free the most binding step
    node.solve(tick, parent)
    warm = node.ws.working_set()
    reps = size.pick(1000, 200, 10)

    def timed(fn) -> float:
        fn()
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        return (time.perf_counter() - t0) / reps * 1e3

    ours_warm = timed(lambda: node.solve(tick, child, warm))
    ours_cold = timed(lambda: node.solve(tick, child))
    lo, hi = tick.bounds(child)
    scale = lay.scale
    big = 1e30
    lo_d, hi_d = np.where(np.isfinite(lo), lo / scale, -big), np.where(np.isfinite(hi), hi / scale, big)
    model = daqp.Model()
    model.setup(lay.H, tick.f, np.ascontiguousarray(lay.A[lay.n:]), hi_d, lo_d, np.zeros(lay.m, np.intc))
    sense = np.zeros(lay.m, np.intc)
    W, sign, _ = warm
    sense[W] = np.where(sign > 0, 1, 3)  # active; 2 = at the lower bound

    def daqp_warm():
        model.update(bupper=hi_d, blower=lo_d, sense=sense)
        return model.solve()

    daqp_ms = timed(daqp_warm)
    same = abs(daqp_warm()[1] + tick.const - plan.cost) <= 1e-6 * plan.cost
    sparse = QpLayout(sv.model, len(sv.horizons), ccfg.horizon_steps, sv.obstacle_horizons, 1,
                      tuple(h.weight for h in sv.horizons), ccfg.state_weights, ccfg.input_weights)
    q, _ = sparse.linear_cost(tick.x_ref, tick.u_ref)
    slo, shi = sparse.l0.copy(), sparse.u0.copy()
    sparse.dynamics_bounds(slo, shi, tick.x0)
    sparse.state_upper(shi, 2, tick.floor)
    plo, phi_ = slo.copy(), shi.copy()
    sparse.obstacle_bounds(plo, phi_, parent, tick.rhs)
    sparse.obstacle_bounds(slo, shi, child, tick.rhs)
    bare = osqp.OSQP()
    bare.setup(sparse.P, q, sparse.A, plo, phi_, eps_abs=1e-5, eps_rel=1e-5, max_iter=20000, polishing=False,
               verbose=False, rho=OSQP_RHO, adaptive_rho_tolerance=OSQP_RHO_TOLERANCE)
    res = bare.solve(raise_error=False)
    zx, zy = res.x.copy(), res.y.copy()

    def osqp_warm():
        bare.update(l=slo, u=shi)
        bare.update_settings(rho=OSQP_RHO)
        bare.warm_start(x=zx, y=zy)
        return bare.solve(raise_error=False)

    osqp_ms = timed(osqp_warm)
    s.add("node_ours_ms", "one node (child of the head-on's optimum): ours from the parent's working set, ms",
          ours_warm, "{:.4f}")
    s.add("node_ours_cold_ms", "  ... ours from an empty working set, ms", ours_cold, "{:.4f}")
    s.add("node_daqp_ms", "  ... DAQP from the same working set (update + solve), ms"
          + ("" if same else " -- a DIFFERENT optimum"), daqp_ms, "{:.4f}")
    s.add("node_osqp_ms", "  ... OSQP, sparse layout, warm from the parent's solution (eps 1e-5), ms", osqp_ms,
          "{:.4f}")
    s.add("node_ratio_daqp", "ratio: DAQP / ours", daqp_ms / ours_warm, "{:.1f}x")
    s.add("node_ratio_osqp", "ratio: OSQP / ours", osqp_ms / ours_warm, "{:.0f}x")


def _exact_instances() -> list:
    from fc.cmpc.predictors import Intruder
    from fc.cmpc.solver import Problem

    x0 = np.zeros(8)
    goal = np.array([2.0, 2.0, 0.0])
    cases = [([2.0, 2.0, 0.0], [-0.7, -0.7, 0.0]), ([2.0, 1.6, 0.0], [-0.8, -0.5, 0.0]),
             ([2.2, 0.0, 0.0], [-0.4, 0.6, 0.0]), ([2.0, 2.0, -0.3], [-0.6, -0.6, 0.1])]
    return [Problem(x0, goal, (Intruder("i", np.array(p), np.array(v), 0.3, 2.0),)) for p, v in cases]
