"""`cmpc bench --only physics`: the vehicle's fixed-step core against scipy's solve_ivp on the same model."""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from ground.bench.section import Section, Size, timed
from sitl import dynamics
from sitl.config import VehicleConfig
from sitl.vehicle import Vehicle


def bench_physics(cfg: VehicleConfig, size: Size) -> Section:
    """Real-time factor of the fixed-step core against a per-step ``solve_ivp`` of the same model."""
    s = Section(f"physics: one vehicle at {cfg.simulation.physics_rate_hz} Hz")
    rate = cfg.simulation.physics_rate_hz
    dt = cfg.physics_dt_s
    p = dynamics.param_vector(cfg)
    hover_w = np.full(4, np.sqrt(cfg.hover_thrust) * cfg.rotor_speed_max_rad_s)
    x0 = dynamics.initial_state([0.0, 0.0, -10.0], rotor_speed_rad_s=hover_w[0])
    sim_s = size.pick(30.0, 5.0, 0.5)
    ivp_s = size.pick(2.0, 0.5, 0.05)

    def vehicle(mode: str) -> Vehicle:
        v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
        if mode == "attitude":
            v.set_attitude_target([1.0, 0.0, 0.0, 0.0], cfg.hover_thrust)
        v.step(rate)  # compile and settle outside the timing
        return v

    v = vehicle("attitude")
    rtf_batch = sim_s / timed(lambda: v.step(int(sim_s * rate)))
    v = vehicle("attitude")

    def one_by_one() -> None:
        for _ in range(int(sim_s * rate)):
            v.step(1)

    rtf_single = sim_s / timed(one_by_one)
    v = vehicle("position")
    rtf_position = sim_s / timed(lambda: v.step(int(sim_s * rate)))

    # The bare model, no controller: our RK4 kernel and solve_ivp on the same derivative.
    dynamics.rk4_step(x0, hover_w, p, dt)

    def rk4_loop() -> None:
        x = x0
        for _ in range(int(sim_s * rate)):
            x, _ = dynamics.rk4_step(x, hover_w, p, dt)

    rtf_rk4 = sim_s / timed(rk4_loop)

    def ivp_loop() -> None:
        x = x0
        for _ in range(int(ivp_s * rate)):
            x = solve_ivp(lambda _t, y: dynamics.derivative(y, hover_w, p), (0.0, dt), x).y[:, -1]

    rtf_ivp = ivp_s / timed(ivp_loop)

    s.add("rtf_core_batch", "fixed-step core + inner loop, batched steps (x real time)", rtf_batch, "{:.0f}")
    s.add("rtf_core_single", "fixed-step core + inner loop, one step per call (x real time)", rtf_single,
          "{:.0f}")
    s.add("rtf_core_position", "  ... in position hold (100 Hz hold controller) (x real time)", rtf_position,
          "{:.0f}")
    s.add("rtf_rk4_model", "bare model, our RK4 step per call (x real time)", rtf_rk4, "{:.0f}")
    s.add("rtf_solve_ivp_model", "bare model, scipy solve_ivp per step (x real time)", rtf_ivp, "{:.2f}")
    s.add("ratio_rk4_vs_solve_ivp", "ratio: our RK4 step / solve_ivp step", rtf_rk4 / rtf_ivp, "{:.0f}x")
    s.add("ratio_core_single_vs_solve_ivp", "ratio: closed-loop core (one step per call) / solve_ivp",
          rtf_single / rtf_ivp, "{:.0f}x")
    s.rows.append(("target", "core >= 200x real time"))
    return s
