"""Offset-free MPC: the disturbance estimate, the reference that holds the goal against it, and
the vehicle held on the goal in a steady wind."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fc.cmpc.config import load_cmpc_config
from fc.cmpc.controller import horizons_for
from fc.cmpc.disturbance import DisturbanceObserver
from fc.cmpc.model import build_model, predict
from fc.cmpc.solver import CmpcSolver, Problem
from fc.core import ControlCore
from ground.scenario.lockstep import run_fast
from ground.scenario.spec import Scenario, Variant
from sitl.config import Wind, load_vehicle_config

CFG = load_cmpc_config()
MODEL = build_model(CFG)


@pytest.mark.parametrize("delay", [0.0, 0.021])
def test_the_reference_is_a_steady_state_against_the_disturbance(delay):
    """At rest the input is held (u_prev = u): with a thrust delay the whole step's thrust holds it."""
    m = build_model(CFG.replace({"thrust_delay_s": delay}))
    d = np.array([-1.2, 0.5, 0.3])
    x, u = m.reference(np.array([1.0, 2.0, -3.0]), d)
    assert m.step(x, u, u) + m.Bd @ d == pytest.approx(x, abs=1e-12)
    assert m.reference(np.zeros(3), np.zeros(3))[1] == pytest.approx(m.u_hover, abs=1e-12)  # no push: hover
    assert x[3:6] == pytest.approx(np.zeros(3))                       # at rest
    assert x[7] == pytest.approx(d[0] / CFG.gravity_m_s2)             # pitched up into a wind from the north...
    assert u[2] == pytest.approx(CFG.hover_thrust * (1 + d[2] / CFG.gravity_m_s2))  # ...more thrust against a push down
    x0, u0 = MODEL.reference(np.zeros(3))
    assert not x0.any() and u0 == pytest.approx(MODEL.u_hover)


def _fly_the_model(cfg, obs, d_true, ticks=60, stale_every=0):
    """The vehicle as the model (the command landing 30 ms after its measurement, its thrust a
    thrust delay after that), the observer fed each tick; every ``stale_every``-th measurement is
    the one before again."""
    delay = cfg.thrust_delay_s
    x, u_before, rng = np.zeros(8), MODEL.u_hover.copy(), np.random.default_rng(1)
    seen, seen_at = x, 0.0
    for k in range(ticks):
        if not (stale_every and k % stale_every == stale_every - 1):
            seen, seen_at = x, k * 0.1
        obs.observe(seen, seen_at)
        u = MODEL.u_hover + rng.normal(0.0, 0.05, 3)  # any inputs: the prediction holds them
        obs.commanded(seen, seen_at, u_before, 0.03, u)
        x = predict(cfg, x, u_before, 0.03, d_true)
        x = predict(cfg, x, np.array([u[0], u[1], u_before[2]]), delay, d_true)
        x = predict(cfg, x, u, 0.07 - delay, d_true)
        u_before = u
    return obs


@pytest.mark.parametrize("delay", [0.0, 0.021])
def test_the_estimate_converges_on_the_model_with_a_constant_disturbance(delay):
    """On the model itself each tick's error shrinks by (1 - gain): the estimate is the disturbance,
    and the position lands where predicted (no error of our own)."""
    cfg = CFG.replace({"disturbance_gain": 0.3, "thrust_delay_s": delay})
    d_true = np.array([0.8, -0.6, 0.2])
    obs = _fly_the_model(cfg, DisturbanceObserver(cfg), d_true)
    assert obs.estimate == pytest.approx(d_true, abs=1e-6)
    assert obs.updates == 59 and obs.error_m < 2.5e-3  # the first misses, before the estimate, still weigh in


