"""The one definition of every Zenoh payload and key expression of the stack.

Payloads are UTF-8 JSON objects with a schema version ``v``. Decoding is strict and never raises:
it returns the value or a :class:`Rejected` with a short reason code (for counters) and a detail
(for logs). Unknown version, missing or extra field, wrong type, NaN/inf and out-of-range values
are all rejected.

Authentication: with a fleet key, a sender adds ``sig``, the hex HMAC-SHA256 of the canonical JSON
(sorted keys, no spaces) of every other field; a receiver with the key rejects reports without a
valid ``sig``. Without a key, unsigned reports are accepted (and a ``sig`` is ignored).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import re
from dataclasses import dataclass

VERSION = 1
ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
NS_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,64}(/[A-Za-z0-9_-]{1,64}){0,7}$")
MAX_PAYLOAD_BYTES = 64 * 1024
MAX_SPEED_M_S = 350.0       # faster than any aircraft that shares this airspace
MAX_HORIZON_POINTS = 1000


# --- keys -------------------------------------------------------------------------------------

def check_id(aircraft_id: str) -> str:
    if not isinstance(aircraft_id, str) or not ID_PATTERN.match(aircraft_id):
        raise ValueError(f"aircraft id must be 1-64 of A-Z a-z 0-9 _ -, got {aircraft_id!r}")
    return aircraft_id


def check_ns(ns: str) -> str:
    if not isinstance(ns, str) or not NS_PATTERN.match(ns):
        raise ValueError(f"namespace must be up to 8 segments of A-Z a-z 0-9 _ - joined by '/', got {ns!r}")
    return ns


def traffic_key(ns: str, aircraft_id: str) -> str:
    return f"{check_ns(ns)}/traffic/{check_id(aircraft_id)}/state"


def plan_key(ns: str, aircraft_id: str) -> str:
    return f"{check_ns(ns)}/fc/{check_id(aircraft_id)}/plan"


def goal_key(ns: str, aircraft_id: str) -> str:
    return f"{check_ns(ns)}/fc/{check_id(aircraft_id)}/goal"


def traffic_selector(ns: str) -> str:
    return f"{check_ns(ns)}/traffic/*/state"


def plan_selector(ns: str) -> str:
    return f"{check_ns(ns)}/fc/*/plan"


def id_from_key(key: str, kind: str = "traffic") -> str | None:
    """The aircraft id in ``<ns>/traffic/<id>/state`` (or ``<ns>/fc/<id>/plan|goal``), or None."""
    parts = str(key).split("/")
    if kind == "traffic" and len(parts) >= 4 and parts[-3] == "traffic" and parts[-1] == "state":
        candidate = parts[-2]
    elif kind == "fc" and len(parts) >= 4 and parts[-3] == "fc" and parts[-1] in ("plan", "goal"):
        candidate = parts[-2]
    else:
        return None
    return candidate if ID_PATTERN.match(candidate) else None


# --- messages ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Rejected:
    """Why a payload was refused: ``reason`` is a short code for counters, ``detail`` for logs."""

    reason: str
    detail: str = ""

    def __bool__(self) -> bool:  # a rejection is falsy, so `if decoded:` reads naturally
        return False


@dataclass(frozen=True)
class TrafficState:
    """One aircraft's broadcast state, as ADS-B or Remote ID would carry it.

    Position is geodetic (WGS-84, height above the ellipsoid); velocity NED; accuracies 1-sigma.
    ``t_us``: UNIX microseconds at send time (simulated time in lockstep runs), strictly
    increasing per sender; ``seq``: increasing integer, optional.
    """

    id: str
    t_us: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_ned_m_s: tuple[float, float, float]
    radius_m: float
    pos_acc_h_m: float = 0.0
    pos_acc_v_m: float = 0.0
    vel_acc_m_s: float = 0.0
    seq: int | None = None

    def to_dict(self) -> dict:
        d = {"v": VERSION, "id": self.id, "t_us": self.t_us, "lat_deg": self.lat_deg, "lon_deg": self.lon_deg,
             "alt_m": self.alt_m, "vel_ned_m_s": list(self.vel_ned_m_s), "radius_m": self.radius_m,
             "pos_acc_h_m": self.pos_acc_h_m, "pos_acc_v_m": self.pos_acc_v_m, "vel_acc_m_s": self.vel_acc_m_s}
        if self.seq is not None:
            d["seq"] = self.seq
        return d

    def encode(self, fleet_key: bytes | None = None) -> bytes:
        return _encode(self.to_dict(), fleet_key)


@dataclass(frozen=True)
class PlanMessage:
    """The controller's published plan and health, for monitoring.

    ``horizons``: (name, positions NED (m) for t = 0..N); ``u0``: (roll_cmd rad, pitch_cmd rad,
    thrust 0..1); ``nearest_intruder_m``: centre distance to the nearest track, or None.
    ``solver`` (fast | exact), ``gap`` (the proven relative optimality gap of the plan, at most
    the configured exact_gap when certified, None without one) and ``nodes`` (QPs solved) are
    optional on the wire: a plan without them decodes with None, so older controllers still show.
    So are ``plan_t_us`` (the time of the horizons' first positions, UNIX microseconds, when it is
    not ``t_us``), ``dt_s`` (the time between positions) and ``controller`` (its name, e.g. ``cmpc``,
    ``cmpc-cooperative``): what another aircraft needs to fly around this plan, and to know whether
    this one yields by the cooperative priority rule.
    """

    id: str
    t_us: int
    status: str
    fallback: str | None
    solve_ms: float
    u0: tuple[float, float, float]
    goal_ned_m: tuple[float, float, float]
    nearest_intruder_m: float | None
    horizons: tuple[tuple[str, tuple[tuple[float, float, float], ...]], ...]
    solver: str | None = None
    gap: float | None = None
    nodes: int | None = None
    plan_t_us: int | None = None
    dt_s: float | None = None
    controller: str | None = None

    def to_dict(self) -> dict:
        return {"v": VERSION, "id": self.id, "t_us": self.t_us, "status": self.status, "fallback": self.fallback,
                "solve_ms": self.solve_ms, "u0": list(self.u0), "goal_ned_m": list(self.goal_ned_m),
                "nearest_intruder_m": self.nearest_intruder_m,
                "horizons": [{"name": n, "pos_ned_m": [list(p) for p in pts]} for n, pts in self.horizons],
                "solver": self.solver, "gap": self.gap, "nodes": self.nodes, "plan_t_us": self.plan_t_us,
                "dt_s": self.dt_s, "controller": self.controller}

    def horizon(self, name: str) -> tuple[tuple[float, float, float], ...] | None:
        return next((pts for n, pts in self.horizons if n == name), None)

    def encode(self, fleet_key: bytes | None = None) -> bytes:
        return _encode(self.to_dict(), fleet_key)


@dataclass(frozen=True)
class GoalMessage:
    """A new goal for a controller, from a ground station: NED metres about the field origin."""

    id: str
    t_us: int
    goal_ned_m: tuple[float, float, float]

    def to_dict(self) -> dict:
        return {"v": VERSION, "id": self.id, "t_us": self.t_us, "goal_ned_m": list(self.goal_ned_m)}

    def encode(self, fleet_key: bytes | None = None) -> bytes:
        return _encode(self.to_dict(), fleet_key)


PLAN_STATUSES = ("optimal", "feasible", "infeasible", "fallback", "idle")
PLAN_SOLVERS = ("fast", "exact")


# --- encoding and signing ---------------------------------------------------------------------

def _canonical(d: dict) -> bytes:
    return json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _encode(d: dict, fleet_key: bytes | None) -> bytes:
    if fleet_key is not None:
        d = dict(d, sig=hmac.new(fleet_key, _canonical(d), hashlib.sha256).hexdigest())
    return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()


def read_fleet_key(path) -> bytes:
    """A fleet key file: its stripped text, as bytes (at least 16 characters)."""
    from pathlib import Path

    text = Path(path).read_text().strip()
    if len(text) < 16:
        raise ValueError(f"{path}: a fleet key needs at least 16 characters")
    return text.encode()


# --- decoding ---------------------------------------------------------------------------------

class _BadPayloadError(Exception):
    def __init__(self, reason: str, detail: str = ""):
        self.reason, self.detail = reason, detail


def _load(payload: bytes, fleet_key: bytes | None) -> dict:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise _BadPayloadError("type", "payload is not bytes")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise _BadPayloadError("too-large", f"{len(payload)} bytes")
    try:
        d = json.loads(bytes(payload).decode("utf-8"), parse_constant=_no_constant)
    except _BadPayloadError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise _BadPayloadError("not-json", str(e)[:80]) from None
    if not isinstance(d, dict):
        raise _BadPayloadError("not-object", type(d).__name__)
    if d.get("v") != VERSION or isinstance(d.get("v"), bool):
        raise _BadPayloadError("version", f"v = {d.get('v')!r}, expected {VERSION}")
    sig = d.pop("sig", None)
    if fleet_key is not None:
        if sig is None:
            raise _BadPayloadError("unsigned")
        expected = hmac.new(fleet_key, _canonical(d), hashlib.sha256).hexdigest()
        if not isinstance(sig, str) or not hmac.compare_digest(sig, expected):
            raise _BadPayloadError("bad-signature")
    return d


def _no_constant(name: str):
    raise _BadPayloadError("nonfinite", f"{name} is not a number")


def _fields(d: dict, required: set[str], optional: set[str] = frozenset()) -> None:
    extra = set(d) - required - optional - {"v"}
    if extra:
        raise _BadPayloadError("extra-field", sorted(extra)[0])
    missing = required - set(d)
    if missing:
        raise _BadPayloadError("missing-field", sorted(missing)[0])


def _f(d: dict, key: str, lo: float, hi: float) -> float:
    value = d[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _BadPayloadError("type", f"{key} must be a number")
    if isinstance(value, float) and not math.isfinite(value):  # (an int is finite; isfinite(10**400) overflows)
        raise _BadPayloadError("nonfinite", key)
    if not lo <= value <= hi:
        raise _BadPayloadError("range", f"{key} = {value} outside [{lo}, {hi}]")
    return float(value)


def _int(d: dict, key: str, lo: int, hi: int) -> int:
    value = d[key]
    if isinstance(value, bool) or not isinstance(value, int):
        raise _BadPayloadError("type", f"{key} must be an integer")
    if not lo <= value <= hi:
        raise _BadPayloadError("range", f"{key} = {value} outside [{lo}, {hi}]")
    return value


def _vec3(value, key: str, limit: float) -> tuple[float, float, float]:
    if not isinstance(value, list) or len(value) != 3:
        raise _BadPayloadError("type", f"{key} must be a list of 3 numbers")
    return tuple(_f({key: v}, key, -limit, limit) for v in value)  # type: ignore[return-value]


def _id(d: dict, key_id: str | None) -> str:
    value = d["id"]
    if not isinstance(value, str) or not ID_PATTERN.match(value):
        raise _BadPayloadError("bad-id", repr(value)[:40])
    if key_id is not None and value != key_id:
        raise _BadPayloadError("id-mismatch", f"payload id {value!r} on the key of {key_id!r}")
    return value


def decode_traffic(payload: bytes, key_id: str | None = None, fleet_key: bytes | None = None):
    """A :class:`TrafficState` or a :class:`Rejected`; never raises."""
    try:
        d = _load(payload, fleet_key)
        _fields(d, {"id", "t_us", "lat_deg", "lon_deg", "alt_m", "vel_ned_m_s", "radius_m", "pos_acc_h_m",
                    "pos_acc_v_m", "vel_acc_m_s"}, {"seq"})
        return TrafficState(
            id=_id(d, key_id), t_us=_int(d, "t_us", 0, 2**63 - 1),
            lat_deg=_f(d, "lat_deg", -90.0, 90.0), lon_deg=_f(d, "lon_deg", -180.0, 180.0),
            alt_m=_f(d, "alt_m", -1000.0, 100_000.0), vel_ned_m_s=_vec3(d["vel_ned_m_s"], "vel_ned_m_s", MAX_SPEED_M_S),
            radius_m=_f(d, "radius_m", 0.0, 1000.0), pos_acc_h_m=_f(d, "pos_acc_h_m", 0.0, 10_000.0),
            pos_acc_v_m=_f(d, "pos_acc_v_m", 0.0, 10_000.0), vel_acc_m_s=_f(d, "vel_acc_m_s", 0.0, 1000.0),
            seq=_int(d, "seq", 0, 2**63 - 1) if "seq" in d else None)
    except _BadPayloadError as e:
        return Rejected(e.reason, e.detail)


def decode_goal(payload: bytes, key_id: str | None = None, fleet_key: bytes | None = None):
    """A :class:`GoalMessage` (positions within 10 km of the origin) or a :class:`Rejected`."""
    try:
        d = _load(payload, fleet_key)
        _fields(d, {"id", "t_us", "goal_ned_m"})
        return GoalMessage(_id(d, key_id), _int(d, "t_us", 0, 2**63 - 1), _vec3(d["goal_ned_m"], "goal_ned_m", 1e4))
    except _BadPayloadError as e:
        return Rejected(e.reason, e.detail)


def decode_plan(payload: bytes, key_id: str | None = None, fleet_key: bytes | None = None):
    """A :class:`PlanMessage` or a :class:`Rejected`."""
    try:
        d = _load(payload, fleet_key)
        _fields(d, {"id", "t_us", "status", "fallback", "solve_ms", "u0", "goal_ned_m", "nearest_intruder_m",
                    "horizons"}, {"solver", "gap", "nodes", "plan_t_us", "dt_s", "controller"})
        solver, gap, nodes = d.get("solver"), d.get("gap"), d.get("nodes")
        plan_t_us = None if d.get("plan_t_us") is None else _int(d, "plan_t_us", 0, 2**63 - 1)
        dt_s = None if d.get("dt_s") is None else _f(d, "dt_s", 1e-3, 10.0)
        controller = d.get("controller")
        if controller is not None and not (isinstance(controller, str) and ID_PATTERN.match(controller)):
            raise _BadPayloadError("type", "controller must be a name")
        if solver not in (None, *PLAN_SOLVERS):
            raise _BadPayloadError("range", f"solver {solver!r}")
        gap = None if gap is None else _f(d, "gap", 0.0, 1e30)
        nodes = None if nodes is None else _int(d, "nodes", 0, 2**31 - 1)
        if d["status"] not in PLAN_STATUSES:
            raise _BadPayloadError("range", f"status {d['status']!r}")
        if d["fallback"] not in (None, "recovery", "previous-contingency", "hover"):
            raise _BadPayloadError("range", f"fallback {d['fallback']!r}")
        nearest = None if d["nearest_intruder_m"] is None else _f(d, "nearest_intruder_m", 0.0, 1e7)
        horizons = d["horizons"]
        if not isinstance(horizons, list) or len(horizons) > 16:
            raise _BadPayloadError("type", "horizons must be a list of at most 16")
        parsed = []
        for h in horizons:
            if not isinstance(h, dict):
                raise _BadPayloadError("type", "a horizon must be an object")
            _fields(h, {"name", "pos_ned_m"})
            if not isinstance(h["name"], str) or len(h["name"]) > 64:
                raise _BadPayloadError("type", "horizon name")
            pts = h["pos_ned_m"]
            if not isinstance(pts, list) or len(pts) > MAX_HORIZON_POINTS:
                raise _BadPayloadError("type", "horizon positions")
            parsed.append((h["name"], tuple(_vec3(p, "pos_ned_m", 1e5) for p in pts)))
        return PlanMessage(_id(d, key_id), _int(d, "t_us", 0, 2**63 - 1), d["status"], d["fallback"],
                           _f(d, "solve_ms", 0.0, 1e7), _vec3(d["u0"], "u0", 10.0),
                           _vec3(d["goal_ned_m"], "goal_ned_m", 1e5), nearest, tuple(parsed), solver, gap, nodes,
                           plan_t_us, dt_s, controller)
    except _BadPayloadError as e:
        return Rejected(e.reason, e.detail)
