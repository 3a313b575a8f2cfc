"""The CMPC solves: structure, feasibility of what they return, optimality against SCIP, the
anytime gap, fallbacks."""

import dataclasses
import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fc.cmpc.condensed import FACETS
from fc.cmpc.config import load_cmpc_config
from fc.cmpc.controller import Controller, horizons_for
from fc.cmpc.predictors import Intruder
from fc.cmpc.qp import QpLayout
from fc.cmpc.search import Budget
from fc.cmpc.solver import CmpcSolver, Problem
from ground.bench.miqp_reference import scip_optimum

BASE = load_cmpc_config()
HEADON = Problem(np.zeros(8), np.array([2.0, 2.0, 0.0]),
                 (Intruder("i1", np.array([2.0, 2.0, 0.0]), np.array([-0.7, -0.7, 0.0]), 0.3, 2.0),))


def solver(controller="cmpc", contingencies=("constant-velocity",), **overrides):
    cfg = BASE.replace(overrides)
    return CmpcSolver(cfg, horizons_for(controller, contingencies, cfg))


def check_plan(s, plan, tol=1e-5):
    """Dynamics, bounds and every chosen obstacle facet hold along every returned horizon."""
    m = s.model
    assert plan.found
    for h in plan.horizons:
        assert h.x.shape == (s.cfg.horizon_steps + 1, 8) and h.u.shape == (s.cfg.horizon_steps, 3)
        for t in range(s.cfg.horizon_steps):
            assert m.step(h.x[t], h.u[t]) == pytest.approx(h.x[t + 1], abs=1e-9)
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
    for plan in (s.solve(HEADON, solver="fast"), s.solve(HEADON)):
        assert len(plan.horizons) == 1 + len(contingencies)
        for h in plan.horizons:
            assert h.x[0] == pytest.approx(HEADON.x0)
            assert h.u[0] == pytest.approx(plan.u0, abs=1e-12)
        check_plan(s, plan)
        assert plan.cost == pytest.approx(sum(h.weight * h.cost for h in plan.horizons))


def test_radii_are_r0_gamma_t_plus_s_and_guarantee_euclidean_clearance():
    s = solver("mpc")
    plan = s.solve(HEADON)
    o = plan.horizons[0].obstacles[0]
    r0 = 0.6
    t = np.arange(31) * 0.1
    assert o.r0_m == pytest.approx(r0)
    assert o.radii_m == pytest.approx(r0 * 1.1 ** t + o.safety_margin_m)
    assert o.safety_margin_m == pytest.approx((math.sqrt(3) - 1) * r0 + BASE.safety_margin_m)  # Euclidean
    dist = np.linalg.norm(plan.horizons[0].x[1:, :3] - o.predicted_ned_m[1:], axis=1)
    assert dist.min() >= r0 - 1e-6
    l1 = solver("mpc", clearance="l1", safety_margin_m=0.0).solve(HEADON).horizons[0].obstacles[0]
    assert l1.safety_margin_m == 0.0 and l1.radii_m[0] == pytest.approx(r0)
    steps = solver("mpc", gamma_time="steps").solve(HEADON).horizons[0].obstacles[0]
    assert steps.radii_m == pytest.approx(r0 * 1.1 ** np.arange(31) + steps.safety_margin_m)


def test_no_intruder_tracks_the_goal_and_is_certified():
    s = solver("none")
    plan = s.solve(Problem(np.zeros(8), np.array([1.0, 0.0, 0.0])), solver="fast")
    assert plan.status == "optimal" and plan.stats.gap == 0.0 and plan.u0[1] < 0  # pitch down to go north
    check_plan(s, plan)


def test_a_far_intruder_changes_nothing():
    far = Problem(np.zeros(8), np.array([1.0, 0.0, 0.0]),
                  (Intruder("far", np.array([50.0, 50.0, 0.0]), np.zeros(3), 0.3, 2.0),))
    with_far = solver("cmpc").solve(far)
    without = solver("none").solve(Problem(np.zeros(8), np.array([1.0, 0.0, 0.0])))
    assert with_far.status == "optimal" and with_far.u0 == pytest.approx(without.u0, abs=1e-9)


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


_SOLVERS = {}


def _cached(controller):
    if controller not in _SOLVERS:
        _SOLVERS[controller] = solver(controller)
    return _SOLVERS[controller]


