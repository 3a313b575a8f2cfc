"""Scenario files (`configs/scenarios/*.toml`): one scripted encounter and the controllers it compares.

    [scenario]   name, title, paper, claim, base_ned_m, duration_s, stop_when_goal_held_s, figure_window_s
    [ownship]    start, goal                      (paper (x, y, z) -> (north, east, down) offsets, m)
    [[controllers]]  label, controller, contingency   (top, then bottom in the figure)
    [[intruders]]    as `cmpc traffic --scenario` reads them, positions relative to base_ned_m

Every key is checked (unknown, missing, wrong type, out of range) and an error names the file and key.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fc.cmpc.controller import CONTROLLERS
from fc.cmpc.predictors import PREDICTORS
from fc.options import OptionError
from ground.traffic.spec import Aircraft, TrafficError, aircraft_from_scenario
from sitl.config import load_vehicle_config

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "configs" / "scenarios"
CLAIMS = ("less-perturbed", "smaller-goal-deviation", "loops")  # what the paper says of each experiment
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
        return f"{self.controller}-{self.contingency}"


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

    def aircraft(self) -> list[Aircraft]:
        """Fresh intruders (their state changes as they fly)."""
        try:
            return aircraft_from_scenario(self.path, self.doc)
        except TrafficError as e:
            raise ScenarioError(str(e)) from None

    def variant(self, controller: str | None = None, contingency: str | None = None) -> Variant:
        """The compared variant that matches; by default the last (the CMPC). A controller the
        scenario does not compare runs with ``contingency`` (default constant velocity)."""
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


def load(name_or_file: str) -> Scenario:
    path = resolve(name_or_file)
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ScenarioError(f"{path}: {e}") from None
    _keys(doc, path, "", {"scenario", "ownship", "controllers", "intruders"}, {"scenario", "ownship", "controllers",
                                                                              "intruders"})
    s = _table(doc, "scenario", path)
    _keys(s, path, "scenario.", {"name", "title", "paper", "claim", "base_ned_m", "duration_s",
                                 "stop_when_goal_held_s", "figure_window_s"},
          {"name", "title", "paper", "claim", "base_ned_m", "duration_s", "figure_window_s"})
    name = _str(s, "name", path, "scenario.")
    if not NAME_RE.fullmatch(name):  # it names output directories
        raise ScenarioError(f"{path}: scenario.name: expected letters, digits, '_' or '-', got {name!r}")
    claim = _str(s, "claim", path, "scenario.")
    if claim not in CLAIMS:
        raise ScenarioError(f"{path}: scenario.claim: expected one of {', '.join(CLAIMS)}, got {claim!r}")
    base = _vec(s, "base_ned_m", path, "scenario.")
    duration = _number(s, "duration_s", path, "scenario.", 0.1, 3600.0)
    held = _number(s, "stop_when_goal_held_s", path, "scenario.", 0.1, 3600.0) if "stop_when_goal_held_s" in s else None
    own = _table(doc, "ownship", path)
    _keys(own, path, "ownship.", {"start", "goal"}, {"start", "goal"})
    variants = []
    entries = doc["controllers"]
    if not isinstance(entries, list) or not entries:
        raise ScenarioError(f"{path}: controllers: expected one or more [[controllers]] tables")
    for i, c in enumerate(entries):
        where = f"controllers[{i}]."
        if not isinstance(c, dict):
            raise ScenarioError(f"{path}: {where[:-1]}: expected a table")
        _keys(c, path, where, {"label", "controller", "contingency"}, {"label", "controller", "contingency"})
        v = Variant(*(_str(c, key, path, where) for key in ("label", "controller", "contingency")))
        if v.controller not in CONTROLLERS:
            raise ScenarioError(f"{path}: {where}controller: expected one of {', '.join(CONTROLLERS)}, "
                                f"got {v.controller!r}")
        if v.contingency not in PREDICTORS:
            raise ScenarioError(f"{path}: {where}contingency: expected one of {', '.join(PREDICTORS)}, "
                                f"got {v.contingency!r}")
        variants.append(v)
    if len({v.slug for v in variants}) != len(variants):
        raise ScenarioError(f"{path}: controllers: two entries with the same controller and contingency")
    if claim == "loops" and [v.contingency for v in variants] != ["constant-velocity", "ballistic"]:
        raise ScenarioError(f"{path}: controllers: claim 'loops' compares a constant-velocity contingency "
                            "(first) with a ballistic one (second)")
    scn = Scenario(path, name, _str(s, "title", path, "scenario."), _str(s, "paper", path, "scenario."), claim,
                   base, base + _vec(own, "start", path, "ownship."), base + _vec(own, "goal", path, "ownship."),
                   duration, held, _number(s, "figure_window_s", path, "scenario.", 0.1, 3600.0), tuple(variants), doc)
    ground = load_vehicle_config().simulation.ground_down_m
    for key, point in (("start", scn.start_ned_m), ("goal", scn.goal_ned_m)):
        if point[2] >= ground:
            raise ScenarioError(f"{path}: ownship.{key}: must be in the air (base_ned_m + {key} has down "
                                f"{point[2]:g} m; the ground is at {ground:g} m)")
    for a in scn.aircraft():  # validates the intruders now, with their file and key
        if a.intruder.id in RESERVED_IDS:
            raise ScenarioError(f"{path}: intruder id {a.intruder.id!r} is reserved (the ownship, or a "
                                "trajectory.csv column prefix)")
    return scn


def _keys(table: dict, path: Path, prefix: str, allowed: set, required: set) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ScenarioError(f"{path}: {prefix}{unknown[0]}: unknown key (expected {', '.join(sorted(allowed))})")
    missing = sorted(required - set(table))
    if missing:
        raise ScenarioError(f"{path}: {prefix}{missing[0]}: missing")


def _table(doc: dict, key: str, path: Path) -> dict:
    value = doc[key]
    if not isinstance(value, dict):
        raise ScenarioError(f"{path}: {key}: expected a table [{key}]")
    return value


def _str(table: dict, key: str, path: Path, prefix: str) -> str:
    value = table[key]
    if not isinstance(value, str) or not value.strip():
        raise ScenarioError(f"{path}: {prefix}{key}: expected a non-empty string, got {value!r}")
    return value


def _number(table: dict, key: str, path: Path, prefix: str, lo: float, hi: float) -> float:
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
            or not lo <= value <= hi:
        raise ScenarioError(f"{path}: {prefix}{key}: expected a number within [{lo:g}, {hi:g}], got {value!r}")
    return float(value)


def _vec(table: dict, key: str, path: Path, prefix: str) -> np.ndarray:
    value = table[key]
    ok = isinstance(value, list) and len(value) == 3 and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    if not ok:
        raise ScenarioError(f"{path}: {prefix}{key}: expected [N, E, D] in metres, got {value!r}")
    return np.array(value, float)
