"""The encounter model of `cmpc campaign` (``configs/encounters.toml``) and its sampler (pure).

A parametric, uncorrelated small-UAS encounter model: every parameter is an independent draw from
a named distribution. One encounter is a function of (model, seed, index) only -- its random
stream is ``numpy.random.default_rng([seed, index])`` and the draws are taken in a fixed order --
so any encounter of a campaign can be flown again alone.

The geometry is set at the closest point of approach (CPA) against the ownship's unmitigated path
(what the campaign runner flies without avoidance; by default a straight line at
``nominal_speed_m_s``), each intruder flying straight at its speed and climb rate: at
``time_to_cpa_s`` an intruder is ``hmd_m`` from the ownship horizontally (perpendicular to their
relative velocity) and ``vmd_m`` vertically, and its start is that point flown back. Wind and the
controllers then change the flown miss distances: these are the unmitigated intent.

    [encounter]     duration_s, base_ned_m
    [ownship]       task, transit_distance_m, transit_heading_deg, nominal_speed_m_s
    [intruders]     count, behavior, approach_bearing_deg, speed_m_s, climb_rate_m_s, hmd_m, vmd_m,
                    time_to_cpa_s, radius_m, divert_delay_s, divert_angle_deg, max_accel_m_s2
    [surveillance]  rate_hz, latency_s, position_noise_m, velocity_noise_m_s, drop_probability
    [wind]          speed_m_s, direction_deg, turbulence_w20_m_s

A parameter is a table ``{dist = ..., ...}``: ``const`` (value), ``uniform`` (lo, hi),
``normal`` (mean, sd, and optional lo, hi: truncated by redrawing), ``choice`` (values, and
optional weights that need not sum to 1).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from configschema import CONFIG_DIR, check_keys, parse_toml, read_toml, vector, where
from fc.options import OptionError

DEFAULT_MODEL = CONFIG_DIR / "encounters.toml"
SURVEILLANCE_PROFILES = CONFIG_DIR / "surveillance.toml"
PROFILE_STREAM = 1  # a profile's draws come from the encounter's stream [seed, index, 1]: the others stay as they are
MAX_INTRUDERS = 4
OWN_ID = "ownship-0"


class ModelError(OptionError):
    """A bad encounter model file; the message names the file, section and key."""


@dataclass(frozen=True)
class Dist:
    """One parameter's distribution."""

    kind: str
    params: dict

    def sample(self, rng: np.random.Generator):
        p = self.params
        if self.kind == "const":
            return p["value"]
        if self.kind == "uniform":
            return float(rng.uniform(p["lo"], p["hi"]))
        if self.kind == "normal":
            lo, hi = p.get("lo", -math.inf), p.get("hi", math.inf)
            for _ in range(100_000):
                v = float(rng.normal(p["mean"], p["sd"]))
                if lo <= v <= hi:
                    return v
            raise ModelError(f"normal({p['mean']}, {p['sd']}) truncated to [{lo}, {hi}] cannot be sampled")
        values, weights = p["values"], p.get("weights")
        probs = None if weights is None else np.asarray(weights, float) / float(np.sum(weights))
        return values[int(rng.choice(len(values), p=probs))]

    def describe(self) -> str:
        p = self.params
        if self.kind == "const":
            return f"{p['value']}"
        if self.kind == "uniform":
            return f"uniform [{p['lo']:g}, {p['hi']:g}]"
        if self.kind == "normal":
            cut = f", truncated to [{p.get('lo', -math.inf):g}, {p.get('hi', math.inf):g}]" \
                if "lo" in p or "hi" in p else ""
            return f"normal (mean {p['mean']:g}, sd {p['sd']:g}{cut})"
        w = p.get("weights") or [1] * len(p["values"])
        total = float(sum(w))
        return "one of " + ", ".join(f"{v} ({x / total:.0%})" for v, x in zip(p["values"], w, strict=True))


