"""`cmpc campaign run`: every sampled encounter flown with every controller, in lockstep.

    (model, seed) -> encounters 0..N-1 (ground.campaign.model.sample) -> for each controller the same
    encounter (paired) -> one record per (encounter, controller), appended to runs.jsonl as it ends

The runs are spread over a local process pool (ground.pool) or a Ray cluster (batches of
encounters as Ray tasks, results streamed back as they finish). A record is a function of (model,
seed, encounter, controller) only, so 1 worker, 2 workers and Ray give the same records (but for
the wall-clock fields of :data:`TIMING_KEYS`), and ``--resume`` flies only what is missing.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fc.cmpc.config import RETIRED, CmpcConfig
from fc.options import OptionError
from ground import pool
from ground.campaign.model import (
    Encounter,
    OwnPath,
    load_model,
    load_profiles,
    model_from_text,
    profile_dists,
    sample,
)
from ground.scenario.flown import FLOWN
from sitl.config import DEFAULT_VEHICLE_CONFIG, Wind, vehicle_config_from_text

log = logging.getLogger("cmpc.campaign")


CONTROLLERS = tuple(FLOWN)
# flown when --controllers is not given: the paper's controllers and the comparators; the robust
# CMPC's pieces (a configuration over the run's own) are asked for by name
DEFAULT_CONTROLLERS = tuple(name for name, f in FLOWN.items() if f.config is None)
RUNS_FILE, PLAN_FILE, FAILURES_FILE = "runs.jsonl", "plan.json", "failures.jsonl"
TIMING_KEYS = ("wall_s", "solve_ms_p99")  # wall-clock fields: they vary from run to run
# Loss of well clear: closer than the radii summed plus the controllers' default margin s, as a centre
# distance (docs/decisions.md says why, and why not a scaled crewed-aviation volume).
WELL_CLEAR_MARGIN_M = 0.15
GOAL_TOLERANCE_M = 0.5  # "at the goal" in a campaign: wind holds the vehicle up to ~0.5 m downwind of it


class CampaignError(OptionError):
    """A bad campaign option or output directory; the message says which."""


@dataclass(frozen=True)
class Campaign:
    """What a campaign flies (plan.json), so ``--resume`` continues the same one."""

    model_file: str
    model_sha256: str
    model_text: str  # the model travels with the tasks: a worker on another machine needs no copy of the file
    seed: int
    encounters: int
    controllers: tuple[str, ...]
    contingency: str
    cmpc: dict  # the controller configuration (CmpcConfig's fields)
    vehicle_text: str = ""  # configs/vehicle.toml as the campaign began: every worker flies this vehicle
    overlays: dict = dataclasses.field(default_factory=dict)  # controller -> the keys it flies over cmpc (its own
                                                              # win over the campaign's --set)
    surveillance: dict = dataclasses.field(default_factory=dict)  # {name, profile}: the reports' quality in place
                                                                  # of the model's (none: the model's)

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"controllers": list(self.controllers)}

    @classmethod
    def from_json(cls, doc: dict) -> Campaign:
        retired = sorted(set(doc["cmpc"]) & set(RETIRED))
        if retired:
            raise CampaignError(f"plan.json: made by an earlier build (its controller configuration has "
                                f"{', '.join(retired)}, retired since): this build would not fly its encounters "
                                "as they were flown; start a new campaign")
        cfg = CmpcConfig().replace(doc["cmpc"], "plan.json cmpc")  # checked; lists read as vectors
        controllers = tuple(doc["controllers"])
        out = cls(str(doc["model_file"]), str(doc["model_sha256"]), str(doc["model_text"]), int(doc["seed"]),
                  int(doc["encounters"]), controllers, str(doc["contingency"]), dataclasses.asdict(cfg),
                  str(doc["vehicle_text"]),
                  # a plan made before the overlays were written down flew this build's
                  dict(doc["overlays"]) if "overlays" in doc else overlays_of(controllers),
                  dict(doc.get("surveillance", {})))
        vehicle_config_from_text(out.vehicle_text, "plan.json vehicle_text")  # checked as the file was
        out.profile  # noqa: B018 - checked here, not in every worker
        if hashlib.sha256(out.model_text.encode()).hexdigest() != out.model_sha256:
            raise ValueError("model_text does not match model_sha256")
        check(out)
        return out

    @property
    def model(self):
        return model_from_text(self.model_text, self.model_file)

    @property
    def profile(self):
        """The surveillance profile's distributions (None: the model's own)."""
        if not self.surveillance:
            return None
        return profile_dists(self.surveillance["profile"], f"plan.json surveillance {self.surveillance['name']}")

    @property
    def vehicle(self):
        return vehicle_config_from_text(self.vehicle_text, "plan.json vehicle_text")

    @property
    def cmpc_json(self) -> str:
        return json.dumps(self.cmpc, sort_keys=True)

    @property
    def controller_config(self) -> CmpcConfig:
        return CmpcConfig().replace(self.cmpc, "plan.json cmpc")

    def tasks(self) -> list[tuple[int, str]]:
        return [(k, c) for k in range(self.encounters) for c in self.controllers]


def check(c: Campaign) -> None:
    from fc.cmpc.predictors import contingency_names

    if not 1 <= c.encounters <= 10_000_000:
        raise CampaignError(f"--encounters must be within [1, 10000000], got {c.encounters}")
    if not 0 <= c.seed < 2**63:
        raise CampaignError(f"--seed must be an integer >= 0, got {c.seed}")
    bad = [x for x in c.controllers if x not in CONTROLLERS]
    if bad or not c.controllers or len(set(c.controllers)) != len(c.controllers):
        raise CampaignError(f"--controllers: expected some of {','.join(CONTROLLERS)}, each once, got "
                            f"{','.join(c.controllers)}")
    try:
        if contingency_names(c.contingency) != c.contingency:
            raise ValueError(f"write it as {contingency_names(c.contingency)!r}")
    except ValueError as e:
        raise CampaignError(f"--contingency: {e}") from None
    now = overlays_of(c.controllers)
    for name in c.controllers:
        if c.overlays.get(name, {}) != now.get(name, {}):
            raise CampaignError(f"plan.json: {name} flew with {c.overlays.get(name, {})} over the campaign's "
                                f"configuration, this build flies it with {now.get(name, {})}: its records would "
                                "not pair with what this build flies; start a new campaign")


def overlays_of(controllers: tuple[str, ...]) -> dict:
    """The configuration keys each named controller flies over the campaign's (those that have any)."""
    return {c: dict(FLOWN[c].config) for c in controllers if c in FLOWN and FLOWN[c].config}