@settings(max_examples=30, deadline=None, derandomize=True)
@given(problem=encounters(), controller=st.sampled_from(["mpc", "cmpc"]))
def test_fast_never_returns_a_plan_that_violates_its_own_obstacle_rows(problem, controller):
    s = _cached(controller)
    plan = s.solve(problem, solver="fast")
    if plan.found:
        check_plan(s, plan)
        assert plan.stats.gap is not None and plan.stats.gap >= 0.0
    else:
        assert plan.status in ("infeasible", "unsolved")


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


_REFERENCE = {}


def reference_optimum(s, problem, key):
    if key not in _REFERENCE:
        value, status = scip_optimum(s, problem, time_limit_s=120.0)
        assert status in ("optimal", "gaplimit")  # gaplimit: proved within SCIP's gap of 1e-6
        _REFERENCE[key] = value
    return _REFERENCE[key]


@pytest.mark.parametrize(("n_steps", "controller", "problem"), reference_instances())
def test_exact_equals_an_independent_miqp_optimum_and_every_cut_search_bounds_its_gap(n_steps, controller,
                                                                                       problem, request):
    s = solver(controller, horizon_steps=n_steps)
    plan = s.solve(problem)
    assert plan.status == "optimal" and plan.stats.gap <= 1e-4
    check_plan(s, plan)
    optimum = reference_optimum(s, problem, request.node.callspec.id)
    assert plan.cost == pytest.approx(optimum, rel=1e-4)
    fast = s.solve(problem, solver="fast")
    assert fast.cost >= optimum * (1 - 1e-4)  # fast is never better than the certified optimum
    # Anytime: the search cut after any number of QPs returns a feasible plan whose reported gap
    # bounds its true distance from the optimum, and says optimal only when it is.
    tick = s.tick_qp(problem)
    for nodes in (1, 2, 3, 5, 8, 13, 21):
        cut = s.search.run(tick, s.starts(tick, problem, None), Budget(max_nodes=nodes))
        assert cut.nodes <= nodes
        if cut.v is None:
            assert cut.status == "unsolved"
            continue
        assert cut.lower <= optimum * (1 + 1e-6) + 1e-9              # a true lower bound
        if cut.gap is None:  # the root not solved yet: a plan, but no bound proven
            assert cut.lower == -math.inf and cut.status == "feasible"
            continue
        assert (cut.cost - optimum) / cut.cost <= cut.gap + 1e-6      # the gap covers the excess
        if cut.status == "optimal":
            assert cut.cost == pytest.approx(optimum, rel=1e-4)


def test_exact_is_never_worse_than_fast_even_when_its_deadline_has_passed():
    """The exact search is the fast one continued: a deadline never stops it earlier."""
    rng = np.random.default_rng(3)
    s = solver("cmpc", ("constant-velocity", "ballistic"), fast_max_nodes=6)
    for _ in range(8):
        intruders = tuple(Intruder(f"i{j}", rng.uniform(-2.5, 2.5, 3) * [1, 1, 0.2] + [1.5, 1.5, 0],
                                   rng.uniform(-0.8, 0.8, 3) * [1, 1, 0.2], 0.3, 2.0) for j in range(2))
        intruders = tuple(i for i in intruders if np.abs(i.pos_ned_m).sum() > 1.5)
        problem = Problem(np.zeros(8), np.array([2.0, 2.0, 0.0]), intruders)
        fast = s.solve(problem, solver="fast")
        late = s.solve(problem, solver="exact", deadline=time.perf_counter() - 1.0)
        assert late.stats.nodes >= fast.stats.nodes
        if fast.found:
            assert late.found and late.cost <= fast.cost * (1 + 1e-12)
            assert late.stats.gap is not None or fast.stats.gap is None
            assert fast.stats.gap is None or late.stats.gap <= fast.stats.gap + 1e-12