# section -> key -> (kind of value: "number" | "text" | "count", lo, hi): what each parameter may take
PARAMETERS: dict[str, dict[str, tuple]] = {
    "ownship": {"task": ("text", ("transit", "hold")), "transit_distance_m": ("number", 0.5, 100.0),
                "transit_heading_deg": ("number", -360.0, 360.0), "nominal_speed_m_s": ("number", 0.05, 10.0)},
    "intruders": {"count": ("count", 1, MAX_INTRUDERS), "behavior": ("text", ("line", "divert", "pursuit")),
                  "approach_bearing_deg": ("number", -360.0, 360.0), "speed_m_s": ("number", 0.05, 20.0),
                  "climb_rate_m_s": ("number", -10.0, 10.0), "hmd_m": ("number", 0.0, 100.0),
                  "vmd_m": ("number", -100.0, 100.0), "time_to_cpa_s": ("number", 0.5, 600.0),
                  "radius_m": ("number", 0.01, 10.0), "divert_delay_s": ("number", 0.0, 600.0),
                  "divert_angle_deg": ("number", -180.0, 180.0), "max_accel_m_s2": ("number", 0.1, 100.0)},
    "surveillance": {"rate_hz": ("number", 0.5, 50.0), "latency_s": ("number", 0.0, 5.0),
                     "position_noise_m": ("number", 0.0, 10.0), "velocity_noise_m_s": ("number", 0.0, 10.0),
                     "drop_probability": ("number", 0.0, 0.9)},
    "wind": {"speed_m_s": ("number", 0.0, 20.0), "direction_deg": ("number", -360.0, 360.0),
             "turbulence_w20_m_s": ("number", 0.0, 30.0)},
}
_DIST_KEYS = {"const": ({"value"}, set()), "uniform": ({"lo", "hi"}, set()),
              "normal": ({"mean", "sd"}, {"lo", "hi"}), "choice": ({"values"}, {"weights"})}


@dataclass(frozen=True)
class EncounterModel:
    path: Path
    duration_s: float
    base_ned_m: tuple[float, float, float]
    params: dict[str, dict[str, Dist]]  # section -> key -> distribution

    def describe(self) -> list[tuple[str, str]]:
        """(``section.key``, its distribution) for every parameter, section by section."""
        return [(f"{s}.{k}", d.describe()) for s, table in self.params.items() for k, d in table.items()]


def load_model(path: str | Path | None = None) -> EncounterModel:
    """Read and check an encounter model (default ``configs/encounters.toml``)."""
    path = Path(path) if path is not None else DEFAULT_MODEL
    return model_from_doc(read_toml(path, ModelError), path)


def model_from_text(text: str, path: str | Path) -> EncounterModel:
    """A model from its file's text (as a campaign carries it to its workers); ``path`` names it in errors."""
    return model_from_doc(parse_toml(text, path, ModelError), Path(path))


def model_from_doc(doc: dict, path: Path) -> EncounterModel:
    check_keys(doc, {"encounter", *PARAMETERS}, path, "", ModelError, kind="section")
    enc = doc["encounter"]
    check_keys(enc, {"duration_s", "base_ned_m"}, path, "encounter", ModelError)
    duration = enc["duration_s"]
    if isinstance(duration, bool) or not isinstance(duration, int | float) or not 1.0 <= duration <= 600.0:
        raise ModelError(f"{where(path, 'encounter', 'duration_s')}: expected a number within [1, 600], "
                         f"got {duration!r}")
    base = vector(3).check(enc["base_ned_m"], where(path, "encounter", "base_ned_m"), ModelError)
    params = {}
    for section, keys in PARAMETERS.items():
        check_keys(doc[section], set(keys), path, section, ModelError)
        params[section] = {k: _dist(doc[section][k], keys[k], where(path, section, k)) for k in keys}
    return EncounterModel(path, float(duration), base, params)


def load_profiles(path: str | Path | None = None) -> dict[str, dict]:
    """The surveillance profiles (default ``configs/surveillance.toml``): name -> its table as written."""
    path = Path(path) if path is not None else SURVEILLANCE_PROFILES
    doc = read_toml(path, ModelError)
    for name, table in doc.items():
        profile_dists(table, f"{path}: [{name}]")
    return doc


def profile_dists(table: dict, at: str) -> dict[str, Dist]:
    """A profile's table (the [surveillance] keys) as distributions, checked as the model's are."""
    keys = PARAMETERS["surveillance"]
    if not isinstance(table, dict) or set(table) != set(keys):
        got = sorted(table) if isinstance(table, dict) else table
        raise ModelError(f"{at}: a profile gives {', '.join(keys)}, got {got!r}")
    return {k: _dist(table[k], keys[k], f"{at}.{k}") for k in keys}