def new_campaign(model_file: str | None, seed: int, encounters: int, controllers: tuple[str, ...],
                 contingency: str, cfg: CmpcConfig, surveillance: str | None = None) -> Campaign:
    model = load_model(model_file)  # checked now, with its file and key
    text = model.path.read_text()
    profile = {}
    if surveillance is not None:
        profiles = load_profiles()
        if surveillance not in profiles:
            raise CampaignError(f"--surveillance: expected one of {', '.join(profiles)}, got {surveillance!r}")
        profile = {"name": surveillance, "profile": profiles[surveillance]}
    c = Campaign(str(model.path), hashlib.sha256(text.encode()).hexdigest(), text, seed, encounters, controllers,
                 contingency, dataclasses.asdict(cfg), DEFAULT_VEHICLE_CONFIG.read_text(), overlays_of(controllers),
                 profile)
    check(c)
    return c


# --- flying ----------------------------------------------------------------------------------

def scenario_of(enc: Encounter, model_file: str, controller: str, contingency: str):
    """The encounter as a scenario the lockstep runner flies, and the variant of campaign controller
    ``controller`` (``contingency``: the campaign's hypothesis)."""
    from ground.scenario.spec import Scenario, Variant

    flown = FLOWN[controller]
    variant = Variant(controller, flown.controller, flown.contingency or contingency)
    scn = Scenario(Path(model_file), f"encounter-{enc.index}", f"encounter {enc.index} (seed {enc.seed})", "", "loops",
                   enc.start_ned_m, enc.start_ned_m, enc.goal_ned_m, enc.duration_s, None, enc.duration_s,
                   (variant,), {"intruders": enc.intruders})
    return scn, variant


def fly(item: tuple) -> list[dict]:
    """One encounter with the given controllers, in a worker: a record (or ``{"error": ...}``) each."""
    doc, index, controllers = item
    try:
        c = Campaign.from_json(doc)
    except Exception as e:
        return [_failure(index, ctl, e) for ctl in controllers]
    out = []
    for controller in controllers:
        try:
            out.append(_fly(c, index, controller)[0])
        except Exception as e:  # reported and flown again by --resume; the others go on
            out.append(_failure(index, controller, e))
    return out