def test_a_deadline_in_the_middle_of_a_search_still_flies_a_safe_input():
    """Four intruders, two contingency horizons: far more than a tick's search. Cut by its deadline,
    the controller still flies a finite input within bounds from a plan that keeps out of every
    region (or says which fallback it flies)."""
    cfg = BASE.replace({"fast_max_nodes": 1})
    ctl = Controller(cfg, "cmpc", ("constant-velocity", "ballistic"))
    intruders = (Intruder("a", np.array([2.0, 2.0, 0.0]), np.array([-0.7, -0.7, 0.0]), 0.3, 2.0),
                 Intruder("b", np.array([2.0, 0.0, 0.0]), np.array([-0.5, 0.5, 0.0]), 0.3, 2.0),
                 Intruder("c", np.array([0.0, 2.0, 0.0]), np.array([0.5, -0.5, 0.0]), 0.3, 2.0),
                 Intruder("d", np.array([1.0, 1.0, -1.6]), np.array([0.0, 0.0, 0.6]), 0.3, 2.0))
    t0 = time.perf_counter()
    d = ctl.step(np.zeros(8), np.array([2.0, 2.0, 0.0]), intruders, deadline=t0 + 0.002)
    assert np.all(np.isfinite(d.u)) and np.all(d.u >= ctl.model.u_min) and np.all(d.u <= ctl.model.u_max)
    if d.fallback is None:
        assert d.plan.status in ("optimal", "feasible") and d.plan.stats.gap is not None
        check_plan(ctl.solver, d.plan)
    unlimited = Controller(cfg, "cmpc", ("constant-velocity", "ballistic")).step(
        np.zeros(8), np.array([2.0, 2.0, 0.0]), intruders)
    assert unlimited.plan.status == "optimal" and unlimited.plan.stats.nodes > d.plan.stats.nodes


def test_infeasible_instance_falls_back_safely():
    inside = Problem(np.zeros(8), np.array([1.0, 0.0, 0.0]),
                     (Intruder("on-top", np.array([0.1, 0.0, 0.0]), np.zeros(3), 0.3, 2.0),))
    s = solver("cmpc")
    assert s.solve(inside, solver="fast").status == "infeasible"
    assert s.solve(inside).status == "infeasible"
    # Inside the avoidance region the controller flies the least intrusion: out, never closer, and says so.
    ctl = Controller(BASE, "cmpc")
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
    assert soft.cost >= s.solve(HEADON).cost * (1 - 1e-3)


def test_reachability_margin_is_the_one_step_reach_of_the_inputs():
    s = solver("mpc", reachability_margin=True)
    bp = s.model.B[:3]
    span = s.model.u_max - s.model.u_min
    assert s.reach_margin_m == pytest.approx(max(np.abs(np.array(a) @ bp) @ span
                                                 for a in np.array(np.meshgrid(*[[1, -1]] * 3)).T.reshape(-1, 3)))
    plan = s.solve(HEADON)
    expected = (math.sqrt(3) - 1) * 0.6 + s.reach_margin_m + BASE.safety_margin_m
    assert plan.horizons[0].obstacles[0].safety_margin_m == pytest.approx(expected)


def test_a_speed_limit_holds_along_every_plan_and_a_faster_vehicle_never_speeds_up():
    limit = 2.0
    far = Problem(np.zeros(8), np.array([20.0, -15.0, 0.0]), HEADON.intruders)
    free = solver("cmpc").solve(far)
    assert np.abs(free.horizons[0].x[:, 3:5]).max() > 2 * limit  # what a far goal asks without a limit
    s = solver("cmpc", max_speed_m_s=limit)
    for plan in (s.solve(far), s.solve(far, solver="fast"), s.solve_recovery(far)):
        check_plan(s, plan, tol=5e-3)
        for h in plan.horizons:
            assert np.abs(h.x[1:, 3:5]).max() <= limit + 5e-3, h.name
    # 6 m/s north, three times the limit, toward a far goal: every tick has a plan, and flown tick by
    # tick (the model as the vehicle) the speed only falls, to the limit
    ctl = Controller(BASE.replace({"max_speed_m_s": limit}), "cmpc")
    x = np.zeros(8)
    x[3] = 6.0
    speeds = [6.0]
    for _ in range(40):
        d = ctl.step(x, x[:3] + np.array([30.0, 0.0, 0.0]))
        assert d.fallback is None
        x = ctl.model.step(x, d.u)
        speeds.append(float(x[3]))
    assert np.all(np.diff(speeds) <= 1e-6) and speeds[-1] <= limit + 1e-3