def _dist(table: object, allowed: tuple, at: str) -> Dist:
    if not isinstance(table, dict) or "dist" not in table:
        raise ModelError(f"{at}: expected a table {{dist = \"const\" | \"uniform\" | \"normal\" | \"choice\", ...}}")
    kind = table["dist"]
    if kind not in _DIST_KEYS:
        raise ModelError(f"{at}: dist: expected one of const, uniform, normal, choice, got {kind!r}")
    need, may = _DIST_KEYS[kind]
    given = set(table) - {"dist"}
    if given - need - may or need - given:
        raise ModelError(f"{at}: a {kind} distribution takes {', '.join(sorted(need))}"
                         + (f" (and optionally {', '.join(sorted(may))})" if may else "") + f", got {sorted(given)}")
    params = {k: table[k] for k in given}
    value_kind = allowed[0]
    if value_kind == "text":
        if kind not in ("const", "choice"):
            raise ModelError(f"{at}: takes one of {', '.join(allowed[1])}: a const or a choice")
        values = [params["value"]] if kind == "const" else params["values"]
        if not isinstance(values, list) or not values or any(v not in allowed[1] for v in values):
            raise ModelError(f"{at}: values must be among {', '.join(allowed[1])}, got {values!r}")
    else:
        lo, hi = allowed[1], allowed[2]
        numbers = ([params["value"]] if kind == "const" else params["values"] if kind == "choice" else
                   [params[k] for k in ("lo", "hi", "mean") if k in params])
        if not isinstance(numbers, list) or not numbers or any(
                isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) for v in numbers):
            raise ModelError(f"{at}: expected numbers, got {numbers!r}")
        if value_kind == "count" and (kind not in ("const", "choice") or any(not isinstance(v, int) for v in numbers)):
            raise ModelError(f"{at}: expected whole numbers (a const or a choice), got {numbers!r}")
        if any(not lo <= v <= hi for v in numbers):
            raise ModelError(f"{at}: values must be within [{lo:g}, {hi:g}], got {numbers!r}")
        if kind == "uniform" and not params["lo"] < params["hi"]:
            raise ModelError(f"{at}: lo must be below hi")
        if kind == "normal":
            sd = params["sd"]
            if isinstance(sd, bool) or not isinstance(sd, int | float) or not math.isfinite(sd) or sd <= 0:
                raise ModelError(f"{at}: sd must be a finite number above 0, got {sd!r}")
            params.setdefault("lo", lo)
            params.setdefault("hi", hi)
            if not params["lo"] < params["hi"]:
                raise ModelError(f"{at}: lo must be below hi")
            mass = 0.5 * (math.erf((params["hi"] - params["mean"]) / (sd * math.sqrt(2)))
                          - math.erf((params["lo"] - params["mean"]) / (sd * math.sqrt(2))))
            if mass < 0.1:  # drawn by redrawing: with 10 % kept, 100,000 tries never all miss
                raise ModelError(f"{at}: the truncation [lo, hi] keeps {mass:.2g} of the distribution (at least 0.1)")
    if kind == "choice":
        w = params.get("weights")
        if w is not None and (not isinstance(w, list) or len(w) != len(params["values"]) or any(
                isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) or x < 0 for x in w)
                or sum(w) <= 0):
            raise ModelError(f"{at}: weights must be one number >= 0 per value, not all 0")
    return Dist(kind, params)


# --- sampling --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Encounter:
    """One sampled encounter: its parameters (flat, for records) and what the runner flies."""

    index: int
    seed: int
    params: dict                 # flat: task, intruders, wind_*, surveillance_*, i1_speed_m_s, ...
    start_ned_m: np.ndarray      # absolute NED about the field origin
    goal_ned_m: np.ndarray
    duration_s: float
    intruders: list[dict]        # [[intruders]] entries as scenario files write them (absolute NED)
    wind: dict                   # speed_m_s, direction_deg, turbulence_w20_m_s, seed


@dataclass(frozen=True)
class OwnPath:
    """The ownship's unmitigated path: NED positions at times ``t_s`` (from t = 0, increasing)."""

    t_s: np.ndarray
    pos: np.ndarray  # (T, 3)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) at ``t``, linear between samples; after the last, at rest there."""
        if t >= self.t_s[-1]:
            return self.pos[-1].copy(), np.zeros(3)
        k = max(int(np.searchsorted(self.t_s, t, side="right")) - 1, 0)
        dt = self.t_s[k + 1] - self.t_s[k]
        vel = (self.pos[k + 1] - self.pos[k]) / dt
        return self.pos[k] + vel * (t - self.t_s[k]), vel


