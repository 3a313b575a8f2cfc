"""The aircraft a scenario file or the command line asks for, validated: every field checked and the
bad one named (:func:`intruder_from_spec`, :func:`aircraft_from_scenario`). Pure: no I/O but the
scenario's own files."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from broadcast import wire
from configschema import integer, number, read_toml
from fc.options import OptionError
from ground.traffic.intruders import (
    Broadcast,
    Divert,
    Hold,
    Line,
    Pursuit,
    Replay,
    Shaping,
    SimulatedIntruder,
    Waypoints,
)


class TrafficError(OptionError):
    """A bad traffic option or scenario entry; the message names it."""


@dataclass
class Aircraft:
    intruder: SimulatedIntruder
    broadcast: Broadcast
    rate_hz: float
    seq: int = 0
    last_t_us: int = 0
    next_report: int | None = None  # index k of the next report, due at k / rate_hz (k < 0 in a lead-in)


COMMON = {"id", "behavior", "radius_m", "rate_hz", "max_speed_m_s", "max_accel_m_s2", "pos_noise_m",
          "vel_noise_m_s", "latency_s", "drop_probability", "seed"}
BEHAVIORS = {
    "line": ({"from", "to", "speed_m_s"}, {"start_delay_s"}),
    "divert": ({"from", "to", "speed_m_s", "divert_at_s", "divert_to"}, {"start_delay_s"}),
    "pursuit": ({"target", "from"}, set()),
    "hold": ({"at"}, set()),
    "waypoints": ({"file"}, set()),
    "replay": ({"file"}, set()),
}


def _ned(value, where: str) -> np.ndarray:
    """N,E,D from a list or a comma-separated string; ``where`` is the key (or file:line) for errors."""
    if isinstance(value, str):
        value = value.split(",")
    try:
        vec = np.array([float(v) for v in value])
    except (TypeError, ValueError):
        raise _Field(where, f"expected N,E,D in metres, got {value!r}") from None
    if vec.shape != (3,) or not np.all(np.isfinite(vec)):
        raise _Field(where, f"expected 3 finite numbers N,E,D, got {value!r}")
    return vec


def _num(spec: dict, key: str, default, lo: float, hi: float) -> float:
    """The number at ``key`` (``default`` when absent), within [lo, hi]."""
    try:
        return number(lo, hi).parse(spec.get(key, default))
    except ValueError as e:
        raise _Field(key, str(e)) from None


def intruder_from_spec(spec: dict, where: str, base_dir: Path | None = None, names=None,
                       offset_ned_m=(0.0, 0.0, 0.0)) -> Aircraft:
    """One aircraft from a flat table (scenario entry or command-line options).

    ``names`` maps a key to how the user wrote it (``--speed`` for ``speed_m_s`` on the command
    line); by default errors say ``<where> <key>`` (``where``: e.g. ``<file>: [intruders[0]]``).
    Every position of the spec (and of its waypoint or replay file) is taken relative to
    ``offset_ned_m``.
    """
    try:
        return _from_spec(spec, base_dir, np.asarray(offset_ned_m, float))
    except _Field as e:
        label = names.get(e.key, e.key) if names else f"{where} {e.key}"
        raise TrafficError(f"{label}: {e.message}") from None


class _Field(Exception):  # noqa: N818 - internal: carries the key, becomes a TrafficError
    def __init__(self, key: str, message: str):
        self.key, self.message = key, message


def _from_spec(spec: dict, base_dir: Path | None, offset: np.ndarray) -> Aircraft:
    behavior = spec.get("behavior")
    if behavior not in BEHAVIORS:
        raise _Field("behavior", f"expected one of {', '.join(BEHAVIORS)}, got {behavior!r}")
    try:
        aircraft_id = wire.check_id(spec.get("id"))
    except ValueError as e:
        raise _Field("id", str(e)) from None
    required, optional = BEHAVIORS[behavior]
    unknown = set(spec) - COMMON - required - optional
    if unknown:
        raise _Field(sorted(unknown)[0], f"not an option of behavior {behavior!r}")
    missing = required - set(spec)
    if missing:
        raise _Field(sorted(missing)[0], f"required by behavior {behavior!r}")
    max_speed = _num(spec, "max_speed_m_s", 2.0, 0.01, 100.0)
    speed = _num(spec, "speed_m_s", max_speed, 0.01, 100.0) if "speed_m_s" in spec else max_speed
    max_speed = max(max_speed, speed)

    def pos(key: str) -> np.ndarray:
        return _ned(spec[key], key) + offset

    if behavior == "line":
        b = Line(pos("from"), pos("to"), speed,
                 _num(spec, "start_delay_s", 0.0, 0.0, 3600.0))
        start = b.start
    elif behavior == "divert":
        b = Divert(pos("from"), pos("to"), speed,
                   _num(spec, "divert_at_s", 0.0, 0.0, 3600.0), pos("divert_to"),
                   _num(spec, "start_delay_s", 0.0, 0.0, 3600.0))
        start = b.start
    elif behavior == "pursuit":
        try:
            target = wire.check_id(spec["target"])
        except ValueError as e:
            raise _Field("target", str(e)) from None
        b = Pursuit(target, pos("from"), max_speed)
        start = b.start
    elif behavior == "hold":
        b = Hold(pos("at"), max_speed)
        start = b.at
    elif behavior == "waypoints":
        b = Waypoints([(p + offset, v) for p, v in _read_waypoints(_path(spec["file"], base_dir), speed)])
        start = b.points[0][0]
    else:
        b = Replay([(t, p + offset, v) for t, p, v in _read_replay(_path(spec["file"], base_dir))])
        start = b.pos[0]
    shaping = Shaping(_num(spec, "pos_noise_m", 0.0, 0.0, 100.0),
                      _num(spec, "vel_noise_m_s", 0.0, 0.0, 100.0),
                      _num(spec, "latency_s", 0.0, 0.0, 10.0),
                      _num(spec, "drop_probability", 0.0, 0.0, 1.0))
    try:
        seed = integer(0).parse(spec.get("seed", 0))
    except ValueError as e:
        raise _Field("seed", str(e)) from None
    intruder = SimulatedIntruder(aircraft_id, b, np.array(start, float), _num(spec, "radius_m", 0.3, 0.0, 1000.0),
                        max_speed, _num(spec, "max_accel_m_s2", 3.0, 0.01, 100.0))
    return Aircraft(intruder, Broadcast(shaping, seed), _num(spec, "rate_hz", 10.0, 0.1, 200.0))


def _path(value, base_dir: Path | None) -> Path:
    p = Path(str(value))
    return p if p.is_absolute() or base_dir is None else base_dir / p


def _read_waypoints(path: Path, speed: float) -> list:
    """JSON list of [N, E, D] or [N, E, D, speed_m_s]."""
    try:
        rows = json.loads(path.read_text())
        points = [(_ned(r[:3], "file"), float(r[3]) if len(r) > 3 else speed) for r in rows]
    except (OSError, ValueError, TypeError, IndexError) as e:
        raise _Field("file", f"{path}: {e}") from None
    if not points:
        raise _Field("file", f"{path}: no waypoints")
    return points


def _read_replay(path: Path) -> list:
    """JSONL of recorded traffic: {"t_s", "pos_ned_m", "vel_ned_m_s"} per line."""
    rows = []
    try:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.strip():
                d = json.loads(line)
                where = f"file ({path}:{n})"
                rows.append((float(d["t_s"]), _ned(d["pos_ned_m"], where), _ned(d["vel_ned_m_s"], where)))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise _Field("file", f"{path}: {e}") from None
    if not rows:
        raise _Field("file", f"{path}: empty recording")
    return rows


def aircraft_from_scenario(path: str | Path, doc: dict | None = None) -> list[Aircraft]:
    """The ``[[intruders]]`` of a scenario file; positions are relative to ``[scenario] base_ned_m``
    when the file has one (a scenario of `cmpc scenario`), else to the field origin."""
    path = Path(path)
    if doc is None:
        doc = read_toml(path, TrafficError)
    entries = doc.get("intruders")
    if not isinstance(entries, list) or not entries:
        raise TrafficError(f"{path}: expected one or more [[intruders]] tables")
    base = doc.get("scenario", {}).get("base_ned_m", (0.0, 0.0, 0.0)) if isinstance(doc.get("scenario"), dict) \
        else (0.0, 0.0, 0.0)
    try:
        offset = _ned(base, "base_ned_m")
    except _Field as e:
        raise TrafficError(f"{path}: [scenario] base_ned_m: {e.message}") from None
    out = [intruder_from_spec(e, f"{path}: [intruders[{i}]]", path.parent, offset_ned_m=offset)
           for i, e in enumerate(entries)]
    ids = [a.intruder.id for a in out]
    if len(set(ids)) != len(ids):
        raise TrafficError(f"{path}: intruder ids must be unique, got {ids}")
    return out