def test_a_recovery_keeps_a_faster_vehicle_within_what_level_commands_leave_it():
    s = solver("cmpc", max_speed_m_s=2.0)
    x0 = np.zeros(8)
    x0[3:5] = [4.0, -3.0]
    inside = Problem(x0, np.array([10.0, 0.0, 0.0]),
                     (Intruder("on-top", np.array([0.2, 0.0, 0.0]), np.zeros(3), 0.3, 2.0),))
    tick = s.tick_qp(inside)
    assert tick.speed[0, 0] > 3.5 and tick.speed[0, 1] > 2.5  # over the limit for the first steps
    assert s.solve(inside).status == "infeasible"
    plan = s.solve_recovery(inside)
    assert plan.found and plan.intrusion_m > 0.0
    for h in plan.horizons:
        assert np.all(np.abs(h.x[1:, 3:5]) <= tick.speed + 5e-3), h.name


def test_plans_keep_above_the_floor_and_climb_back_from_below_it():
    floor_d = -BASE.min_altitude_m
    # a goal under the floor: the plan goes down to the floor and no lower
    low = Problem(np.array([0, 0, -3.0, 0, 0, 0, 0, 0]), np.array([0.0, 0.0, 2.0]), ())
    for mode in ("fast", "exact"):
        plan = solver("mpc").solve(low, solver=mode)
        assert plan.found and plan.horizons[0].x[1:, 2].max() <= floor_d + 1e-6, mode
        assert plan.horizons[0].x[-1, 2] > floor_d - 0.3  # it does go down to it
    # already below it (on the ground, say): feasible, never lower than now, climbing to the goal
    under = Problem(np.array([0, 0, 0.0, 0, 0, 0, 0, 0]), np.array([0.0, 0.0, -2.0]), ())
    plan = solver("mpc").solve(under)
    assert plan.found and plan.horizons[0].x[1:, 2].max() <= 1e-6 and plan.horizons[0].x[-1, 2] < -0.5


def test_the_starts_pass_a_level_head_on_intruder_over_and_under_first():
    """Passed closest vertically (same altitude), the first alternatives flip the vertical side; the
    previous plan moved a step comes before all of them."""
    s = solver("cmpc")
    tick = s.tick_qp(HEADON)
    previous = s.solve(HEADON)
    starts = [f for f, _ in s.starts(tick, HEADON, previous)]
    shifted = np.concatenate([previous.warm_start.facets[:, :, 1:], previous.warm_start.facets[:, :, -1:]], axis=2)
    assert np.array_equal(starts[0], shifted)
    base, first, second = starts[1:4]

    def bits(facets):  # a facet index's sign bits: (north, east, down)
        return np.stack([(facets >> 2) & 1, (facets >> 1) & 1, facets & 1], axis=-1)

    for alt in (first, second):
        changed = np.any(bits(alt) != bits(base), axis=(0, 1, 2))
        assert not changed[0] and not changed[1], changed  # north and east as the path has them
    assert np.all(bits(first)[..., 2] != bits(second)[..., 2])  # one over, one under
    assert len(s.starts(tick, HEADON, None)) == len(starts) - 1  # no previous plan: no shifted start
    renamed = Problem(HEADON.x0, HEADON.goal_ned_m, (Intruder("other", *[getattr(HEADON.intruders[0], k) for k in
                                                                         ("pos_ned_m", "vel_ned_m_s", "radius_m",
                                                                          "max_speed_m_s")]),))
    assert len(s.starts(s.tick_qp(renamed), renamed, previous)) == len(starts) - 1  # another intruder


def test_each_facet_is_one_bound_of_a_shared_row():
    """Facets a and -a share a row: a's lower bound or -a's upper bound; a plan meets the QP's
    obstacle rows exactly when it is on the chosen facet's side of each step's half-space."""
    s = solver("cmpc")
    tick = s.tick_qp(HEADON)
    lay = s.layout
    obs = slice(lay.row_obs, lay.m)
    rng = np.random.default_rng(7)
    for f in range(8):
        facets = np.full((1, 1, lay.N), -1)
        facets[0, 0, 3] = f
        lo, hi = tick.bounds(facets)
        assert np.isfinite(np.r_[lo[obs], hi[obs]]).sum() == 1  # one bound of one row switched on
        for _ in range(20):
            v = rng.normal(0.0, 3.0, lay.n)
            row = (lay.A @ v * lay.scale)[obs]
            inside_rows = bool(np.all(row >= lo[obs] - 1e-12) and np.all(row <= hi[obs] + 1e-12))
            p = tick.positions(v)[0, 3]  # step 4 of the contingency horizon
            assert inside_rows == bool(FACETS[f] @ p >= tick.rhs[0, 0, 3, f]), f