def straight_path(start: np.ndarray, goal: np.ndarray, speed_m_s: float, duration_s: float,
                  dt_s: float = 0.05) -> OwnPath:
    """Straight from ``start`` to ``goal`` at ``speed_m_s``, then at rest: the default nominal path."""
    t = np.arange(0.0, duration_s + dt_s / 2, dt_s)
    offset = goal - start
    dist = float(np.linalg.norm(offset))
    share = np.minimum(t * speed_m_s / dist, 1.0) if dist > 0 else np.zeros_like(t)
    return OwnPath(t, start + share[:, None] * offset)


def sample(model: EncounterModel, seed: int, index: int,
           path_of: Callable[[np.ndarray, np.ndarray], OwnPath] | None = None,
           surveillance: dict[str, Dist] | None = None) -> Encounter:
    """Encounter ``index`` of the campaign with ``seed``. ``path_of(start, goal)`` gives the path the
    ownship flies without avoidance (the campaign runner flies it: windless, no intruders); by default
    a straight line at ``nominal_speed_m_s``. Each intruder's CPA geometry is set against that path;
    ``i<j>_nominal_min_m`` and ``_t_s`` record the closest approach of the two nominal paths over
    the whole flight (an intruder may pass closer before or after its CPA time, e.g. once the ownship
    stops at its goal). ``surveillance``: a profile's distributions in place of the model's, drawn
    from a stream of their own (the model's are drawn all the same), so that everything else about
    the encounter is as without it."""
    rng = np.random.default_rng([seed, index])
    P = model.params
    own, intr, surv, wind = P["ownship"], P["intruders"], P["surveillance"], P["wind"]
    base = np.asarray(model.base_ned_m, float)
    task = own["task"].sample(rng)
    heading = math.radians(own["transit_heading_deg"].sample(rng))
    distance = own["transit_distance_m"].sample(rng)
    speed_own = own["nominal_speed_m_s"].sample(rng)
    transit = task == "transit"
    direction = np.array([math.cos(heading), math.sin(heading), 0.0]) if transit else np.array([1.0, 0.0, 0.0])
    goal = base + direction * distance if transit else base.copy()
    path = (path_of or (lambda a, b: straight_path(a, b, speed_own, model.duration_s)))(base.copy(), goal.copy())
    params = {"task": task, "transit_distance_m": distance if transit else None,
              "transit_heading_deg": math.degrees(heading) if transit else None}
    report = {k: surv[k].sample(rng) for k in surv}
    if surveillance is not None:
        own_stream = np.random.default_rng([seed, index, PROFILE_STREAM])
        report = {k: surveillance[k].sample(own_stream) for k in surv}
    params |= {f"surveillance_{k}": v for k, v in report.items()}
    air = {k: wind[k].sample(rng) for k in wind}
    params |= {f"wind_{k}": v for k, v in air.items()}
    count = int(intr["count"].sample(rng))
    params["intruders"] = count
    entries = []
    for j in range(count):
        d = {k: intr[k].sample(rng) for k in intr if k != "count"}  # the same draws whatever the behaviour
        t_cpa = d["time_to_cpa_s"]
        own_at, own_v_at = path.at(t_cpa)
        # approach_bearing_deg: where the intruder comes from, relative to the ownship's heading (north
        # for a hold): its course is that bearing reversed, whatever the ownship's own motion
        bearing = math.atan2(direction[1], direction[0]) + math.radians(d["approach_bearing_deg"])
        v_h = -np.array([math.cos(bearing), math.sin(bearing), 0.0]) * d["speed_m_s"]
        v = v_h + np.array([0.0, 0.0, -d["climb_rate_m_s"]])  # climb is up: NED down negative
        rel_h = (v - own_v_at) * np.array([1.0, 1.0, 0.0])
        norm = float(np.linalg.norm(rel_h))
        perp = np.array([-rel_h[1], rel_h[0], 0.0]) / norm if norm > 1e-9 else np.array([-direction[1],
                                                                                         direction[0], 0.0])
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        at_cpa = own_at + side * d["hmd_m"] * perp + np.array([0.0, 0.0, -d["vmd_m"]])
        start = at_cpa - v * t_cpa
        far = start + v * (model.duration_s + 10.0)  # the line goes on beyond the flight
        entry = {"id": f"intruder-{j + 1}", "behavior": d["behavior"], "radius_m": d["radius_m"],
                 "rate_hz": report["rate_hz"], "max_speed_m_s": float(np.linalg.norm(v)),
                 "max_accel_m_s2": d["max_accel_m_s2"], "pos_noise_m": report["position_noise_m"],
                 "vel_noise_m_s": report["velocity_noise_m_s"], "latency_s": report["latency_s"],
                 "drop_probability": report["drop_probability"], "seed": int(rng.integers(2**31))}
        if d["behavior"] == "pursuit":
            entry |= {"target": OWN_ID, "from": start.tolist(), "max_speed_m_s": d["speed_m_s"]}
        else:
            entry |= {"from": start.tolist(), "to": far.tolist(), "speed_m_s": float(np.linalg.norm(v))}
        if d["behavior"] == "divert":
            turn = math.radians(d["divert_angle_deg"])
            c, s = math.cos(turn), math.sin(turn)
            at = start + v * d["divert_delay_s"]
            new_v = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
            to = at + new_v * (model.duration_s + 10.0)
            entry |= {"divert_at_s": d["divert_delay_s"], "divert_to": to.tolist()}
        if d["behavior"] != "pursuit":
            # The simulated intruder starts at rest and accelerates (and turns) within max_accel_m_s2:
            # fly it, and move its whole path so that it is at the CPA point at the CPA time (its
            # motion does not depend on where it is, so the move is exact).
            line = _flown(entry, path.t_s)
            shift = at_cpa - np.array([np.interp(t_cpa, path.t_s, line[:, i]) for i in range(3)])
            line = line + shift
            for k in ("from", "to", "divert_to"):
                if k in entry:
                    entry[k] = (np.asarray(entry[k]) + shift).tolist()
        entries.append(entry)
        drawn = {f"i{j + 1}_{k}": v for k, v in d.items()} | {f"i{j + 1}_side": side}
        if d["behavior"] == "pursuit":  # it chases: no planned geometry
            for k in ("hmd_m", "vmd_m", "time_to_cpa_s", "approach_bearing_deg", "side"):
                drawn[f"i{j + 1}_{k}"] = None
            drawn |= {f"i{j + 1}_nominal_min_m": None, f"i{j + 1}_nominal_min_t_s": None}
        else:
            gap, at_s = _closest(line - path.pos, path.t_s)
            drawn |= {f"i{j + 1}_nominal_min_m": gap, f"i{j + 1}_nominal_min_t_s": at_s}
        if d["behavior"] != "divert":
            drawn[f"i{j + 1}_divert_delay_s"] = drawn[f"i{j + 1}_divert_angle_deg"] = None
        params |= drawn
    air_seed = int(rng.integers(2**31))
    return Encounter(index, seed, params, base.copy(), goal, model.duration_s, entries, air | {"seed": air_seed})


