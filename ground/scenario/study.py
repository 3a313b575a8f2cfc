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
import hashlib
import itertools
import json
import logging
import math
import os
import shlex
import statistics
import traceback
from dataclasses import dataclass
from pathlib import Path

from fc.cmpc.config import CmpcConfig, ConfigError, parse_overrides
from fc.frames import DEFAULT_FIELD_CONFIG
from ground import pool
from ground.progress import duration_text
from ground.scenario import claims
from ground.scenario import spec as scenarios
from ground.scenario.spec import Scenario, ScenarioError
from ground.signals import Terminated
from sitl.config import DEFAULT_VEHICLE_CONFIG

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
FAILURES_FILE = "failures.jsonl"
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
        """name -> {axis: value}, every combination of the axes. The one combination that is the
        paper's formulation is named ``paper``, the one that is the base configuration ``ours``; the
        others by their values."""
        keys = list(self.axes)
        settings = [dict(zip(keys, values, strict=True)) for values in itertools.product(*self.axes.values())]
        paper = [k for k, st in enumerate(settings) if all((self.base | st)[a] == v for a, v in PAPER_PROFILE.items())]
        ours = [k for k, st in enumerate(settings) if all(self.base[a] == v for a, v in st.items())]
        names = ["-".join(value_text(v) for v in st.values()) or "base" for st in settings]
        if len(set(names)) < len(names):  # values that print alike (0.1000001, 0.1000002)
            names = ["-".join(repr(v) for v in st.values()) for st in settings]
        if len(ours) == 1:
            names[ours[0]] = "ours"
        if len(paper) == 1:
            names[paper[0]] = "paper"
        return dict(zip(names, settings, strict=True))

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
        """A study from plan.json, every value checked again; ValueError if it is not one."""
        base = CmpcConfig().replace(doc["base"], "base")  # checked; lists read as vectors
        axes = {k: tuple(v) for k, v in doc["axes"].items()}
        check_axes(axes, base)
        seeds = doc["seeds"]
        if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= MAX_SEEDS:
            raise ValueError(f"seeds: expected an integer within [1, {MAX_SEEDS}], got {seeds!r}")
        noise = tuple(float(v) for v in doc["noise"])
        if len(noise) != 2 or not all(0.0 <= v < 1.0 for v in noise):
            raise ValueError(f"noise: expected [position_m, velocity_m_s], got {doc['noise']!r}")
        return cls(tuple(str(n) for n in doc["scenarios"]), axes, seeds, dataclasses.asdict(base), noise)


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


MAX_SEEDS = 10_000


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
        if isinstance(getattr(base, name), tuple):
            raise StudyError(f"--axis {name}: a list-valued key cannot be an axis (fly one study per value "
                             "with --set)")
        if name in axes:
            raise StudyError(f"--axis {name}: given twice")
        axes[name] = tuple(v for _, v in parsed)
    return check_axes(axes, base, "--axis")


def check_axes(axes: dict[str, tuple], base: CmpcConfig, where: str = "axes") -> dict[str, tuple]:
    """``axes`` with each value as the configuration reads it; StudyError for an unknown key, a
    value out of range or a value given twice."""
    out = {}
    for name, values in axes.items():
        if not values:
            raise StudyError(f"{where} {name}: no values")
        try:
            checked = tuple(getattr(base.replace({name: v}, f"{where} {name}={value_text(v)}"), name) for v in values)
        except ConfigError as e:
            raise StudyError(str(e)) from None
        if isinstance(checked[0], tuple):
            raise StudyError(f"{where} {name}: a list-valued key cannot be an axis")
        if len(set(checked)) != len(checked):
            raise StudyError(f"{where} {name}: a value given twice")
        out[name] = checked
    return out


def default_axes(base: CmpcConfig) -> dict[str, tuple]:
    return {k: tuple(getattr(base.replace({k: v}), k) for v in values) for k, values in DEFAULT_AXES.items()}


# --- flying ----------------------------------------------------------------------------------