def test_two_intruders_on_one_row_keep_the_tighter_bound():
    """Intruders share the obstacle rows: two facets on the same side of a row keep the larger lower
    bound, opposite sides give both bounds."""
    two = Problem(np.zeros(8), np.array([2.0, 2.0, 0.0]), HEADON.intruders + (
        Intruder("i2", np.array([2.5, 2.0, 0.0]), np.array([-0.7, -0.7, 0.0]), 0.3, 2.0),))
    s = solver("cmpc")
    tick = s.tick_qp(two)
    lay = s.layout
    facets = np.full((1, 2, lay.N), -1)
    facets[0, :, 5] = 0
    lo, _ = tick.bounds(facets)
    row = lay.row_obs + 5 * 4
    assert lo[row] == pytest.approx(max(tick.rhs_v[0, 0, 5, 0], tick.rhs_v[0, 1, 5, 0]) * lay.scale[row])
    facets[0, 1, 5] = 7  # the opposite facet of the same row: its upper bound
    lo, hi = tick.bounds(facets)
    assert lo[row] == pytest.approx(tick.rhs_v[0, 0, 5, 0] * lay.scale[row])
    assert hi[row] == pytest.approx(-tick.rhs_v[0, 1, 5, 7] * lay.scale[row])


def test_an_encounter_solves_the_same_wherever_it_happens():
    """The QP is relative to the ownship: the same encounter 40 m higher and 150 m away gives the
    same plan, moved. (The intruder comes a little off the diagonal and from a little above: in
    the exactly symmetric head-on, passing left or right, over or under cost the same, and which of
    the tied plans a search returns can follow the last bit of rounding.)"""
    offset = np.array([100.0, -110.0, -40.0])

    def moved(p: Problem) -> Problem:
        x0 = p.x0.copy()
        x0[:3] += offset
        return Problem(x0, p.goal_ned_m + offset, tuple(
            Intruder(i.id, i.pos_ned_m + offset, i.vel_ned_m_s, i.radius_m, i.max_speed_m_s) for i in p.intruders))

    here, there = solver("cmpc"), solver("cmpc")
    up = Problem(np.r_[0.0, 0.0, -10.0, np.zeros(5)], HEADON.goal_ned_m + [0.0, 0.0, -10.0],
                 (Intruder("i1", np.array([2.0, 1.7, -10.2]), np.array([-0.7, -0.6, 0.05]), 0.3, 2.0),))
    a, b = here.solve(up), there.solve(moved(up))  # 10 m up: the floor (0.5 m) far below in both
    for _ in range(6):  # a few ticks, each from the last plan
        assert a.status == b.status == "optimal" and a.stats.nodes == b.stats.nodes
        assert a.u0 == pytest.approx(b.u0, abs=1e-9) and a.cost == pytest.approx(b.cost, rel=1e-9)
        for ha, hb in zip(a.horizons, b.horizons, strict=True):
            assert hb.x[:, :3] - offset == pytest.approx(ha.x[:, :3], abs=1e-8)
        up = Problem(a.horizons[0].x[1], up.goal_ned_m, tuple(
            Intruder(i.id, i.pos_ned_m + 0.1 * i.vel_ned_m_s, i.vel_ned_m_s, i.radius_m, i.max_speed_m_s)
            for i in up.intruders))
        a, b = here.solve(up, a), there.solve(moved(up), b)


# --- the recovery and the sparse reference layout -------------------------------------------

