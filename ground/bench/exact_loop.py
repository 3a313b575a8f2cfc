"""`cmpc bench --only exact-loop`: the exact solve on the ticks the controller really meets.

1. Record: fly the paper's five scenarios in lockstep with each controller they compare, the exact
   solver in the loop (the paper's method), and keep every tick's problem.
2. Replay, in order per run (each tick from the plan the replay made the tick before): our exact
   solve (ms, nodes, certified), the same ticks cold (no previous plan), the fast solve's excess
   cost over the certified optimum, and CPLEX CE's branch and bound on a sample of them.
3. More intruders: crossing encounters flown by the exact solver with the processes' deadline on
   the controller's own model, K = 2 and 3 horizons, 2 and 4 intruders, replayed the same way.

The crossing geometry (the ownship flies (0, 0, 0) -> (2, 2, 0), NED metres): a head-on intruder
from (2, 2, 0) at 1 m/s, crossers from (2, 0, 0) and (0, 2, 0) at 0.7 m/s across its path, and
one from 1.6 m above the midpoint descending at 0.6 m/s; 2 intruders are the first two.
"""

from __future__ import annotations

import time

import numpy as np

from ground.bench.section import Section, Size, converging_intruders

CPLEX_LIMIT_S = 60.0


def _record_paper(cfg, size: Size) -> list[tuple[str, str, tuple, list]]:
    """(scenario, variant slug, contingencies, [(problem, ...)]) of every run, exact in the loop."""
    from fc.cmpc.solver import Problem
    from ground.scenario import spec as scenario
    from ground.scenario.lockstep import run_fast

    runs = []
    names = size.pick(("headon", "headon-divert", "hold-pass", "hold-ballistic", "hold-line"),
                      ("headon", "hold-ballistic"), ("headon",))
    for name in names:
        scn = scenario.load(name)
        for variant in scn.variants:
            ticks = []
            run_fast(scn, variant, cmpc_cfg=cfg, solver="exact",
                     on_tick=lambda t, ticks=ticks: ticks.append(Problem(t.x0, t.goal_ned_m, t.intruders)))
            runs.append((name, variant.controller, variant.contingencies, ticks))
    return runs


def _replay(solver, problems, mode: str, deadline_ms: float | None = None, chained: bool = True):
    """Per tick (ms, nodes, status, cost) of ``solver`` solving ``problems`` in order."""
    out, previous = [], None
    for p in problems:
        t0 = time.perf_counter()
        plan = solver.solve(p, previous if chained else None, mode,
                            None if deadline_ms is None else t0 + deadline_ms * 1e-3)
        out.append(((time.perf_counter() - t0) * 1e3, plan.stats.nodes, plan.status, plan.cost))
        previous = plan if plan.found else None
    return out


def _stats(rows) -> tuple[np.ndarray, np.ndarray, float, int]:
    """ms, nodes, the share of the ticks with a plan that are certified, and the ticks proved
    infeasible (no plan keeps out: the controller flies its recovery there)."""
    ms = np.array([r[0] for r in rows])
    nodes = np.array([r[1] for r in rows])
    planned = [r[2] for r in rows if r[2] != "infeasible"]
    return ms, nodes, float(np.mean([s == "optimal" for s in planned])) if planned else float("nan"), \
        len(rows) - len(planned)


def _fmt_ms(ms: np.ndarray) -> str:
    return f"{np.percentile(ms, 50):.2f} / {np.percentile(ms, 99):.2f} / {ms.max():.2f}"


