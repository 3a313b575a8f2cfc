"""Scenario files (`configs/scenarios/*.toml`): one scripted encounter and the controllers it compares.

    [scenario]   name, title, paper, claim, base_ned_m, duration_s, stop_when_goal_held_s, figure_window_s
    [ownship]    start, goal                      (paper (x, y, z) -> (north, east, down) offsets, m)
      or [[ownships]]  id, start, goal            (several ownships, each with its own controller)
    [[controllers]]  label, controller, contingency   (top, then bottom in the figure)
    [controller]     keys of configs/cmpc.toml this scenario flies with (optional, with [[ownships]]
                     only); over --config, under --set
    [[intruders]]    as `cmpc traffic --scenario` reads them, positions relative to base_ned_m
                     (optional with [[ownships]])

Every key is checked (unknown, missing, wrong type, out of range) and an error names the file and key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from configschema import CONFIG_DIR, check_keys, check_table, choice, number, read_toml, text, vector
from fc.cmpc.config import CmpcConfig, check_overrides, load_cmpc_config
from fc.cmpc.controller import CONTROLLERS
from fc.cmpc.predictors import PREDICTORS
from fc.options import OptionError
from ground.traffic.spec import Aircraft, TrafficError, aircraft_from_scenario
from sitl.config import load_vehicle_config

SCENARIO_DIR = CONFIG_DIR / "scenarios"
CLAIMS = ("less-perturbed", "smaller-goal-deviation", "loops", "cooperative")  # what is said of each experiment
GOAL_TOLERANCE_M = 0.1                                             # "at the goal"
OWN_ID = "ownship-0"                                               # the ownship's broadcast id in scenarios
RESERVED_IDS = {OWN_ID, "own", "goal"}                             # trajectory.csv prefixes these
NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")


class ScenarioError(OptionError):
    """A bad scenario file or name; the message names the file and key."""


@dataclass(frozen=True)
class Variant:
    label: str
    controller: str
    contingency: str

    @property
    def slug(self) -> str:
        return f"{self.controller}-{self.contingency.replace(',', '+')}"

    @property
    def contingencies(self) -> tuple[str, ...]:
        """The hypotheses of its contingency horizons: ``contingency`` names one, or several joined
        by commas (``constant-velocity,ballistic``: a CMPC with three horizons)."""
        return tuple(self.contingency.split(","))


@dataclass(frozen=True)
class Ownship:
    id: str
    start_ned_m: np.ndarray      # absolute: local NED about the field origin
    goal_ned_m: np.ndarray


@dataclass(frozen=True)
class Scenario:
    path: Path
    name: str
    title: str
    paper: str
    claim: str
    base_ned_m: np.ndarray
    start_ned_m: np.ndarray      # absolute: local NED about the field origin
    goal_ned_m: np.ndarray
    duration_s: float
    stop_when_goal_held_s: float | None
    figure_window_s: float
    variants: tuple[Variant, ...]
    doc: dict
    ownships: tuple[Ownship, ...] = ()  # none given: the one ownship, from start to goal
    controller: dict = field(default_factory=dict)  # [controller]: controller keys -> values

    def __post_init__(self):
        if not self.ownships:
            object.__setattr__(self, "ownships", (Ownship(OWN_ID, self.start_ned_m, self.goal_ned_m),))

    @property
    def fleet(self) -> bool:
        """Several ownships ([[ownships]]), each flown by its own controller."""
        return "ownships" in self.doc

    def controller_config(self, base: CmpcConfig | None = None) -> CmpcConfig:
        """``base`` (default configs/cmpc.toml) with this scenario's [controller] keys."""
        base = base or load_cmpc_config()
        return base.replace(self.controller, f"{self.path}: [controller]") if self.controller else base

    def seeded(self, vcfg) -> list[str]:
        """What a run's seed changes: the vehicle file's measurement noise, the intruders' noisy or
        dropped reports (empty: the run flies the same whatever the seed)."""
        n = vcfg.noise
        out = ["the vehicle's measurement noise"] if any(
            (n.position_m, n.velocity_m_s, n.attitude_rad, n.body_rate_rad_s)) else []
        for a in self.aircraft():
            s = a.broadcast.shaping
            if s.pos_noise_m or s.vel_noise_m_s or s.drop_probability:
                out.append(f"{a.intruder.id}'s report noise and drops")
        return out

    def aircraft(self) -> list[Aircraft]:
        """Fresh intruders (their state changes as they fly)."""
        if "intruders" not in self.doc:
            return []
        try:
            return aircraft_from_scenario(self.path, self.doc)
        except TrafficError as e:
            raise ScenarioError(str(e)) from None

    def variant(self, controller: str | None = None, contingency: str | None = None) -> Variant:
        """The compared variant that matches; by default the last (the CMPC). A controller the
        scenario does not compare runs with ``contingency`` (default constant velocity); the
        cooperative one only among several ownships."""
        if controller == "cmpc-cooperative" and not self.fleet:
            raise ScenarioError(f"{self.name}: cmpc-cooperative needs other ownships that publish plans "
                                "(a scenario with [[ownships]])")
        matches = [v for v in self.variants if controller in (None, v.controller)
                   and contingency in (None, v.contingency)]
        if matches:
            return matches[-1]
        if controller is None:
            raise ScenarioError(f"{self.name}: compares no variant with contingency {contingency!r}")
        c = contingency or "constant-velocity"
        return Variant(f"{controller.upper()} ({c})", controller, c)


def available() -> list[Path]:
    return sorted(SCENARIO_DIR.glob("*.toml"))


PAPER_ORDER = ("headon", "headon-divert", "hold-pass", "hold-ballistic", "hold-line")  # as the paper's section IV


