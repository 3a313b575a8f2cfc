"""`cmpc scenario list | run | paper`: the paper's experiments, reproducible with one command.

``run`` flies one scenario with one controller (``--mode fast``: lockstep in this process;
``--mode sitl``: the real processes) and writes ``metrics.json``, ``trajectory.csv``,
``trajectory.png`` (and ``flight.tlog`` in sitl mode) into ``--out``. ``paper`` runs every scenario
with each of its controllers and writes ``report.md``: the metrics table, the figure pairs, and for
each of the paper's claims whether our run supports it.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from fc.cmpc.config import CmpcConfig, load_cmpc_config
from fc.cmpc.controller import CONTROLLERS
from fc.cmpc.predictors import PREDICTORS, contingency_names
from fc.cmpc.solver import SOLVERS
from fc.options import traffic_sources
from ground import pool
from ground.progress import BatchProgress, Progress
from ground.records import add_format_arguments, write_records
from ground.scenario import claims, figures, metrics
from ground.scenario import spec as scenarios
from ground.scenario.flown import COMPARATORS, FLOWN, Flown
from ground.scenario.options import add_controller_arguments, controller_config
from ground.scenario.spec import Scenario, ScenarioError, Variant
from ground.signals import unwind_on_sigterm

log = logging.getLogger("cmpc.scenario")
TABLE_KEYS = (("collided", "collided"), ("min_separation_m", "min sep. m"), ("time_to_goal_s", "to goal s"),
              ("mean_goal_deviation_m", "mean dev. m"), ("max_goal_deviation_m", "max dev. m"),
              ("path_length_m", "path m"), ("solve_ms_p50", "solve p50 ms"), ("solve_ms_p99", "solve p99 ms"),
              ("certified_fraction", "certified"), ("fallbacks", "fallbacks"))


def run_one(scn: Scenario, variant: Variant, mode: str, out: Path, seed: int = 0, progress=None,
            monitor_http: tuple[str, int] | None = None, solver: str | None = None,
            cfg: CmpcConfig | None = None, traffic_source: str = "zenoh", flown: Flown | None = None) -> dict:
    """Fly one run with the controller configuration ``cfg`` (default configs/cmpc.toml) and write its
    outputs, the configuration flown among them (cmpc.toml); returns the metrics. ``flown``: a
    lockstep comparator (:mod:`ground.scenario.flown`) in the variant's place."""
    out.mkdir(parents=True, exist_ok=True)
    cfg = cfg or load_cmpc_config()
    solver = solver or cfg.solver
    (out / "cmpc.toml").write_text(cfg.to_toml())
    if scn.fleet:
        if traffic_source != "zenoh":
            raise ScenarioError(f"{scn.name}: several ownships hear each other over Zenoh (--traffic-source zenoh)")
        return _run_fleet(scn, variant, mode, out, seed, progress, solver, cfg, monitor_http)
    extra = {}
    if mode == "fast":
        from ground.scenario.lockstep import run_fast

        run = run_fast(scn, variant, cmpc_cfg=cfg, seed=seed, solver=solver, progress=progress,
                       oracle=bool(flown and flown.oracle), autopilot_params=flown.autopilot if flown else None)
        traj = run.trajectory
        extra = {"real_time_factor": run.real_time_factor, "seed": seed}
    else:
        from ground.scenario.stack import run_sitl

        run = run_sitl(scn, variant, out, progress=progress, monitor_http=monitor_http, solver=solver,
                       config_file=out / "cmpc.toml", traffic_source=traffic_source)
        traj = run.trajectory
        extra = {"tlog": run.tlog.name, "start_skew_s": run.start_skew_s, "max_tick_gap_s": run.max_tick_gap_s,
                 "max_telemetry_age_s": run.max_telemetry_age_s, "starved": run.starved, "overruns": run.overruns,
                 "traffic_source": traffic_source}
    m = metrics.compute(traj, cfg.ownship_radius_m, scenario=scn.name, controller=variant.slug, mode=mode,
                        solver=solver)
    m.update(label=variant.label, **extra)
    traj.write_csv(out / "trajectory.csv")
    figures.trajectory_png(out / "trajectory.png", traj, scn.base_ned_m, f"{scn.title}: {variant.label} ({mode})",
                           scn.figure_window_s)
    (out / "metrics.json").write_text(json.dumps(m, indent=2) + "\n")
    (out / "report.md").write_text(f"# {scn.title} ({scn.paper}): {variant.label}, mode `{mode}`, solver `{solver}`\n\n"
                                   + table([m]) + "\n\n![trajectory](trajectory.png)\n")
    return m


