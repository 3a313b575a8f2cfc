"""`cmpc bench --only campaign`: the encounter campaign's throughput, this build beside a baseline.

The same encounters (configs/encounters.toml, seed 0) are flown by the baseline build and by this
one, each in its own process from its own source tree (the baseline unpacked from git), one worker
each, one after the other in the same bench run: per controller the encounters per core-hour by the
mean wall time of a record, the median and p99 record, and the real-time factor of the
no-controller lockstep flight alone; then this build with 2 workers against 1; then the CMPC alone
on 300 encounters by both builds (the sample its target was set on).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ground.bench.section import Section, Size

ROOT = Path(__file__).resolve().parents[2]
# The build before the campaign's throughput work (no node budget in lockstep, the OSQP recovery).
BASELINE_REV = "f17968f"
CONTROLLERS = "none,mpc,cmpc"
LONG_ENCOUNTERS = 300  # the CMPC's throughput target was set on this many (the baseline's tail needs them)

# Flies encounters with the no-controller lockstep runner and prints its real-time factor: the
# flight alone (the unmitigated path each encounter is placed against is flown first, untimed).
# Written against the campaign API both builds share.
_RTF_SCRIPT = """
import dataclasses, json, sys, time
from fc.cmpc.config import load_cmpc_config
from ground.campaign import run as campaign
from ground.scenario.lockstep import run_fast
from sitl.config import Wind
n = int(sys.argv[1])
c = campaign.new_campaign(None, 0, n, ("none",), "constant-velocity", load_cmpc_config())
encs = [campaign.encounter(c, k) for k in range(n)]
def fly(enc):
    scn, variant = campaign.scenario_of(enc, c.model_file, "none", c.contingency)
    w = enc.wind
    wind = Wind(w["speed_m_s"], w["direction_deg"], w["turbulence_w20_m_s"], w["seed"])
    vcfg = dataclasses.replace(c.vehicle, wind=wind)
    return run_fast(scn, variant, vehicle_cfg=vcfg, cmpc_cfg=c.controller_config, solver=c.controller_config.solver)
fly(encs[0])
sim = wall = 0.0
for enc in encs:
    t0 = time.perf_counter()
    sim += fly(enc).sim_s
    wall += time.perf_counter() - t0
print(json.dumps({"rtf": sim / wall}))
"""


def _env(tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    env.pop("PYTHONSAFEPATH", None)
    return env


def _campaign(tree: Path, out: Path, n: int, workers: int,
              controllers: str = CONTROLLERS) -> tuple[float, dict[str, np.ndarray]]:
    """Wall time of ``cmpc campaign run`` from ``tree`` and the records' wall times per controller."""
    cmd = [sys.executable, "-m", "ground.cli", "campaign", "run", "--encounters", str(n), "--seed", "0",
           "--controllers", controllers, "--workers", str(workers), "--out", str(out)]
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=tree, env=_env(tree), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   timeout=3600)
    wall = time.perf_counter() - t0
    walls: dict[str, list[float]] = {}
    for line in (out / "runs.jsonl").read_text().splitlines():
        rec = json.loads(line)
        walls.setdefault(rec["controller"], []).append(rec["wall_s"])
    return wall, {c: np.array(w) for c, w in walls.items()}


def _rtf(tree: Path, n: int) -> float:
    out = subprocess.run([sys.executable, "-c", _RTF_SCRIPT, str(n)], cwd=tree, env=_env(tree), check=True,
                         capture_output=True, text=True, timeout=3600).stdout
    return float(json.loads(out.strip().splitlines()[-1])["rtf"])


def _baseline(tmp: Path) -> Path | None:
    """The baseline's source tree unpacked into ``tmp``, or None without a git checkout that has it."""
    tree = tmp / "baseline"
    tree.mkdir()
    try:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", BASELINE_REV], check=True, capture_output=True,
                                 timeout=120).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True, timeout=120)
    except (OSError, subprocess.SubprocessError):
        return None
    return tree