def fly(study_doc: dict, task: Task, out: str) -> dict:
    """One run of ``task`` (in a worker): its record, or ``{"error": ...}`` if it failed."""
    try:
        return _fly(Study.from_json(study_doc), task, Path(out))
    except Exception as e:  # a failed run is reported and flown again by --resume; the others go on
        return _failure(task, f"{type(e).__name__}: {e}", traceback.format_exc())


def _failure(task: Task, error: str, where: str = "") -> dict:
    return {"task": dataclasses.asdict(task), "error": error, "where": where}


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
        tmp = d / f"trajectory.csv.{os.getpid()}"
        run.trajectory.write_csv(tmp)
        tmp.replace(d / "trajectory.csv")  # whole or not at all, if the worker is stopped meanwhile
    return {"scenario": task.scenario, "controller": task.controller, "contingency": task.contingency,
            "profile": task.profile, "seed": task.seed, "metrics": m}


def _record_task(rec: dict) -> Task:
    task = Task(rec["scenario"], rec["controller"], rec["contingency"], rec["profile"], rec["seed"])
    if not isinstance(rec["metrics"], dict):
        raise TypeError("metrics is not a mapping")
    return task


def read_runs(path: Path) -> list[dict]:
    """The whole records of runs.jsonl (see :class:`ground.pool.RunLog`)."""
    return pool.RunLog(path.parent, _record_task, runs=path.name).read()


def input_digests(names: tuple[str, ...]) -> dict[str, str]:
    """SHA-256 of the files a run reads besides the plan (the vehicle, the field, the scenarios)."""
    paths = [DEFAULT_VEHICLE_CONFIG, DEFAULT_FIELD_CONFIG, *(scenarios.resolve(n) for n in names)]
    return {p.name if p.parent.name == "configs" else f"scenarios/{p.name}": hashlib.sha256(p.read_bytes()).hexdigest()
            for p in paths}