def table(rows: list[dict]) -> str:
    head = "| scenario | controller | " + " | ".join(h for _, h in TABLE_KEYS) + " |"
    lines = [head, "|" + "---|" * (len(TABLE_KEYS) + 2)]
    for m in rows:
        cells = [_cell(m.get(k)) for k, _ in TABLE_KEYS]
        lines.append(f"| {m['scenario']} | {m.get('label', m['controller'])} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(v) -> str:
    if v is None:
        return "never"
    if isinstance(v, bool):
        return "**yes**" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"
    return str(v)


def _run_fleet(scn: Scenario, variant: Variant, mode: str, out: Path, seed: int, progress, solver: str,
               cfg: CmpcConfig, monitor_http: tuple[str, int] | None = None) -> dict:
    """A scenario with several ownships: every one flown, the run's and each one's metrics."""
    extra = {"seed": seed}
    if mode == "fast":
        from ground.scenario.lockstep import run_fast

        run = run_fast(scn, variant, cmpc_cfg=cfg, seed=seed, solver=solver, progress=progress)
        extra["real_time_factor"] = run.real_time_factor
    else:
        from ground.scenario.stack import run_sitl

        run = run_sitl(scn, variant, out, progress=progress, monitor_http=monitor_http, solver=solver,
                       config_file=out / "cmpc.toml")
        extra = {"tlog": run.tlog.name, "max_tick_gap_s": run.max_tick_gap_s,
                 "max_telemetry_age_s": run.max_telemetry_age_s, "starved": run.starved, "overruns": run.overruns,
                 "cpu_share": run.cpu_share}
    per = {oid: metrics.compute(traj, cfg.ownship_radius_m, scenario=scn.name, controller=variant.slug, mode=mode,
                                solver=solver) for oid, traj in run.trajectories.items()}
    m = metrics.fleet(per, run.trajectories, cfg.ownship_radius_m, scenario=scn.name, controller=variant.slug,
                      mode=mode, solver=solver)
    m.update(label=variant.label, **extra)
    next(iter(run.trajectories.values())).write_csv(out / "trajectory.csv")  # the first's view: every aircraft
    figures.fleet_png(out / "trajectory.png", run.trajectories, scn.base_ned_m,
                      f"{scn.title}: {variant.label} ({mode})")
    (out / "metrics.json").write_text(json.dumps(m, indent=2) + "\n")
    rows = "\n".join(f"| {o['id']} | {'yes' if o['collided'] else 'no'} | {o['min_separation_m']:.3f} | "
                     f"{_num(o['time_to_goal_s'])} | {o['path_length_m']:.2f} | {o['fallbacks']} |"
                     for o in m["ownships"])
    (out / "report.md").write_text(
        f"# {scn.title}: {variant.label}, mode `{mode}`, solver `{solver}`\n\n" + table([m]) +
        f"\n\nNMAC pairs {m['nmac_count']}, deadlock {'yes' if m['deadlock'] else 'no'}, path over straight "
        f"line {_num(m['path_ratio_mean'])}"
        + (f", real-time factor {m['real_time_factor']:.2f}" if mode == "fast" else
           f", overruns {m['overruns']}, CPU per process {m['cpu_share']}") + "\n\n"
        "| ownship | collided | min sep. m | to goal s | path m | fallbacks |\n|---|---|---|---|---|---|\n"
        + rows + "\n\n![trajectory](trajectory.png)\n")
    return m


def _num(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def paper(out: Path, mode: str, seed: int = 0, names: list[str] | None = None,
          solver: str | None = None, cfg: CmpcConfig | None = None) -> tuple[Path, list[dict]]:
    out.mkdir(parents=True, exist_ok=True)
    scns = scenarios.load_many(names)
    runs = [(s, v) for s in scns for v in s.variants]
    rows: list[dict] = []
    sections = []
    t0 = time.monotonic()
    for k, (scn, variant) in enumerate(runs, 1):
        bar = Progress(f"[{k}/{len(runs)}] {scn.name} {variant.slug}")
        m = run_one(scn, variant, mode, out / scn.name / variant.slug, seed, bar, solver=solver, cfg=cfg)
        bar.done(f"min sep {_cell(m['min_separation_m'])} m, to goal {_cell(m['time_to_goal_s'])} s")
        rows.append(m)
    for scn in scns:
        pair = [r for r in rows if r["scenario"] == scn.name]
        trajs = []
        radii = {a.intruder.id: a.intruder.radius_m for a in scn.aircraft()}
        for v in scn.variants:
            d = out / scn.name / v.slug
            trajs.append((v.label, metrics.Trajectory.read_csv(d / "trajectory.csv", radii)))
        figures.pair_png(out / f"{scn.name}.png", trajs, scn.base_ned_m, scn.figure_window_s)
        status, why = claims.verdict(scn.claim, pair[0], pair[-1]) if len(pair) > 1 else \
            ("not checked", "one controller only")
        sections.append(f"### {scn.title} ({scn.paper}: `{scn.name}`)\n\n"
                        f"Claim ({claims.CLAIM_TEXT[scn.claim]}): **{status}** by this run: {why}.\n\n"
                        f"![{scn.name}]({scn.name}.png)\n\n"
                        f"Top: {scn.variants[0].label}; bottom: {scn.variants[-1].label}. "
                        f"The figure shows the first {scn.figure_window_s:g} s; a dot every 0.1 s.\n")
    report = out / "report.md"
    report.write_text(
        f"# The paper's experiments, mode `{mode}`, solver `{rows[0]['solver'] if rows else solver}`\n\n"
        f"Every scenario of `configs/scenarios/` with each of the controllers it compares "
        f"(seed {seed}, {time.monotonic() - t0:.0f} s). Minimum separation is the centre distance; a "
        f"collision is a centre distance below the sum of the two radii. Time to goal: the first time "
        f"within 0.1 m of it, interpolated between samples.\n\n" + table(rows)
        + "\n\n## The paper's claims\n\n" + "\n".join(sections))
    (out / "metrics.json").write_text(json.dumps(rows, indent=2) + "\n")
    return report, rows


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    ls = sub.add_parser("list", help="list the scenarios and the controllers each compares",
                        description="The shipped scenarios (the paper's experiments and the fleets), then each "
                                    "scenario file given or found in a folder given (your own, flown by path: "
                                    "cmpc scenario run ./mine.toml); a file that does not load says why.")
    ls.add_argument("paths", nargs="*", metavar="PATH", help="a scenario file, or a folder of them")
    r = sub.add_parser("run", help="fly one scenario with one controller",
                       description="Fly one scenario and write metrics.json, trajectory.csv, trajectory.png "
                                   "(and flight.tlog in sitl mode) into --out.")
    r.add_argument("scenario", metavar="NAME|FILE", help="a name from `cmpc scenario list`, or a TOML file")
    r.add_argument("--controller", choices=CONTROLLERS + COMPARATORS,
                   help="which controller (default: the scenario's last, i.e. the CMPC); also the campaign's "
                        f"{', '.join(COMPARATORS)} (the oracle and the autopilots' own avoidance in fast mode "
                        "only; the robust CMPC's pieces in both)")
    r.add_argument("--contingency", type=_contingencies, metavar="NAME[,NAME]",
                   help=f"its hypothesis, one of {', '.join(sorted(PREDICTORS))}, or several joined by commas for "
                        "one contingency horizon each (default: as the scenario compares it)")
    _common(r, "runs/<scenario>-<controller>-<contingency>-<mode>")
    r.add_argument("--monitor", metavar="HOST:PORT",
                   help="sitl mode: watch the run live on the monitor's dashboard at http://HOST:PORT/ "
                        "(e.g. 127.0.0.1:8080)")
    r.add_argument("--traffic-source", type=traffic_sources, default="zenoh", metavar="SOURCE[,SOURCE]",
                   help="sitl mode: how the controller hears the intruders: zenoh (their broadcasts, default), "
                        "mavlink (the vehicle's simulated ADS-B receiver), remote-id (its Remote ID relays), or "
                        "several joined by commas (both = zenoh,mavlink)")
    q = sub.add_parser("paper", help="run every scenario with both of its controllers and write report.md",
                       description="Every scenario, each compared controller, then report.md with the metrics "
                                   "table, figure pairs (one controller above the other) and the paper's claims "
                                   "checked against our runs.")
    q.add_argument("--only", metavar="NAME", action="append", help="only this scenario (repeatable)")
    _common(q, "runs/paper-<mode>")
    from ground.scenario import study

    paper_profile = ", ".join(f"{k}={study.value_text(v)}" for k, v in study.PAPER_PROFILE.items())
    why = "; ".join(f"{k} ({'/'.join(study.value_text(v) for v in vs)}): {study.AXIS_WHY[k]}"
                    for k, vs in study.DEFAULT_AXES.items())
    fl = sub.add_parser(
        "fleet", help="several ownships: the cooperative CMPC against the CMPC and the MPC, over seeds",
        description="Fly the scenarios with several ownships ([[ownships]]: swap-2, swap-4, swap-8, crossing-4, "
                    "mixed-4) with each controller they compare and N seeds of measurement noise, in lockstep over "
                    "a process pool, and write fleet.md and fleet.json into --out (NMAC, deadlocks, path ratio, "
                    "time to all goals, real-time factor; the figure of seed 0). Ctrl-C stops and keeps what "
                    "finished; --resume continues.")
    fl.add_argument("--scenarios", metavar="A,B", help="comma-separated scenario names (default: every fleet one)")
    fl.add_argument("--seeds", type=int, metavar="N", help="seeds 0..N-1 (default 1: seed 0, no noise)")
    fl.add_argument("--workers", type=int, metavar="W", help="processes flying runs side by side (default: one a core)")
    fl.add_argument("--out", metavar="DIR", default="runs/fleet", help="output directory (default runs/fleet)")
    fl.add_argument("--resume", action="store_true", help="continue the comparison in --out")
    add_controller_arguments(fl)
    st = sub.add_parser(
        "study", help="which claims hold: the scenarios x profiles (readings of the paper) x seeds",
        description="Fly the paper's scenarios with the controllers each compares, under every profile (one "
                    "combination of the axes' values) and N seeds of measurement noise (seed 0: none), in lockstep "
                    "over a process pool; judge each claim per profile and seed as `cmpc scenario paper` does; "
                    "write study.json and study.md into --out. Ctrl-C stops and keeps what finished; --resume "
                    f"continues. The default axes are readings the paper leaves open -- {why}. The profile "
                    f"`paper` ({paper_profile}) is the "
                    "paper's formulation as literally as we read it; `ours` is the base configuration.")
    st.add_argument("--scenarios", metavar="A,B", help="comma-separated scenario names (default: all five)")
    st.add_argument("--axis", metavar="KEY=V1,V2", action="append",
                    help="an axis: a key of configs/cmpc.toml and its values (repeatable; replaces the default "
                         "axes: " + ", ".join(study.DEFAULT_AXES) + ")")
    st.add_argument("--seeds", type=int, metavar="N", help="seeds 0..N-1 (default 8)")
    st.add_argument("--workers", type=int, metavar="W",
                    help="processes flying runs side by side (default: one a core)")
    st.add_argument("--out", metavar="DIR", default="runs/study", help="output directory (default runs/study)")
    st.add_argument("--resume", action="store_true",
                    help="continue the study in --out: fly only the runs it does not hold yet (with every run "
                         "there, only rewrite study.json and study.md)")
    st.add_argument("--readme", metavar="FILE",
                    help="also replace the study section of FILE (between <!-- study:begin --> and "
                         "<!-- study:end -->), e.g. README.md")
    add_controller_arguments(st)
    rc = sub.add_parser("records", help="a study's or a fleet comparison's records as JSON lines, CSV or Parquet",
                        description="Every record of the study or fleet comparison in DIR (its runs.jsonl), as "
                                    "flown. The columns: docs/usage.md, Records.")
    rc.add_argument("dir", metavar="DIR")
    add_format_arguments(rc)


def _list(paths: list[str]) -> int:
    """The shipped scenarios by name, then the user's by path: 0, or 2 if one given does not load."""
    own = [f for p in map(Path, paths) for f in (sorted(p.glob("*.toml")) if p.is_dir() else [p])]
    print(f"shipped ({scenarios.SCENARIO_DIR}):")
    for path in scenarios.available():
        _describe(scenarios.load(path.stem), path.stem)
    bad = 0
    if own:
        print("yours:")
    for path in own:
        try:
            _describe(scenarios.load(str(path)), str(path))
        except (ScenarioError, OSError) as e:
            print(f"  {path}: does not load: {e}")
            bad += 1
    return 2 if bad else 0


def _describe(scn: Scenario, how: str) -> None:
    print(f"  {how:16s} {scn.paper:14s} {scn.title}")
    for v in scn.variants:
        print(f"  {'':16s} {'':14s}   --controller {v.controller} --contingency {v.contingency}  ({v.label})")


def _whole_record(rec: dict) -> None:
    """A study's or a fleet comparison's record: the run it is of and its metrics."""
    if not isinstance(rec.get("metrics"), dict) or "scenario" not in rec:
        raise KeyError("metrics")


def _contingencies(text: str) -> str:
    try:
        return contingency_names(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _common(p: argparse.ArgumentParser, default_out: str) -> None:
    p.add_argument("--mode", choices=("fast", "sitl"), default="fast",
                   help="fast: lockstep in one process, faster than real time (default); sitl: the real processes")
    p.add_argument("--out", metavar="DIR", help=f"output directory (default {default_out})")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="seed of measurement noise and report noise and drops (fast mode; default 0); a run "
                        "says what it changes: the shipped scenarios have none")
    p.add_argument("--solver", choices=SOLVERS,
                   help="exact: the certified optimum every tick, the paper's method (in fast mode without a "
                        "time limit; over the processes the best found by each tick's budget, its gap said); "
                        "fast: the same search cut at a fixed number of QPs (default: configs/cmpc.toml, exact)")
    add_controller_arguments(p)


def main(args: argparse.Namespace) -> int:
    unwind_on_sigterm()
    if not 0 <= getattr(args, "seed", 0) < 2**31:
        raise ScenarioError(f"--seed must be an integer within [0, 2^31), got {args.seed}")
    if args.action == "list":
        return _list(args.paths)
    if args.action == "run":
        scn = scenarios.load(args.scenario)
        flown = FLOWN.get(args.controller) if args.controller in COMPARATORS else None
        if flown is not None and (flown.oracle or flown.autopilot is not None) and args.mode != "fast":
            raise ScenarioError(f"--controller {flown.name} flies in fast mode only (over the processes: the oracle "
                                "has no truth to read; the autopilots' avoidance is `cmpc sitl --adsb` with its "
                                "parameters set over MAVLink)")
        variant = (Variant(flown.name, flown.controller, flown.contingency or args.contingency or "constant-velocity")
                   if flown is not None else scn.variant(args.controller, args.contingency))
        out = Path(args.out or f"runs/{scn.name}-{flown.name if flown else variant.slug}-{args.mode}")
        http = None
        if args.monitor:
            from ground.monitor.app import parse_http

            if args.mode != "sitl":
                raise ScenarioError("--monitor needs --mode sitl (fast mode runs faster than anyone can watch)")
            http = parse_http(args.monitor, "--monitor")
            print(f"dashboard: http://{http[0]}:{http[1]}/ (from when the vehicle is up)")
        if args.traffic_source != "zenoh" and args.mode != "sitl":
            raise ScenarioError("--traffic-source needs --mode sitl (in fast mode there is no vehicle link)")
        if args.seed and args.mode == "fast":
            from sitl.config import load_vehicle_config

            changes = scn.seeded(load_vehicle_config())
            print(f"--seed {args.seed}: " + (f"changes {', '.join(changes)}" if changes else
                  "nothing in this run is random (no measurement noise in the vehicle file, no intruder's "
                  "reports noisy or dropped): it flies as seed 0 does"), file=sys.stderr)
        bar = Progress(f"{scn.name} {variant.slug} ({args.mode})")
        cfg = controller_config(args, scn)
        if flown is not None and flown.config:
            cfg = cfg.replace(flown.config, f"--controller {flown.name}")
        m = run_one(scn, variant, args.mode, out, args.seed, bar, http, args.solver, cfg, args.traffic_source, flown)
        bar.done()
        print(table([m]))
        print(f"report: {out / 'report.md'} (metrics.json, trajectory.csv, trajectory.png"
              + (", flight.tlog, logs/" if args.mode == "sitl" else "") + ")")
        return 0
    if args.action == "study":
        return run_study(args)
    if args.action == "records":
        runs = Path(args.dir) / "runs.jsonl"
        if not runs.exists():
            raise ScenarioError(f"{args.dir}: no runs.jsonl (the --out of `cmpc scenario study` or `fleet`)")
        if (Path(args.dir) / "plan.json").exists() and '"encounter"' in runs.open().readline():
            raise ScenarioError(f"{args.dir}: a campaign's records: `cmpc campaign records {args.dir}`")
        return write_records(pool.RunLog(runs.parent, _whole_record).read(), args)
    if args.action == "fleet":
        from ground.scenario import fleet_compare

        return fleet_compare.main(args)
    fleets = [n for n in args.only or () if scenarios.load(n).fleet]
    if fleets:
        raise ScenarioError(f"--only {fleets[0]}: several ownships: `cmpc scenario fleet` compares those")
    out = Path(args.out or f"runs/paper-{args.mode}")
    report, rows = paper(out, args.mode, args.seed, args.only, args.solver, controller_config(args))
    print(table(rows))
    print(f"report: {report}")
    return 0


def run_study(args: argparse.Namespace) -> int:
    import os

    from ground.scenario import study
    out = Path(args.out)
    workers = args.workers if args.workers is not None else os.cpu_count() or 1
    if not 1 <= workers <= 256:
        raise ScenarioError(f"--workers must be within [1, 256], got {workers}")
    readme = Path(args.readme) if args.readme else None
    if readme is not None and not readme.is_file():
        raise ScenarioError(f"--readme {readme}: no such file")
    given = args.scenarios or args.axis or args.seeds is not None or args.config or args.preset or args.overrides
    defined = None
    if given or not args.resume:
        names = study.scenario_names(args.scenarios) if args.scenarios is not None else None
        defined = study.study_from_options(names, args.axis, args.seeds, controller_config(args))
    plan, command = study.prepare(out, defined, args.resume,
                                  study.command_line(["scenario", "study", *study_argv(args)]))
    bar = BatchProgress("study")
    t0 = time.monotonic()
    before = study.previous_elapsed(out) if args.resume else 0.0
    outcome = study.run(plan, out, workers, bar)
    elapsed = before + time.monotonic() - t0
    total = len(plan.tasks(scenarios.load_many(list(plan.scenarios))))
    bar.done(f"{len(outcome.records)} of {total} runs", stopped=bool(outcome.stopped))
    report = study.write_outputs(plan, out, outcome.records, elapsed, workers, command, readme)
    print(f"report: {report} (study.json, runs.jsonl{', figures/' if (out / 'figures').is_dir() else ''})")
    return pool.finish(outcome.stopped, len(outcome.failures), len(outcome.records), total, out / study.FAILURES_FILE,
                       f"cmpc scenario study --resume --out {out}")


def study_argv(args: argparse.Namespace) -> list[str]:
    """The options that define the study, as given (for the report's command line)."""
    out = []
    for flag, value in (("--scenarios", args.scenarios), ("--seeds", args.seeds), ("--config", args.config),
                        ("--preset", args.preset)):
        if value is not None:
            out += [flag, str(value)]
    for item in args.axis or ():
        out += ["--axis", item]
    for item in args.overrides:
        out += ["--set", item]
    return out + ["--out", args.out]
