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

from fc.cmpc.config import load_cmpc_config
from fc.cmpc.controller import CONTROLLERS
from fc.cmpc.predictors import PREDICTORS
from fc.cmpc.solver import SOLVERS
from ground.scenario import figures, metrics
from ground.scenario import spec as scenarios
from ground.scenario.spec import Scenario, ScenarioError, Variant
from ground.signals import unwind_on_sigterm

log = logging.getLogger("cmpc.scenario")
TABLE_KEYS = (("collided", "collided"), ("min_separation_m", "min sep. m"), ("time_to_goal_s", "to goal s"),
              ("mean_goal_deviation_m", "mean dev. m"), ("max_goal_deviation_m", "max dev. m"),
              ("path_length_m", "path m"), ("solve_ms_p50", "solve p50 ms"), ("solve_ms_p99", "solve p99 ms"),
              ("certified_fraction", "certified"), ("fallbacks", "fallbacks"))
SETTLED_SPEED_M_S = 0.05  # "stationary": mean speed over the second half of the run below this
LOOPING_SPEED_M_S = 0.1   # "loops": faster than this over the second half, and twice the other's


CLAIM_TEXT = {"less-perturbed": "the CMPC is less perturbed and earlier to the goal than the MPC",
              "smaller-goal-deviation": "the CMPC keeps a smaller mean deviation from its hold point than the MPC",
              "loops": "with a ballistic contingency the vehicle keeps looping; with a constant-velocity one it "
                       "comes to rest"}


class Progress:
    """A one-line progress bar on a terminal, a line per quarter otherwise (logs, CI)."""

    def __init__(self, label: str, stream=sys.stderr):
        self.label, self.stream, self.tty = label, stream, stream.isatty()
        self._quarter = -1

    def __call__(self, fraction: float) -> None:
        fraction = min(max(fraction, 0.0), 1.0)
        if self.tty:
            bar = "#" * int(fraction * 30)
            self.stream.write(f"\r{self.label} [{bar:<30}] {fraction * 100:3.0f}%")
            self.stream.flush()
        elif int(fraction * 4) > self._quarter:
            self._quarter = int(fraction * 4)
            self.stream.write(f"{self.label}: {fraction * 100:.0f}%\n")

    def done(self, text: str = "") -> None:
        if self.tty:
            self.stream.write(f"\r{self.label} [{'#' * 30}] done {text}\n")
        else:
            self.stream.write(f"{self.label}: done {text}\n")
        self.stream.flush()


def run_one(scn: Scenario, variant: Variant, mode: str, out: Path, seed: int = 0, progress=None,
            monitor_http: tuple[str, int] | None = None, solver: str | None = None) -> dict:
    """Fly one run and write its outputs; returns the metrics."""
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_cmpc_config()
    solver = solver or cfg.solver
    extra = {}
    if mode == "fast":
        from ground.scenario.lockstep import run_fast

        run = run_fast(scn, variant, cmpc_cfg=cfg, seed=seed, solver=solver, progress=progress)
        traj = run.trajectory
        extra = {"real_time_factor": run.real_time_factor, "seed": seed}
    else:
        from ground.scenario.stack import run_sitl

        run = run_sitl(scn, variant, out, progress=progress, monitor_http=monitor_http, solver=solver)
        traj = run.trajectory
        extra = {"tlog": run.tlog.name, "start_skew_s": run.start_skew_s, "max_tick_gap_s": run.max_tick_gap_s,
                 "max_telemetry_age_s": run.max_telemetry_age_s, "starved": run.starved, "overruns": run.overruns}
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


def verdict(scn: Scenario, first: dict, second: dict) -> tuple[str, str]:
    """("supported" | "partly supported" | "not supported", why) for the paper's claim on ``scn``;
    ``second`` is the run the paper says does better."""
    a, b = first, second
    if scn.claim == "less-perturbed":
        ta, tb = a["time_to_goal_s"], b["time_to_goal_s"]
        parts = (tb is not None and (ta is None or tb < ta), b["path_length_m"] < a["path_length_m"])
        why = (f"time to goal {_cell(tb)} s vs {_cell(ta)} s ({'earlier' if parts[0] else 'not earlier'}); "
               f"path {b['path_length_m']:.2f} m vs {a['path_length_m']:.2f} m "
               f"({'less' if parts[1] else 'not less'} perturbed)")
    elif scn.claim == "smaller-goal-deviation":
        parts = (b["mean_goal_deviation_m"] < a["mean_goal_deviation_m"],)
        why = (f"mean goal deviation {b['mean_goal_deviation_m']:.3f} m vs {a['mean_goal_deviation_m']:.3f} m; "
               f"returns to within 0.1 m of the goal {b['goal_crossings']} vs {a['goal_crossings']} times")
    else:
        va, vb = a["mean_speed_second_half_m_s"], b["mean_speed_second_half_m_s"]
        parts = (vb > LOOPING_SPEED_M_S and vb > 2 * va, va <= SETTLED_SPEED_M_S)
        why = (f"mean speed over the second half: ballistic contingency {vb:.3f} m/s "
               f"({'keeps moving' if parts[0] else 'does not keep moving'}), constant-velocity contingency "
               f"{va:.3f} m/s ({'comes to rest' if parts[1] else 'does not come to rest'}; rest means below "
               f"{SETTLED_SPEED_M_S} m/s)")
    if b["collided"]:
        return "not supported", why + "; and it collided"
    return ("supported" if all(parts) else "partly supported" if any(parts) else "not supported"), why


