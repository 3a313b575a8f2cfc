"""`cmpc bench --only gamma`: the paper's radius growth and the one-step reachability check on the head-on."""

from __future__ import annotations

import numpy as np

from ground.bench.section import Section, Size
from sitl.config import VehicleConfig
from sitl.vehicle import Vehicle


def _fly_headon(vcfg: VehicleConfig, ccfg, ticks: int = 50) -> tuple[int, float, int]:
    """The paper's head-on encounter flown by the simulated vehicle (nonlinear, 400 Hz inner loops)
    under the CMPC at 10 Hz: (fallback ticks, minimum centre distance m, infeasible solves)."""
    from fc.cmpc.controller import Controller
    from fc.cmpc.predictors import Intruder
    from fc.core import attitude_command, measured_state
    from sitl import quat

    base = np.array([0.0, 0.0, -10.0])
    v = Vehicle(vcfg, spawn_ned_m=base, airborne=True)
    ctl = Controller(ccfg, "cmpc", ("constant-velocity",))
    ctl.warm_up()
    pos, vel = base + [2.0, 2.0, 0.0], np.array([-0.7, -0.7, 0.0])
    steps = int(round(ccfg.dt_s * vcfg.simulation.physics_rate_hz))
    min_dist, infeasible = np.inf, 0
    for _ in range(ticks):
        x0 = measured_state(v.position, v.velocity, v.euler)
        d = ctl.step(x0, base + [2.0, 2.0, 0.0], (Intruder("i", pos.copy(), vel, 0.3, 2.0),))
        infeasible += d.plan.status == "infeasible" or (d.fallback is not None and d.plan.status == "fallback")
        roll, pitch, yaw, thrust = attitude_command(d.u, ccfg.hover_thrust, vcfg.hover_thrust)  # as cmpc fc sends it
        v.set_attitude_target(quat.from_euler(*np.radians([roll, pitch, yaw])), thrust)
        for _ in range(steps):
            v.step(1)
            pos = pos + vel / vcfg.simulation.physics_rate_hz
            min_dist = min(min_dist, float(np.linalg.norm(v.position - pos)))
    return ctl.fallbacks, min_dist, infeasible


def bench_gamma(cfg: VehicleConfig, size: Size) -> Section:
    """Is the paper's radius growth (gamma) still needed when the one-step reachability check is on?"""
    from fc.cmpc.config import load_cmpc_config

    s = Section("gamma and the reachability check: head-on, CMPC flying the simulated vehicle (fallback ticks, "
                "min distance; collision below 0.6 m)")
    ccfg = load_cmpc_config()
    for label, over in (("gamma 1.1, check off (default)", {}), ("gamma 1.0, check off", {"gamma": 1.0}),
                        ("gamma 1.0, check on", {"gamma": 1.0, "reachability_margin": True}),
                        ("gamma 1.1, check on", {"reachability_margin": True}),
                        ("gamma 1.0, l1 clearance, check off", {"gamma": 1.0, "clearance": "l1"}),
                        ("gamma 1.1, l1 clearance (the paper)", {"clearance": "l1"})):
        fallbacks, dist, _ = _fly_headon(cfg, ccfg.replace(over), size.pick(60, 40, 5))
        key = label.split(" (")[0].replace(" ", "_").replace(",", "").replace(".", "")
        s.add(f"{key}_fallbacks", f"{label}: fallbacks, min distance m", fallbacks, "{:.0f}")
        s.rows[-1] = (s.rows[-1][0], f"{fallbacks}, {dist:.3f}")
        s.values[f"{key}_min_distance_m"] = dist
    return s
