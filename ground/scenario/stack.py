"""`cmpc scenario run --mode sitl`: the real stack as processes, supervised.

    cmpc router  <-  cmpc sitl --airborne  <-MAVLink->  cmpc fc  <-Zenoh->  cmpc traffic
                                   | GCS link                      | traffic/*/state
                                   v                               v
                      this process: GCS link + .tlog      traffic recorder, goal sender

One `cmpc sitl` and one `cmpc fc` per ownship (a fleet: several, the same way).
Start-up: the vehicle spawns in Hold at the ownship's start; `cmpc fc` takes it over and holds
there; `cmpc traffic` starts, told to begin at a controller tick a few seconds ahead (t = 0 of the
encounter; it reports the intruders waiting at their start from LEAD_IN_S before), and the
goal is sent over Zenoh (as a ground station re-tasks a vehicle) just before that tick, so the
ownship and the intruders start together, and the first tick knows both, as in lockstep.
Shut-down: SIGTERM in reverse order, each process waited for (killed after a timeout and
reported); ports are released with them.
The trajectory comes from the controller's per-tick log and the recorded broadcasts.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from broadcast import wire
from broadcast.bus import ZenohBus
from fc.frames import Origin, geodetic_to_ned
from ground.launch import AdsbOut, Fc, ProcessError, Router, Sitl, Supervisor, Traffic
from ground.monitor.gcs_link import GcsLink
from ground.monitor.recording import TlogWriter
from ground.ports import free_tcp_port, free_udp_ports
from ground.scenario.metrics import Trajectory, all_goals_held, goal_held_since
from ground.scenario.spec import Scenario, Variant

log = logging.getLogger("cmpc.scenario")
START_TIMEOUT_S = 60.0
START_LEAD_S = 4.0        # the encounter starts this long after the controller flies (traffic start-up)
GOAL_LEAD_S = 0.05        # the goal is sent this long before the tick that starts the encounter
TICK_JITTER_US = 20_000   # that tick may come this much early
STARVED_GAP_S = 0.3       # ticks further apart than 3 control periods, or planned from telemetry older
STARVED_AGE_S = 0.1       # than 5 of its 50 Hz periods: the processes did not get the CPU in time (when
                          # they do: 0.10-0.20 s and 2-30 ms; stalls made up to 1.8 s and 0.3 s, and
                          # runs up to 2 s later to the goal)


class StackError(ProcessError):
    """A part of the stack failed; the message says which and where its log is."""


@dataclass
class SitlRun:
    trajectories: dict[str, Trajectory]  # per ownship, the others (ownships, then intruders) as its intruders
    tlog: Path
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    start_skew_s: float = 0.0  # how late the intruders' first broadcast was (a slow traffic start-up if large)
    max_tick_gap_s: float = 0.0  # the longest interval between two controller ticks in the run (0.1 s due)
    max_telemetry_age_s: float = 0.0  # the oldest telemetry a tick planned from (the vehicle sends at 50 Hz)
    overruns: int = 0  # ticks whose step missed the controller's deadline (flown: the last plan's next input)
    cpu_share: dict[str, float] = field(default_factory=dict)  # process -> CPU seconds per wall second

    @property
    def trajectory(self) -> Trajectory:
        """The first ownship's: the only one's in a scenario with one."""
        return next(iter(self.trajectories.values()))

    @property
    def starved(self) -> bool:
        """The machine could not keep the stack in real time: the run is not comparable with lockstep."""
        return self.max_tick_gap_s > STARVED_GAP_S or self.max_telemetry_age_s > STARVED_AGE_S


def _dashboard(link: GcsLink, bus: ZenohBus, origin: Origin, http: tuple[str, int]) -> threading.Thread:
    """`cmpc monitor`'s dashboard on this run's own GCS link and Zenoh session, in a thread."""
    from ground.monitor.airspace import load_monitor_config
    from ground.monitor.app import Monitor
    from ground.monitor.dashboard import serve

    monitor = Monitor(load_monitor_config(), origin, link, bus).open(start_links=False)
    stop = threading.Event()
    thread = threading.Thread(target=serve, args=(monitor, *http, stop), name="dashboard", daemon=True)
    thread.stop = stop
    thread.start()
    return thread


class _TrafficRecorder:
    """Every broadcast of ``ids`` (decoded, in local NED) and whether one of ``intruders`` was heard."""

    def __init__(self, bus: ZenohBus, origin: Origin, ids: set[str], intruders: set[str], path: Path):
        self.origin, self.ids, self.intruders = origin, ids, intruders
        self.rows: list[tuple[int, str, np.ndarray, np.ndarray]] = []
        self.rejected = 0
        self._lock = threading.Lock()
        self._file = open(path, "w", buffering=1)
        self.first = threading.Event()
        bus.subscribe(wire.traffic_selector(bus.ns), self._on)

    def _on(self, key: str, payload: bytes) -> None:
        state = wire.decode_traffic(payload, wire.id_from_key(key))
        if not state:
            self.rejected += 1
            return
        if state.id not in self.ids:
            return  # the ownship's own broadcast
        pos = geodetic_to_ned(state.lat_deg, state.lon_deg, state.alt_m, self.origin)
        vel = np.array(state.vel_ned_m_s, float)
        with self._lock:
            self.rows.append((state.t_us, state.id, pos, vel))
            self._file.write(json.dumps({"t_us": state.t_us, "id": state.id, "pos_ned_m": pos.tolist(),
                                         "vel_ned_m_s": vel.tolist(), "radius_m": state.radius_m}) + "\n")
        if state.id in self.intruders:
            self.first.set()

    def snapshot(self) -> list:
        with self._lock:
            return list(self.rows)

    def close(self) -> None:
        self._file.close()


def run_sitl(scn: Scenario, variant: Variant, out_dir: Path, *, origin: Origin | None = None,
             progress=None, monitor_http: tuple[str, int] | None = None, solver: str | None = None,
             config_file: Path | None = None, traffic_source: str = "zenoh") -> SitlRun:
    """Fly every ownship of ``scn`` over the real processes; raises :class:`ProcessError` (a
    :class:`StackError` when the stack does not come up or a process fails) if any part fails.
    One router; for each ownship `cmpc sitl` and `cmpc fc` (in a fleet with ``--instance i``: their
    own ports, system ids and aircraft ids); the traffic of the intruders if any. This process
    is the ground station of them all (one GCS port, as QGroundControl with several vehicles),
    records every broadcast and, with ``monitor_http``, serves the monitor's dashboard of them all.
    ``solver``: the controllers' (exact or fast; default: the configuration's). ``config_file``: the
    controllers' TOML (default: configs/cmpc.toml under the scenario's [controller], written to
    ``out_dir``). ``traffic_source``: the controller's (zenoh, mavlink: through the vehicle's
    simulated ADS-B receiver at 10 Hz, remote-id: its Remote ID relays, or several joined by commas);
    several ownships hear each other over Zenoh."""
    if scn.fleet and traffic_source != "zenoh":
        raise StackError(f"{scn.name}: several ownships hear each other over Zenoh (--traffic-source zenoh)")
    origin = origin or Origin.load()
    logs = out_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    if config_file is None and scn.controller:
        config_file = out_dir / "cmpc.toml"
        config_file.write_text(scn.controller_config().to_toml())
    tlog = out_dir / "flight.tlog"
    owns = scn.ownships
    # one ownship: fc.jsonl, logs/sitl.log, logs/fc.log; a fleet: a file and a name per vehicle
    fc_logs = {o.id: out_dir / (f"fc-{o.id}.jsonl" if scn.fleet else "fc.jsonl") for o in owns}
    names = [(f"sitl-{i}", f"fc-{i}") if scn.fleet else ("sitl", "fc") for i in range(len(owns))]
    for stale in (tlog, out_dir / "traffic.jsonl", *fc_logs.values()):  # a previous run's must not be read as ours
        stale.unlink(missing_ok=True)
    aircraft = scn.aircraft()
    own_ids = [o.id for o in owns]
    radius = float(_vehicle_radius())
    radii = {**{i: radius for i in own_ids}, **{a.intruder.id: a.intruder.radius_m for a in aircraft}}
    intruder_ids = {a.intruder.id for a in aircraft}
    ns = f"scn-{uuid.uuid4().hex[:10]}"
    zport = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    gcs_to, *ports = free_udp_ports(1 + 3 * len(owns))  # all at once: none handed out twice
    adsb = traffic_source != "zenoh"
    poll_s = 0.5 if scn.fleet else 0.2  # reading every controller's log costs CPU the processes need
    procs = Supervisor(logs)
    bus = gcs = recorder = dashboard = None
    cpu: dict[str, float] = {}
    t_start = time.monotonic()
    try:
        procs.start("router", Router(endpoint))
        _wait(lambda: _listening(zport), 15.0, "cmpc router to listen", procs)
        gcs = GcsLink(f"udpin:127.0.0.1:{gcs_to}", TlogWriter(tlog)).start()  # the monitor's link
        bus = ZenohBus(ns, "peer", [endpoint], ["tcp/127.0.0.1:0"])
        bus.open()
        recorder = _TrafficRecorder(bus, origin, set(radii) if scn.fleet else intruder_ids, intruder_ids,
                                    out_dir / "traffic.jsonl")
        if monitor_http is not None:
            dashboard = _dashboard(gcs, bus, origin, monitor_http)
        for i, own in enumerate(owns):
            off_to, off_bind, gcs_bind = ports[3 * i:3 * i + 3]
            instance = i if scn.fleet else None
            procs.start(names[i][0], Sitl(own.start_ned_m, off_to, off_bind, gcs_to, gcs_bind, origin=origin,
                                          instance=instance,
                                          adsb=AdsbOut(own.id, ns, endpoint) if adsb else None,
                                          extra=("--remote-id",) if "remote-id" in traffic_source else ()))
            procs.start(names[i][1], Fc(off_to, own.start_ned_m, variant.controller, variant.contingency, own.id, ns,
                                        endpoint, origin=origin, log=fc_logs[own.id], traffic_source=traffic_source,
                                        solver=solver, config=config_file, instance=instance))
        _wait(lambda: all(any(r["mode"] == "OFFBOARD" for r in _read_ticks(p)) for p in fc_logs.values()),
              START_TIMEOUT_S * max(1, len(owns) // 2), "every cmpc fc to fly its vehicle in OFFBOARD", procs)
        # t = 0: a tick of the first controller a few seconds ahead (its ticks are 0.1 s apart); the
        # traffic starts then, and the goals arrive just before, so that tick flies them.
        t0_us = _tick_ahead(_read_ticks(fc_logs[own_ids[0]]), time.time() + START_LEAD_S)
        _start_traffic_and_wait(procs, scn, ns, endpoint, origin, t0_us, with_traffic=bool(aircraft))
        for own in owns:
            goal = wire.GoalMessage(own.id, int(time.time() * 1e6), tuple(float(v) for v in own.goal_ned_m))
            bus.put(wire.goal_key(ns, own.id), goal.encode())
        if aircraft:
            _wait(recorder.first.is_set, START_TIMEOUT_S, "the first intruder broadcast", procs)
        t_end = time.monotonic() + scn.duration_s
        while time.monotonic() < t_end:
            procs.check_alive()
            time.sleep(poll_s)
            if progress is not None:
                progress(min(1.0 - (t_end - time.monotonic()) / scn.duration_s, 1.0))
            if scn.stop_when_goal_held_s is not None and all_goals_held(
                    _trajectories(scn, fc_logs, recorder.snapshot(), t0_us, radii).values(),
                    scn.stop_when_goal_held_s):
                break
        cpu = procs.cpu_share(time.monotonic() - t_start)
    finally:
        codes = _shut_down(procs, dashboard, gcs, bus, recorder)
    _check_exits(codes, logs)
    reports = recorder.snapshot()
    # the intruders' first report of the flight (t >= 0; the lead-in's come before), due at t = 0
    skew_s = (min((r[0] for r in reports if r[1] in intruder_ids and r[0] >= t0_us - 5_000), default=t0_us)
              - t0_us) * 1e-6
    if skew_s > 0.1:
        log.warning("the traffic began %.2f s after t = 0 (slow start-up): the encounter is out of phase", skew_s)
    trajs = _trajectories(scn, fc_logs, reports, t0_us, radii)
    ends = [goal_held_since(t) for t in trajs.values()]
    end = scn.duration_s + 1e-9
    if scn.stop_when_goal_held_s is not None and all(e is not None for e in ends):
        end = min(end, max(ends) + scn.stop_when_goal_held_s + 1e-9)
    gap_s = age_s = 0.0
    overruns = 0
    for path in fc_logs.values():
        flown = [r for r in _read_ticks(path) if t0_us - TICK_JITTER_US <= r["t_us"] <= t0_us + end * 1e6]
        gap_s = max(gap_s, max(((b["t_us"] - a["t_us"]) * 1e-6 for a, b in zip(flown, flown[1:], strict=False)),
                               default=0.0))
        age_s = max(age_s, max((r["telemetry_age_ms"] * 1e-3 for r in flown), default=0.0))
        overruns += sum(bool(r["overrun"]) for r in flown)
    run = SitlRun({i: _cut(t, end) for i, t in trajs.items()}, tlog, codes, skew_s, gap_s, age_s, overruns, cpu)
    if run.starved:
        log.warning("the processes did not get the CPU in time (ticks up to %.2f s apart, telemetry up to %.2f s "
                    "old): a loaded machine; this run is not comparable with lockstep", gap_s, age_s)
    return run


def _start_traffic_and_wait(procs: Supervisor, scn: Scenario, ns: str, endpoint: str, origin: Origin, t0_us: int,
                            with_traffic: bool = True) -> None:
    """Start the scenario's intruders at ``t0_us`` (reported waiting from LEAD_IN_S before), then
    return just before it, when the goals are to be sent."""
    if with_traffic:
        procs.start("traffic", Traffic(ns, endpoint, scenario=scn.path, origin=origin,
                                       duration_s=scn.duration_s + 5.0, start_at_s=t0_us * 1e-6))
    while (left := t0_us * 1e-6 - GOAL_LEAD_S - time.time()) > 0:
        procs.check_alive()
        time.sleep(min(left, 0.05))


def _shut_down(procs: Supervisor, dashboard, gcs: GcsLink | None, bus: ZenohBus | None,
               recorder: _TrafficRecorder | None) -> dict[str, int | None]:
    """Stop what a run started, however it ended: the dashboard, the processes (their exit codes),
    then this process's links."""
    if dashboard is not None:
        dashboard.stop.set()
        dashboard.join(timeout=5.0)
    codes = procs.stop_all()
    if gcs is not None:
        gcs.stop()
        gcs.tlog.close()
    if bus is not None:
        bus.close()
    if recorder is not None:
        recorder.close()
    return codes