def test_a_stale_measurement_is_not_compared_with_the_commands_since():
    """Telemetry that repeats a measurement (every third here): the comparison starts over instead
    of pairing it with a later command's history, so the estimate is still the disturbance."""
    cfg = CFG.replace({"disturbance_gain": 0.3, "thrust_delay_s": 0.021})
    d_true = np.array([0.8, -0.6, 0.2])
    obs = _fly_the_model(cfg, DisturbanceObserver(cfg), d_true, ticks=120, stale_every=3)
    assert obs.estimate == pytest.approx(d_true, abs=1e-4) and obs.error_m < 5e-3  # paired wrongly: ~2 cm
    assert obs.updates < 80  # the comparisons around each stale one were left out


def test_the_estimate_is_bounded_and_survives_bad_measurements():
    cfg = CFG.replace({"disturbance_gain": 1.0, "disturbance_max_m_s2": 2.0})
    core = ControlCore(cfg, "mpc", ("constant-velocity",), deadline_ms=None)
    hover = np.zeros(8)
    core.tick(hover, np.zeros(3), [], measured_at_s=0.0)
    fast = hover.copy()
    fast[3] = 5.0  # 5 m/s in 0.1 s: a 50 m/s^2 push, more than any wind
    tick = core.tick(fast, np.zeros(3), [], measured_at_s=0.1)
    assert np.linalg.norm(tick.disturbance) == pytest.approx(2.0)
    lost = core.tick(np.full(8, np.nan), np.zeros(3), [], measured_at_s=0.2)
    assert lost.disturbance == pytest.approx(tick.disturbance)      # kept, not NaN, and the fallback flies
    again = core.tick(hover, np.zeros(3), [], measured_at_s=0.3)     # compared with nothing: unchanged
    assert again.disturbance == pytest.approx(tick.disturbance)
    # the next is compared with that one: hover measured where the model (pushed by the estimate)
    # put the vehicle elsewhere, so the estimate moves back by the whole residual (gain 1)
    x = predict(cfg, hover, again.u, 0.1, again.disturbance)
    back = core.tick(hover, np.zeros(3), [], measured_at_s=0.4).disturbance
    assert back == pytest.approx(again.disturbance + (hover[3:6] - x[3:6]) / 0.1)


def test_a_position_glitch_counts_as_a_bounded_miss():
    from fc.cmpc.disturbance import MAX_MISS_M

    obs = DisturbanceObserver(CFG.replace({"ownship_error_sigmas": 1.0}))
    hover = np.zeros(8)
    obs.observe(hover, 0.0)
    obs.commanded(hover, 0.0, MODEL.u_hover, 0.0, MODEL.u_hover)
    jumped = hover.copy()
    jumped[0] = 10.0  # an estimator reset moves the position 10 m
    obs.observe(jumped, 0.1)
    assert obs.error_m == pytest.approx(MAX_MISS_M)


def test_without_the_switch_nothing_changes_and_a_zero_estimate_plans_as_the_model():
    core = ControlCore(CFG, "mpc", ("constant-velocity",), deadline_ms=None)
    assert core.observer is None and core.tick(np.zeros(8), np.ones(3), []).disturbance is None
    solver = CmpcSolver(CFG, horizons_for("cmpc", ("constant-velocity",), CFG))
    x0, goal = np.array([0.0, 0.0, -1.0, 0.5, 0.0, 0.0, 0.0, 0.0]), np.array([3.0, 1.0, -1.0])
    plain = solver.solve(Problem(x0, goal))
    zero = solver.solve(Problem(x0, goal, disturbance=np.zeros(3)))
    assert zero.u0 == pytest.approx(plain.u0, abs=1e-12) and zero.cost == pytest.approx(plain.cost, rel=1e-12)
    # a disturbance is planned against: a push east is met by rolling west at once
    pushed = solver.solve(Problem(x0, goal, disturbance=np.array([0.0, 1.5, 0.0])))
    assert pushed.u0[0] < plain.u0[0] - 0.05


START, GOAL = np.array([0.0, 0.0, -10.0]), np.array([4.0, 0.0, -10.0])
MPC = Variant("mpc", "mpc", "constant-velocity")


