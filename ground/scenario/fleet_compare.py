"""`cmpc scenario fleet`: the cooperative CMPC against the CMPC that does not listen and the MPC,
on the scenarios with several ownships, over seeds of measurement noise, in lockstep over a process
pool (`cmpc scenario study`'s machinery: one record a run in runs.jsonl as it ends, --resume).

Seed 0 flies without noise; seed k > 0 with the study's measurement noise, seeded per vehicle. The
report (fleet.md, fleet.json) gives, per scenario and controller: the runs with an NMAC, the NMAC
pairs, deadlocks, the mean path over the straight line, the time until all are at their goals, the
least separation, the real-time factor; and the figure of seed 0.
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
import time
import traceback
from collections.abc import Mapping
from pathlib import Path

from fc.cmpc.config import CmpcConfig
from ground import pool
from ground.scenario import spec as scenarios
from ground.scenario.options import controller_config
from ground.scenario.spec import ScenarioError

REPORT_FILE, SUMMARY_FILE, PLAN_FILE = "fleet.md", "fleet.json", "plan.json"


@dataclasses.dataclass(frozen=True)
class FleetTask:
    scenario: str
    controller: str
    contingency: str
    seed: int

    @property
    def key(self) -> tuple:
        return (self.scenario, self.controller, self.contingency, self.seed)


def tasks(names: list[str], seeds: int) -> list[FleetTask]:
    scns = [scenarios.load(n) for n in names]
    single = [s.name for s in scns if not s.fleet]
    if single:
        raise ScenarioError(f"--scenarios: {single[0]} has one ownship (`cmpc scenario study` compares those)")
    return [FleetTask(s.name, v.controller, v.contingency, seed) for s in scns for seed in range(seeds)
            for v in s.variants]


def fly(task: FleetTask, out: str, cfg: CmpcConfig) -> dict:
    """One run (in a worker): its record, or ``{"error": ...}``."""
    try:
        return _fly(task, Path(out), cfg)
    except Exception as e:  # reported, and flown again by --resume; the others go on
        return {"task": dataclasses.asdict(task), "error": f"{type(e).__name__}: {e}", "where": traceback.format_exc()}


def _fly(task: FleetTask, out: Path, cfg: CmpcConfig) -> dict:
    from ground.scenario import figures, metrics
    from ground.scenario.lockstep import run_fast
    from ground.scenario.study import NOISE
    from sitl.config import load_vehicle_config

    scn = scenarios.load(task.scenario)
    variant = scn.variant(task.controller, task.contingency)
    vcfg = load_vehicle_config()
    if task.seed:
        vcfg = dataclasses.replace(vcfg, noise=dataclasses.replace(vcfg.noise, position_m=NOISE[0],
                                                                   velocity_m_s=NOISE[1]))
    run = run_fast(scn, variant, vehicle_cfg=vcfg, cmpc_cfg=cfg, seed=task.seed, solver=cfg.solver)
    per = {oid: metrics.compute(t, cfg.ownship_radius_m, scenario=scn.name, controller=variant.slug, mode="fast",
                                solver=cfg.solver) for oid, t in run.trajectories.items()}
    m = metrics.fleet(per, run.trajectories, cfg.ownship_radius_m, scenario=scn.name, controller=variant.slug,
                      mode="fast", solver=cfg.solver)
    m.update(label=variant.label, real_time_factor=run.real_time_factor, seed=task.seed)
    if task.seed == 0:
        d = out / "figures"
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / f".{scn.name}-{variant.slug}.png"
        figures.fleet_png(tmp, run.trajectories, scn.base_ned_m, f"{scn.title}: {variant.label}")
        tmp.replace(d / f"{scn.name}-{variant.slug}.png")
    return {**dataclasses.asdict(task), "metrics": m}


def _fly_item(item: tuple) -> dict:
    return fly(*item)


def _valid(rec: dict) -> FleetTask:
    task = FleetTask(rec["scenario"], rec["controller"], rec["contingency"], rec["seed"])
    if not isinstance(rec["metrics"], dict):
        raise TypeError("metrics is not a mapping")
    return task


def run(names: list[str], seeds: int, out: Path, workers: int, resume: bool,
        configs: Mapping[str, CmpcConfig] | None = None, progress=None) -> tuple[list[dict], int, str]:
    """Fly what runs.jsonl does not hold yet, each scenario with its controller configuration in
    ``configs`` (default configs/cmpc.toml under the scenario's [controller]); (records, failed
    runs, how it stopped: "" | interrupted | terminated).
    plan.json keeps the options, the configuration and the digests of what the runs read (the
    vehicle and field configurations, the scenarios), so a resumed comparison is the same one."""
    from ground.scenario.study import input_digests
    from ground.signals import Terminated

    if configs is None:
        configs = {n: scenarios.load(n).controller_config() for n in names}
    out.mkdir(parents=True, exist_ok=True)
    plan = {"scenarios": names, "seeds": seeds, "inputs": input_digests(tuple(names)),
            "config": {n: configs[n].to_toml() for n in names}}
    plan_path = out / PLAN_FILE
    if plan_path.exists() and not resume:
        raise ScenarioError(f"{out} holds a comparison already: --resume continues it, or choose another --out")
    if resume and plan_path.exists():
        held = json.loads(plan_path.read_text())
        if held != plan:
            differ = sorted(k for k in plan if held.get(k) != plan[k])
            raise ScenarioError(f"--resume: {out} holds another comparison (its {', '.join(differ)} differ: the "
                                "options, or files it read, changed)")
    plan_path.write_text(json.dumps(plan, indent=2) + "\n")
    todo_all = tasks(names, seeds)
    log = pool.RunLog(out, _valid)
    done = {_valid(r).key: r for r in log.read()}
    todo = [t for t in todo_all if t.key not in done]
    if progress is not None:
        progress.begin(len(todo_all), len(done))
    stopped, failed = "", 0
    with log:
        try:
            for k, rec in pool.imap(_fly_item, [(t, str(out), configs[t.scenario]) for t in todo], workers):
                if isinstance(rec, pool.WorkerDied) or "error" in rec:
                    failed += 1
                    log.fail(rec if isinstance(rec, dict) else {"task": dataclasses.asdict(todo[k]),
                                                                  "error": f"worker died ({rec.exitcode})"})
                else:
                    log.add(rec)
                    done[todo[k].key] = rec
                if progress is not None:
                    progress.step(len(done) + failed)
        except KeyboardInterrupt as e:
            stopped = "terminated" if isinstance(e, Terminated) else "interrupted"
    order = {t.key: i for i, t in enumerate(todo_all)}
    return sorted(done.values(), key=lambda r: order.get(_valid(r).key, math.inf)), failed, stopped


def summarize(records: list[dict]) -> list[dict]:
    """One row per (scenario, controller) over its seeds."""
    rows = {}
    for r in records:
        rows.setdefault((r["scenario"], r["controller"], r["contingency"]), []).append(r["metrics"])
    out = []
    for (scn, controller, contingency), ms in rows.items():
        def mean(key, ms=ms):
            vals = [m[key] for m in ms if m[key] is not None]
            return statistics.fmean(vals) if vals else None
        out.append({"scenario": scn, "controller": controller, "contingency": contingency, "label": ms[0]["label"],
                    "runs": len(ms), "runs_with_nmac": sum(m["nmac_count"] > 0 for m in ms),
                    "nmac_pairs": sum(m["nmac_count"] for m in ms), "deadlocks": sum(m["deadlock"] for m in ms),
                    "all_at_goals": sum(m["time_to_all_goals_s"] is not None for m in ms),
                    "path_ratio_mean": mean("path_ratio_mean"), "time_to_all_goals_s_mean": mean("time_to_all_goals_s"),
                    "min_separation_m": min((m["min_separation_m"] for m in ms if m["min_separation_m"] is not None),
                                            default=None),
                    "solver": ms[0]["solver"],
                    "fallbacks_mean": mean("fallbacks"), "real_time_factor_mean": mean("real_time_factor")})
    return out


def report(rows: list[dict], out: Path, wall_s: float, config: str = "configs/cmpc.toml",
           settings: Mapping[str, dict] | None = None) -> Path:
    """fleet.md and fleet.json; ``settings``: scenario -> its [controller] keys (over ``config``)."""
    def f(v, d=3):
        return "-" if v is None else f"{v:.{d}f}"

    lines = ["# Several ownships: the cooperative CMPC against the CMPC and the MPC", "",
             f"Lockstep, solver `{rows[0]['solver'] if rows else '-'}`, the controller of {config}, {wall_s:.0f} s "
             "of wall time for what this invocation flew. Seed 0 without "
             "noise, seeds > 0 with measurement noise. NMAC: two aircraft closer than their radii summed; "
             "deadlock: an ownship away from its goal came no closer to it by 0.1 m in 5 s; path ratio: the "
             "path flown over the straight line, averaged over the ownships."
             + "".join(f" {n} sets {', '.join(f'{k} = {v}' for k, v in kv.items())} in its [controller] "
                       "(--set overrides it)." for n, kv in (settings or {}).items() if kv), "",
             "| scenario | controller | runs | runs with NMAC | NMAC pairs | deadlocks | all at goals | path ratio | "
             "to all goals s | least sep. m | fallbacks | real-time factor |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scenario']} | {r['label']} | {r['runs']} | {r['runs_with_nmac']} | {r['nmac_pairs']} | "
                     f"{r['deadlocks']} | {r['all_at_goals']} | {f(r['path_ratio_mean'])} | "
                     f"{f(r['time_to_all_goals_s_mean'], 2)} | {f(r['min_separation_m'])} | "
                     f"{f(r['fallbacks_mean'], 1)} | {f(r['real_time_factor_mean'], 2)} |")
    figs = sorted((out / "figures").glob("*.png")) if (out / "figures").exists() else []
    if figs:
        lines += ["", "## Seed 0", ""] + [f"![{p.stem}](figures/{p.name})" for p in figs]
    path = out / REPORT_FILE
    path.write_text("\n".join(lines) + "\n")
    (out / SUMMARY_FILE).write_text(json.dumps(rows, indent=2) + "\n")
    return path


def main(args) -> int:
    import os

    from ground.progress import BatchProgress

    names = [n.strip() for n in args.scenarios.split(",")] if args.scenarios else \
        [p.stem for p in scenarios.available() if scenarios.load(p.stem).fleet]
    seeds = 1 if args.seeds is None else args.seeds
    if not 1 <= seeds <= 10_000:
        raise ScenarioError(f"--seeds must be within [1, 10000], got {seeds}")
    workers = args.workers if args.workers is not None else os.cpu_count() or 1
    if not 1 <= workers <= 256:
        raise ScenarioError(f"--workers must be within [1, 256], got {workers}")
    out = Path(args.out)
    total = len(tasks(names, seeds))
    bar = BatchProgress("fleet")
    t0 = time.monotonic()
    scns = {n: scenarios.load(n) for n in names}
    configs = {n: controller_config(args, scn) for n, scn in scns.items()}
    records, failed, stopped = run(names, seeds, out, workers, args.resume, configs, bar)
    bar.done(f"{len(records)} of {total} runs", stopped=bool(stopped))
    sets = (f" --preset {args.preset}" if args.preset else "") + "".join(f" --set {o}" for o in args.overrides)
    chosen = (f" --config {args.config}" if args.config else "") + sets  # a resume must choose the same
    path = report(summarize(records), out, time.monotonic() - t0, (args.config or "configs/cmpc.toml") + sets,
                  {n: scn.controller for n, scn in scns.items()})
    print(f"report: {path} ({SUMMARY_FILE}, runs.jsonl, figures/)")
    return pool.finish(stopped, failed, len(records), total, out / "failures.jsonl",
                       f"cmpc scenario fleet --resume --out {out}{chosen}")
