"""`cmpc scenario study`: which of the paper's claims hold, and under which reading of the paper.

    scenarios x the controllers each compares x profiles (every combination of the axes) x seeds
      -> lockstep runs spread over a process pool; each record appended to runs.jsonl as it ends
      -> a verdict per (scenario, profile, seed), judged as `cmpc scenario paper` judges one
      -> study.json (profiles, runs, verdicts) and study.md (per claim: each profile's verdict counts,
         the spread of the numbers the claim rests on, what the claim depends on)

A profile sets one value of each axis (a key of configs/cmpc.toml) over the base configuration.
Seed 0 flies without noise; seed k > 0 with seeded measurement noise on the vehicle and the
intruders' report drops reseeded. A run is a function of (scenario, controller, profile, seed)
only, so any number of workers gives the same records, and ``--resume`` flies only what is missing.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import math
import multiprocessing
import shlex
import signal
import statistics
import traceback
from dataclasses import dataclass
from pathlib import Path

from fc.cmpc.config import CmpcConfig, ConfigError, parse_overrides
from ground.progress import Progress
from ground.scenario import claims
from ground.scenario import spec as scenarios
from ground.scenario.spec import Scenario, ScenarioError

log = logging.getLogger("cmpc.scenario.study")

# The readings the paper leaves open, each an axis of the default study (key -> values).
DEFAULT_AXES: dict[str, tuple] = {
    "gamma_time": ("seconds", "steps"),
    "clearance": ("l1", "euclidean"),
    "safety_margin_m": (0.0, 0.15),
    "solver": ("exact", "fast"),
}
AXIS_WHY = {
    "gamma_time": "r_t = r0 gamma^t with \"t the time within the MPC problem\": t in seconds (the radius grows "
                  "1.33x over the 3 s horizon) or in steps, the index of x_t in eq. (7) (17x over 30 steps); "
                  "the paper does not say which",
    "clearance": "eq. (7) keeps the L1 distance above r_t + s, which lets the centres come as close as "
                 "(r_t + s)/sqrt(3); ours scales the margin so that the Euclidean distance keeps r0",
    "safety_margin_m": "the paper has a margin s in eq. (7) but gives no value; ours (0.15 m) covers how far "
                       "the vehicle strays from its plan at closest approach",
    "solver": "the paper solves by branch and bound (the certified optimum, `exact`); `fast` is the same "
              "search cut at a fixed number of QPs, a heuristic",
}
# The paper's formulation as literally as we read it: eq. (7) in L1 with no margin given, t the step
# index of eq. (7), branch and bound to the optimum.
PAPER_PROFILE = {"gamma_time": "steps", "clearance": "l1", "safety_margin_m": 0.0, "solver": "exact"}
NOISE = (0.002, 0.005)  # seed > 0: 1-sigma position (m) and velocity (m/s) noise of the measured state
TIMING_KEYS = ("solve_ms_p50", "solve_ms_p99", "real_time_factor")  # wall-clock metrics: vary run to run
STUDY_FILE, RUNS_FILE, REPORT_FILE, PLAN_FILE = "study.json", "runs.jsonl", "study.md", "plan.json"
FIGURE_PROFILES = ("paper", "ours")
README_BEGIN, README_END = "<!-- study:begin -->", "<!-- study:end -->"


class StudyError(ScenarioError):
    """A bad study definition or output directory; the message says which option."""


@dataclass(frozen=True)
class Study:
    """What a study flies: it is written to plan.json, so ``--resume`` continues the same one."""

    scenarios: tuple[str, ...]
    axes: dict[str, tuple]
    seeds: int
    base: dict              # the base configuration (CmpcConfig's fields)
    noise: tuple[float, float] = NOISE

    @property
    def profiles(self) -> dict[str, dict]:
        """name -> {axis: value}, every combination of the axes; the one that is the paper's
        formulation is named ``paper``, the one that is the base configuration ``ours``."""
        keys = list(self.axes)
        out = {}
        for values in itertools.product(*(self.axes[k] for k in keys)):
            setting = dict(zip(keys, values, strict=True))
            effective = self.base | setting
            if all(effective[k] == v for k, v in PAPER_PROFILE.items()):
                name = "paper"
            elif all(self.base[k] == v for k, v in setting.items()):
                name = "ours"
            else:
                name = "-".join(_text(v) for v in values) or "base"
            out[name] = setting
        return out

    def config(self, profile: str) -> CmpcConfig:
        return CmpcConfig(**self.base).replace(self.profiles[profile], f"profile {profile}")

    def tasks(self, scns: list[Scenario]) -> list[Task]:
        return [Task(s.name, v.controller, v.contingency, p, seed)
                for s in scns for p in self.profiles for v in s.variants for seed in range(self.seeds)]

    def to_json(self) -> dict:
        return {"scenarios": list(self.scenarios), "axes": {k: list(v) for k, v in self.axes.items()},
                "seeds": self.seeds, "noise": list(self.noise), "base": self.base}

    @classmethod
    def from_json(cls, doc: dict) -> Study:
        base = CmpcConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in doc["base"].items()})
        return cls(tuple(doc["scenarios"]), {k: tuple(v) for k, v in doc["axes"].items()}, int(doc["seeds"]),
                   dataclasses.asdict(base), tuple(doc["noise"]))


@dataclass(frozen=True)
class Task:
    scenario: str
    controller: str
    contingency: str
    profile: str
    seed: int

    @property
    def key(self) -> tuple:
        return (self.scenario, self.controller, self.contingency, self.profile, self.seed)


def parse_axes(items: list[str], base: CmpcConfig) -> dict[str, tuple]:
    """``KEY=V1,V2`` options as axes, each value checked as the configuration file's would be."""
    axes: dict[str, tuple] = {}
    for item in items:
        key, sep, values = item.partition("=")
        parts = [v.strip() for v in values.split(",")] if sep else []
        if not key.strip() or not parts or not all(parts):
            raise StudyError(f"--axis {item!r}: expected KEY=V1,V2,... (a key of configs/cmpc.toml)")
        parsed = [next(iter(parse_overrides([f"{key}={v}"], "--axis").items())) for v in parts]
        name = parsed[0][0]
        if name in axes:
            raise StudyError(f"--axis {name}: given twice")
        checked = tuple(getattr(base.replace({name: v}, f"--axis {name}={v}"), name) for _, v in parsed)
        if len(set(checked)) != len(checked):
            raise StudyError(f"--axis {name}: a value given twice")
        axes[name] = checked
    return axes


