"""The controller's model: exact discretization, hover equilibrium, and agreement with the vehicle."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fc.cmpc.config import ConfigError, load_cmpc_config
from fc.cmpc.model import build_model, continuous
from sitl.identify import identify_attitude_tau, identify_thrust_tau


@pytest.fixture(scope="module")
def ccfg():
    return load_cmpc_config()


def test_zero_order_hold_matches_integrating_the_continuous_model(ccfg):
    m = build_model(ccfg)
    ac, bc, cc = continuous(ccfg)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x, u = rng.normal(size=8), rng.normal(size=3)
        sol = solve_ivp(lambda _t, y, u=u: ac @ y + bc @ u + cc, (0, ccfg.dt_s), x, rtol=1e-12, atol=1e-12)
        assert m.step(x, u) == pytest.approx(sol.y[:, -1], abs=1e-9)


def test_hover_at_the_goal_is_an_equilibrium(ccfg):
    m = build_model(ccfg)
    for goal in ([0, 0, 0], [2.0, -3.0, -10.0]):
        x_ref = m.x_ref(goal)
        assert m.step(x_ref, m.u_hover) == pytest.approx(x_ref, abs=1e-12)
    assert m.u_hover[2] == pytest.approx(0.25)


def test_signs_match_the_vehicle_frames(ccfg):
    m = build_model(ccfg)
    hover = m.u_hover
    east = m.step(np.zeros(8), hover + [0.1, 0, 0])  # roll right
    north = m.step(np.zeros(8), hover + [0, -0.1, 0])  # pitch nose down
    up = m.step(np.zeros(8), hover + [0, 0, 0.1])
    assert east[6] > 0 and m.step(east, hover + [0.1, 0, 0])[4] > 0
    assert m.step(north, hover + [0, -0.1, 0])[3] > 0
    assert up[5] < 0


def test_model_constants_agree_with_the_simulated_vehicle(ccfg, cfg):
    # tau is identified on the real (nonlinear) vehicle, as the controller issue requires.
    tau = identify_attitude_tau(cfg)
    assert ccfg.attitude_tau_s == pytest.approx(tau, rel=0.2)
    # the lift follows the rotors within a quarter of a control step (instant in the model by default)
    thrust_tau = identify_thrust_tau(cfg)
    assert thrust_tau == pytest.approx(cfg.motors.time_constant_s, rel=0.3) and thrust_tau < 0.25 * ccfg.dt_s
    assert ccfg.ownship_radius_m == cfg.airframe.collision_radius_m
    assert ccfg.max_thrust_to_weight == cfg.airframe.max_thrust_to_weight
    assert ccfg.gravity_m_s2 == cfg.simulation.gravity_m_s2
    assert ccfg.linear_drag_per_mass_1_s == pytest.approx(cfg.airframe.linear_drag_kg_s[0] / cfg.airframe.mass_kg,
                                                          rel=1e-3)


def test_bad_configs_name_the_key(tmp_path, ccfg):
    from fc.cmpc.config import DEFAULT_CMPC_CONFIG

    text = DEFAULT_CMPC_CONFIG.read_text()
    for old, new, msg in [("gamma = 1.1", "gamma = 0.5", r"\[obstacles\] gamma: must be within"),
                          ("gamma = 1.1", "", r"\[obstacles\] gamma: missing key"),
                          ('clearance = "euclidean"', 'clearance = "l2"', "clearance: expected one of"),
                          ("horizon_steps = 30", "horizon_steps = 30.5", "horizon_steps: expected an integer"),
                          ("dt_s = 0.1", "dt_s = 0.1\nfoo = 1", r"\[model\] foo: unknown key"),
                          ("exact_gap = 1e-4", "exact_gap = 1e-4\neps_abs = 5e-4", r"\[solver\]: eps_abs: retired")]:
        path = tmp_path / "c.toml"
        path.write_text(text.replace(old, new, 1))
        with pytest.raises(ConfigError, match=msg):
            load_cmpc_config(path)
    with pytest.raises(ConfigError, match="unknown key"):
        ccfg.replace({"nope": 1})
    with pytest.raises(ConfigError, match="osqp_rho: retired"):
        ccfg.replace({"osqp_rho": 10.0})


def test_a_thrust_delay_flies_the_previous_thrust_first_then_the_new_one(ccfg):
    from fc.cmpc.model import predict

    delay = 0.021
    cfg = ccfg.replace({"thrust_delay_s": delay})
    m, plain = build_model(cfg), build_model(ccfg)
    rng = np.random.default_rng(3)
    x, u, u_prev = rng.normal(0.0, 0.3, 8), plain.u_hover + rng.normal(0.0, 0.1, 3), plain.u_hover + [0.0, 0.0, 0.1]
    first = np.array([u[0], u[1], u_prev[2]])  # the tilt commands act at once, the thrust after the delay
    expected = predict(ccfg, predict(ccfg, x, first, delay), u, ccfg.dt_s - delay)
    assert m.step(x, u, u_prev) == pytest.approx(expected, abs=1e-12)
    assert m.step(x, u, u) == pytest.approx(plain.step(x, u), abs=1e-12)  # a held thrust: no delay to see
    assert not m.B1[:, :2].any() and m.B1[5, 2] < 0  # only the thrust is delayed
