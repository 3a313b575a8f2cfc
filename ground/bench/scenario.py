"""`cmpc bench --only scenario`: the lockstep fast mode's real-time factor, and fast against the processes."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from ground.bench.section import Section, Size, never_or
from sitl.config import VehicleConfig
from sitl.vehicle import Vehicle


def bench_scenario(cfg: VehicleConfig, size: Size) -> Section:
    """`cmpc scenario`: the lockstep fast mode's real-time factor next to the physics alone, and
    the head-on encounter in fast mode next to the real process stack."""
    import tempfile
    from pathlib import Path

    from fc.cmpc.config import load_cmpc_config
    from ground.scenario import metrics
    from ground.scenario import spec as scenario
    from ground.scenario.lockstep import run_fast
    from ground.scenario.stack import run_sitl
    from ground.traffic.sim import STEP_S
    from sitl.autopilot import Autopilot, Mode

    s = Section("scenario: lockstep fast mode (real-time factor = simulated s / wall s) and fast vs sitl")
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    v.warm_up()
    ap = Autopilot(v)
    ap.offboard_attitude(0, [1.0, 0.0, 0.0, 0.0], cfg.hover_thrust)  # as in lockstep: OFFBOARD, attitude
    ap.set_mode(0, *Mode.OFFBOARD.value)
    chunk, sim_s = round(cfg.simulation.physics_rate_hz * STEP_S), 20.0
    best = math.inf
    for _ in range(3):  # best of 3, as the runs below
        t0 = time.perf_counter()
        for k in range(int(sim_s / STEP_S)):  # the lockstep loop's vehicle part: physics, commander
            if k % 5 == 0:
                ap.offboard_attitude(v.clock.t_us, [1.0, 0.0, 0.0, 0.0], cfg.hover_thrust)
            v.step(chunk)
            ap.update(v.clock.t_us)
        best = min(best, time.perf_counter() - t0)
    physics = sim_s / best
    s.add("physics_rtf", "physics only (vehicle + autopilot, 400 Hz): real-time factor", physics, "{:.0f}x")
    ccfg = load_cmpc_config()
    names = size.pick(("headon", "headon-divert", "hold-pass", "hold-ballistic", "hold-line"),
                      ("headon", "hold-line"), ("headon",))
    # A run is deterministic, so it is timed as the best of 3 (as timeit does: this VM's neighbours
    # slow single runs by up to 2x). The encounters are chaotic at the millimetre level and the cost
    # follows the path, so each CMPC run is also flown with seeded measurement noise (2 mm, 5 mm/s),
    # each noisy run timed the same way: the median of the clean run and the noisy ones says more
    # than one path does.
    noisy = dataclasses.replace(cfg, noise=dataclasses.replace(cfg.noise, position_m=0.002, velocity_m_s=0.005))
    worst = worst_median = np.inf
    for name in names:
        scn = scenario.load(name)
        for variant in (scenario.Variant("none", "none", "constant-velocity"), *scn.variants):
            def best(seed: int = 0, scn=scn, variant=variant) -> float:
                return max(run_fast(scn, variant, cmpc_cfg=ccfg, vehicle_cfg=noisy if seed else None, seed=seed)
                           .real_time_factor for _ in range(size.pick(3, 1)))

            rtf = best()
            key = f"{name}_{variant.slug}_rtf"
            s.add(key, f"{name}, {variant.slug}: real-time factor", rtf, "{:.1f}x")
            if variant.controller == "cmpc":
                band = [rtf] + [best(k) for k in range(1, size.pick(5, 2))]
                median = float(np.median(band))
                s.rows[-1] = (s.rows[-1][0], f"{rtf:.1f}x (and {len(band) - 1} with noise: median "
                              f"{median:.1f}x, {min(band):.1f}-{max(band):.1f}x)")
                worst, worst_median = min(worst, rtf), min(worst_median, median)
    s.add("cmpc_rtf_worst", "worst with the CMPC in the loop (target >= 20x), worst median / physics only",
          worst / physics, "{:.3f}")
    s.rows[-1] = (s.rows[-1][0], f"{worst:.1f}x, {worst_median:.1f}x / {physics:.0f}x "
                  f"({'met' if worst >= 20 else 'NOT met'})")
    scn = scenario.load("headon")
    variant = scn.variant("cmpc")
    fast = metrics.compute(run_fast(scn, variant, cmpc_cfg=ccfg).trajectory, ccfg.ownship_radius_m,
                           scenario="headon", controller=variant.slug, mode="fast")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(size.pick(3, 1)):
            run = run_sitl(scn, variant, Path(tmp) / str(k))
            rows.append(metrics.compute(run.trajectory, ccfg.ownship_radius_m, scenario="headon",
                                        controller=variant.slug, mode="sitl")
                        | {"starved": run.starved, "overruns": run.overruns})
    s.add("headon_fast_min_sep_m", f"headon CMPC fast ({ccfg.solver}): min separation m, time to goal s",
          fast["min_separation_m"], "{:.3f}")
    s.rows[-1] = (s.rows[-1][0], f"{fast['min_separation_m']:.3f}, {never_or(fast['time_to_goal_s'])}")
    for k, m in enumerate(rows):
        dsep = abs(m["min_separation_m"] - fast["min_separation_m"])
        dttg = abs(m["time_to_goal_s"] - fast["time_to_goal_s"]) if None not in (
            m["time_to_goal_s"], fast["time_to_goal_s"]) else float("inf")
        agree = dsep <= 0.15 and dttg <= 0.1
        s.add(f"headon_sitl{k}_dsep_m", f"headon CMPC sitl run {k + 1}: min sep, to goal (diff to fast; "
              "target <= 0.15 m, <= 0.1 s); overruns, certified share", dsep, "{:.3f}")
        s.rows[-1] = (s.rows[-1][0], f"{m['min_separation_m']:.3f}, {never_or(m['time_to_goal_s'])} "
                      f"({dsep:.3f} m, {dttg:.2f} s: {'agree' if agree else 'DISAGREE'}"
                      + ("; starved: the machine did not keep it in real time" if m["starved"] else "")
                      + f"); {m['overruns']}, {m['certified_fraction']:.3f}")
        s.values[f"headon_sitl{k}_dttg_s"] = dttg
        s.values[f"headon_sitl{k}_overruns"] = m["overruns"]
        s.values[f"headon_sitl{k}_certified"] = m["certified_fraction"]
    return s