def default_axes(base: CmpcConfig) -> dict[str, tuple]:
    return {k: tuple(getattr(base.replace({k: v}), k) for v in values) for k, values in DEFAULT_AXES.items()}


# --- flying ----------------------------------------------------------------------------------

def fly(study_doc: dict, task: Task, out: str) -> dict:
    """One run of ``task`` (in a worker): its record, or ``{"error": ...}`` if it failed."""
    try:
        return _fly(Study.from_json(study_doc), task, Path(out))
    except Exception as e:  # a failed run is reported and flown again by --resume; the others go on
        log.debug("run %s failed", task, exc_info=True)
        return {"task": dataclasses.astuple(task), "error": f"{type(e).__name__}: {e}",
                "where": traceback.format_exc(limit=-3)}


def _fly(study: Study, task: Task, out: Path) -> dict:
    from ground.scenario import metrics
    from ground.scenario.lockstep import run_fast
    from sitl.config import load_vehicle_config

    scn = scenarios.load(task.scenario)
    variant = scn.variant(task.controller, task.contingency)
    cfg = study.config(task.profile)
    vcfg = load_vehicle_config()
    if task.seed:
        pos_m, vel_m_s = study.noise
        vcfg = dataclasses.replace(vcfg, noise=dataclasses.replace(vcfg.noise, position_m=pos_m, velocity_m_s=vel_m_s))
    run = run_fast(scn, variant, vehicle_cfg=vcfg, cmpc_cfg=cfg, seed=task.seed, solver=cfg.solver)
    m = metrics.compute(run.trajectory, cfg.ownship_radius_m, scenario=scn.name, controller=variant.slug,
                        mode="fast", solver=cfg.solver)
    m.update(label=variant.label, real_time_factor=run.real_time_factor, seed=task.seed)
    if task.seed == 0:  # the trajectories of the clean runs, for figures
        d = out / "runs" / task.profile / scn.name / variant.slug
        d.mkdir(parents=True, exist_ok=True)
        run.trajectory.write_csv(d / "trajectory.csv")
    return {"scenario": task.scenario, "controller": task.controller, "contingency": task.contingency,
            "profile": task.profile, "seed": task.seed, "metrics": m}


