"""`cmpc monitor`: the ground station. A MAVLink GCS link, a Zenoh subscriber, a web dashboard and
a recorder, in one process.

Data flow: the GCS link's thread and Zenoh's threads only store what arrives (under a lock); the
dashboard's event loop asks :meth:`Monitor.snapshot` for one JSON-ready picture per push. Intruder
geometry (distance, closing speed, closest approach, alert level) is computed there, from the latest
state of everything, so each push is consistent.
"""

from __future__ import annotations

import argparse
import collections
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from broadcast import adsb, wire
from broadcast.options import add_zenoh_arguments, bus_from_args, fleet_key_from_args
from broadcast.reports import ReportTable
from fc.frames import Origin, geodetic_to_ned
from fc.options import OptionError, add_origin_argument, origin_from_args
from ground.monitor.airspace import LEVELS, MonitorConfig, MonitorConfigError, encounter, load_monitor_config
from ground.monitor.gcs_link import GcsLink, parse_url
from ground.monitor.recording import JsonlWriter, TlogWriter

log = logging.getLogger(__name__)
DEFAULT_HTTP = "127.0.0.1:8080"
DEFAULT_MAVLINK = "udpin:0.0.0.0:14550"
MAX_AIRCRAFT = 256   # tracks and plans kept: a flood of made-up ids must not grow memory without end
FORGET_S = 60.0      # a track or plan not heard of for this long is dropped from the picture
MAX_PLAN_POINTS = 100  # per horizon on the page (the controller's has 31)


@dataclass
class TrafficTrack:
    state: wire.TrafficState
    pos: np.ndarray
    vel: np.ndarray
    rx: float
    source: str = "zenoh"  # zenoh | adsb (heard by a vehicle's ADS-B receiver, on the MAVLink link)


