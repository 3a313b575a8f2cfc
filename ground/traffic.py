"""`cmpc traffic`: simulated intruders that broadcast their state over Zenoh like real aircraft.

One intruder from the command line, or several from a scenario file's ``[[intruders]]`` tables;
both go through :func:`intruder_from_spec`, which validates every field and names the bad one.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fc import wire
from fc.bus import ZenohBus
from fc.frames import Origin, geodetic_to_ned, ned_to_geodetic
from fc.options import (
    OptionError,
    add_origin_argument,
    add_zenoh_arguments,
    bus_from_args,
    fleet_key_from_args,
    origin_from_args,
)
from ground.intruders import Broadcast, Divert, Hold, Intruder, Line, Pursuit, Replay, Shaping, Waypoints

log = logging.getLogger("cmpc.traffic")
STEP_S = 0.02         # kinematics at 50 Hz
LEAD_IN_S = 0.54      # with a start time, the aircraft are reported at their start this long before it,
                      # so that every receiver knows them when the encounter begins: at t = 0 as at any
                      # other time (a first report racing the controller's first tick decided the
                      # path of a head-on run: over the intruder or past it). Not a multiple of the
                      # control period (t = 0 is a tick), so the first report races no tick either.
PROGRESS_S = 5.0


class TrafficError(OptionError):
    """A bad traffic option or scenario entry; the message names it."""


@dataclass
class Aircraft:
    intruder: Intruder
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


def _num(spec: dict, key: str, default, lo: float, hi: float, where: str) -> float:
    value = spec.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
            or not lo <= value <= hi:
        raise _Field(key, f"expected a number within [{lo}, {hi}], got {value!r}")
    return float(value)


def intruder_from_spec(spec: dict, where: str, base_dir: Path | None = None, names=None,
                       offset_ned_m=(0.0, 0.0, 0.0)) -> Aircraft:
    """One aircraft from a flat table (scenario entry or command-line options).

    ``names`` maps a key to how the user wrote it (``--speed`` for ``speed_m_s`` on the command
    line); by default errors say ``<where>.<key>``. Every position of the spec (and of its
    waypoint or replay file) is taken relative to ``offset_ned_m``.
    """
    try:
        return _from_spec(spec, where, base_dir, np.asarray(offset_ned_m, float))
    except _Field as e:
        label = names.get(e.key, e.key) if names else f"{where}.{e.key}"
        raise TrafficError(f"{label}: {e.message}") from None


class _Field(Exception):  # noqa: N818 - internal: carries the key, becomes a TrafficError
    def __init__(self, key: str, message: str):
        self.key, self.message = key, message


def _from_spec(spec: dict, where: str, base_dir: Path | None, offset: np.ndarray) -> Aircraft:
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
    max_speed = _num(spec, "max_speed_m_s", 2.0, 0.01, 100.0, where)
    speed = _num(spec, "speed_m_s", max_speed, 0.01, 100.0, where) if "speed_m_s" in spec else max_speed
    max_speed = max(max_speed, speed)

    def pos(key: str) -> np.ndarray:
        return _ned(spec[key], key) + offset

    if behavior == "line":
        b = Line(pos("from"), pos("to"), speed,
                 _num(spec, "start_delay_s", 0.0, 0.0, 3600.0, where))
        start = b.start
    elif behavior == "divert":
        b = Divert(pos("from"), pos("to"), speed,
                   _num(spec, "divert_at_s", 0.0, 0.0, 3600.0, where), pos("divert_to"),
                   _num(spec, "start_delay_s", 0.0, 0.0, 3600.0, where))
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
    shaping = Shaping(_num(spec, "pos_noise_m", 0.0, 0.0, 100.0, where),
                      _num(spec, "vel_noise_m_s", 0.0, 0.0, 100.0, where),
                      _num(spec, "latency_s", 0.0, 0.0, 10.0, where),
                      _num(spec, "drop_probability", 0.0, 0.0, 1.0, where))
    seed = spec.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _Field("seed", f"expected a non-negative integer, got {seed!r}")
    intruder = Intruder(aircraft_id, b, np.array(start, float), _num(spec, "radius_m", 0.3, 0.0, 1000.0, where),
                        max_speed, _num(spec, "max_accel_m_s2", 3.0, 0.01, 100.0, where))
    return Aircraft(intruder, Broadcast(shaping, seed), _num(spec, "rate_hz", 10.0, 0.1, 200.0, where))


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
        try:
            doc = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise TrafficError(f"{path}: {e}") from None
    entries = doc.get("intruders")
    if not isinstance(entries, list) or not entries:
        raise TrafficError(f"{path}: expected one or more [[intruders]] tables")
    base = doc.get("scenario", {}).get("base_ned_m", (0.0, 0.0, 0.0)) if isinstance(doc.get("scenario"), dict) \
        else (0.0, 0.0, 0.0)
    try:
        offset = _ned(base, "base_ned_m")
    except _Field as e:
        raise TrafficError(f"{path}: scenario.base_ned_m: {e.message}") from None
    out = [intruder_from_spec(e, f"{path}: intruders[{i}]", path.parent, offset_ned_m=offset)
           for i, e in enumerate(entries)]
    ids = [a.intruder.id for a in out]
    if len(set(ids)) != len(ids):
        raise TrafficError(f"{path}: intruder ids must be unique, got {ids}")
    return out


class TrafficSim:
    """The aircraft flown on a fixed STEP_S step, each broadcasting at its own rate. Pure (time
    passed in), so `cmpc traffic` and the lockstep scenario runner fly the same traffic."""

    def __init__(self, aircraft: list[Aircraft]):
        self.aircraft = aircraft

    @property
    def target_ids(self) -> set[str]:
        """Aircraft that some intruder pursues (their broadcasts must be fed to :meth:`step`)."""
        return {a.intruder.behavior.target_id for a in self.aircraft if isinstance(a.intruder.behavior, Pursuit)}

    def step(self, t_s: float, targets: dict[str, np.ndarray]) -> list[tuple[Aircraft, np.ndarray, np.ndarray]]:
        """The reports due at ``t_s`` (aircraft, pos, vel), then every aircraft advanced by STEP_S;
        ``targets`` holds the latest broadcast position of each pursued aircraft. Before t = 0 (a
        lead-in) nothing moves: each aircraft is reported flying straight into its start state at
        its initial velocity (at rest there, for every behaviour but a replay)."""
        reports = []
        for a in self.aircraft:
            if a.next_report is None:  # the first report at or after the first step
                a.next_report = math.ceil(t_s * a.rate_hz - 1e-6)
            if t_s * a.rate_hz + 1e-6 >= a.next_report:
                pos, vel = a.intruder.pos, a.intruder.vel
                a.broadcast.offer(t_s, pos + vel * min(t_s, 0.0), vel)
                a.next_report += 1
            reports.extend((a, pos, vel) for _, pos, vel in a.broadcast.due(t_s))
            if t_s >= -1e-9:
                a.intruder.step(t_s, STEP_S, targets.get(getattr(a.intruder.behavior, "target_id", None)))
        return reports

    def totals(self) -> tuple[int, int]:
        return sum(a.broadcast.sent for a in self.aircraft), sum(a.broadcast.dropped for a in self.aircraft)


def encode_report(a: Aircraft, pos, vel, t_us: int, origin: Origin, ns: str,
                  fleet_key: bytes | None = None) -> tuple[str, bytes]:
    """(key, payload) of one broadcast at ``t_us`` (kept strictly increasing per sender)."""
    t_us = max(int(t_us), a.last_t_us + 1)
    lat, lon, alt = ned_to_geodetic(pos, origin)
    s = a.broadcast.shaping
    state = wire.TrafficState(a.intruder.id, t_us, lat, lon, alt, tuple(float(v) for v in vel),
                              a.intruder.radius_m, s.pos_noise_m, s.pos_noise_m, s.vel_noise_m_s, a.seq)
    a.seq += 1
    a.last_t_us = t_us
    return wire.traffic_key(ns, a.intruder.id), state.encode(fleet_key)


class TrafficProcess:
    """Flies the aircraft in real time and publishes their broadcasts until stopped."""

    def __init__(self, aircraft: list[Aircraft], bus: ZenohBus, origin: Origin, duration_s: float | None,
                 fleet_key: bytes | None = None, start_at_s: float | None = None):
        self.sim = TrafficSim(aircraft)
        self.start_at_s = start_at_s  # UNIX time of t = 0 (None: now)
        self.bus, self.origin = bus, origin
        self.duration_s, self.fleet_key = duration_s, fleet_key
        self._targets: dict[str, np.ndarray] = {}
        self._stop = threading.Event()

    @property
    def aircraft(self) -> list[Aircraft]:
        return self.sim.aircraft

    def stop(self, *_args) -> None:
        self._stop.set()

    def _on_target(self, key: str, payload: bytes) -> None:
        state = wire.decode_traffic(payload, wire.id_from_key(key), self.fleet_key)
        if state:
            self._targets[state.id] = geodetic_to_ned(state.lat_deg, state.lon_deg, state.alt_m, self.origin)

    def run(self) -> tuple[int, int]:
        for target in self.sim.target_ids:
            self.bus.subscribe(wire.traffic_key(self.bus.ns, target), self._on_target)
        step, t0 = 0, time.monotonic()  # t0: the monotonic time of t = 0
        if self.start_at_s is not None:  # several processes starting one encounter together
            first = -round(LEAD_IN_S / STEP_S)
            self._stop.wait(max(0.0, self.start_at_s + first * STEP_S - time.time()))
            t0 = time.monotonic() + (self.start_at_s - time.time())
            late = time.monotonic() - t0
            if late < 0:  # a late wake-up skips what is past of the lead-in; t = 0 stays put
                step = max(first, math.ceil(late / STEP_S))
            else:  # past t = 0: the flight starts now, out of phase (the scenario runner reports it)
                t0 = time.monotonic()
        next_progress = PROGRESS_S
        while not self._stop.is_set():
            t_s = step * STEP_S
            if self.duration_s is not None and t_s >= self.duration_s:
                break
            for a, pos, vel in self.sim.step(t_s, dict(self._targets)):
                self.bus.put(*encode_report(a, pos, vel, int(time.time() * 1e6), self.origin, self.bus.ns,
                                            self.fleet_key))
            if t_s >= next_progress:
                sent, dropped = self.sim.totals()
                log.info("t=%.0f s: %d aircraft, sent %d, dropped %d", t_s, len(self.aircraft), sent, dropped)
                next_progress += PROGRESS_S
            step += 1
            self._stop.wait(max(0.0, t0 + step * STEP_S - time.monotonic()))
        return self.sim.totals()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", metavar="FILE", help="fly every [[intruders]] entry of a scenario TOML file")
    p.add_argument("--id", metavar="ID", help="aircraft id on Zenoh (A-Z a-z 0-9 _ -)")
    p.add_argument("--behavior", choices=sorted(BEHAVIORS), help="what the intruder does")
    p.add_argument("--from", dest="from_", metavar="N,E,D", help="start, metres NED (line, divert, pursuit)")
    p.add_argument("--to", metavar="N,E,D", help="end of the line, metres NED (line, divert)")
    p.add_argument("--speed", type=float, metavar="V", help="speed along the line, m/s (line, divert)")
    p.add_argument("--start-delay", type=float, metavar="S", help="wait at the start this long, s (line, divert)")
    p.add_argument("--divert-at", type=float, metavar="T", help="time of the diversion, s (divert)")
    p.add_argument("--divert-to", metavar="N,E,D", help="new target after the diversion, metres NED (divert)")
    p.add_argument("--target", metavar="ID", help="aircraft to pursue, by its broadcast id (pursuit)")
    p.add_argument("--max-speed", type=float, metavar="V", help="maximum speed, m/s (default 2)")
    p.add_argument("--max-accel", type=float, metavar="A", help="maximum acceleration, m/s^2 (default 3)")
    p.add_argument("--at", metavar="N,E,D", help="where to hold, metres NED (hold)")
    p.add_argument("--file", metavar="F", help="waypoints JSON [[N,E,D(,speed)],...] or replay JSONL")
    p.add_argument("--rate", type=float, metavar="HZ", help="broadcast rate, Hz (default 10)")
    p.add_argument("--radius", type=float, metavar="M", help="the aircraft's radius, m (default 0.3)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: run until stopped)")
    p.add_argument("--start-at", type=float, metavar="UNIX_S",
                   help="begin (t = 0 of every behaviour) at this UNIX time (default: now); the aircraft are "
                        f"reported waiting at their start from {LEAD_IN_S:g} s before it, silent until then")
    p.add_argument("--pos-noise", type=float, metavar="M", help="broadcast position noise, 1-sigma m (default 0)")
    p.add_argument("--vel-noise", type=float, metavar="M/S", help="broadcast velocity noise, 1-sigma m/s (default 0)")
    p.add_argument("--latency", type=float, metavar="S", help="broadcast latency, s (default 0)")
    p.add_argument("--drop", type=float, metavar="P", help="probability of dropping a broadcast (default 0)")
    p.add_argument("--seed", type=int, metavar="S", help="seed of noise and drops (default 0)")
    add_zenoh_arguments(p)
    add_origin_argument(p)


_FLAG_KEYS = {"id": "id", "behavior": "behavior", "from_": "from", "to": "to", "speed": "speed_m_s",
              "start_delay": "start_delay_s", "divert_at": "divert_at_s", "divert_to": "divert_to", "target": "target",
              "max_speed": "max_speed_m_s", "max_accel": "max_accel_m_s2", "at": "at", "file": "file",
              "rate": "rate_hz", "radius": "radius_m", "pos_noise": "pos_noise_m", "vel_noise": "vel_noise_m_s",
              "latency": "latency_s", "drop": "drop_probability", "seed": "seed"}


def main(args: argparse.Namespace) -> int:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise TrafficError(f"--duration must be a positive number of seconds, got {args.duration}")
    if args.start_at is not None and not (math.isfinite(args.start_at) and abs(args.start_at - time.time()) < 3600):
        raise TrafficError(f"--start-at must be a UNIX time within an hour of now, got {args.start_at}")
    if args.scenario:
        given = [f for f in _FLAG_KEYS if f not in ("seed",) and getattr(args, f) is not None]
        if given:
            raise TrafficError(f"--scenario takes no per-intruder options (got --{given[0].rstrip('_')})")
        aircraft = aircraft_from_scenario(args.scenario)
    else:
        if not args.id or not args.behavior:
            raise TrafficError("give --id and --behavior, or --scenario FILE")
        spec = {key: getattr(args, flag) for flag, key in _FLAG_KEYS.items() if getattr(args, flag) is not None}
        flags = {key: "--" + flag.rstrip("_").replace("_", "-") for flag, key in _FLAG_KEYS.items()}
        aircraft = [intruder_from_spec(spec, "cmpc traffic", names=flags)]
    origin = origin_from_args(args)
    fleet_key = fleet_key_from_args(args)
    bus = bus_from_args(args)
    try:
        bus.open()
    except OSError as e:
        log.error("%s", e)
        return 1
    proc = TrafficProcess(aircraft, bus, origin, args.duration, fleet_key, args.start_at)
    signal.signal(signal.SIGINT, proc.stop)
    signal.signal(signal.SIGTERM, proc.stop)
    log.info("flying %s on %s/traffic/*/state", ", ".join(f"{a.intruder.id} ({a.intruder.behavior.name})"
                                                          for a in aircraft), bus.ns)
    try:
        sent, dropped = proc.run()
    finally:
        bus.close()
    log.info("stopped: sent %d, dropped %d", sent, dropped)
    return 0
