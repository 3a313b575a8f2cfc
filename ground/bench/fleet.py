"""`cmpc bench --only fleet`: several ownships in lockstep, each controller on one swap."""

from __future__ import annotations

from ground.bench.section import Section, Size
from sitl.config import VehicleConfig


def bench_fleet(cfg: VehicleConfig, size: Size) -> Section:
    """Several ownships in lockstep: the cooperative CMPC, the CMPC and the MPC side by side on one
    swap (seed 0): NMAC pairs, the path over the straight line, the real-time factor. Over 50 seeds:
    `cmpc scenario fleet --scenarios swap-8 --seeds 50` (docs/benchmarks.md)."""
    from ground.scenario import metrics
    from ground.scenario import spec as scenarios
    from ground.scenario.lockstep import run_fast

    name = size.pick("swap-8", "swap-4")
    scn = scenarios.load(name)
    ccfg = scn.controller_config()  # with the scenario's [controller], as `cmpc scenario fleet` flies it
    s = Section(f"fleet: {name} in lockstep, seed 0, each controller (target: 0 NMAC for the cooperative CMPC)")
    ratios = {}
    for v in scn.variants:
        run = run_fast(scn, v, vehicle_cfg=cfg, cmpc_cfg=ccfg)
        per = {o: metrics.compute(t, ccfg.ownship_radius_m, scenario=name, controller=v.slug, mode="fast")
               for o, t in run.trajectories.items()}
        m = metrics.fleet(per, run.trajectories, ccfg.ownship_radius_m, scenario=name, controller=v.slug, mode="fast")
        ratios[v.controller] = m["path_ratio_mean"]
        s.add(f"{v.controller}_nmac_pairs", f"{v.controller}: NMAC pairs", m["nmac_count"], "{:d}")
        s.add(f"{v.controller}_path_ratio", f"{v.controller}: path over straight line (mean)", m["path_ratio_mean"],
              "{:.3f}")
        s.add(f"{v.controller}_real_time_factor", f"{v.controller}: real-time factor ({len(scn.ownships)} vehicles)",
              run.real_time_factor, "{:.2f}")
    s.add("path_ratio_cmpc_over_cooperative", "path ratio: CMPC / cooperative CMPC",
          ratios["cmpc"] / ratios["cmpc-cooperative"], "{:.2f}x")
    return s