def prepare(out: Path, study: Study | None, resume: bool, command: str = "") -> tuple[Study, str]:
    """(the study to fly into ``out``, the command that defined it): a new one (``out`` must not
    hold another), or with ``resume`` the one ``out`` holds (``study``, if given, must be the same,
    and so must the vehicle, field and scenario files it was begun with)."""
    plan = out / PLAN_FILE
    if resume:
        if not plan.exists():
            raise StudyError(f"--resume: {out} holds no study ({PLAN_FILE} missing)")
        try:
            doc = json.loads(plan.read_text())
            held = Study.from_json(doc)
        except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise StudyError(f"--resume: {plan}: not a study plan ({e})") from None
        if study is not None and study != held:
            differ = [f.name for f in dataclasses.fields(Study) if getattr(study, f.name) != getattr(held, f.name)]
            raise StudyError(f"--resume: {out} holds another study (its {', '.join(differ)} differ); resume it "
                             "without --scenarios/--axis/--seeds/--config/--set, or choose another --out")
        changed = [k for k, v in input_digests(held.scenarios).items() if doc.get("inputs", {}).get(k) != v]
        if changed:
            raise StudyError(f"--resume: {', '.join(changed)} changed since the study in {out} began: its runs would "
                             "mix two setups; begin a new study (another --out)")
        return held, doc.get("command", "")
    if study is None:
        raise StudyError("no study to fly")
    if plan.exists() or (out / RUNS_FILE).exists():
        raise StudyError(f"{out} already holds a study: --resume continues it, or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    doc = study.to_json() | {"command": command, "inputs": input_digests(study.scenarios)}
    plan.write_text(json.dumps(doc, indent=2) + "\n")
    return study, command


def previous_elapsed(out: Path) -> float:
    """The flying time study.json in ``out`` says was spent before (0 without one)."""
    try:
        return float(json.loads((out / STUDY_FILE).read_text())["study"]["elapsed_s"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0.0


@dataclass
class Outcome:
    records: list[dict]          # in task order
    failures: list[dict]
    stopped: str = ""            # "" | "interrupted" (Ctrl-C) | "terminated" (SIGTERM)


def run(study: Study, out: Path, workers: int = 1, progress=None) -> Outcome:
    """Fly every task of ``study`` that ``out/runs.jsonl`` does not hold yet, appending each record
    as it ends (failures to failures.jsonl). Ctrl-C or SIGTERM stops the workers; what finished is
    kept."""
    tasks = study.tasks(scenarios.load_many(list(study.scenarios)))
    index = {t.key: k for k, t in enumerate(tasks)}
    done = {}
    runs_path = out / RUNS_FILE
    for rec in read_runs(runs_path):
        if _record_task(rec).key in index:
            done[_record_task(rec).key] = rec
    todo = [t for t in tasks if t.key not in done]
    outcome = Outcome([], [])
    doc = study.to_json()
    if progress is not None:
        progress.begin(len(tasks), len(done))
    with pool.RunLog(out, _record_task, RUNS_FILE, FAILURES_FILE) as runs_log:
        def keep(rec: dict) -> None:
            if "error" in rec:
                outcome.failures.append(rec)
                runs_log.fail(rec)
                t = rec["task"]
                log.error("run %s/%s-%s/%s/seed %s failed: %s (the traceback: %s)", t["scenario"], t["controller"],
                          t["contingency"], t["profile"], t["seed"], rec["error"], out / FAILURES_FILE)
            else:
                runs_log.add(rec)
                done[_record_task(rec).key] = rec
            if progress is not None:
                progress.step(len(done) + len(outcome.failures))

        try:
            for k, rec in pool.imap(_fly_item, [(doc, t, str(out)) for t in todo], workers):
                keep(_failure(todo[k], f"its worker died (exit code {rec.exitcode})")
                     if isinstance(rec, pool.WorkerDied) else rec)
        except KeyboardInterrupt as e:
            outcome.stopped = "terminated" if isinstance(e, Terminated) else "interrupted"
    outcome.records = sorted(done.values(), key=lambda r: index[_record_task(r).key])
    return outcome


def _fly_item(item: tuple) -> dict:
    return fly(*item)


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
            evidence, collided = [], [0, 0]
            for seed in range(study.seeds):
                a = by.get((scn.name, first.controller, first.contingency, profile, seed))
                b = by.get((scn.name, second.controller, second.contingency, profile, seed))
                if a is None or b is None:
                    continue
                counts[claims.verdict(scn.claim, a, b)[0]] += 1
                evidence.append(claims.evidence(scn.claim, a, b))
                collided[0] += bool(a["collided"])
                collided[1] += bool(b["collided"])
            out.append({"scenario": scn.name, "claim": scn.claim, "profile": profile,
                        "supported": counts[claims.SUPPORTED], "partly": counts[claims.PARTLY],
                        "not_supported": counts[claims.NOT_SUPPORTED], "n": sum(counts.values()),
                        "collided_first": collided[0], "collided_second": collided[1],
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
    """What one claim's verdict (its rows, one per profile) depends on, in a sentence: the readings
    its best profiles share (and how it fares with and without them), the axes that change no
    verdict, and where a run collided."""
    rows = [r for r in rows if r["n"]]
    if not rows:
        return "no runs yet"
    profiles = study.profiles
    if all(r["supported"] == r["n"] for r in rows):
        text = "holds in every profile and seed"
    elif all(r["not_supported"] == r["n"] for r in rows):
        text = "holds in no profile and no seed"
    else:
        best = max(_score(r) for r in rows)
        top = [r for r in rows if _score(r) >= best - 0.125]
        shared = {a: profiles[top[0]["profile"]][a] for a in study.axes
                  if len({profiles[r["profile"]][a] for r in top}) == 1}
        inside = [r for r in rows if all(profiles[r["profile"]][a] == v for a, v in shared.items())]
        outside = [r for r in rows if r not in inside]
        if shared and outside:
            readings = ", ".join(f"{a}={value_text(v)}" for a, v in shared.items())
            text = f"best with {readings} ({_support(inside)}); elsewhere {_support(outside)}"
        else:
            text = f"{_support(rows)}; no one reading decides it"
    same = [a for a in study.axes if _changes_nothing(study, rows, a)]
    if same and "every" not in text and " no profile" not in text:
        text += f"; {' and '.join(f'`{a}`' for a in same)} change{'s' if len(same) == 1 else ''} no verdict"
    crashed = [r for r in rows if r["collided_second"] or r["collided_first"]]
    if crashed:
        runs = sum(r["collided_second"] + r["collided_first"] for r in crashed)
        shared = {a: profiles[crashed[0]["profile"]][a] for a in study.axes
                  if len({profiles[r["profile"]][a] for r in crashed}) == 1}
        readings = ", ".join(f"{a}={value_text(v)}" for a, v in shared.items())
        every = [r for r in rows if all(profiles[r["profile"]][a] == v for a, v in shared.items())]
        where = (f"in profile {crashed[0]['profile']}" if len(crashed) == 1 else
                 f"in every profile with {readings}" if shared and len(every) == len(crashed) else
                 f"in {len(crashed)} profiles, all with {readings}" if shared else f"in {len(crashed)} profiles")
        text += f"; {runs} runs collided, {where}"
    return text


def _changes_nothing(study: Study, rows: list[dict], axis: str) -> bool:
    """Whether profiles that differ in ``axis`` alone always have the same verdict counts."""
    profiles = study.profiles
    groups: dict[tuple, list] = {}
    for r in rows:
        rest = tuple(v for a, v in profiles[r["profile"]].items() if a != axis)
        groups.setdefault(rest, []).append((r["supported"], r["partly"], r["not_supported"]))
    return any(len(g) > 1 for g in groups.values()) and all(len(set(g)) == 1 for g in groups.values())


def _support(rows: list[dict]) -> str:
    n = sum(r["n"] for r in rows)
    s, p = sum(r["supported"] for r in rows), sum(r["partly"] for r in rows)
    return f"supported in {s} of {n}" + (f", partly in {p}" if p else "")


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
        f"{duration_text(elapsed_s)} of flying on {workers} worker{'s' if workers != 1 else ''}. Made by:",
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
        lines.append(f"| {name} | " + " | ".join(value_text(setting[a]) for a in axes) + " |")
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
                  "| profile | supported | partly | not supported | collided (first, second) | "
                  + " | ".join(h for _, h in ev) + " |",
                  "|---|---|---|---|---|" + "---|" * len(ev)]
        for r in mine:
            cells = [_spread_text(r["evidence"][k], "_diff_" in k) for k, _ in ev]
            lines.append(f"| {r['profile']} | {r['supported']} of {r['n']} | {r['partly']} of {r['n']} | "
                         f"{r['not_supported']} of {r['n']} | {r['collided_first']}, {r['collided_second']} | "
                         + " | ".join(cells) + " |")
        lines.append("")
        lines.append("Spreads: median [min, max] over the seeds; \"never\": a run that did not reach its goal "
                     "within the scenario's time, so the difference has no value.")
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


def _spread_text(s: dict, signed: bool) -> str:
    if s["median"] is None:
        return f"never ({s['undefined']} of {s['undefined']})" if s["undefined"] else "-"
    f = "{:+.3f}" if signed else "{:.3f}"
    text = f"{f.format(s['median'])} [{f.format(s['min'])}, {f.format(s['max'])}]"
    return text + (f"; never in {s['undefined']} of {s['n'] + s['undefined']}" if s["undefined"] else "")



def value_text(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)




def command_line(argv: list[str]) -> str:
    return "cmpc " + " ".join(shlex.quote(a) for a in argv)


def scenario_names(text: str) -> list[str]:
    """``--scenarios A,B``: names of configs/scenarios/ (a study re-reads its scenarios by name), each once."""
    names = [n.strip() for n in text.split(",")]
    if not all(names):
        raise StudyError(f"--scenarios {text!r}: an empty name")
    known = {p.stem for p in scenarios.available()}
    for n in names:
        if n not in known:
            raise StudyError(f"--scenarios: {n!r} is not a scenario of configs/scenarios/ (known: "
                             f"{', '.join(sorted(known))}); a study flies those by name")
        if scenarios.load(n).fleet:
            raise StudyError(f"--scenarios: {n!r} has several ownships: `cmpc scenario fleet` compares those")
    return list(dict.fromkeys(names))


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