def _failure(index: int, controller: str, e: BaseException | str) -> dict:
    error = e if isinstance(e, str) else f"{type(e).__name__}: {e}"
    return {"encounter": index, "controller": controller, "error": error,
            "where": "" if isinstance(e, str) else traceback.format_exc()}


def fly_batch(items: list[tuple]) -> list[dict]:
    """Encounters (doc, index, controllers): the unit of work of a Ray task."""
    return [rec for item in items for rec in fly(item)]


def replay(c: Campaign, index: int, controller: str):
    """Fly one (encounter, controller) of ``c`` here: (its record, its trajectory)."""
    return _fly(c, index, controller)


def encounter(c: Campaign, index: int):
    """Encounter ``index`` of ``c``, its geometry set against the ownship's unmitigated path."""
    return sample(c.model, c.seed, index, lambda start, goal: _own_path(c.vehicle_text, c.model.duration_s,
                                                                        tuple(start), tuple(goal), c.cmpc_json),
                  c.profile)


@functools.lru_cache(maxsize=64)
def _own_path(vehicle_text: str, duration_s: float, start: tuple, goal: tuple, cmpc_json: str) -> OwnPath:
    """The ownship flown without avoidance, wind or intruders: deterministic, so it is the same in
    every worker; cached per worker (an encounter's controllers fly in one worker, and every hold
    encounter has the same path)."""
    from ground.scenario.lockstep import run_fast
    from ground.scenario.spec import Scenario, Variant

    variant = Variant("none", "none", "constant-velocity")
    scn = Scenario(Path("own-path"), "own-path", "own path", "", "loops", np.array(start), np.array(start),
                   np.array(goal), duration_s, None, duration_s, (variant,), {})
    cfg = CmpcConfig().replace(json.loads(cmpc_json), "plan.json cmpc")
    calm = dataclasses.replace(vehicle_config_from_text(vehicle_text, "vehicle"), wind=Wind())
    traj = run_fast(scn, variant, vehicle_cfg=calm, cmpc_cfg=cfg, solver=cfg.solver).trajectory
    return OwnPath(traj.t_s.copy(), traj.own_pos.copy())


def _fly(c: Campaign, index: int, controller: str):
    import time

    t0 = time.perf_counter()
    enc = encounter(c, index)  # its first run also flies the ownship's unmitigated path: counted in wall_s
    return fly_encounter(c, enc, controller, t0)


def fly_encounter(c: Campaign, enc: Encounter, controller: str, t0: float | None = None):
    """Fly ``enc`` with ``controller``: (its record, its trajectory)."""
    import time

    from ground.scenario import metrics
    from ground.scenario.lockstep import run_fast

    t0 = time.perf_counter() if t0 is None else t0
    scn, variant = scenario_of(enc, c.model_file, controller, c.contingency)
    flown = FLOWN[controller]
    overlay = c.overlays.get(controller)
    cfg = c.controller_config.replace(overlay, f"controller {controller}") if overlay else c.controller_config
    w = enc.wind
    vcfg = dataclasses.replace(c.vehicle, wind=Wind(w["speed_m_s"], w["direction_deg"], w["turbulence_w20_m_s"],
                                                    w["seed"]))
    run = run_fast(scn, variant, vehicle_cfg=vcfg, cmpc_cfg=cfg, solver=cfg.solver, oracle=flown.oracle,
                   autopilot_params=flown.autopilot)
    wall = time.perf_counter() - t0
    traj = run.trajectory
    m = metrics.compute(traj, vcfg.airframe.collision_radius_m, scenario=scn.name, controller=variant.slug,
                        mode="fast", solver=cfg.solver)
    rec = record(c, enc, controller, traj, m, vcfg.airframe.collision_radius_m, wall)
    if flown.autopilot is not None:  # the vehicle's own avoidance: how often it acted
        rec["avoidance_actions"] = run.avoidance_actions
    return rec, traj