def test_the_sparse_layout_solved_by_osqp_is_the_condensed_qp():
    """The reference formulation the benchmarks give OSQP (states kept as variables) has the
    condensed QP's optimum for the same facets."""
    import osqp

    s = solver("cmpc")
    plan = s.solve(HEADON)
    tick = s.tick_qp(HEADON)
    c = s.cfg
    lay = QpLayout(s.model, len(s.horizons), c.horizon_steps, s.obstacle_horizons, len(HEADON.intruders),
                   tuple(h.weight for h in s.horizons), c.state_weights, c.input_weights)
    q, const = lay.linear_cost(tick.x_ref, tick.u_ref)
    lo, hi = lay.l0.copy(), lay.u0.copy()
    lay.dynamics_bounds(lo, hi, tick.x0)
    lay.state_upper(hi, 2, tick.floor)
    lay.obstacle_bounds(lo, hi, plan.warm_start.facets, tick.rhs)
    qp = osqp.OSQP()
    qp.setup(lay.P, q, lay.A, lo, hi, eps_abs=1e-9, eps_rel=1e-9, max_iter=200_000, polishing=True, verbose=False)
    res = qp.solve(raise_error=False)
    assert str(res.info.status) == "solved"
    assert res.info.obj_val + const == pytest.approx(plan.cost, rel=1e-6)


def test_a_recovery_is_the_exact_optimum_of_its_soft_qp():
    """The soft QP solved by the dual active set: every row met, and the optimum OSQP finds for it."""
    s = solver("cmpc")
    inside = Problem(np.zeros(8), np.array([1.0, 0.0, 0.0]),
                     (Intruder("on-top", np.array([0.3, 0.0, 0.0]), np.zeros(3), 0.3, 2.0),))
    tick = s.tick_qp(inside)
    recovery = s.recovery
    soft = recovery._workspace()
    st = soft.tick(tick)
    facets = s.starts(tick, inside, None)[0][0]
    cost, pos, z, _ = recovery._solve(soft, st, facets)
    lo = recovery._lo / soft.scale
    rows = soft.A @ z
    assert np.all(rows >= np.where(np.isfinite(lo), lo, -np.inf) - 1e-7)
    assert np.all(rows <= st.hi / soft.scale + 1e-7)
    slack = z[soft.n:].reshape(soft.k_obs, soft.N)
    assert slack.max() > 0.2  # it starts inside: it must intrude
    # the same QP by OSQP (an independent method), to a tight tolerance: the same optimum
    import osqp
    import scipy.sparse as sp

    lay = s.layout
    H = sp.block_diag([lay.H, 2 * soft.quadratic * sp.identity(soft.ns)]).tocsc()
    f = np.concatenate([tick.f, np.full(soft.ns, soft.penalty)])
    assert 0.5 * z @ (H @ z) + f @ z + tick.const == pytest.approx(cost, rel=1e-9)
    ref = osqp.OSQP()
    ref.setup(H, f, sp.csc_matrix(soft.A), np.where(np.isfinite(lo), lo, -1e20), np.minimum(st.hi / soft.scale, 1e20),
              eps_abs=1e-10, eps_rel=1e-10, max_iter=500_000, polishing=True, verbose=False)
    res = ref.solve(raise_error=False)
    assert str(res.info.status) == "solved"
    assert res.info.obj_val + tick.const == pytest.approx(cost, rel=1e-7)
    assert res.x[:soft.n] == pytest.approx(z[:soft.n], abs=1e-4)


def test_a_recovery_with_no_time_left_gives_the_previous_contingency():
    import time

    # a tick inside the region (every plan infeasible) with no time left for the recovery: the
    # previous plan's contingency, not a late recovery
    ctl = Controller(BASE, "cmpc")
    assert ctl.step(HEADON.x0, HEADON.goal_ned_m, HEADON.intruders).fallback is None
    inside = (Intruder("on-top", HEADON.x0[:3] + np.array([0.1, 0.0, 0.0]), np.zeros(3), 0.3, 2.0),)
    d = ctl.step(HEADON.x0, HEADON.goal_ned_m, inside, until=time.perf_counter())
    assert d.fallback == "previous-contingency"
    assert ctl.step(HEADON.x0, HEADON.goal_ned_m, inside).fallback == "recovery"  # with time, the recovery



