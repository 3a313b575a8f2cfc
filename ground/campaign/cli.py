"""`cmpc campaign run | report | records | replay | check`: encounter Monte Carlo with risk ratios."""

from __future__ import annotations

import argparse
import json
import os
import random
import shlex
import time
from pathlib import Path

from ground import pool
from ground.campaign import run as campaign
from ground.campaign.run import CONTROLLERS, DEFAULT_CONTROLLERS, FLOWN, CampaignError
from ground.progress import BatchProgress
from ground.records import add_format_arguments, write_records
from ground.scenario.options import add_controller_arguments, controller_config
from ground.signals import unwind_on_sigterm


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    r = sub.add_parser(
        "run", help="fly N sampled encounters with each controller",
        description="Sample encounters 0..N-1 from the encounter model (configs/encounters.toml) with the seed and "
                    "fly each with every controller (the same encounter for each: paired), in lockstep, on a local "
                    "process pool or a Ray cluster. Each record is appended to DIR/runs.jsonl as it ends; Ctrl-C "
                    "or SIGTERM keeps what finished and --resume flies only what is missing. Then writes the report. "
                    "The controllers: " + "; ".join(f"{f.name}: {f.about}" for f in FLOWN.values()) + ".")
    r.add_argument("--encounters", type=int, metavar="N", help="how many encounters (default 100)")
    r.add_argument("--seed", type=int, metavar="S", help="the campaign's seed (default 0)")
    r.add_argument("--controllers", metavar="LIST", help=f"comma-separated, of {','.join(CONTROLLERS)} (default: "
                   f"{','.join(DEFAULT_CONTROLLERS)})")
    r.add_argument("--contingency", metavar="NAME",
                   help="the intruder hypothesis of mpc and of cmpc's contingency horizon (default constant-velocity)")
    r.add_argument("--model", metavar="FILE", help="encounter model (default configs/encounters.toml)")
    r.add_argument("--surveillance", metavar="PROFILE",
                   help="the intruders' reports as a medium gives them, in place of the model's [surveillance]: "
                        "zenoh, adsb or remote-id (configs/surveillance.toml); the encounters stay the same")
    add_controller_arguments(r)
    where = r.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="W", help="local worker processes (default: one a core)")
    where.add_argument("--ray", metavar="auto|local|ADDRESS",
                       help="run on Ray: auto joins the cluster of this machine (or starts one), local starts one "
                            "here, ADDRESS (host:port of a head node) submits to it; pip install '.[cluster]'")
    r.add_argument("--batch", type=int, default=8, metavar="K",
                   help="encounters per Ray task, each flown with every controller (default 8)")
    r.add_argument("--out", metavar="DIR", required=True, help="output directory")
    r.add_argument("--resume", action="store_true", help="continue the campaign in --out")
    r.add_argument("--add-controllers", metavar="LIST",
                   help="with --resume: fly these controllers too, on the same encounters (the records kept pair "
                        "with them)")
    rep = sub.add_parser("report", help="summary.json, report.md and miss_cdf.png of a campaign",
                         description="Per controller P(NMAC) and P(LoWC) with 95 % Wilson intervals, risk ratios "
                                     "with paired-bootstrap 95 % intervals, the NMACs per bin of each sampled "
                                     "parameter, the closest encounters and the throughput.")
    rep.add_argument("dir", metavar="DIR")
    rec = sub.add_parser("records", help="a campaign's records as JSON lines, CSV or Parquet",
                         description="Every record of the campaign in DIR, in the campaign's order; with an oracle "
                                     "in the campaign, each also says whether the oracle had an NMAC in its "
                                     "encounter (oracle_nmac). The columns: docs/usage.md, Records.")
    rec.add_argument("dir", metavar="DIR")
    add_format_arguments(rec)
    rp = sub.add_parser("replay", help="fly one encounter of a campaign again, with its figure",
                        description="Fly encounter INDEX of the campaign in DIR with each of its controllers, compare "
                                    "with the recorded runs and write trajectories and a figure.")
    rp.add_argument("dir", metavar="DIR")
    rp.add_argument("index", type=int, metavar="INDEX")
    rp.add_argument("--out", metavar="DIR", help="where to write (default DIR/replay-INDEX)")
    ck = sub.add_parser("check", help="fly a sample of a campaign's encounters again: are its records this build's?",
                        description="Draw N of the encounters DIR holds every controller's record of (seeded), fly "
                                    "each again with every controller on this build and compare every field but the "
                                    "wall-clock times with the records. Exits 1 if any run differs (and names it).")
    ck.add_argument("dir", metavar="DIR")
    ck.add_argument("--encounters", type=int, default=40, metavar="N", help="how many to fly again (default 40)")
    ck.add_argument("--seed", type=int, default=0, metavar="S", help="the sample's seed (default 0)")
    ck.add_argument("--workers", type=int, metavar="W", help="local worker processes (default: one a core)")