class Monitor:
    """The ground station's state. :meth:`open` starts the links; :meth:`close` stops and flushes."""

    def __init__(self, cfg: MonitorConfig, origin: Origin, link: GcsLink, bus=None,
                 fleet_key: bytes | None = None, recording: tuple[JsonlWriter, JsonlWriter] | None = None):
        """``recording``: where traffic and plans go (see :func:`open_recording`); the MAVLink
        recording is the link's ``tlog``."""
        self.cfg, self.origin, self.link, self.bus, self.fleet_key = cfg, origin, link, bus, fleet_key
        self.tracks: dict[str, TrafficTrack] = {}
        self.plans: dict[str, tuple[wire.PlanMessage, float]] = {}
        self.rejected = collections.Counter()   # Zenoh payloads refused, by reason
        self.adsb_rejected = collections.Counter()  # ADSB_VEHICLE refused, by reason (the controller's rules)
        self.remote_id_rejected = collections.Counter()  # OPEN_DRONE_ID_* refused, by reason (the same rules)
        self._adsb_rules = ReportTable(fleet_key=fleet_key, max_tracks=64)
        link.on_adsb, link.on_remote_id = self.on_adsb, self.on_remote_id
        self.actions: collections.deque = collections.deque(maxlen=20)
        self._lock = threading.Lock()
        self._traffic_log, self._plan_log = recording or (None, None)

    def open(self, start_links: bool = True) -> Monitor:
        """Start the GCS link and open the Zenoh session (unless the caller runs them), then subscribe."""
        if start_links:
            self.link.start()
        if self.bus is not None:
            if start_links:
                self.bus.open()
            self.bus.subscribe(wire.traffic_selector(self.bus.ns), self.on_traffic)
            self.bus.subscribe(wire.plan_selector(self.bus.ns), self.on_plan)
        return self

    def close(self) -> None:
        self.link.stop()
        if self.bus is not None:
            self.bus.close()
        for writer in self._writers():
            writer.close()

    def flush(self) -> None:
        for writer in self._writers():
            writer.flush()

    def _writers(self) -> list:
        return [w for w in (self._traffic_log, self._plan_log, self.link.tlog) if w is not None]

    # --- Zenoh (its threads: decode, store, record) ---------------------------------------------

    def on_traffic(self, key: str, payload: bytes) -> None:
        now = time.time()
        state = wire.decode_traffic(payload, wire.id_from_key(key), self.fleet_key)
        if not state:
            self._reject("traffic", state)
            return
        self._adsb_rules.offer(key, payload, int(now * 1e6))  # what ADS-B reports are checked against
        pos = geodetic_to_ned(state.lat_deg, state.lon_deg, state.alt_m, self.origin)
        with self._lock:
            previous = self.tracks.get(state.id)
            # out of order, unless the last one is stale: a sender that restarted (or a forged
            # far-future time) freezes a track for at most stale_s
            if previous is not None and previous.source == "zenoh" and state.t_us <= previous.state.t_us \
                    and now - previous.rx <= self.cfg.stale_s:
                self.rejected["traffic:out-of-order"] += 1
                return
            if previous is None and not _room(self.tracks, lambda t: t.rx, now):
                self.rejected["traffic:too-many"] += 1
                return
            self.tracks[state.id] = TrafficTrack(state, pos, np.array(state.vel_ned_m_s, float), now)
        if self._traffic_log is not None:
            self._traffic_log.write({"rx_us": int(now * 1e6), "key": key, "msg": state.to_dict(),
                                     "pos_ned_m": [round(float(x), 4) for x in pos]})

    def on_adsb(self, msg, now: float) -> None:
        """An ADSB_VEHICLE heard on the GCS link (its thread): refused by the controller's rules, or
        the aircraft's track (while its Zenoh broadcast is not live), marked as ADS-B."""
        report = adsb.report_from_message(msg)
        self._show_unsigned(report and self._adsb_rules.offer_adsb(report, int(now * 1e6)), now, self.adsb_rejected)

    def on_remote_id(self, msg, now: float) -> None:
        """Remote ID heard on the GCS link (its thread): a basic ID names the aircraft of its
        transmitter; a location, by the controller's rules, is its track, marked as Remote ID."""
        fields = msg.to_dict()
        if msg.get_type() == "OPEN_DRONE_ID_BASIC_ID":
            named = self._adsb_rules.offer_basic_id(fields)
            if not named:
                with self._lock:
                    self.remote_id_rejected[named.reason] += 1
            return
        self._show_unsigned(self._adsb_rules.offer_remote_id(fields, int(now * 1e6)), now, self.remote_id_rejected)

    def _show_unsigned(self, heard, now: float, rejected: collections.Counter) -> None:
        if not heard:
            if heard.reason != "superseded":  # the aircraft's own broadcast is live: shown from it
                with self._lock:
                    rejected[heard.reason] += 1
            return
        state = heard.state
        pos = geodetic_to_ned(state.lat_deg, state.lon_deg, state.alt_m, self.origin)
        with self._lock:
            if state.id not in self.tracks and not _room(self.tracks, lambda t: t.rx, now):
                rejected["too-many"] += 1
                return
            self.tracks[state.id] = TrafficTrack(state, pos, np.array(state.vel_ned_m_s, float), now, heard.source)

    def on_plan(self, key: str, payload: bytes) -> None:
        now = time.time()
        plan = wire.decode_plan(payload, wire.id_from_key(key, "fc"), self.fleet_key)
        if not plan:
            self._reject("plan", plan)
            return
        with self._lock:
            if plan.id not in self.plans and not _room(self.plans, lambda p: p[1], now):
                self.rejected["plan:too-many"] += 1
                return
            self.plans[plan.id] = (plan, now)
        if self._plan_log is not None:
            self._plan_log.write({"rx_us": int(now * 1e6), "key": key, "msg": plan.to_dict()})

    def _reject(self, kind: str, why: wire.Rejected) -> None:
        with self._lock:
            self.rejected[f"{kind}:{why.reason}"] += 1
        log.debug("rejected %s payload: %s %s", kind, why.reason, why.detail)

    # --- operator actions -----------------------------------------------------------------------

    def act(self, action: str, system_id: int | None = None, aircraft_id: str | None = None,
            goal_ned_m=None) -> dict:
        """Hold, Land (MAVLink, waits for the ACK) or a new goal (Zenoh): ``{"ok", "result", ...}``.
        Raises ValueError on bad arguments."""
        if action in ("hold", "land"):
            if not isinstance(system_id, int) or isinstance(system_id, bool) or not 1 <= system_id <= 255:
                raise ValueError("system_id must be an integer 1..255")
            try:
                result = self.link.hold(system_id) if action == "hold" else self.link.land(system_id)
            except KeyError as e:
                raise ValueError(str(e.args[0])) from None
            target = f"vehicle {system_id}"
        elif action == "goal":
            if self.bus is None:
                raise ValueError("no Zenoh session: goals cannot be sent")
            aircraft_id = wire.check_id(aircraft_id)
            if not isinstance(goal_ned_m, (list, tuple)) or len(goal_ned_m) != 3 or \
                    not all(isinstance(v, int | float) and not isinstance(v, bool) for v in goal_ned_m):
                raise ValueError("goal_ned_m must be [N, E, D], three numbers")
            if not all(abs(v) <= 1e4 for v in goal_ned_m):  # (also false for NaN)
                raise ValueError("goal_ned_m must be within 10 km of the origin")
            goal = tuple(float(v) for v in goal_ned_m)
            msg = wire.GoalMessage(aircraft_id, int(time.time() * 1e6), goal)
            self.bus.put(wire.goal_key(self.bus.ns, aircraft_id), msg.encode(self.fleet_key))
            result, target = "SENT", aircraft_id
        else:
            raise ValueError(f"unknown action {action!r} (hold, land, goal)")
        entry = {"t": time.time(), "action": action, "target": target, "result": result}
        with self._lock:
            self.actions.append(entry)
        log.info("operator %s %s: %s", action, target, result)
        return {"ok": result in ("ACCEPTED", "SENT"), **entry}

    # --- the picture ----------------------------------------------------------------------------

    def snapshot(self, now: float | None = None) -> dict:
        now = time.time() if now is None else now
        cfg = self.cfg
        vehicles, link_counters = self.link.snapshot(now)
        with self._lock:
            _forget(self.tracks, lambda t: t.rx, now)
            _forget(self.plans, lambda p: p[1], now)
            tracks = dict(self.tracks)
            plans = dict(self.plans)
            rejected = dict(self.rejected)
            adsb_rejected, remote_id_rejected = dict(self.adsb_rejected), dict(self.remote_id_rejected)
            actions = list(self.actions)
        # ownships: the MAVLink vehicles (ownship-<sysid-1>) and whatever publishes a plan, each
        # only while its position is fresh (a frozen position must not judge separations)
        owns: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for v in vehicles:
            if v["pos_ned_m"] is not None and now - v["position_rx"] <= cfg.stale_s:
                owns[v["id"]] = (np.array(v["pos_ned_m"]), np.array(v["vel_ned_m_s"] or (0.0, 0.0, 0.0)))
        for pid in plans:
            if pid not in owns and pid in tracks and now - tracks[pid].rx <= cfg.stale_s:
                owns[pid] = (tracks[pid].pos, tracks[pid].vel)
        traffic, alerts = [], []
        for tid, tr in sorted(tracks.items()):
            age = max(0.0, now - tr.rx)
            row = {"id": tid, "own": tid in owns, "age_s": round(age, 3), "stale": age > cfg.stale_s,
                   "pos_ned_m": _r(tr.pos), "vel_ned_m_s": _r(tr.vel), "radius_m": tr.state.radius_m,
                   "source": tr.source,
                   "distance_m": None, "closing_m_s": None, "cpa_t_s": None, "cpa_m": None, "level": "clear",
                   "nearest_own": None}
            if not row["own"]:
                best = None  # the most threatened ownship: highest level, then least separation
                for oid, (op, ov) in owns.items():
                    enc = encounter(op, ov, tr.pos, tr.vel, cfg)
                    if best is None or enc.threat < best[1].threat:
                        best = (oid, enc)
                if best is not None:
                    oid, enc = best
                    row.update(distance_m=round(enc.distance_m, 3), closing_m_s=round(enc.closing_m_s, 3),
                               cpa_t_s=round(enc.cpa_t_s, 2), cpa_m=round(enc.cpa_m, 3),
                               level="clear" if row["stale"] else enc.level, nearest_own=oid)
                    if row["level"] != "clear":
                        alerts.append({"level": row["level"], "intruder": tid, "ownship": oid,
                                       "distance_m": row["distance_m"], "cpa_t_s": row["cpa_t_s"],
                                       "cpa_m": row["cpa_m"]})
            traffic.append(row)
        alerts.sort(key=lambda a: (-LEVELS.index(a["level"]), a["distance_m"]))
        plan_rows = [{"id": pid, "age_s": round(now - rx, 3), "status": p.status, "fallback": p.fallback,
                      "solve_ms": round(p.solve_ms, 2), "solver": p.solver, "gap": p.gap, "nodes": p.nodes,
                      "goal_ned_m": list(p.goal_ned_m),
                      "nearest_intruder_m": p.nearest_intruder_m,
                      "horizons": [{"name": n, "pos_ned_m": [_r(x) for x in _thin(pts)]} for n, pts in p.horizons]}
                     for pid, (p, rx) in sorted(plans.items())]
        level = alerts[0]["level"] if alerts else "clear"
        return {"t": now, "level": level, "alerts": alerts, "vehicles": vehicles, "traffic": traffic,
                "plans": plan_rows, "actions": actions[-5:],
                "counters": {"mavlink": link_counters, "zenoh_rejected": rejected, "adsb_rejected": adsb_rejected,
                             "remote_id_rejected": remote_id_rejected,
                             "recording_errors": [w.error for w in self._writers() if w.error]},
                "config": {"caution_m": cfg.caution_m, "warning_m": cfg.warning_m, "lookahead_s": cfg.lookahead_s,
                           "stale_s": cfg.stale_s, "trail_s": cfg.trail_s, "push_hz": cfg.push_hz,
                           "ns": getattr(self.bus, "ns", None)}}