def test_a_tree_that_outgrows_its_storage_grows_and_finds_the_same_optimum():
    from fc.cmpc.search import Search

    s = solver("cmpc", ("constant-velocity", "ballistic"))
    problem = Problem(np.zeros(8), np.array([2.0, 2.0, 0.0]), HEADON.intruders + (
        Intruder("i2", np.array([2.0, 0.0, 0.0]), np.array([-0.5, 0.5, 0.0]), 0.3, 2.0),))
    roomy = s.solve(problem)
    tick = s.tick_qp(problem)
    s.search = Search(s.layout, s.cfg.exact_gap, tree_nodes=8)
    cramped = s.solve(problem)
    small = s.search.tree((len(s.obstacle_horizons), 2, s.layout.N))
    assert small.parent.shape[0] > 8 and cramped.stats.nodes == roomy.stats.nodes > 8
    assert cramped.status == roomy.status == "optimal" and cramped.cost == pytest.approx(roomy.cost, rel=1e-12)
    assert np.array_equal(cramped.warm_start.facets, roomy.warm_start.facets) and tick.n_intruders == 2


def test_a_search_paused_anywhere_is_the_same_search():
    """Cut into clock slices of a few QPs (as a deadline does) or run in one go, the search solves
    the same QPs in the same order: the same plan, node count and bound."""
    s = solver("cmpc", ("constant-velocity", "ballistic"))
    rng = np.random.default_rng(11)
    for trial in range(6):  # 2 to 4 intruders: searches that outlast the limits below
        intruders = tuple(Intruder(f"i{j}", rng.uniform(0.5, 2.5, 3) * [1, 1, 0.2], rng.uniform(-0.8, 0.8, 3)
                                   * [1, 1, 0.2], 0.3, 2.0) for j in range(2 + trial % 3))
        problem = Problem(np.zeros(8), np.array([2.0, 2.0, 0.0]), intruders)
        tick = s.tick_qp(problem)
        for limit in (30, 61, 150):
            whole = s.search.run(tick, s.starts(tick, problem, None), Budget(max_nodes=limit))
            sliced = s.search.run(tick, s.starts(tick, problem, None),
                                  Budget(max_nodes=limit, deadline=time.perf_counter() + 3600.0))
            assert (sliced.nodes, sliced.status, sliced.cost, sliced.lower) == \
                (whole.nodes, whole.status, whole.cost, whole.lower)
            assert whole.nodes <= limit


def test_a_search_cut_before_its_root_has_a_plan_but_no_gap():
    """Settling the starts can use a small budget up: the plan is flown, its gap unknown (None, not
    infinite), and the plan message that carries it encodes."""
    from broadcast import wire

    s = solver("cmpc", fast_max_nodes=2)
    plan = s.solve(HEADON, solver="fast")
    assert plan.found and plan.status == "feasible" and plan.stats.gap is None
    msg = wire.PlanMessage("own", 1, plan.status, None, plan.stats.solve_ms, (0.0, 0.0, 0.25), (2.0, 2.0, 0.0), None,
                           (), plan.stats.solver, plan.stats.gap, plan.stats.nodes)
    assert wire.decode_plan(msg.encode()).gap is None


def test_inputs_that_are_not_numbers_never_reach_the_solver():
    ctl = Controller(BASE, "cmpc")
    good = ctl.step(HEADON.x0, HEADON.goal_ned_m, HEADON.intruders)
    assert good.fallback is None
    bad_state = HEADON.x0.copy()
    bad_state[4] = math.nan
    d = ctl.step(bad_state, HEADON.goal_ned_m, HEADON.intruders)
    assert d.fallback == "previous-contingency" and np.all(np.isfinite(d.u))
    d = ctl.step(HEADON.x0, np.array([2.0, math.inf, 0.0]), HEADON.intruders)
    assert d.fallback is not None and np.all(np.isfinite(d.u))
    ghost = Intruder("ghost", np.array([1.0, math.nan, 0.0]), np.zeros(3), 0.3, 2.0)
    d = ctl.step(HEADON.x0, HEADON.goal_ned_m, HEADON.intruders + (ghost,))
    assert d.fallback is None and d.plan.warm_start.intruder_ids == ("i1",)
    assert ctl.rejected == {"state": 1, "goal": 1, "intruder": 1}
    assert np.isfinite(d.plan.cost) and all(np.all(np.isfinite(h.x)) for h in d.plan.horizons)


