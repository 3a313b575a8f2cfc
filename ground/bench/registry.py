"""`cmpc bench`: the sections by name, run in order, printed as tables (and kept as JSON)."""

from __future__ import annotations

import json
from collections.abc import Callable

from ground.bench import (
    campaign,
    cmpc,
    exact_loop,
    fc_process,
    fleet,
    gamma,
    load,
    monitor,
    physics,
    scenario,
    sitl_process,
    traffic,
)
from ground.bench.section import Section, Size
from sitl.config import VehicleConfig, load_vehicle_config

SECTIONS: dict[str, Callable[[VehicleConfig, Size], Section]] = {
    "physics": physics.bench_physics,
    "sitl": sitl_process.bench_sitl,
    "cmpc": cmpc.bench_cmpc,
    "exact-loop": exact_loop.bench_exact_loop,
    "gamma": gamma.bench_gamma,
    "traffic": traffic.bench_traffic,
    "fc": fc_process.bench_fc,
    "scenario": scenario.bench_scenario,
    "monitor": monitor.bench_monitor,
    "campaign": campaign.bench_campaign,
    "fleet": fleet.bench_fleet,
    "load": load.bench_load,
}


def run(only: list[str] | None, size: Size, json_path: str | None, out=print) -> dict:
    """Run the sections named in ``only`` (all if None) at ``size``; print each; the values by section."""
    cfg = load_vehicle_config()
    results = {}
    for name, fn in SECTIONS.items():
        if only and name not in only:
            continue
        section = fn(cfg, size)
        out(f"\n== {section.title}")
        width = max(len(label) for label, _ in section.rows)
        for label, value in section.rows:
            out(f"  {label:<{width}}  {value}")
        results[name] = section.values
    if json_path:
        with open(json_path, "w") as f:
            json.dump(results, f, indent=2)
        out(f"\nwrote {json_path}")
    return results