def _flown(entry: dict, t_s: np.ndarray) -> np.ndarray:
    """Positions (at ``t_s``) of the line or divert intruder of ``entry`` as the traffic simulation
    flies it: stepped until its speed and heading settle (it accelerates from rest, and turns when
    it diverts, within max_accel_m_s2), straight on from there."""
    from ground.traffic.sim import STEP_S
    from ground.traffic.spec import intruder_from_spec

    intruder = intruder_from_spec(entry, "encounter").intruder
    settle_s = entry.get("divert_at_s", 0.0) + 2.0 * entry["speed_m_s"] / entry["max_accel_m_s2"] + 4 * STEP_S
    steps = min(int(math.ceil(settle_s / STEP_S)), int(round(t_s[-1] / STEP_S)) + 1)
    pos = np.empty((steps + 1, 3))
    pos[0] = intruder.pos
    for k in range(steps):
        intruder.step(k * STEP_S, STEP_S)
        pos[k + 1] = intruder.pos
    grid = np.arange(steps + 1) * STEP_S
    late = t_s > grid[-1]
    out = np.stack([np.interp(t_s, grid, pos[:, i]) for i in range(3)], axis=1)
    out[late] = pos[-1] + intruder.vel * (t_s[late, None] - grid[-1])
    return out


def _closest(rel: np.ndarray, t_s: np.ndarray) -> tuple[float, float]:
    """(least distance, its time) of relative positions ``rel`` (T, 3), between samples too."""
    a, d = rel[:-1], np.diff(rel, axis=0)
    dd = np.einsum("tk,tk->t", d, d)
    s = np.clip(-np.einsum("tk,tk->t", a, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    gaps = np.linalg.norm(a + s[:, None] * d, axis=1)
    k = int(np.argmin(gaps))
    return float(gaps[k]), float(t_s[k] + s[k] * (t_s[k + 1] - t_s[k]))