def test_a_region_grows_with_its_tracker_covariance_and_the_search_still_finds_the_optimum():
    """k sigma of where the intruder may be (its state's covariance carried at constant velocity over
    the horizon, the axes' sigmas summed) is added to each step's radius; the grown regions are
    ordinary ones to the branch and bound: its optimum is SCIP's."""
    from fc.cmpc.predictors import position_sigma_along

    cov = np.zeros((3, 2, 2))
    cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 0], cov[:, 1, 1] = 0.01, 0.002, 0.002, 0.004
    (i,) = HEADON.intruders
    tracked = Problem(HEADON.x0, HEADON.goal_ned_m, (dataclasses.replace(i, cov=cov),))
    plain = solver("mpc", horizon_steps=12)
    grown = solver("mpc", horizon_steps=12, tracker="kalman", uncertainty_sigmas=2.0)
    base = plain.tick_qp(tracked).radii[0]
    assert np.array_equal(grown.tick_qp(HEADON).radii[0], base)        # no covariance: as the paper's
    extra = grown.tick_qp(tracked).radii[0] - base
    t = np.arange(13) * BASE.dt_s
    assert extra == pytest.approx(2.0 * position_sigma_along(cov, t))
    assert np.all(np.diff(extra) > 0) and extra[0] == pytest.approx(2.0 * 3 * 0.1)  # 2 sigma on each axis
    assert extra[-1] == pytest.approx(2.0 * 3 * math.sqrt(0.01 + 2 * 1.2 * 0.002 + 1.2 ** 2 * 0.004))
    plan = grown.solve(tracked)
    assert plan.status == "optimal"
    check_plan(grown, plan)
    value, status = scip_optimum(grown, tracked, time_limit_s=120.0)
    assert status in ("optimal", "gaplimit") and plan.cost == pytest.approx(value, rel=1e-4)
    assert plan.cost > plain.solve(tracked).cost  # the larger region costs more to keep out of


def test_a_thrust_delay_plans_with_the_thrust_in_force_and_the_search_still_finds_the_optimum():
    """With thrust_delay_s each step's first moments fly the previous thrust (u_prev before u_0):
    every horizon obeys that model, and the branch and bound still finds SCIP's optimum."""
    delayed = solver("mpc", horizon_steps=12, thrust_delay_s=0.021)
    m = delayed.model
    assert m.delayed and not solver("mpc").model.delayed
    climbing = dataclasses.replace(HEADON, u_prev=m.u_hover + np.array([0.0, 0.0, 0.2]))
    plan = delayed.solve(climbing)
    assert plan.status == "optimal"
    for h in plan.horizons:
        prev = np.vstack([climbing.u_prev, h.u[:-1]])
        for t in range(12):
            assert m.step(h.x[t], h.u[t], prev[t]) == pytest.approx(h.x[t + 1], abs=1e-9)
    value, status = scip_optimum(delayed, climbing, time_limit_s=120.0)
    assert status in ("optimal", "gaplimit") and plan.cost == pytest.approx(value, rel=1e-4)
    # the thrust still rising from the last command carries the plan up in its first step
    assert plan.horizons[0].x[1, 5] < delayed.solve(HEADON).horizons[0].x[1, 5]


@pytest.mark.parametrize("disturbance", [None, np.array([0.4, -0.3, 0.5])])
def test_the_condensed_qp_is_the_rollout_with_a_delay_and_a_disturbance(disturbance):
    """The QP's objective at a plan's inputs (its Gamma, its free response of x_0, u_prev and d) is
    the cost of the states the model steps through: the two descriptions of the plan agree."""
    s = solver("cmpc", horizon_steps=12, thrust_delay_s=0.021)
    problem = dataclasses.replace(HEADON, u_prev=s.model.u_hover + np.array([0.05, -0.02, 0.1]),
                                  disturbance=disturbance)
    plan = s.solve(problem)
    tick, lay = s.tick_qp(problem), s.layout
    v = np.concatenate([plan.u0] + [h.u[1:].ravel() for h in plan.horizons])
    assert 0.5 * v @ lay.H @ v + tick.f @ v + tick.const == pytest.approx(plan.cost, rel=1e-9)
    m = s.model
    for h in plan.horizons:
        prev = np.vstack([problem.u_prev, h.u[:-1]])
        push = np.zeros(8) if disturbance is None else m.Bd @ disturbance
        for t in range(12):
            assert m.step(h.x[t], h.u[t], prev[t]) + push == pytest.approx(h.x[t + 1], abs=1e-9)