def _hover_in_wind(gain: float):
    """Fly to the goal in a steady 3 m/s wind from the north-east; the final offset and estimate."""
    far = {"id": "far", "behavior": "line", "from": [100.0, 100.0, -10.0], "to": [101.0, 100.0, -10.0],
           "speed_m_s": 0.1, "radius_m": 0.3}
    scn = Scenario(Path("wind-test"), "wind-test", "", "", "loops", START, START, GOAL, 15.0, None, 15.0, (MPC,),
                   {"intruders": [far]})
    vcfg = dataclasses.replace(load_vehicle_config(), wind=Wind(speed_m_s=3.0, direction_deg=45.0))
    ticks = []
    t = run_fast(scn, MPC, vehicle_cfg=vcfg, cmpc_cfg=CFG.replace({"disturbance_gain": gain}),
                 on_tick=ticks.append).trajectory
    return float(np.linalg.norm(t.own_pos[-1] - GOAL)), ticks[-1].disturbance


def test_the_estimate_converges_on_a_constant_wind_in_lockstep_and_removes_the_offset():
    offset, _ = _hover_in_wind(0.0)
    assert offset > 0.3  # the model does not know the wind: the cost trades distance for tilt
    offset_free, d = _hover_in_wind(0.2)
    wind_from_ne = -3.0 * np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0])  # blowing to the south-west
    assert d == pytest.approx(CFG.linear_drag_per_mass_1_s * wind_from_ne, abs=0.1)  # the drag's push, k w
    assert offset_free < 0.03


def test_the_prediction_error_is_what_an_unknown_push_moves_the_vehicle_in_a_tick():
    """Without the estimate (gain 0) a constant push d the model does not know lands the vehicle
    about d dt^2 / 2 (L1) from where it predicted; on the model itself the error is zero."""
    cfg = CFG.replace({"ownship_error_sigmas": 1.0})
    d = np.array([0.8, -0.6, 0.0])
    for push, expected in ((d, 0.5 * np.abs(d).sum() * 0.1 ** 2), (np.zeros(3), 0.0)):
        obs, x, u = DisturbanceObserver(cfg), np.zeros(8), MODEL.u_hover.copy()
        for k in range(30):
            obs.observe(x, k * 0.1)
            obs.commanded(x, k * 0.1, u, 0.0, u)
            x = predict(cfg, x, u, 0.1, push)
        assert obs.estimate == pytest.approx(np.zeros(3))  # no estimate asked for
        assert obs.error_m == pytest.approx(expected, rel=0.05, abs=1e-12)


def test_the_regions_grow_by_our_own_prediction_error_a_tick_per_step():
    from tests.fc.test_cmpc_solver import HEADON

    grown = CmpcSolver(CFG.replace({"ownship_error_sigmas": 2.0}), horizons_for("cmpc", ("constant-velocity",), CFG))
    plain = CmpcSolver(CFG, horizons_for("cmpc", ("constant-velocity",), CFG))
    base = plain.tick_qp(HEADON).radii[0]
    assert np.array_equal(grown.tick_qp(HEADON).radii[0], base)  # no error measured yet: as the paper's
    erring = dataclasses.replace(HEADON, own_error_m=0.01)
    assert grown.tick_qp(erring).radii[0] - base == pytest.approx(2.0 * 0.01 * np.arange(CFG.horizon_steps + 1))


def test_the_robust_preset_is_every_piece_the_campaign_flies_and_an_unknown_one_is_refused():
    from fc.cmpc.config import PRESETS, ConfigError, load_cmpc_config
    from ground.scenario import flown

    assert PRESETS["robust"] == flown.ROBUST | flown.OWN_ERROR | flown.OFFSET_FREE | flown.THRUST_DELAY
    cfg = load_cmpc_config(preset="robust")
    assert {k: getattr(cfg, k) for k in PRESETS["robust"]} == PRESETS["robust"]
    assert load_cmpc_config(preset=None) == load_cmpc_config()  # the paper's CMPC: the file as it is
    with pytest.raises(ConfigError, match="--preset fastest: no such preset"):
        load_cmpc_config(preset="fastest")