def bench_campaign(cfg, size: Size) -> Section:
    n = size.pick(40, 6, 2)  # enough that starting the workers (~2 s each) is a small share
    s = Section(f"campaign: {n} encounters x {CONTROLLERS}, the baseline build ({BASELINE_REV}) beside this one, "
                "one worker each (targets: CMPC encounters per core-hour >= 2x, p99 record <= 5x the median, "
                "no-controller lockstep >= 150x real time, 2 workers >= 1.8x one)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        builds = {"this build": ROOT}
        base = None if size is Size.TINY else _baseline(tmp)  # tiny: the baseline's compile alone takes minutes
        if base is not None:
            builds = {"baseline": base, **builds}
        else:
            s.rows.append(("baseline", "skipped at the tiny size" if size is Size.TINY else
                           f"unavailable: no git checkout holding {BASELINE_REV}"))
        results = {}
        for name, tree in builds.items():
            if size is not Size.TINY:  # the tree's kernels compiled into its cache (tiny: this tree's, by make)
                _campaign(tree, tmp / f"warm-{len(results)}", 1, 1)
            wall, walls = _campaign(tree, tmp / f"run-{len(results)}", n, 1)
            results[name] = (wall, walls, _rtf(tree, size.pick(10, 3, 1)))
        wall_2, _ = _campaign(ROOT, tmp / "two-workers", n, 2)
        # the CMPC alone on the sample its target was set on (300 encounters), both builds
        long = {name: _campaign(tree, tmp / f"cmpc-{k}", LONG_ENCOUNTERS, 1, "cmpc")[1]["cmpc"]
                for k, (name, tree) in enumerate(builds.items())} if base is not None else {}
    for name, (wall, walls, rtf) in results.items():
        key = "before" if name == "baseline" else "after"
        for ctl, w in walls.items():
            p50, p99 = np.percentile(w, [50, 99])
            s.add(f"{key}_{ctl}_encounters_per_core_hour", f"{name}, {ctl}: encounters per core-hour (mean record "
                  f"{w.mean():.3f} s)", 3600.0 / w.mean(), "{:,.0f}")
            s.add(f"{key}_{ctl}_p99_over_p50", f"{name}, {ctl}: p99 record / median ({p99:.2f} s / {p50:.2f} s)",
                  p99 / p50, "{:.1f}x")
        s.add(f"{key}_none_rtf", f"{name}: no-controller lockstep, real-time factor", rtf, "{:.0f}x")
        s.add(f"{key}_wall_s", f"{name}: the campaign, 1 worker, wall s", wall, "{:.1f}")
    if "baseline" in results:
        before, after = results["baseline"][1], results["this build"][1]
        for ctl in after:
            s.add(f"{ctl}_throughput_ratio", f"{ctl}: encounters per core-hour, this build / baseline",
                  before[ctl].mean() / after[ctl].mean(), "{:.2f}x")
        s.add("none_rtf_ratio", "no-controller lockstep real-time factor, this build / baseline",
              results["this build"][2] / results["baseline"][2], "{:.2f}x")
    for name, w in long.items():
        key = "before" if name == "baseline" else "after"
        p50, p90, p99 = np.percentile(w, [50, 90, 99])
        s.add(f"{key}_cmpc_{LONG_ENCOUNTERS}_encounters_per_core_hour",
              f"{name}, cmpc alone, {LONG_ENCOUNTERS} encounters: per core-hour (mean {w.mean():.3f} s, p50 "
              f"{p50:.3f}, p90 {p90:.2f}, p99 {p99:.2f} s)", 3600.0 / w.mean(), "{:,.0f}")
    if long:
        s.add(f"cmpc_{LONG_ENCOUNTERS}_throughput_ratio", f"cmpc, {LONG_ENCOUNTERS} encounters: per core-hour, "
              "this build / baseline", long["baseline"].mean() / long["this build"].mean(), "{:.2f}x")
    s.add("wall_2_workers_s", "this build, 2 workers: wall s", wall_2, "{:.1f}")
    s.add("speedup_2_workers", f"2 workers / 1 (this machine has {os.cpu_count()} cores)",
          results["this build"][0] / wall_2, "{:.2f}x")
    return s