def main(args: argparse.Namespace) -> int:
    unwind_on_sigterm()
    if args.action == "run":
        return _run(args)
    out = Path(args.dir)
    held = campaign.prepare(out, None, resume=True)
    records = campaign.read_runs(out / campaign.RUNS_FILE)
    order = {t: k for k, t in enumerate(held.tasks())}
    records = sorted((r for r in records if campaign.key(r) in order), key=lambda r: order[campaign.key(r)])
    if args.action == "records":
        from ground.campaign.report import oracle_avoided

        avoided = oracle_avoided(records)  # each record says whether the oracle avoided its encounter
        rows = [r | ({} if (known := avoided.get(int(r["encounter"]))) is None else {"oracle_nmac": not known})
                for r in records]
        return write_records(rows, args)
    if args.action == "report":
        from ground.campaign import report

        path = report.write(out, records, held.controllers, held.to_json(), _elapsed(out), _command(out))
        print(f"report: {path} (summary.json, miss_cdf.png)")
        return 0
    if args.action == "check":
        return _check(held, records, args.encounters, args.seed, args.workers)
    return _replay(out, held, records, args.index, Path(args.out) if args.out else out / f"replay-{args.index}")


def _run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    workers = args.workers if args.workers is not None else os.cpu_count() or 1
    if not 1 <= workers <= 256:
        raise CampaignError(f"--workers must be within [1, 256], got {workers}")
    if not 1 <= args.batch <= 10_000:
        raise CampaignError(f"--batch must be within [1, 10000], got {args.batch}")
    given = any(v is not None for v in (args.encounters, args.seed, args.controllers, args.contingency, args.model,
                                        args.config, args.preset, args.surveillance)) or args.overrides
    defined = None
    if given or not args.resume:
        cfg = controller_config(args)
        controllers = tuple(c.strip() for c in args.controllers.split(",")) if args.controllers else DEFAULT_CONTROLLERS
        defined = campaign.new_campaign(args.model, 0 if args.seed is None else args.seed,
                                        100 if args.encounters is None else args.encounters, controllers,
                                        _contingency(args.contingency), cfg, args.surveillance)
    if args.add_controllers is not None and not args.resume:
        raise CampaignError("--add-controllers continues a campaign: give --resume too")
    held = campaign.prepare(out, defined, args.resume)
    if args.add_controllers is not None:
        before = held.controllers
        held = campaign.add_controllers(out, held, tuple(c.strip() for c in args.add_controllers.split(",")))
        added = [c for c in held.controllers if c not in before]
        if added and (out / "command.txt").exists():  # the commands that made the campaign, in order
            with open(out / "command.txt", "a") as f:
                f.write(shlex.join(["cmpc", "campaign", "run", "--resume", "--add-controllers", ",".join(added),
                                    "--out", args.out]) + "\n")
    if not args.resume:
        (out / "command.txt").write_text(_command_line(args) + "\n")
    bar = ClockedProgress(out / "elapsed.json", _elapsed(out) or 0.0)
    outcome = campaign.run(held, out, workers, args.ray, bar, args.batch)
    elapsed = bar.write()
    total = len(held.tasks())
    bar.done(f"{len(outcome.records)} of {total} runs", bool(outcome.stopped))
    from ground.campaign import report

    path = report.write(out, outcome.records, held.controllers, held.to_json(), elapsed, _command(out))
    print(f"report: {path} (summary.json, runs.jsonl, miss_cdf.png)")
    return pool.finish(outcome.stopped, len(outcome.failures), len(outcome.records), total,
                       out / campaign.FAILURES_FILE, f"cmpc campaign run --resume --out {out}")


class ClockedProgress(BatchProgress):
    """The campaign's progress bar, keeping ``elapsed.json`` (the time spent flying it, over every
    resume) up to date as records come in, so a campaign killed outright loses at most ``every_s``."""

    def __init__(self, path: Path, before_s: float, every_s: float = 10.0):
        super().__init__("campaign")
        self.path, self.before_s, self.every_s = path, before_s, every_s
        self.t0 = self.last = time.monotonic()

    def step(self, done: int) -> None:
        super().step(done)
        if time.monotonic() - self.last >= self.every_s:
            self.write()

    def write(self) -> float:
        """Write elapsed.json now; the seconds it says."""
        self.last = time.monotonic()
        elapsed = self.before_s + self.last - self.t0
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"elapsed_s": elapsed}) + "\n")
        tmp.replace(self.path)  # whole or not at all: a kill mid-write keeps the last one
        return elapsed