def _check_exits(codes: dict[str, int | None], logs: Path) -> None:
    failed = {n: c for n, c in codes.items() if c != 0}
    if failed:
        raise StackError("processes failed: " + ", ".join(f"cmpc {n} exit {c}" for n, c in failed.items())
                         + f"; logs in {logs}")


def _tick_ahead(ticks: list[dict], not_before_s: float) -> int:
    """The controller's first tick time (UNIX us) at or after ``not_before_s``, from its log."""
    last = ticks[-1]["t_us"]
    period = round(np.median(np.diff([r["t_us"] for r in ticks[-11:]]))) if len(ticks) > 2 else 100_000
    n = max(0, math.ceil((not_before_s * 1e6 - last) / period))
    return int(last + n * period)


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _wait(predicate, timeout_s: float, what: str, procs: Supervisor) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        procs.check_alive()
        if time.monotonic() > deadline:
            raise StackError(f"timed out after {timeout_s:.0f} s waiting for {what}; logs in {procs.log_dir}")
        time.sleep(0.05)


def _read_ticks(path: Path) -> list[dict]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            break  # a line being written
    return rows


def _trajectory(ticks: list[dict], reports: list, t0_us: int, radii: dict[str, float], ids: list[str],
                goal_ned_m: np.ndarray) -> Trajectory:
    """One sample per controller tick from t0 on; intruders interpolated from their broadcasts. The
    goal is the scenario's from t0 on (the controller's log shows it a tick later)."""
    ticks = [r for r in ticks if r["t_us"] >= t0_us - TICK_JITTER_US]
    # each row at the time of its position sample: the tick's time less the telemetry's age
    t_us = np.array([r["t_us"] - r["telemetry_age_ms"] * 1e3 for r in ticks], float)
    n, m = len(ticks), len(ids)
    ipos, ivel = np.full((n, m, 3), math.nan), np.full((n, m, 3), math.nan)
    for j, i in enumerate(ids):
        rep = sorted((r for r in reports if r[1] == i), key=lambda r: r[0])
        if not rep:
            continue
        rt = np.array([r[0] for r in rep], float)
        for d in range(3):
            ipos[:, j, d] = np.interp(t_us, rt, [r[2][d] for r in rep], left=math.nan)
            ivel[:, j, d] = np.interp(t_us, rt, [r[3][d] for r in rep], left=math.nan)

    def arr(key):
        return np.array([r[key] for r in ticks], float).reshape(n, 3)

    return Trajectory(t_s=(t_us - t0_us) * 1e-6, own_pos=arr("pos_ned_m"), own_vel=arr("vel_ned_m_s"),
                      goal=np.tile(goal_ned_m, (n, 1)), intruder_ids=list(ids),
                      intruder_radius_m=np.array([radii[i] for i in ids]), intruder_pos=ipos, intruder_vel=ivel,
                      tick=np.ones(n, bool), u=arr("u0"), solve_ms=np.array([r["solve_ms"] for r in ticks], float),
                      status=[r["status"] for r in ticks], fallback=[r["fallback"] or "" for r in ticks],
                      mode=[r["mode"] for r in ticks],
                      gap=np.array([math.nan if r["fallback"] or r["gap"] is None else r["gap"] for r in ticks], float),
                      nodes=np.array([r["nodes"] for r in ticks], float))


def _cut(traj: Trajectory, end_s: float) -> Trajectory:
    return traj.rows(traj.t_s <= end_s)


def _trajectories(scn: Scenario, fc_logs: dict[str, Path], reports: list, t0_us: int,
                        radii: dict[str, float]) -> dict[str, Trajectory]:
    """Each ownship's own path from its controller's log; the others' from their broadcasts."""
    out = {}
    for own in scn.ownships:
        others = [i for i in radii if i != own.id]
        out[own.id] = _trajectory(_read_ticks(fc_logs[own.id]), reports, t0_us, radii, others, own.goal_ned_m)
    return out


def _vehicle_radius() -> float:
    from sitl.config import load_vehicle_config

    return load_vehicle_config().airframe.collision_radius_m