def _r(v) -> list[float]:
    return [round(float(x), 3) for x in v]


def _thin(points: tuple) -> tuple:
    step = -(-len(points) // MAX_PLAN_POINTS)
    return points if step <= 1 else points[::step] + points[-1:]


def _forget(table: dict, rx_of, now: float) -> None:
    for key in [k for k, v in table.items() if now - rx_of(v) > FORGET_S]:
        del table[key]


def _room(table: dict, rx_of, now: float) -> bool:
    """Whether ``table`` may take one more aircraft (forgetting the long unheard first)."""
    if len(table) >= MAX_AIRCRAFT:
        _forget(table, rx_of, now)
    return len(table) < MAX_AIRCRAFT


def open_recording(directory: Path) -> tuple[TlogWriter, JsonlWriter, JsonlWriter]:
    """``flight.tlog``, ``traffic.jsonl``, ``plans.jsonl`` in ``directory`` (created); raises
    OptionError rather than overwrite an earlier recording."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        tlog = TlogWriter(directory / "flight.tlog")
        try:
            return tlog, JsonlWriter(directory / "traffic.jsonl"), JsonlWriter(directory / "plans.jsonl")
        except OSError:
            tlog.close()
            raise
    except FileExistsError as e:
        raise OptionError(f"--record: {e}") from None
    except OSError as e:
        raise OptionError(f"--record: cannot record into {directory}: {e.strerror or e}") from None


# --- command line -------------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--http", default=DEFAULT_HTTP, metavar="HOST:PORT",
                   help=f"serve the dashboard here (default {DEFAULT_HTTP}: this machine only; on another "
                        "address the views are open to that network and operator actions need a token, "
                        "printed at start)")
    p.add_argument("--token-file", metavar="FILE",
                   help="the operator token (its first word, 16 characters or more) instead of a new one; "
                        "on a loopback address too")
    p.add_argument("--mavlink", default=DEFAULT_MAVLINK, metavar="URL",
                   help=f"the ground link, as QGroundControl listens (default {DEFAULT_MAVLINK})")
    p.add_argument("--record", metavar="DIR",
                   help="record the flight: DIR/flight.tlog (MAVLink in and out), DIR/traffic.jsonl, DIR/plans.jsonl")
    p.add_argument("--once", action="store_true",
                   help="print a status table of what is seen within --timeout and exit "
                        "(0 if a vehicle was seen, 1 otherwise); no web server")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="how long --once listens (default 5)")
    p.add_argument("--config", metavar="FILE", help="alert thresholds and display (default configs/monitor.toml)")
    p.add_argument("--no-zenoh", action="store_true", help="MAVLink only: no traffic, plans or goals")
    add_zenoh_arguments(p)
    add_origin_argument(p)


def parse_http(text: str, option: str = "--http") -> tuple[str, int]:
    host, sep, port = (text or "").rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise OptionError(f"{option}: expected HOST:PORT (e.g. {DEFAULT_HTTP}), got {text!r}")
    return host, int(port)


def build(args) -> Monitor:
    """The monitor the options describe (links bound, not started); raises OptionError."""
    try:
        cfg = load_monitor_config(args.config)
        parse_url(args.mavlink)
    except (MonitorConfigError, ValueError) as e:
        raise OptionError(str(e)) from None
    if not 0 < args.timeout <= 3600:
        raise OptionError(f"--timeout: must be in (0, 3600] s, got {args.timeout}")
    origin, fleet_key = origin_from_args(args), fleet_key_from_args(args)
    bus = None if args.no_zenoh else bus_from_args(args)
    try:
        link = GcsLink(args.mavlink, None, cfg.statustext_keep)
    except OSError as e:
        raise OptionError(str(e)) from None
    recording = None
    if args.record:  # only once the port is ours: a failed start must not leave empty files
        try:
            link.tlog, *recording = open_recording(Path(args.record))
        except OptionError:
            link.sock.close()
            raise
    return Monitor(cfg, origin, link, bus, fleet_key, recording)


def main(args) -> int:
    from ground.monitor.dashboard import operator_token

    http = None if args.once else parse_http(args.http)
    try:
        token = None if http is None else operator_token(http[0], args.token_file)
    except ValueError as e:
        raise OptionError(str(e)) from None
    monitor = build(args)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())  # before the links open: a signal meanwhile stops it too
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        monitor.open()
    except OSError as e:  # e.g. the Zenoh session cannot open
        monitor.close()
        print(f"cmpc monitor: {e}", file=sys.stderr)
        return 1
    try:
        if args.once:
            return _once(monitor, args.timeout, stop)
        from ground.monitor.dashboard import serve
        return serve(monitor, *http, stop, token)
    finally:
        monitor.close()


def _once(monitor: Monitor, timeout_s: float, stop: threading.Event) -> int:
    """Listen until a vehicle has sent its position (and a little longer for traffic), or time out."""
    deadline = time.monotonic() + timeout_s
    seen_at = None
    while not stop.is_set() and time.monotonic() < deadline:
        vehicles, _ = monitor.link.snapshot()
        if seen_at is None and any(v["pos_ned_m"] is not None for v in vehicles):
            seen_at = time.monotonic()
        if seen_at is not None and time.monotonic() - seen_at > min(1.0, timeout_s / 4):
            break
        time.sleep(0.05)
    print(status_table(monitor.snapshot()))
    return 0 if monitor.link.snapshot()[0] else 1


def status_table(snap: dict) -> str:
    def f(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)

    lines = [f"{'VEHICLE':<10} {'MODE':<9} {'ARMED':<5} {'BATT%':>5} {'AGE s':>6} {'N':>8} {'E':>8} {'D':>8} "
             f"{'SPEED':>6}"]
    for v in snap["vehicles"]:
        p = v["pos_ned_m"] or (None, None, None)
        lines.append(f"{v['system_id']:<10} {v['mode']:<9} {'yes' if v['armed'] else 'no':<5} "
                     f"{f(v['battery_pct'], '{:d}'):>5} {v['link_age_s']:>6.2f} {f(p[0]):>8} {f(p[1]):>8} "
                     f"{f(p[2]):>8} {f(v['speed_m_s']):>6}")
    if not snap["vehicles"]:
        lines.append("(no vehicle heard)")
    lines.append("")
    lines.append(f"{'TRAFFIC':<14} {'AGE s':>6} {'DIST m':>7} {'CLOSE m/s':>9} {'CPA s':>6} {'CPA m':>6} LEVEL")
    for t in snap["traffic"]:
        lines.append(f"{t['id'] + (' (own)' if t['own'] else ''):<14} {t['age_s']:>6.2f} {f(t['distance_m']):>7} "
                     f"{f(t['closing_m_s']):>9} {f(t['cpa_t_s'], '{:.1f}'):>6} {f(t['cpa_m']):>6} {t['level']}")
    if not snap["traffic"]:
        lines.append("(no traffic heard)")
    bad = snap["counters"]["mavlink"].get("bad_data", 0)
    rejected = sum(snap["counters"]["zenoh_rejected"].values())
    lines.append("")
    lines.append(f"alert: {snap['level']}; MAVLink bad data: {bad}; Zenoh payloads rejected: {rejected}")
    return "\n".join(lines)
