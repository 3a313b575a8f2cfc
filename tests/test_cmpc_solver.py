"""The CMPC solves: structure, feasibility of what they return, optimality against SCIP, fallbacks."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fc.cmpc.config import load_cmpc_config
from fc.cmpc.controller import Controller, horizons_for
from fc.cmpc.predictors import Intruder
from fc.cmpc.qp import QpSolver
from fc.cmpc.solver import CmpcSolver, Problem
from ground.miqp_reference import scip_optimum

BASE = load_cmpc_config()
HEADON = Problem(np.zeros(8), np.array([2.0, 2.0, 0.0]),
                 (Intruder("i1", np.array([2.0, 2.0, 0.0]), np.array([-0.7, -0.7, 0.0]), 0.3, 2.0),))


def solver(controller="cmpc", contingencies=("constant-velocity",), **overrides):
    cfg = BASE.replace(overrides)
    return CmpcSolver(cfg, horizons_for(controller, contingencies, cfg))


def check_plan(s, plan, tol=2e-3):
    """Dynamics, bounds and every chosen obstacle facet hold along every returned horizon."""
    m = s.model
    assert plan.found
    for h in plan.horizons:
        assert h.x.shape == (s.cfg.horizon_steps + 1, 8) and h.u.shape == (s.cfg.horizon_steps, 3)
        for t in range(s.cfg.horizon_steps):
            assert m.step(h.x[t], h.u[t]) == pytest.approx(h.x[t + 1], abs=tol)
        assert np.all(h.u >= m.u_min - tol) and np.all(h.u <= m.u_max + tol)
        assert np.all(np.abs(h.x[1:, 6:]) <= s.cfg.tilt_max_rad + tol)
        for o in h.obstacles:
            for t in range(1, s.cfg.horizon_steps + 1):
                a = np.array(o.facets[t])
                assert a @ (h.x[t, :3] - o.predicted_ned_m[t]) >= o.radii_m[t] - tol, (h.name, o.id, t)
            assert o.facets[0] is None


@pytest.mark.parametrize("contingencies", [("constant-velocity",), ("constant-velocity", "ballistic")])
def test_every_horizon_starts_at_x0_and_shares_u0(contingencies):
    s = solver("cmpc", contingencies)
    for plan in (s.solve_fast(HEADON), s.solve_exact(HEADON)):
        assert len(plan.horizons) == 1 + len(contingencies)
        for h in plan.horizons:
            assert h.x[0] == pytest.approx(HEADON.x0)
            assert h.u[0] == pytest.approx(plan.u0, abs=1e-12)
        check_plan(s, plan)
        assert plan.cost == pytest.approx(sum(h.weight * h.cost for h in plan.horizons))


def test_radii_are_r0_gamma_t_plus_s_and_guarantee_euclidean_clearance():
    s = solver("mpc")
    plan = s.solve_exact(HEADON)
    o = plan.horizons[0].obstacles[0]
    r0 = 0.6
    t = np.arange(31) * 0.1
    assert o.r0_m == pytest.approx(r0)
    assert o.radii_m == pytest.approx(r0 * 1.1 ** t + o.safety_margin_m)
    assert o.safety_margin_m == pytest.approx((math.sqrt(3) - 1) * r0 + BASE.safety_margin_m)  # Euclidean
    dist = np.linalg.norm(plan.horizons[0].x[1:, :3] - o.predicted_ned_m[1:], axis=1)
    assert dist.min() >= r0 - 1e-3
    l1 = solver("mpc", clearance="l1", safety_margin_m=0.0).solve_exact(HEADON).horizons[0].obstacles[0]
    assert l1.safety_margin_m == 0.0 and l1.radii_m[0] == pytest.approx(r0)


def test_no_intruder_tracks_the_goal_and_is_certified():
    s = solver("none")
    plan = s.solve_fast(Problem(np.zeros(8), np.array([1.0, 0.0, 0.0])))
    assert plan.status == "optimal" and plan.u0[1] < 0  # pitch down to go north
    check_plan(s, plan)


def test_a_far_intruder_changes_nothing():
    far = Problem(np.zeros(8), np.array([1.0, 0.0, 0.0]),
                  (Intruder("far", np.array([50.0, 50.0, 0.0]), np.zeros(3), 0.3, 2.0),))
    with_far = solver("cmpc").solve_fast(far)
    without = solver("none").solve_fast(Problem(np.zeros(8), np.array([1.0, 0.0, 0.0])))
    assert with_far.status == "optimal" and with_far.u0 == pytest.approx(without.u0, abs=1e-3)


@st.composite
def encounters(draw):
    n = draw(st.integers(1, 2))
    intruders = []
    for j in range(n):
        pos = draw(st.lists(st.floats(-3, 3), min_size=3, max_size=3))
        pos[2] = draw(st.floats(-0.5, 0.5))
        if np.abs(pos).sum() < 1.2:
            pos[0] += 2.0  # start outside the avoidance region: otherwise infeasible by design
        vel = draw(st.lists(st.floats(-1, 1), min_size=3, max_size=3))
        intruders.append(Intruder(f"i{j}", np.array(pos), np.array(vel), 0.3, 2.0))
    goal = np.array(draw(st.lists(st.floats(-3, 3), min_size=3, max_size=3)))
    return Problem(np.zeros(8), goal, tuple(intruders))


@settings(max_examples=30, deadline=None, derandomize=True)
@given(problem=encounters(), controller=st.sampled_from(["mpc", "cmpc"]))
def test_fast_never_returns_a_plan_that_violates_its_own_obstacle_rows(problem, controller):
    s = _cached(controller)
    plan = s.solve_fast(problem)
    if plan.found:
        check_plan(s, plan)
    else:
        assert plan.status == "infeasible"


_SOLVERS = {}


def _cached(controller):
    if controller not in _SOLVERS:
        _SOLVERS[controller] = solver(controller)
    return _SOLVERS[controller]


def reference_instances():
    """20 generated encounters, N from 10 to 30, sized so that SCIP proves optimality in seconds."""
    rng = np.random.default_rng(7)
    out = []
    plan = [(10, "mpc")] * 8 + [(10, "cmpc")] * 5 + [(12, "mpc")] * 3 + [(15, "mpc")] * 2 + [(20, "mpc"), (30, "mpc")]
    for i, (n_steps, controller) in enumerate(plan):
        if n_steps >= 20:
            # A crossing that binds only briefly, so that SCIP finishes at long horizons too.
            pos, vel = np.array([3.0, -1.5, 0.0]), np.array([-0.2, 1.0, 0.0])
            goal = np.array([1.5, 0.0, 0.0])
        else:
            ang = rng.uniform(0, 2 * np.pi)
            pos = np.array([2.0 * np.cos(ang), 2.0 * np.sin(ang), rng.uniform(-0.3, 0.3)])
            vel = -pos / np.linalg.norm(pos) * rng.uniform(0.3, 1.0)
            goal = rng.uniform(-2, 2, 3) * [1, 1, 0.2]
        # every other short one away from the field origin (SCIP took 75 s on the N = 30 one moved)
        away = np.array([5.0, -3.0, 0.0]) * (i % 2 and n_steps < 20)
        x0 = np.r_[away, np.zeros(5)]
        problem = Problem(x0, goal + away, (Intruder("i", pos + away, vel, 0.3, 2.0),))
        out.append(pytest.param(n_steps, controller, problem, id=f"{i}-N{n_steps}-{controller}"))
    return out


@pytest.mark.parametrize(("n_steps", "controller", "problem"), reference_instances())
def test_exact_equals_an_independent_miqp_optimum(n_steps, controller, problem):
    s = solver(controller, horizon_steps=n_steps)
    plan = s.solve_exact(problem)
    assert plan.status == "optimal" and plan.gap <= 1e-4
    check_plan(s, plan)
    reference, status = scip_optimum(s, problem, time_limit_s=120.0)
    assert status in ("optimal", "gaplimit")  # gaplimit: proved within SCIP's gap of 1e-6
    assert plan.cost == pytest.approx(reference, rel=1e-4)
    fast = s.solve_fast(problem)
    assert fast.cost >= plan.cost * (1 - 1e-4)  # fast is never better than the certified optimum


def test_infeasible_instance_falls_back_safely():
    inside = Problem(np.zeros(8), np.array([1.0, 0.0, 0.0]),
                     (Intruder("on-top", np.array([0.1, 0.0, 0.0]), np.zeros(3), 0.3, 2.0),))
    s = solver("cmpc")
    assert s.solve_fast(inside).status == "infeasible"
    assert s.solve_exact(inside).status == "infeasible"
    # Inside the avoidance region the controller flies the least intrusion: out, never closer, and says so.
    # (The wall-time budget lifted: on a loaded machine it would cut the recovery's QPs short.)
    ctl = Controller(BASE.replace({"fast_time_budget_ms": 10_000.0}), "cmpc")
    d = ctl.step(inside.x0, inside.goal_ned_m, inside.intruders)
    assert d.fallback == "recovery" and d.plan.status == "fallback" and ctl.fallbacks == 1
    assert d.plan.intrusion_m > 0.5
    o = d.plan.horizons[1].obstacles[0]
    l1 = np.abs(d.plan.horizons[1].x[1:, :3] - o.predicted_ned_m[1:]).sum(axis=1)
    assert l1.min() >= 0.1 - 2e-3  # never closer than the 0.1 m it is at now
    out = np.flatnonzero(l1 >= o.radii_m[1:] - 2e-3)
    assert out.size and out[0] < 10 and np.all(np.diff(l1[:out[0] + 1]) > 0)  # straight out, within 1 s
    assert np.all(l1[out[0]:] >= o.radii_m[1 + out[0]:] - 2e-3)                 # and stays out
    assert np.all(np.isfinite(d.u)) and np.all(d.u >= ctl.model.u_min) and np.all(d.u <= ctl.model.u_max)
    # A late solve with no plan to fall back on: level hover.
    late = Controller(BASE, "cmpc")
    assert late.fallback().fallback == "hover" and late.fallback().u == pytest.approx([0.0, 0.0, 0.25])
    # A late solve after a good plan: that plan's next contingency input.
    late = Controller(BASE, "cmpc")
    good = late.step(HEADON.x0, HEADON.goal_ned_m, HEADON.intruders)
    assert good.fallback is None
    d = late.fallback()
    assert d.fallback == "previous-contingency" and late.fallbacks == 1
    assert d.u == pytest.approx(good.plan.horizons[1].u[1], abs=1e-5)  # clipped to the bounds


def test_recovery_of_a_feasible_problem_intrudes_nowhere():
    s = solver("cmpc")
    soft = s.solve_recovery(HEADON)  # a penalty, not a constraint: a few mm of slack at most
    assert soft.intrusion_m < 5e-3
    check_plan(s, soft, tol=5e-3)
    assert soft.cost >= s.solve_exact(HEADON).cost * (1 - 1e-3)


def test_reachability_margin_is_the_one_step_reach_of_the_inputs():
    s = solver("mpc", reachability_margin=True)
    bp = s.model.B[:3]
    span = s.model.u_max - s.model.u_min
    assert s.reach_margin_m == pytest.approx(max(np.abs(np.array(a) @ bp) @ span
                                                 for a in np.array(np.meshgrid(*[[1, -1]] * 3)).T.reshape(-1, 3)))
    plan = s.solve_fast(HEADON)
    expected = (math.sqrt(3) - 1) * 0.6 + s.reach_margin_m + BASE.safety_margin_m
    assert plan.horizons[0].obstacles[0].safety_margin_m == pytest.approx(expected)


def test_plans_keep_above_the_floor_and_climb_back_from_below_it():
    floor_d = -BASE.min_altitude_m
    # a goal under the floor: the plan goes down to the floor and no lower
    low = Problem(np.array([0, 0, -3.0, 0, 0, 0, 0, 0]), np.array([0.0, 0.0, 2.0]), ())
    for mode in ("fast", "exact"):
        plan = getattr(solver("mpc"), f"solve_{mode}")(low)
        assert plan.found and plan.horizons[0].x[1:, 2].max() <= floor_d + 1e-3, mode
        assert plan.horizons[0].x[-1, 2] > floor_d - 0.3  # it does go down to it
    # already below it (on the ground, say): feasible, never lower than now, climbing to the goal
    under = Problem(np.array([0, 0, 0.0, 0, 0, 0, 0, 0]), np.array([0.0, 0.0, -2.0]), ())
    plan = solver("mpc").solve_fast(under)
    assert plan.found and plan.horizons[0].x[1:, 2].max() <= 1e-3 and plan.horizons[0].x[-1, 2] < -0.5


def test_exploration_keeps_step_with_the_task_not_with_uptime():
    """A controller that held somewhere for a while before it got its goal explores on the same
    ticks after it as one started fresh (`cmpc fc` holds for seconds before a scenario's goal)."""
    import fc.cmpc.solver as solver_module

    calls = []
    real = solver_module.CmpcSolver.solve_fast

    def spy(self, problem, previous=None, explore="all", deadline=None):
        calls.append(explore)
        return real(self, problem, previous, explore, deadline)

    solver_module.CmpcSolver.solve_fast = spy
    try:
        def explores(idle_ticks):
            calls.clear()
            ctl = Controller(BASE, "cmpc")
            for _ in range(idle_ticks):
                ctl.step(HEADON.x0, HEADON.x0[:3], ())  # holding where it is
            del calls[:]
            for _ in range(12):
                ctl.step(HEADON.x0, HEADON.goal_ned_m, HEADON.intruders)
            return list(calls)

        fresh, held = explores(0), explores(7)
    finally:
        solver_module.CmpcSolver.solve_fast = real
    assert fresh == held and fresh[0] == "all" and fresh[10] == 1


def test_a_fast_solve_spends_at_most_its_iteration_budget_and_is_repeatable(monkeypatch):
    """`fast_max_iters` bounds the OSQP iterations of one fast solve (each QP capped by what is left),
    whatever the clock says; the workspace's own cap is back for the next solve."""
    import fc.cmpc.qp as qp

    spent = []
    real = qp.QpSolver.solve

    def counting(self, *a, **k):
        res = real(self, *a, **k)
        spent.append(res.iters)
        return res

    monkeypatch.setattr(qp.QpSolver, "solve", counting)
    s = solver("cmpc", fast_max_iters=60, fast_time_budget_ms=10_000.0)
    plan = s.solve_fast(HEADON)
    assert 0 < sum(spent) <= 60 and plan.nodes >= 1
    again = solver("cmpc", fast_max_iters=60, fast_time_budget_ms=10_000.0).solve_fast(HEADON)
    assert again.status == plan.status and again.u0 == pytest.approx(plan.u0, abs=1e-12)  # deterministic
    workspace = s._solver("fast", 1)
    prep = s.prepare(HEADON)
    cold = (np.zeros(workspace.layout.n_var), np.zeros(workspace.layout.n_con))
    capped = workspace.solve(prep.q, prep.lo, prep.hi, *cold, max_iter=25)
    free = workspace.solve(prep.q, prep.lo, prep.hi, *cold)  # the workspace's own cap again
    assert capped.iters <= 25 and capped.status != "solved"
    assert free.status == "solved" and 25 < free.iters <= BASE.max_iter


def test_the_warm_start_moves_the_plan_a_step_and_keeps_the_duals():
    s = solver("cmpc")
    plan = s.solve_fast(HEADON)
    lay = s.layout(1)
    z, y = plan.qp_solution
    zs, ys = lay.shift(z, y)
    for h in range(lay.K):
        for t in range(1, lay.N):
            assert zs[lay.x_index(h, t):lay.x_index(h, t) + 8] == pytest.approx(z[lay.x_index(h, t + 1):
                                                                                   lay.x_index(h, t + 1) + 8])
        last = lay.x_index(h, lay.N)
        assert zs[last:last + 8] == pytest.approx(z[last:last + 8])  # the last step repeated
    assert zs[0:3] == pytest.approx(z[lay.u_index(0, 1):lay.u_index(0, 1) + 3])  # the nominal's next input
    assert ys == pytest.approx(y) and ys is not y


def test_alternatives_try_over_and_under_a_level_head_on_intruder_first():
    """Passed closest vertically (same altitude), the first alternatives flip the vertical side."""
    s = solver("cmpc")
    prep = s.prepare(HEADON)
    base, first, second = list(itertools.islice(s._alternatives(prep, None), 3))

    def bits(facets):  # a facet index's sign bits: (north, east, down)
        return np.stack([(facets >> 2) & 1, (facets >> 1) & 1, facets & 1], axis=-1)

    for alt in (first, second):
        changed = np.any(bits(alt) != bits(base), axis=(0, 1, 2))
        assert not changed[0] and not changed[1], changed  # north and east as the path has them
    assert np.all(bits(first)[..., 2] != bits(second)[..., 2])  # one over, one under


def test_each_facet_is_one_bound_of_a_shared_row():
    """Facets a and -a share a row: a's lower bound or -a's upper bound; a point meets the QP's
    obstacle rows exactly when it is on the chosen facet's side of each step's half-space."""
    from fc.cmpc.qp import FACETS

    s = solver("cmpc")
    prep = s.prepare(HEADON)
    lay = prep.layout
    rng = np.random.default_rng(7)
    for f in range(8):
        facets = np.full((1, 1, lay.N), -1, int)
        facets[0, 0, 3] = f
        lo, hi = prep.bounds(facets)
        obs = slice(lay.row_obs, lay.row_obs + lay.n_obs_rows)
        assert np.isfinite(np.r_[lo[obs], hi[obs]]).sum() == 1  # one bound of one row switched on
        for _ in range(20):
            z = rng.normal(0.0, 3.0, lay.n_var)
            row = (lay.A @ z)[obs]
            inside_rows = bool(np.all(row >= lo[obs]) and np.all(row <= hi[obs]))
            p = z[lay.x_index(1, 4):lay.x_index(1, 4) + 3]  # step 4 of the contingency horizon
            assert inside_rows == bool(FACETS[f] @ p >= prep.rhs[0, 0, 3, f]), f


def test_a_qp_solves_the_same_whatever_the_workspace_solved_before():
    """OSQP adapts its step size rho within a solve; the next solve starts at the configured rho
    again, so a QP takes the same iterations in a used workspace as in a fresh one."""
    s = solver("cmpc")
    plan = s.solve_fast(HEADON)
    inside = Problem(np.zeros(8), np.array([1.0, 0.0, 0.0]),
                     (Intruder("on-top", np.array([0.1, 0.0, 0.0]), np.zeros(3), 0.3, 2.0),))
    s.solve_fast(inside)  # infeasible QPs: their last one moves rho far from the configured one
    used, fresh = s._solver("fast", 1), solver("cmpc")._solver("fast", 1)
    prep = s.prepare(HEADON)
    lo, hi = prep.bounds(plan.facets)
    warm = s.warm_start(plan, prep)
    a = used.solve(prep.q, lo, hi, *warm)
    b = fresh.solve(prep.q, lo, hi, *warm)
    assert a.status == b.status == "solved"
    assert a.iters == b.iters and a.x == pytest.approx(b.x, abs=1e-9)


def test_an_encounter_solves_the_same_wherever_it_happens():
    """The QP is relative to the ownship: the same encounter 40 m higher and 150 m away gives the
    same plan, moved (OSQP's accuracy followed the altitude when it was in NED coordinates)."""
    offset = np.array([100.0, -110.0, -40.0])

    def moved(p: Problem) -> Problem:
        x0 = p.x0.copy()
        x0[:3] += offset
        return Problem(x0, p.goal_ned_m + offset, tuple(
            Intruder(i.id, i.pos_ned_m + offset, i.vel_ned_m_s, i.radius_m, i.max_speed_m_s) for i in p.intruders))

    here, there = (solver("cmpc", fast_time_budget_ms=10_000.0) for _ in range(2))  # iterations decide, not the clock
    up = Problem(np.r_[0.0, 0.0, -10.0, np.zeros(5)], HEADON.goal_ned_m + [0.0, 0.0, -10.0], tuple(
        Intruder(i.id, i.pos_ned_m + [0.0, 0.0, -10.0], i.vel_ned_m_s, i.radius_m, i.max_speed_m_s)
        for i in HEADON.intruders))  # 10 m up: the floor (0.5 m) far below in both
    a, b = here.solve_fast(up), there.solve_fast(moved(up))
    for _ in range(5):  # a few ticks, each warm-started from the last
        up = Problem(a.horizons[0].x[1], up.goal_ned_m, tuple(
            Intruder(i.id, i.pos_ned_m + 0.1 * i.vel_ned_m_s, i.vel_ned_m_s, i.radius_m, i.max_speed_m_s)
            for i in up.intruders))
        a, b = here.solve_fast(up, a), there.solve_fast(moved(up), b)
        assert (a.status, a.nodes) == (b.status, b.nodes)
        assert a.u0 == pytest.approx(b.u0, abs=1e-7) and a.cost == pytest.approx(b.cost, rel=1e-7)
        for ha, hb in zip(a.horizons, b.horizons, strict=True):
            assert hb.x[:, :3] - offset == pytest.approx(ha.x[:, :3], abs=1e-6)


def test_an_iterate_osqp_stopped_short_on_is_polished_to_the_optimum():
    """A QP cut at a few iterations comes back at its optimum (the active rows solved exactly), and a
    wrong guess of the active rows is refused rather than returned."""
    s = solver("cmpc")
    plan = s.solve_fast(HEADON)
    workspace = s._solver("fast", 1)
    prep = s.prepare(HEADON)
    lo, hi = prep.bounds(plan.facets)
    cold = (np.zeros(prep.layout.n_var), np.zeros(prep.layout.n_con))
    cut = workspace.solve(prep.q, lo, hi, *cold, max_iter=50)
    assert cut.status != "solved" and cut.solved  # stopped short, polished
    tight = QpSolver(prep.layout, 1e-9, 1e-9, 100_000, True, BASE.osqp_rho, BASE.osqp_rho_tolerance)
    exact = tight.solve(prep.q, lo, hi)
    assert exact.status == "solved"
    assert cut.obj == pytest.approx(exact.obj, rel=1e-6) and cut.x == pytest.approx(exact.x, abs=1e-5)
    assert workspace._residual(cut.x, lo, hi) <= 1e-6
    assert cut.y == pytest.approx(exact.y, abs=1e-3)  # the multipliers too: they warm-start the next tick
    # from iterates near the optimum, the guess of the active rows is right or wrong by chance: a
    # polish comes back only as the optimum (with this seed, both happen)
    rng = np.random.default_rng(1)
    outcomes = []
    for _ in range(20):
        noise = 10 ** rng.uniform(-6, -1)
        got = workspace._polished(prep.q, lo, hi, exact.x + rng.normal(0, noise, exact.x.shape),
                                  exact.y + rng.normal(0, noise, exact.y.shape))
        outcomes.append(got is not None)
        if got is not None:
            assert workspace._residual(got[0], lo, hi) <= 1e-6
            assert 0.5 * got[0] @ (prep.layout.P @ got[0]) + prep.q @ got[0] == pytest.approx(exact.obj, rel=1e-6)
    assert any(outcomes) and not all(outcomes)