def _replay(out: Path, held, records: list[dict], index: int, dest: Path) -> int:
    from ground.scenario import figures

    if not 0 <= index < held.encounters:
        raise CampaignError(f"INDEX must be within [0, {held.encounters - 1}], got {index}")
    dest.mkdir(parents=True, exist_ok=True)
    recorded = {r["controller"]: r for r in records if r["encounter"] == index}
    trajs = []
    for controller in held.controllers:
        rec, traj = campaign.replay(held, index, controller)
        traj.write_csv(dest / f"{controller}.csv")
        trajs.append((f"{controller}: min sep {rec['min_separation_m']:.3f} m"
                      + (" NMAC" if rec["nmac"] else ""), traj))
        same = recorded.get(controller)
        agree = "not recorded" if same is None else "same as recorded" if campaign.differs(same, rec) is None \
            else "DIFFERS from the record"
        print(f"{controller:5s} min separation {rec['min_separation_m']:.3f} m, NMAC {rec['nmac']}, LoWC "
              f"{rec['lowc']}, fallbacks {rec['fallbacks']}: {agree}")
    enc = campaign.encounter(held, index)
    radii = held.controller_config.ownship_radius_m + enc.intruders[0]["radius_m"]
    figures.compare_png(dest / "encounter.png", trajs, enc.start_ned_m, radii, f"encounter {index} (seed {held.seed})")
    (dest / "encounter.json").write_text(json.dumps({"encounter": index, "seed": held.seed, "params": enc.params,
                                                     "intruders": enc.intruders, "wind": enc.wind}, indent=1) + "\n")
    print(f"figure: {dest / 'encounter.png'} (trajectories {', '.join(f'{c}.csv' for c in held.controllers)}, "
          "encounter.json)")
    return 0


def _check(held, records: list[dict], n: int, seed: int, workers: int | None) -> int:
    workers = workers if workers is not None else os.cpu_count() or 1
    if not 1 <= workers <= 256:
        raise CampaignError(f"--workers must be within [1, 256], got {workers}")
    recorded = {campaign.key(r): r for r in records}
    whole = [k for k in range(held.encounters) if all((k, c) in recorded for c in held.controllers)]
    if not whole:
        raise CampaignError("no encounter holds every controller's record yet: nothing to check")
    if not 1 <= n <= len(whole):
        raise CampaignError(f"--encounters must be within [1, {len(whole)}] (the encounters with every controller's "
                            f"record), got {n}")
    sample = sorted(random.Random(seed).sample(whole, n))
    items = [(held.to_json(), k, held.controllers) for k in sample]
    bar = BatchProgress("check")
    bar.begin(n * len(held.controllers), 0)
    flown, differ, failed = 0, [], []
    try:
        for i, recs in pool.imap(campaign.fly, items, workers):
            if isinstance(recs, pool.WorkerDied):
                recs = [{"encounter": sample[i], "controller": c, "error": f"its worker died (exit code "
                         f"{recs.exitcode})"} for c in held.controllers]
            for rec in recs:
                run = f"encounter {rec['encounter']}, {rec['controller']}"
                if "error" in rec:
                    failed.append(f"{run}: {rec['error']}")
                elif (field := campaign.differs(recorded[campaign.key(rec)], rec)) is not None:
                    differ.append(f"{run}: {field}")
                flown += 1
                bar.step(flown)
    except BaseException:  # Ctrl-C or SIGTERM: say what was found before going
        bar.done(f"{flown} of {n * len(held.controllers)} runs flown", stopped=True)
        _print_check(flown, differ, failed, sample)
        raise
    bar.done(f"{flown - len(differ) - len(failed)} of {flown} runs as recorded")
    _print_check(flown, differ, failed, sample)
    return 1 if differ or failed else 0


def _print_check(flown: int, differ: list[str], failed: list[str], sample: list[int]) -> None:
    print(f"check: {flown - len(differ) - len(failed)} of {flown} runs as recorded (encounters "
          f"{', '.join(map(str, sample))})")
    for line in differ:
        print(f"DIFFERS: {line}")
    for line in failed:
        print(f"FAILED: {line}")


def _contingency(text: str | None) -> str:
    from fc.cmpc.predictors import contingency_names

    try:
        return contingency_names(text or "constant-velocity")
    except ValueError as e:
        raise CampaignError(f"--contingency: {e}") from None


def _command_line(args: argparse.Namespace) -> str:
    """The options that define the campaign, as given."""
    parts = ["cmpc", "campaign", "run"]
    for flag, value in (("--encounters", args.encounters), ("--seed", args.seed), ("--controllers", args.controllers),
                        ("--contingency", args.contingency), ("--model", args.model), ("--config", args.config),
                        ("--preset", args.preset), ("--surveillance", args.surveillance)):
        if value is not None:
            parts += [flag, str(value)]
    for item in args.overrides:
        parts += ["--set", item]
    return " ".join(shlex.quote(p) for p in [*parts, "--out", args.out])


def _elapsed(out: Path) -> float | None:
    try:
        return float(json.loads((out / "elapsed.json").read_text())["elapsed_s"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _command(out: Path) -> str:
    """The commands that made the campaign, in order, each in backticks."""
    try:
        lines = [line for line in (out / "command.txt").read_text().splitlines() if line.strip()]
    except OSError:
        lines = []
    return ", then ".join(f"`{line}`" for line in lines or [f"cmpc campaign run --out {out}"])