def bench_exact_loop(vcfg, size: Size) -> Section:
    from fc.cmpc.config import load_cmpc_config
    from fc.cmpc.controller import Controller, horizons_for
    from fc.cmpc.solver import CmpcSolver, Problem
    from ground.bench.miqp_reference import cplex_optimum

    s = Section("exact-loop: the exact solve on every tick of the paper's scenarios (exact in the loop), replayed; "
                "fast against it; CPLEX CE on a sample; more intruders")
    cfg = load_cmpc_config()
    runs = _record_paper(cfg, size)
    solvers: dict = {}

    def solver_for(controller, conts, c=cfg):
        key = (controller, conts, c)
        if key not in solvers:
            solvers[key] = CmpcSolver(c, horizons_for(controller, conts, c))
            solvers[key].warm_up()
        return solvers[key]

    by_k: dict[int, list] = {1: [], 2: []}
    cold: dict[int, list] = {1: [], 2: []}
    excess: dict[int, list] = {1: [], 2: []}
    sample: list = []
    for _, controller, conts, problems in runs:
        sv = solver_for(controller, conts)
        k = len(sv.horizons)
        exact = _replay(sv, problems, "exact")
        by_k[k] += exact
        cold[k] += _replay(sv, problems[::5], "exact", chained=False)
        fast = _replay(sv, problems, "fast")
        excess[k] += [(f[3] - e[3]) / max(e[3], 1e-9) for f, e in zip(fast, exact, strict=True)
                      if np.isfinite(e[3]) and np.isfinite(f[3])]
        # CPLEX on ticks where the intruder matters (the exact search branched), a few per run
        branched = [i for i, e in enumerate(exact) if e[1] > 3 and np.isfinite(e[3])]
        sample += [(sv, problems[i], exact[i]) for i in branched[::max(1, len(branched) // size.pick(2, 1))][:2]]
    s.rows.append(("recorded", f"{sum(len(r[3]) for r in runs)} ticks of {len(runs)} runs "
                               f"({', '.join(sorted({r[0] for r in runs}))})"))
    for k, label in ((1, "K=1 (mpc)"), (2, "K=2 (cmpc), 1 intruder")):
        ms, nodes, certified, infeasible = _stats(by_k[k])
        s.add(f"exact_K{k}_p50_ms", f"exact {label}: p50 / p99 / max ms", float(np.percentile(ms, 50)), "{:.2f}")
        s.rows[-1] = (s.rows[-1][0], _fmt_ms(ms))
        s.values[f"exact_K{k}_p99_ms"], s.values[f"exact_K{k}_max_ms"] = float(np.percentile(ms, 99)), float(ms.max())
        s.add(f"exact_K{k}_nodes_p99", "  ... nodes p50 / p99 / max; certified share", float(np.percentile(nodes, 99)),
              "{:.0f}")
        s.rows[-1] = (s.rows[-1][0], f"{np.percentile(nodes, 50):.0f} / {np.percentile(nodes, 99):.0f} / "
                                     f"{nodes.max()}; {certified:.4f}")
        s.values[f"exact_K{k}_certified"] = certified
        cms = _stats(cold[k])[0]
        s.add(f"exact_K{k}_cold_median_ms", "  ... cold (no previous plan, every 5th tick): median / max ms",
              float(np.median(cms)), "{:.2f}")
        s.rows[-1] = (s.rows[-1][0], f"{np.median(cms):.2f} / {cms.max():.2f}")
        ex = np.array(excess[k])
        s.add(f"fast_K{k}_excess_p99", f"fast {label}: excess cost over the optimum p50 / p99 / max",
              float(np.percentile(ex, 99)), "{:.2e}")
        s.rows[-1] = (s.rows[-1][0], f"{np.percentile(ex, 50):.2e} / {np.percentile(ex, 99):.2e} / {ex.max():.2e}")
    s.rows.append(("targets", "K=2, 1 intruder: p50 <= 5, p99 <= 50, max <= 100 ms, all certified; cold median "
                              "<= 10 ms; fast excess p99 <= 1 %"))
    ours, theirs, agree, unfinished = [], [], [], []
    for sv, problem, (ms, _, _, cost) in sample:
        try:
            value, status, _, wall = cplex_optimum(sv, problem, CPLEX_LIMIT_S)
        except Exception as e:  # noqa: BLE001 - e.g. the Community Edition's size limit
            s.rows.append(("cplex", f"failed: {str(e)[:60]}"))
            continue
        ours.append(ms)
        theirs.append(wall * 1e3)
        if "optimal" in status:
            agree.append(abs(value - cost) <= 1e-4 * max(abs(cost), 1e-9))
        else:  # its time limit: its best plan so far, which ours must not be worse than
            unfinished.append((value - cost) / max(abs(cost), 1e-9))
    if ours:
        s.add("cplex_median_ms", f"CPLEX CE on {len(ours)} of those ticks: median ms (ours on them)",
              float(np.median(theirs)), "{:.1f}")
        s.rows[-1] = (s.rows[-1][0], f"{np.median(theirs):.1f} ({np.median(ours):.2f})")
        s.add("cplex_ratio", f"ratio: CPLEX / ours, median of the per-tick ratios (CPLEX capped at "
              f"{CPLEX_LIMIT_S:g} s)", float(np.median(np.array(theirs) / np.array(ours))), "{:.0f}x")
        s.add("cplex_same_optimum", f"same optimum where CPLEX proved one, within 1e-4 (of {len(agree)})",
              float(np.mean(agree)) if agree else float("nan"), "{:.3f}")
        if unfinished:
            s.add("cplex_unfinished", f"CPLEX out of time on {len(unfinished)}: its best above ours by (min)",
                  float(min(unfinished)), "{:.2e}")
    # more intruders: fly the crossing encounter on the controller's model with the loop's deadline
    multi = cfg.replace({"max_intruders": 4})
    for k, conts in ((2, ("constant-velocity",)), (3, ("constant-velocity", "ballistic"))):
        for n in (2, 4):
            ctl = Controller(multi, "cmpc", conts, "exact")
            ctl.warm_up()
            problems, x = [], np.zeros(8)
            intruders = converging_intruders(n)
            for _ in range(size.pick(60, 30, 5)):
                problems.append(Problem(x.copy(), np.array([2.0, 2.0, 0.0]), tuple(intruders)))
                d = ctl.step(x, np.array([2.0, 2.0, 0.0]), tuple(intruders),
                             time.perf_counter() + multi.solve_budget_ms * 1e-3)
                x = ctl.model.step(x, d.u)
                intruders = [type(i)(i.id, i.pos_ned_m + 0.1 * i.vel_ned_m_s, i.vel_ned_m_s, i.radius_m,
                                     i.max_speed_m_s) for i in intruders]
            sv = solver_for("cmpc", conts, multi)
            ms, nodes, certified, _ = _stats(_replay(sv, problems, "exact", multi.solve_budget_ms))
            s.add(f"exact_K{k}_n{n}_p99_ms", f"exact K={k}, {n} intruders, deadline {multi.solve_budget_ms:g} ms: "
                  "p50 / p99 / max ms; certified share", float(np.percentile(ms, 99)), "{:.1f}")
            s.rows[-1] = (s.rows[-1][0], f"{_fmt_ms(ms)}; {certified:.3f}")
            s.values[f"exact_K{k}_n{n}_certified"] = certified
    s.rows.append(("target", "K=3, 4 intruders: certified on >= 95 % of ticks, p99 <= 50 ms"))
    return s