def _record_task(rec: dict) -> Task:
    return Task(rec["scenario"], rec["controller"], rec["contingency"], rec["profile"], rec["seed"])


def read_runs(path: Path) -> list[dict]:
    """The records in runs.jsonl; a line cut short (the process killed while writing it) is skipped."""
    out = []
    if not path.exists():
        return out
    for n, line in enumerate(path.read_text().splitlines(), 1):
        try:
            rec = json.loads(line)
            _record_task(rec)
            out.append(rec)
        except (json.JSONDecodeError, KeyError, TypeError):
            log.warning("%s:%d: not a complete record; that run is flown again", path, n)
    return out


def prepare(out: Path, study: Study | None, resume: bool, command: str = "") -> tuple[Study, str]:
    """(the study to fly into ``out``, the command that defined it): a new one (``out`` must not
    hold another), or with ``resume`` the one ``out`` holds (``study``, if given, must be the same)."""
    plan = out / PLAN_FILE
    if resume:
        if not plan.exists():
            raise StudyError(f"--resume: {out} holds no study ({PLAN_FILE} missing)")
        try:
            doc = json.loads(plan.read_text())
            held = Study.from_json(doc)
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise StudyError(f"--resume: {plan}: not a study plan ({e})") from None
        if study is not None and study != held:
            raise StudyError(f"--resume: {out} holds another study (its {PLAN_FILE}); resume it without "
                             "--scenarios/--axis/--seeds/--config/--set, or choose another --out")
        return held, doc.get("command", "")
    if study is None:
        raise StudyError("no study to fly")
    if plan.exists() or (out / RUNS_FILE).exists():
        raise StudyError(f"{out} already holds a study: --resume continues it, or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    plan.write_text(json.dumps(study.to_json() | {"command": command}, indent=2) + "\n")
    return study, command


def previous_elapsed(out: Path) -> float:
    """The flying time study.json in ``out`` says was spent before (0 without one)."""
    try:
        return float(json.loads((out / STUDY_FILE).read_text())["study"]["elapsed_s"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0.0


def run(study: Study, out: Path, workers: int = 1, progress=None) -> tuple[list[dict], list[dict], bool]:
    """Fly every task of ``study`` that ``out/runs.jsonl`` does not hold yet, appending each record
    as it ends. Returns (records in task order, failures, interrupted). Ctrl-C (or SIGTERM) stops
    the workers; what finished is kept."""
    scns = scenarios.load_many(list(study.scenarios))
    tasks = study.tasks(scns)
    index = {t.key: k for k, t in enumerate(tasks)}
    done = {}
    for rec in read_runs(out / RUNS_FILE):
        if _record_task(rec).key in index:
            done[_record_task(rec).key] = rec
    todo = [t for t in tasks if t.key not in done]
    failures: list[dict] = []
    interrupted = False
    doc = study.to_json()
    if progress is not None:
        progress.begin(len(tasks), len(done))
    with (out / RUNS_FILE).open("a") as runs_file:
        def keep(rec: dict) -> None:
            if "error" in rec:
                failures.append(rec)
                log.error("run %s failed: %s", "/".join(map(str, rec["task"])), rec["error"])
            else:
                runs_file.write(json.dumps(rec) + "\n")
                runs_file.flush()
                done[_record_task(rec).key] = rec
            if progress is not None:
                progress.step(len(done) + len(failures))

        try:
            if workers <= 1 or len(todo) <= 1:
                for t in todo:
                    keep(fly(doc, t, str(out)))
            else:
                ctx = multiprocessing.get_context("spawn")
                pool = ctx.Pool(min(workers, len(todo)), initializer=_worker_init)
                try:
                    for rec in pool.imap_unordered(_fly_star, [(doc, t, str(out)) for t in todo]):
                        keep(rec)
                    pool.close()
                except BaseException:
                    pool.terminate()
                    raise
                finally:
                    pool.join()
        except KeyboardInterrupt:
            interrupted = True
    records = sorted(done.values(), key=lambda r: index[_record_task(r).key])
    return records, failures, interrupted


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent decides


def _fly_star(args: tuple) -> dict:
    return fly(*args)


class StudyProgress:
    """The study's progress bar: runs done of all, the time left at the rate so far."""

    def __init__(self):
        self.total = self.start = 0
        self.bar: Progress | None = None

    def begin(self, total: int, start: int) -> None:
        self.total, self.start = total, start
        self.bar = Progress("study", lines=20, eta=True)

    def step(self, done: int) -> None:
        left = self.total - self.start
        self.bar((done - self.start) / left if left else 1.0, f"{done}/{self.total} runs")

    def done(self, text: str) -> None:
        if self.bar is not None:
            self.bar.done(text)


# --- judging ---------------------------------------------------------------------------------

def verdicts(study: Study, records: list[dict]) -> list[dict]:
    """Per (scenario, profile): the claim's verdict counted over the seeds with both runs."""
    scns = scenarios.load_many(list(study.scenarios))
    by = {(r["scenario"], r["controller"], r["contingency"], r["profile"], r["seed"]): r["metrics"] for r in records}
    out = []
    for scn in scns:
        if len(scn.variants) < 2:
            continue
        first, second = scn.variants[0], scn.variants[-1]
        for profile in study.profiles:
            counts = dict.fromkeys(claims.VERDICTS, 0)
            evidence = []
            for seed in range(study.seeds):
                a = by.get((scn.name, first.controller, first.contingency, profile, seed))
                b = by.get((scn.name, second.controller, second.contingency, profile, seed))
                if a is None or b is None:
                    continue
                counts[claims.verdict(scn.claim, a, b)[0]] += 1
                evidence.append(claims.evidence(scn.claim, a, b))
            out.append({"scenario": scn.name, "claim": scn.claim, "profile": profile,
                        "supported": counts[claims.SUPPORTED], "partly": counts[claims.PARTLY],
                        "not_supported": counts[claims.NOT_SUPPORTED], "n": sum(counts.values()),
                        "evidence": {k: _spread([e[k] for e in evidence]) for k, _ in claims.EVIDENCE[scn.claim]}})
    return out


def _spread(values: list[float | None]) -> dict:
    known = [v for v in values if v is not None]
    return {"median": statistics.median(known) if known else None, "min": min(known, default=None),
            "max": max(known, default=None), "n": len(known), "undefined": len(values) - len(known)}


def _score(v: dict) -> float:
    """Support on a 0..1 scale: supported 1, partly 1/2."""
    return (v["supported"] + 0.5 * v["partly"]) / v["n"] if v["n"] else math.nan


def depends(study: Study, rows: list[dict]) -> str:
    """What one claim's verdict (its rows, one per profile) depends on, in a sentence."""
    rows = [r for r in rows if r["n"]]
    if not rows:
        return "no runs yet"
    total = sum(r["n"] for r in rows)
    score = sum(_score(r) * r["n"] for r in rows) / total
    if all(r["supported"] == r["n"] for r in rows):
        return "holds in every profile and seed"
    if all(r["not_supported"] == r["n"] for r in rows):
        return "holds in no profile and no seed"
    profiles = study.profiles
    parts = []
    for axis, values in study.axes.items():
        means = []
        for v in values:
            sel = [r for r in rows if profiles[r["profile"]][axis] == v]
            n = sum(r["n"] for r in sel)
            means.append((v, sum(_score(r) * r["n"] for r in sel) / n if n else math.nan))
        known = [s for _, s in means if not math.isnan(s)]
        if known and max(known) - min(known) >= 0.5:
            parts.append(f"`{axis}` (support " + ", ".join(f"{_pct(s)} with {_text(v)}" for v, s in means) + ")")
    if parts:
        return "depends on " + " and ".join(parts)
    if all(r["supported"] in (0, r["n"]) and r["partly"] in (0, r["n"]) for r in rows):
        return f"support {_pct(score)} overall; no one axis decides it"
    return f"support {_pct(score)} overall; it moves with the seed more than with any one axis"


# --- reporting -------------------------------------------------------------------------------

def write_outputs(study: Study, out: Path, records: list[dict], elapsed_s: float, workers: int,
                  command: str, readme: Path | None = None) -> Path:
    """study.json and study.md from the records so far; with ``readme``, its study section too."""
    rows = verdicts(study, records)
    doc = {"profiles": study.profiles, "runs": records,
           "verdicts": [{k: v for k, v in r.items() if k != "evidence"} for r in rows],
           "evidence": [{"scenario": r["scenario"], "profile": r["profile"], **r["evidence"]} for r in rows],
           "study": study.to_json() | {"command": command, "elapsed_s": elapsed_s, "workers": workers}}
    (out / STUDY_FILE).write_text(json.dumps(doc, indent=1) + "\n")
    figures = _figures(study, out)
    (out / REPORT_FILE).write_text(report(study, records, rows, elapsed_s, workers, command, figures))
    if readme is not None:
        update_readme(readme, readme_section(study, rows, command))
    return out / REPORT_FILE


def report(study: Study, records: list[dict], rows: list[dict], elapsed_s: float, workers: int,
           command: str, figures: dict) -> str:
    scns = scenarios.load_many(list(study.scenarios))
    profiles = study.profiles
    total = sum(len(s.variants) for s in scns) * len(profiles) * study.seeds
    axes = list(study.axes)
    lines = [
        "# Which of the paper's claims hold: a study",
        "",
        f"{len(records)} of {total} lockstep runs: {len(scns)} scenario{'s' if len(scns) != 1 else ''} x the "
        f"controllers each compares x "
        f"{len(profiles)} profiles x {study.seeds} seeds (seed 0 without noise, the others with "
        f"{study.noise[0] * 1e3:g} mm / {study.noise[1] * 1e3:g} mm/s of measurement noise), "
        f"{_duration(elapsed_s)} of flying on {workers} worker{'s' if workers != 1 else ''}. Made by:",
        "",
        f"    {command}",
        "",
        "Each verdict is judged as `cmpc scenario paper` judges one (`ground/scenario/claims.py`); "
        "\"k of n\" counts seeds.",
        "",
        "## The profiles",
        "",
        "| profile | " + " | ".join(f"`{a}`" for a in axes) + " |",
        "|---|" + "---|" * len(axes),
    ]
    for name, setting in profiles.items():
        lines.append(f"| {name} | " + " | ".join(_text(setting[a]) for a in axes) + " |")
    lines += ["", "`paper`: the paper's formulation as literally as we read it; `ours`: the base configuration "
              "(configs/cmpc.toml unless --config/--set said otherwise). Why each is an axis:", ""]
    lines += [f"* `{a}`: {AXIS_WHY.get(a, 'given with --axis')}." for a in axes]
    lines += ["", "## Summary", "", "Seeds that support the claim, of those flown:", "",
              "| experiment | claim | `paper` | `ours` | all profiles | what it depends on |",
              "|---|---|---|---|---|---|"]
    for scn in scns:
        mine = [r for r in rows if r["scenario"] == scn.name]
        if not mine:
            continue
        lines.append(f"| {scn.paper} {scn.name} | {claims.CLAIM_TEXT[scn.claim]} | {_counts(mine, 'paper')} | "
                     f"{_counts(mine, 'ours')} | {_counts(mine)} | {depends(study, mine)} |")
    for scn in scns:
        mine = [r for r in rows if r["scenario"] == scn.name]
        if not mine:
            continue
        ev = claims.EVIDENCE[scn.claim]
        lines += ["", f"## {scn.title} ({scn.paper}: `{scn.name}`)", "",
                  f"Claim: {claims.CLAIM_TEXT[scn.claim]}. First {scn.variants[0].label}, then "
                  f"{scn.variants[-1].label}. **{depends(study, mine)}.**", "",
                  "| profile | supported | partly | not supported | " + " | ".join(h for _, h in ev) + " |",
                  "|---|---|---|---|" + "---|" * len(ev)]
        for r in mine:
            cells = [_spread_text(r["evidence"][k]) for k, _ in ev]
            lines.append(f"| {r['profile']} | {r['supported']} of {r['n']} | {r['partly']} of {r['n']} | "
                         f"{r['not_supported']} of {r['n']} | " + " | ".join(cells) + " |")
        lines.append("")
        lines.append("Spreads: median [min, max] over the seeds.")
        for profile in FIGURE_PROFILES:
            if (scn.name, profile) in figures:
                lines += ["", f"![{scn.name}, {profile}]({figures[scn.name, profile]})", "",
                          f"Profile `{profile}`, seed 0. Top: {scn.variants[0].label}; bottom: "
                          f"{scn.variants[-1].label}; the first {scn.figure_window_s:g} s, a dot every 0.1 s."]
    return "\n".join(lines) + "\n"


def _figures(study: Study, out: Path) -> dict:
    """The figure pairs of the paper's and our profile (seed 0), where both runs are there."""
    from ground.scenario import figures
    from ground.scenario.metrics import Trajectory

    made = {}
    for scn in scenarios.load_many(list(study.scenarios)):
        radii = {a.intruder.id: a.intruder.radius_m for a in scn.aircraft()}
        for profile in FIGURE_PROFILES:
            if profile not in study.profiles:
                continue
            csvs = [out / "runs" / profile / scn.name / v.slug / "trajectory.csv" for v in scn.variants]
            if not all(p.exists() for p in csvs):
                continue
            (out / "figures").mkdir(exist_ok=True)
            name = f"figures/{scn.name}-{profile}.png"
            figures.pair_png(out / name, [(v.label, Trajectory.read_csv(p, radii))
                                          for v, p in zip(scn.variants, csvs, strict=True)],
                             scn.base_ned_m, scn.figure_window_s)
            made[scn.name, profile] = name
    return made


def readme_section(study: Study, rows: list[dict], command: str) -> str:
    """The README's table of the claims, from a study."""
    scns = scenarios.load_many(list(study.scenarios))
    lines = [README_BEGIN,
             f"From `{command}` ({len(study.profiles)} profiles x {study.seeds} seeds; every table in "
             "[docs/study.md](docs/study.md)): \"k of n\" counts the seeds that support the claim.",
             "",
             "| experiment | the paper's claim | `paper` profile | `ours` | what it depends on |",
             "|---|---|---|---|---|"]
    for scn in scns:
        mine = [r for r in rows if r["scenario"] == scn.name]
        if mine:
            lines.append(f"| {scn.paper} `{scn.name}` | {claims.CLAIM_TEXT[scn.claim]} | {_counts(mine, 'paper')} | "
                         f"{_counts(mine, 'ours')} | {depends(study, mine)} |")
    return "\n".join(lines + [README_END])


def update_readme(path: Path, section: str) -> None:
    """Replace the study section of ``path`` (between its markers) with ``section``."""
    text = path.read_text()
    begin, end = text.find(README_BEGIN), text.find(README_END)
    if begin < 0 or end < begin:
        raise StudyError(f"--readme {path}: no {README_BEGIN} ... {README_END} section to replace")
    path.write_text(text[:begin] + section + text[end + len(README_END):])


def _counts(rows: list[dict], profile: str | None = None) -> str:
    """The seeds that support the claim, "k of n" (and how many partly), over the rows of ``profile``."""
    sel = [r for r in rows if profile in (None, r["profile"])]
    n = sum(r["n"] for r in sel)
    if not n:
        return "-"
    s, p = sum(r["supported"] for r in sel), sum(r["partly"] for r in sel)
    return f"{s} of {n}" + (f" (partly {p})" if p else "")


def _spread_text(s: dict) -> str:
    if s["median"] is None:
        return "never" if s["undefined"] else "-"
    text = f"{s['median']:+.3f} [{s['min']:+.3f}, {s['max']:+.3f}]"
    return text + (f"; {s['undefined']} never" if s["undefined"] else "")


def _pct(score: float) -> str:
    return "-" if math.isnan(score) else f"{score * 100:.0f} %"


def _text(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _duration(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600} h {s % 3600 // 60} min" if s >= 3600 else f"{s // 60} min {s % 60} s" if s >= 60 else f"{s} s"


def command_line(argv: list[str]) -> str:
    return "cmpc " + " ".join(shlex.quote(a) for a in argv)


def study_from_options(names: list[str] | None, axes: list[str] | None, seeds: int | None,
                       base: CmpcConfig) -> Study:
    """The study the command line defines (defaults: every scenario, the default axes, 8 seeds)."""
    if seeds is not None and not 1 <= seeds <= 10_000:
        raise StudyError(f"--seeds must be within [1, 10000], got {seeds}")
    try:
        chosen = parse_axes(axes, base) if axes else default_axes(base)
    except ConfigError as e:
        raise StudyError(str(e)) from None
    scns = scenarios.load_many(names)
    return Study(tuple(s.name for s in scns), chosen, 8 if seeds is None else seeds, dataclasses.asdict(base))