def load_many(names: list[str] | None = None) -> list[Scenario]:
    """The named scenarios (default: every single-ownship one of configs/scenarios/, the paper's
    experiments) in the paper's order."""
    scns = [load(n) for n in names] if names else [s for s in (load(p.stem) for p in available()) if not s.fleet]
    order = {name: k for k, name in enumerate(PAPER_ORDER)}
    return sorted(scns, key=lambda s: order.get(s.name, len(order)))


def resolve(name_or_file: str) -> Path:
    """A scenario by name (`configs/scenarios/NAME.toml`) or by path."""
    p = Path(name_or_file)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ScenarioError(f"no scenario file {p}")
        return p
    p = SCENARIO_DIR / f"{name_or_file}.toml"
    if not p.is_file():
        names = ", ".join(q.stem for q in available())
        raise ScenarioError(f"no scenario named {name_or_file!r}; known: {names}")
    return p


# the sections' rules; [[intruders]] are the traffic's own (ground.traffic.spec). The name names
# output directories: letters, digits, '_' and '-' only.
_SCENARIO = {"name": text(NAME_RE.pattern), "title": text(), "paper": text(), "claim": choice(*CLAIMS),
             "base_ned_m": vector(3), "duration_s": number(0.1, 3600.0), "stop_when_goal_held_s": number(0.1, 3600.0),
             "figure_window_s": number(0.1, 3600.0)}
_OWNSHIP = {"start": vector(3), "goal": vector(3)}
_OWNSHIPS = {"id": text(NAME_RE.pattern), "start": vector(3), "goal": vector(3)}
_CONTROLLER = {"label": text(), "controller": choice(*CONTROLLERS), "contingency": choice(*PREDICTORS)}


def load(name_or_file: str) -> Scenario:
    path = resolve(name_or_file)
    doc = read_toml(path, ScenarioError)
    fleet = "ownships" in doc
    own_section = "ownships" if fleet else "ownship"
    check_keys(doc, {"scenario", own_section, "controllers"} | (set() if fleet else {"intruders"}), path, "",
               ScenarioError, kind="section", optional=frozenset({"intruders", "controller"} if fleet else ()))
    s = check_table(doc["scenario"], _SCENARIO, path, "scenario", ScenarioError,
                    optional=frozenset({"stop_when_goal_held_s"}))
    if fleet:
        entries = doc["ownships"]
        if not isinstance(entries, list) or len(entries) < 2:
            raise ScenarioError(f"{path}: ownships: expected two or more [[ownships]] tables")
        owns = [check_table(o, _OWNSHIPS, path, f"ownships[{i}]", ScenarioError) for i, o in enumerate(entries)]
        if len({o["id"] for o in owns}) != len(owns):
            raise ScenarioError(f"{path}: ownships: two with the same id")
        clash = [o["id"] for o in owns if o["id"] in RESERVED_IDS - {OWN_ID}]
        if clash:
            raise ScenarioError(f"{path}: ownships: id {clash[0]!r} is reserved (a trajectory.csv column prefix)")
        own = owns[0]
    else:
        own = check_table(doc["ownship"], _OWNSHIP, path, "ownship", ScenarioError)
        owns = [dict(own, id=OWN_ID)]
    entries = doc["controllers"]
    if not isinstance(entries, list) or not entries:
        raise ScenarioError(f"{path}: controllers: expected one or more [[controllers]] tables")
    variants = [Variant(**check_table(c, _CONTROLLER, path, f"controllers[{i}]", ScenarioError))
                for i, c in enumerate(entries)]
    if len({v.slug for v in variants}) != len(variants):
        raise ScenarioError(f"{path}: controllers: two entries with the same controller and contingency")
    if s["claim"] == "loops" and [v.contingency for v in variants] != ["constant-velocity", "ballistic"]:
        raise ScenarioError(f"{path}: controllers: claim 'loops' compares a constant-velocity contingency "
                            "(first) with a ballistic one (second)")
    base = np.array(s["base_ned_m"])
    ownships = tuple(Ownship(o["id"], base + np.array(o["start"], float), base + np.array(o["goal"], float))
                     for o in owns)
    scn = Scenario(path, s["name"], s["title"], s["paper"], s["claim"], base, base + np.array(own["start"]),
                   base + np.array(own["goal"]), s["duration_s"], s.get("stop_when_goal_held_s"),
                   s["figure_window_s"], tuple(variants), doc, ownships,
                   check_overrides(doc.get("controller", {}), path, "controller", ScenarioError))
    ground = load_vehicle_config().simulation.ground_down_m
    for i, o in enumerate(ownships):
        where = f"[[ownships]][{i}]" if fleet else "[ownship]"
        for key, point in (("start", o.start_ned_m), ("goal", o.goal_ned_m)):
            if point[2] >= ground:
                raise ScenarioError(f"{path}: {where} {key}: must be in the air (base_ned_m + {key} has down "
                                    f"{point[2]:g} m; the ground is at {ground:g} m)")
    reserved = RESERVED_IDS | {o.id for o in ownships}
    for a in scn.aircraft():  # validates the intruders now, with their file and key
        if a.intruder.id in reserved:
            raise ScenarioError(f"{path}: intruder id {a.intruder.id!r} is reserved (an ownship, or a "
                                "trajectory.csv column prefix)")
        target = getattr(a.intruder.behavior, "target_id", None)
        if target is not None and target not in {o.id for o in ownships}:
            raise ScenarioError(f"{path}: intruder {a.intruder.id!r}: target {target!r} is no ownship of the "
                                f"scenario ({', '.join(o.id for o in ownships)})")
    if not fleet and any(v.controller == "cmpc-cooperative" for v in variants):
        raise ScenarioError(f"{path}: controllers: cmpc-cooperative needs [[ownships]] (others that publish plans)")
    return scn