def closest_approach(rel: np.ndarray) -> np.ndarray:
    """Per intruder, the least distance of relative positions ``rel`` (T, M, 3) between samples too
    (the relative motion taken as straight within a step); NaN where never known."""
    a, b = rel[:-1], rel[1:]
    d = b - a
    dd = np.einsum("tmk,tmk->tm", d, d)
    s = np.clip(-np.einsum("tmk,tmk->tm", a, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    gaps = np.linalg.norm(a + s[..., None] * d, axis=2)
    gaps = np.concatenate([gaps, np.linalg.norm(rel[-1:], axis=2)], axis=0)
    gaps = np.fmin(gaps, np.linalg.norm(rel, axis=2))  # a sample known alone counts too
    never = np.all(np.isnan(gaps), axis=0)
    return np.where(never, np.nan, np.where(np.isnan(gaps), np.inf, gaps).min(axis=0))


def record(c: Campaign, enc: Encounter, controller: str, traj, m: dict, own_radius_m: float, wall_s: float) -> dict:
    """The output contract's record of one flown (encounter, controller)."""
    rel = traj.intruder_pos - traj.own_pos[:, None, :]
    closest = closest_approach(rel)
    combined = own_radius_m + traj.intruder_radius_m
    seen = ~np.isnan(closest)
    lowc = bool(np.any(closest[seen] < combined[seen] + WELL_CLEAR_MARGIN_M))
    to_goal = np.linalg.norm(traj.own_pos - traj.goal, axis=1)
    transit = enc.params["task"] == "transit"
    return {"encounter": enc.index, "controller": controller, "seed": c.seed, "params": enc.params,
            "min_separation_m": float(np.min(closest[seen])) if seen.any() else None,
            "min_clearance_m": float(np.min((closest - combined)[seen])) if seen.any() else None,
            "nmac": bool(np.any(closest[seen] < combined[seen])), "lowc": lowc,
            "time_to_goal_s": metrics_time_to_goal(traj) if transit else None,
            "goal_closest_m": float(to_goal.min()) if transit else None,
            "mean_goal_deviation_m": m["mean_goal_deviation_m"], "fallbacks": m["fallbacks"],
            "solve_ms_p99": m["solve_ms_p99"], "wall_s": wall_s}


def metrics_time_to_goal(traj) -> float | None:
    from ground.scenario.metrics import time_to_goal

    return time_to_goal(traj, GOAL_TOLERANCE_M)


def differs(recorded: dict, flown: dict) -> str | None:
    """The first field but wall-clock time in which a run flown again differs from its record (a field
    on one side only differs too), compared as the records keep them: as JSON."""
    for k in sorted((recorded.keys() | flown.keys()) - set(TIMING_KEYS)):
        if k not in recorded or k not in flown:
            return f"{k} (only {'recorded' if k in recorded else 'flown'})"
        if json.dumps(recorded[k], sort_keys=True) != json.dumps(flown[k], sort_keys=True):
            return k
    return None


def key(rec: dict) -> tuple[int, str]:
    return int(rec["encounter"]), str(rec["controller"])


def _valid(rec: dict) -> None:
    key(rec)
    if not isinstance(rec["params"], dict) or not isinstance(rec["nmac"], bool) or not isinstance(rec["lowc"], bool):
        raise TypeError("not a record")


def read_runs(path: Path) -> list[dict]:
    """The whole records of runs.jsonl (see :class:`ground.pool.RunLog`)."""
    return pool.RunLog(path.parent, _valid, runs=path.name).read()


def prepare(out: Path, campaign: Campaign | None, resume: bool) -> Campaign:
    """The campaign to fly into ``out``: a new one, or with ``resume`` the one it holds (which
    ``campaign``, if given, must equal)."""
    plan = out / PLAN_FILE
    if resume:
        if not plan.exists():
            raise CampaignError(f"--resume: {out} holds no campaign ({PLAN_FILE} missing)")
        try:
            held = Campaign.from_json(json.loads(plan.read_text()))
        except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise CampaignError(f"--resume: {plan}: not a campaign plan ({e})") from None
        if campaign is not None and campaign != held:
            differ = [f.name for f in dataclasses.fields(Campaign)
                      if getattr(campaign, f.name) != getattr(held, f.name)]
            raise CampaignError(f"--resume: {out} holds another campaign (its {', '.join(differ)} differ)")
        return held  # it carries its model: the file may have changed since
    if campaign is None:
        raise CampaignError("no campaign to fly")
    if plan.exists() or (out / RUNS_FILE).exists():
        raise CampaignError(f"{out} already holds a campaign: --resume continues it, or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    plan.write_text(json.dumps(campaign.to_json(), indent=2) + "\n")
    return campaign


def add_controllers(out: Path, held: Campaign, extra: tuple[str, ...]) -> Campaign:
    """``held`` flying ``extra`` controllers too (its plan.json rewritten): a record is a function of
    (model, seed, encounter, controller) only, so the ones flown stay valid and pair with the new."""
    bad = [c for c in extra if c not in CONTROLLERS]
    if bad or not extra:
        raise CampaignError(f"--add-controllers: expected some of {','.join(CONTROLLERS)}, got {','.join(extra)}")
    new = tuple(c for c in extra if c not in held.controllers)
    grown = dataclasses.replace(held, controllers=held.controllers + new,
                                overlays=held.overlays | overlays_of(new))
    (out / PLAN_FILE).write_text(json.dumps(grown.to_json(), indent=2) + "\n")
    return grown


@dataclass
class Outcome:
    records: list[dict]
    failures: list[dict]
    stopped: str = ""  # "" | "interrupted" | "terminated"


def run(c: Campaign, out: Path, workers: int = 1, ray_address: str | None = None, progress=None,
        batch: int = 8) -> Outcome:
    """Fly what ``out/runs.jsonl`` does not hold yet; each record appended as it ends."""
    from ground.signals import Terminated

    tasks = c.tasks()
    order = {t: k for k, t in enumerate(tasks)}
    runs_path = out / RUNS_FILE
    done = {key(r): r for r in read_runs(runs_path) if key(r) in order}
    todo = [t for t in tasks if t not in done]
    outcome = Outcome([], [])
    doc = c.to_json()
    if progress is not None:
        progress.begin(len(tasks), len(done))
    with pool.RunLog(out, _valid, RUNS_FILE, FAILURES_FILE) as runs_log:
        def keep(rec: dict) -> None:
            if "error" in rec:
                outcome.failures.append(rec)
                runs_log.fail(rec)
                log.error("encounter %s, %s failed: %s (traceback in %s)", rec["encounter"], rec["controller"],
                          rec["error"], out / FAILURES_FILE)
            else:
                runs_log.add(rec)
                done[key(rec)] = rec
            if progress is not None:
                progress.step(len(done) + len(outcome.failures))

        by_encounter: dict[int, list[str]] = {}
        for k, ctl in todo:
            by_encounter.setdefault(k, []).append(ctl)
        items = [(doc, k, tuple(ctls)) for k, ctls in by_encounter.items()]
        try:
            if ray_address is not None:
                for rec in _ray(items, ray_address, batch):
                    keep(rec)
            else:
                for n, recs in pool.imap(fly, items, workers):
                    if isinstance(recs, pool.WorkerDied):
                        recs = [_failure(items[n][1], ctl, f"its worker died (exit code {recs.exitcode})")
                                for ctl in items[n][2]]
                    for rec in recs:
                        keep(rec)
        except KeyboardInterrupt as e:
            outcome.stopped = "terminated" if isinstance(e, Terminated) else "interrupted"
    outcome.records = sorted(done.values(), key=lambda r: order[key(r)])
    return outcome


def _ray(items: list[tuple], address: str, batch: int):
    """The records of ``items`` flown as Ray tasks of ``batch`` items each, as they finish."""
    try:
        import ray
    except ImportError:
        raise CampaignError("--ray needs Ray: pip install '.[cluster]'") from None
    if not ray.is_initialized():
        if address == "auto":
            try:
                ray.init(address="auto", log_to_driver=False)
            except ConnectionError:
                ray.init(log_to_driver=False, include_dashboard=False)  # no cluster to join: start one here
        elif address == "local":
            ray.init(log_to_driver=False, include_dashboard=False)
        else:
            ray.init(address=address, log_to_driver=False)
    remote = ray.remote(fly_batch)
    batches = {}
    for i in range(0, len(items), batch):
        batches[remote.remote(items[i:i + batch])] = items[i:i + batch]
    pending = list(batches)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            try:
                yield from ray.get(ready[0])
            except (ray.exceptions.RayError, OSError) as e:  # a node or worker lost: those runs fail, others go on
                yield from (_failure(k, ctl, f"its Ray task failed: {type(e).__name__}")
                            for _, k, ctls in batches[ready[0]] for ctl in ctls)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)


__all__ = ["Campaign", "CONTROLLERS", "DEFAULT_CONTROLLERS", "FLOWN", "TIMING_KEYS", "run", "prepare", "new_campaign",
           "read_runs", "fly", "replay"]