def paper(out: Path, mode: str, seed: int = 0, names: list[str] | None = None,
          solver: str | None = None) -> tuple[Path, list[dict]]:
    out.mkdir(parents=True, exist_ok=True)
    scns = [scenarios.load(n) for n in (names or [p.stem for p in scenarios.available()])]
    order = {"headon": 0, "headon-divert": 1, "hold-pass": 2, "hold-ballistic": 3, "hold-line": 4}
    scns.sort(key=lambda s: order.get(s.name, 99))
    runs = [(s, v) for s in scns for v in s.variants]
    rows: list[dict] = []
    sections = []
    t0 = time.monotonic()
    for k, (scn, variant) in enumerate(runs, 1):
        bar = Progress(f"[{k}/{len(runs)}] {scn.name} {variant.slug}")
        m = run_one(scn, variant, mode, out / scn.name / variant.slug, seed, bar, solver=solver)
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
        status, why = verdict(scn, pair[0], pair[-1]) if len(pair) > 1 else ("not checked", "one controller only")
        sections.append(f"### {scn.title} ({scn.paper}: `{scn.name}`)\n\n"
                        f"Claim ({CLAIM_TEXT[scn.claim]}): **{status}** by this run: {why}.\n\n"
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
    sub.add_parser("list", help="list the scenarios and the controllers each compares")
    r = sub.add_parser("run", help="fly one scenario with one controller",
                       description="Fly one scenario and write metrics.json, trajectory.csv, trajectory.png "
                                   "(and flight.tlog in sitl mode) into --out.")
    r.add_argument("scenario", metavar="NAME|FILE", help="a name from `cmpc scenario list`, or a TOML file")
    r.add_argument("--controller", choices=CONTROLLERS,
                   help="which controller (default: the scenario's last, i.e. the CMPC)")
    r.add_argument("--contingency", choices=sorted(PREDICTORS),
                   help="its hypothesis (default: as the scenario compares it)")
    _common(r, "runs/<scenario>-<controller>-<contingency>-<mode>")
    r.add_argument("--monitor", metavar="HOST:PORT",
                   help="sitl mode: watch the run live on the monitor's dashboard at http://HOST:PORT/ "
                        "(e.g. 127.0.0.1:8080)")
    q = sub.add_parser("paper", help="run every scenario with both of its controllers and write report.md",
                       description="Every scenario, each compared controller, then report.md with the metrics "
                                   "table, figure pairs (one controller above the other) and the paper's claims "
                                   "checked against our runs.")
    q.add_argument("--only", metavar="NAME", action="append", help="only this scenario (repeatable)")
    _common(q, "runs/paper-<mode>")


def _common(p: argparse.ArgumentParser, default_out: str) -> None:
    p.add_argument("--mode", choices=("fast", "sitl"), default="fast",
                   help="fast: lockstep in one process, faster than real time (default); sitl: the real processes")
    p.add_argument("--out", metavar="DIR", help=f"output directory (default {default_out})")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of noise and drops (fast mode; default 0)")
    p.add_argument("--solver", choices=SOLVERS,
                   help="exact: the certified optimum every tick, the paper's method (in fast mode without a "
                        "time limit; over the processes the best found by each tick's budget, its gap said); "
                        "fast: the same search cut at a fixed number of QPs (default: configs/cmpc.toml, exact)")


def main(args: argparse.Namespace) -> int:
    unwind_on_sigterm()
    if not 0 <= getattr(args, "seed", 0) < 2**31:
        raise ScenarioError(f"--seed must be an integer within [0, 2^31), got {args.seed}")
    if args.action == "list":
        for path in scenarios.available():
            scn = scenarios.load(path.stem)
            print(f"{scn.name:16s} {scn.paper:14s} {scn.title}")
            for v in scn.variants:
                print(f"{'':16s} {'':14s}   --controller {v.controller} --contingency {v.contingency}  ({v.label})")
        return 0
    if args.action == "run":
        scn = scenarios.load(args.scenario)
        variant = scn.variant(args.controller, args.contingency)
        out = Path(args.out or f"runs/{scn.name}-{variant.slug}-{args.mode}")
        http = None
        if args.monitor:
            from ground.monitor.app import parse_http

            if args.mode != "sitl":
                raise ScenarioError("--monitor needs --mode sitl (fast mode runs faster than anyone can watch)")
            http = parse_http(args.monitor, "--monitor")
            print(f"dashboard: http://{http[0]}:{http[1]}/ (from when the vehicle is up)")
        bar = Progress(f"{scn.name} {variant.slug} ({args.mode})")
        m = run_one(scn, variant, args.mode, out, args.seed, bar, http, args.solver)
        bar.done()
        print(table([m]))
        print(f"report: {out / 'report.md'} (metrics.json, trajectory.csv, trajectory.png"
              + (", flight.tlog, logs/" if args.mode == "sitl" else "") + ")")
        return 0
    out = Path(args.out or f"runs/paper-{args.mode}")
    report, rows = paper(out, args.mode, args.seed, args.only, args.solver)
    print(table(rows))
    print(f"report: {report}")
    return 0
