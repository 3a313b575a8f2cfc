"""`cmpc soak`: the whole stack flying random encounters while a seeded schedule injects faults.

The stack: a router, `cmpc sitl` (airborne at the hold point), `cmpc fc` holding that point,
`cmpc traffic` holding an aircraft 70 m away (a beacon, always heard) and, every 20 s, another
`cmpc traffic` flying an intruder across the hold point (a process a pass, so an intruder is heard
only while it crosses), `cmpc monitor` recording. The fc's MAVLink link passes a UDP fault relay;
the fc and the traffic reach the router through TCP fault relays, as Zenoh clients (a peer would
meet the others directly, around its relay). The vehicle's GCS link passes a tap on its way to
the monitor: what the vehicle said, when, is the soak's evidence.

After a warm-up, one fault every ``SLOT_S`` (every class once in a shuffled order, then drawn at
random), each held for its class's duration; all from ``--seed``. Written into ``--out``:
``soak.json`` (the contract in docs/soak.md: faults with outcome and recovery, crashes, collisions,
memory and descriptor growth, records lost, unresponsive processes) and ``soak.md``; the processes'
memory samples (``samples.csv``), logs, the fc's tick logs and the monitor's recording beside them.

Definitions:
* a failsafe: the vehicle leaves OFFBOARD during a fault or within 3 s of its end; ``recovered_s``:
  from the fault's end to the vehicle's first OFFBOARD heartbeat after it (0 without a failsafe);
* a collision: the vehicle's centre within its radius plus an intruder's of the intruder's last
  report (at most 0.5 s old); "controllable" when the CMPC had flown the vehicle (OFFBOARD, no fault
  active) for the 2 s before it -- not when a fault had just handed it an intruder at close range;
* a crash: a process that exits without being told to (it is restarted);
* unresponsive: a process not heard (sitl: heartbeat; fc: plan; traffic: report; router: TCP
  connect; monitor: HTTP) for 10 s outside a fault window (its start to 10 s after its end);
* memory and descriptors: each process's longest-lived run, from 60 s after its start to the end,
  sampled every 5 s (``samples.csv``); growth is the least of its last minute against the least of
  its first (a connection open at one sample, a flood's burst being read, is not growth; a run
  shorter than 4 minutes: its last quarter against its first);
* records lost: LOCAL_POSITION_NED the vehicle sent that the monitor's tlog lacks, in seconds.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import random
import signal
import socket
import subprocess
import threading
import time
import urllib.request
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from broadcast import wire
from broadcast.options import OptionError
from fc.frames import Origin, geodetic_to_ned, ned_to_geodetic
from ground.launch import CMPC, Aircraft, Fc, Monitor, Router, Sitl, Supervisor, Traffic
from ground.ports import free_tcp_port, free_udp_ports
from ground.progress import Progress
from ground.soak.faults import LinkFaults, TcpRelay, UdpRelay, cpu_load, mavlink_flood

log = logging.getLogger("cmpc.soak")
M = mavlink

HOLD_NED = (0.0, 0.0, -10.0)
SLOT_S = 25.0             # one fault per slot
WARM_UP_S = 60.0          # before the first fault (and the baseline of memory and descriptors)
FAILSAFE_WINDOW_S = 3.0   # a mode change this long after a fault's end still counts as its failsafe
START_TIMEOUT_S = 180.0   # for the stack to fly before the soak proper begins
QUIET_S = 10.0            # unheard this long outside a fault window: unresponsive
RESTART_WINDOW_S = 20.0   # a restarted vehicle is heard (in Hold) within this of its restart
RESTART_AFTER_S = 2.0     # a process that crashed is started again this much later (no restart storm)
SAMPLE_EVERY_S = 5.0      # memory and descriptors of every process...
MAX_SAMPLES = 2000        # ...or less often, so that a soak takes at most this many
GROWTH_WINDOW_S = 60.0    # growth: the least of the last this long against the least of the first
SETTLED_S = 2.0           # a collision counts as controllable after the CMPC flew this long undisturbed
OWN_RADIUS_M = 0.3
ENCOUNTER_EVERY_S = 20.0  # an intruder starts across the hold point this often
ENCOUNTER_M = 8.0         # ...from this far out, to as far beyond
DURATIONS_S = {"link-loss": 2.0, "link-delay": 5.0, "link-reorder": 5.0, "zenoh-stall": 3.0, "router-kill": 2.0,
               "fc-kill": 1.0, "fc-freeze": 2.0, "traffic-kill": 2.0, "vehicle-restart": 0.0, "traffic-flood": 3.0,
               "mavlink-flood": 3.0, "clock-skew": 5.0, "cpu-load": 8.0, "inject-failure": 4.0}
TARGETS = {"link-loss": "offboard link", "link-delay": "offboard link", "link-reorder": "offboard link",
           "zenoh-stall": "fc's Zenoh link", "router-kill": "router", "fc-kill": "fc", "fc-freeze": "fc",
           "traffic-kill": "traffic", "vehicle-restart": "sitl", "traffic-flood": "Zenoh traffic",
           "mavlink-flood": "sitl's links", "clock-skew": "Zenoh traffic", "cpu-load": "machine",
           "inject-failure": "sitl GPS"}
KINDS = tuple(DURATIONS_S)
CUTS_SETPOINTS = {"link-loss", "fc-kill", "fc-freeze"}  # the vehicle's offboard-loss failsafe must act
COM_OF_LOSS_T_S = 1.0     # configs/vehicle.toml
FAILSAFE_SLACK_S = 0.5    # the target: a failsafe within COM_OF_LOSS_T + this


class SoakError(OptionError):
    """A bad option of `cmpc soak`."""


class StartError(RuntimeError):
    """The stack did not come up: nothing to soak."""


@dataclass(frozen=True)
class Fault:
    t_s: float
    kind: str
    target: str
    duration_s: float


def schedule(duration_s: float, seed: int, classes: tuple[str, ...] = KINDS) -> list[Fault]:
    """The faults of a soak: every class once (shuffled), then random ones, one per slot."""
    rng = random.Random(seed)
    slots = int((duration_s - WARM_UP_S - SLOT_S / 2) // SLOT_S)
    kinds = list(classes)
    rng.shuffle(kinds)
    kinds += [rng.choice(classes) for _ in range(max(0, slots - len(kinds)))]
    return [Fault(round(WARM_UP_S + i * SLOT_S + rng.uniform(0.0, 0.2 * SLOT_S), 2), kind, TARGETS[kind],
                  DURATIONS_S[kind]) for i, kind in enumerate(kinds[:max(slots, 0)])]


def encounter(k: int, seed: int) -> tuple[str, list[float], list[float], float]:
    """The ``k``-th intruder: (id, from, to, speed m/s), a straight pass over the hold point from a
    seeded bearing, 8 m out to 8 m beyond."""
    rng = random.Random(seed * 1_000_003 + k)
    bearing, speed = rng.uniform(0, 2 * math.pi), rng.uniform(0.8, 1.5)
    a = [round(HOLD_NED[0] + ENCOUNTER_M * math.cos(bearing), 3),
         round(HOLD_NED[1] + ENCOUNTER_M * math.sin(bearing), 3), HOLD_NED[2]]
    b = [round(2 * HOLD_NED[0] - a[0], 3), round(2 * HOLD_NED[1] - a[1], 3), HOLD_NED[2]]
    return f"intruder-{k}", a, b, round(speed, 2)


def _parser() -> M.MAVLink:
    mav = M.MAVLink(None, 255, 190)
    mav.robust_parsing = True
    return mav


class Observer:
    """What the vehicle said (through the GCS tap) and what was heard on Zenoh, time-stamped."""

    def __init__(self, origin: Origin):
        self.origin = origin
        self._mav = _parser()
        self.lock = threading.Lock()
        self.modes: list[tuple[float, int]] = []              # (t, custom_mode) at each change
        self.mode = None
        self.positions = 0                                    # LOCAL_POSITION_NED seen while counting
        self.counting: tuple[float, float] | None = None      # (from, to) UNIX time: the soak proper
        self.pos: np.ndarray | None = None
        self.intruders: dict[str, tuple[float, np.ndarray, float]] = {}  # id -> (t, NED, radius)
        self.heard: dict[str, float] = defaultdict(float)     # what was last heard when
        self.in_collision: set[str] = set()
        self.collisions: list[dict] = []
        self.offboard_since = math.inf  # monotonic: since when the vehicle flies OFFBOARD
        self.acks: list[tuple[float, int, int]] = []  # (t, command, result) of the vehicle's COMMAND_ACKs
        self.calm_since: float | None = 0.0  # since when no fault is active (None: one is)

    def on_vehicle(self, data: bytes) -> None:
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a flood's garbage reaches the tap too
            self._mav = _parser()
            return
        now = time.monotonic()
        for m in msgs:
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.get_srcComponent() == 1:
                with self.lock:
                    self.heard["sitl"] = now
                    if m.custom_mode != self.mode:
                        self.mode = m.custom_mode
                        self.modes.append((now, m.custom_mode))
                        self.offboard_since = now if m.custom_mode == OFFBOARD else math.inf
            elif kind == "COMMAND_ACK" and m.get_srcComponent() == 1:
                with self.lock:
                    self.acks.append((now, m.command, m.result))
                    del self.acks[:-64]
            elif kind == "LOCAL_POSITION_NED":
                with self.lock:
                    if self.counting is not None and self.counting[0] <= time.time() <= self.counting[1]:
                        self.positions += 1
                    self.pos = np.array([m.x, m.y, m.z])
                self._check_collisions(now)

    def on_traffic(self, key: str, payload: bytes) -> None:
        s = wire.decode_traffic(payload, key.rsplit("/", 2)[-2])
        if not s or not s.id.startswith(SCENARIO_IDS):  # a rejection, or another sender (fc, floods)
            return
        now = time.monotonic()
        with self.lock:
            self.heard["traffic"] = now
            self.intruders[s.id] = (now, geodetic_to_ned(s.lat_deg, s.lon_deg, s.alt_m, self.origin), s.radius_m)

    def on_plan(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.heard["fc"] = time.monotonic()

    def _controllable(self, now: float) -> bool:
        """The CMPC has flown the vehicle, with no fault active, for the last ``SETTLED_S``."""
        return self.calm_since is not None and now - max(self.offboard_since, self.calm_since) >= SETTLED_S

    def _check_collisions(self, now: float) -> None:
        with self.lock:
            if self.pos is None:
                return
            for iid, (t, ned, radius) in self.intruders.items():
                close = now - t <= 0.5 and float(np.linalg.norm(ned - self.pos)) < OWN_RADIUS_M + radius
                if close and iid not in self.in_collision:
                    self.in_collision.add(iid)
                    self.collisions.append({"t": now, "intruder": iid, "controllable": self._controllable(now)})
                elif not close:
                    self.in_collision.discard(iid)


OFFBOARD = 6 << 16
SCENARIO_IDS = ("intruder-", "watch-")  # the aircraft `cmpc traffic` flies in a soak


class Stack:
    """The processes, relays and ports of one soak; every process can be killed and restarted."""

    def __init__(self, out: Path, seed: int, duration_s: float):
        self.out, self.seed, self.duration_s = out, seed, duration_s
        self.ns = f"soak-{os.getpid()}-{seed}"
        self.router_port = free_tcp_port()
        self.mavsdk_port, self.offboard_bind, self.gcs_bind, self.monitor_port = free_udp_ports(4)
        self.http_port = free_tcp_port()
        router = ("127.0.0.1", self.router_port)
        self.offboard_relay = UdpRelay(("127.0.0.1", 0), ("127.0.0.1", self.mavsdk_port), seed=seed)
        self.fc_relay = TcpRelay(("127.0.0.1", 0), router, seed=seed + 1)
        self.traffic_relay = TcpRelay(("127.0.0.1", 0), router, seed=seed + 2)
        self.origin = Origin.load()
        self.observer = Observer(self.origin)
        self.gcs_tap = UdpRelay(("127.0.0.1", 0), ("127.0.0.1", self.monitor_port), seed=seed + 3,
                                tap=self.observer.on_vehicle)
        self.sup = Supervisor(out, append=True)
        self.runs: dict[str, list[dict]] = defaultdict(list)  # per process: each run's pid, start, samples
        self.crashes: list[dict] = []
        self.t0 = time.monotonic()
        self._fc_runs = 0
        self._monitor_runs = 0
        self._restart_at: dict[str, float] = {}  # a crashed process is started again at this time
        self.encounters: list[subprocess.Popen] = []  # the intruders crossing now, a process each

    # --- processes --------------------------------------------------------------------------

    def _what(self, name: str):
        """The description of process ``name`` (a restarted vehicle respawns where it was last heard)."""
        fc_link, traffic_link = (f"tcp/127.0.0.1:{r.listen[1]}" for r in (self.fc_relay, self.traffic_relay))
        if name == "router":
            return Router(f"tcp/127.0.0.1:{self.router_port}")
        if name == "sitl":
            pos = self.observer.pos if self.observer.pos is not None and self.observer.pos[2] < -1.0 else HOLD_NED
            return Sitl([round(float(v), 2) for v in pos], self.offboard_relay.listen[1], self.offboard_bind,
                        self.gcs_tap.listen[1], self.gcs_bind)
        if name == "fc":
            self._fc_runs += 1
            return Fc(self.mavsdk_port, HOLD_NED, ns=self.ns, zenoh_connect=fc_link, zenoh_mode="client",
                      log=self.out / f"fc-{self._fc_runs}.jsonl", connect_timeout_s=30.0)
        if name == "traffic":  # the beacon: always heard, far away
            return Traffic(self.ns, traffic_link, aircraft=Aircraft("watch-0", "hold", at=(50, 50, -10), rate_hz=10.0),
                           zenoh_mode="client")
        self._monitor_runs += 1  # a fresh directory a run: a recording is never overwritten
        return Monitor(self.monitor_port, ("127.0.0.1", self.http_port), self.ns, f"tcp/127.0.0.1:{self.router_port}",
                       record=self.out / f"recording-{self._monitor_runs}")

    def start(self, name: str) -> None:
        """Start ``name`` (stopping a copy that still runs: never two of one process)."""
        proc = self.sup.start(name, self._what(name))
        self.runs[name].append({"pid": proc.pid, "start": time.monotonic(), "samples": []})

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Stop ``name`` with ``sig`` (SIGKILL if it has not stopped within 10 s); an expected exit."""
        self.sup.kill(name, sig)

    def signal(self, name: str, sig: int) -> None:
        self.sup.signal(name, sig)

    def check(self) -> None:
        """A process that exited by itself is a crash: counted, and started again."""
        for name, code in self.sup.exited():
            self.crashes.append({"t_s": round(time.monotonic() - self.t0, 2), "process": name, "exit_code": code})
            log.error("cmpc %s exited by itself (code %s): restarting it in %.0f s", name, code, RESTART_AFTER_S)
            self._restart_at[name] = time.monotonic() + RESTART_AFTER_S
        for name, at in list(self._restart_at.items()):
            if time.monotonic() >= at:
                del self._restart_at[name]
                self.start(name)

    def sample(self) -> None:
        for name, proc in self.sup.procs.items():
            if proc.poll() is None:
                rss, fds = _rss_kib(proc.pid), _fds(proc.pid)
                if rss is not None:
                    self.runs[name][-1]["samples"].append((time.monotonic(), rss, fds))

    def fly_encounter(self, k: int) -> None:
        """The ``k``-th intruder as a process of its own that ends with its pass: an aircraft is heard
        only while it crosses, never parked at either end."""
        iid, a, b, speed = encounter(k, self.seed)
        what = Traffic(self.ns, f"tcp/127.0.0.1:{self.traffic_relay.listen[1]}",
                       aircraft=Aircraft(iid, "line", start=a, end=b, speed_m_s=speed, rate_hz=20.0),
                       duration_s=round(2 * ENCOUNTER_M / speed, 1), zenoh_mode="client")
        self.encounters = [p for p in self.encounters if p.poll() is None]
        with open(self.out / "traffic.log", "a") as log_file:  # the child holds its own copy
            self.encounters.append(subprocess.Popen([*CMPC, *what.argv()], stdout=log_file, stderr=subprocess.STDOUT,
                                                    stdin=subprocess.DEVNULL))

    def kill_encounters(self) -> None:
        for p in self.encounters:
            if p.poll() is None:
                p.kill()
            p.wait()
        self.encounters.clear()

    def stop_all(self) -> dict[str, int | None]:
        self.kill_encounters()
        return self.sup.stop_all(("traffic", "fc", "monitor", "sitl", "router"), timeout_s=15.0)


class FaultRunner:
    """Starts and ends each fault on the stack; the input faults run in threads or processes."""

    def __init__(self, stack: Stack, seed: int):
        self.stack, self.rng = stack, random.Random(seed + 100)
        self._busy: list[subprocess.Popen] = []
        self._stop_input = threading.Event()
        self._threads: list[threading.Thread] = []
        self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._cmd_mav = M.MAVLink(_Out(self._cmd, stack.gcs_bind), 255, 190)
        self.bus = None
        self.unacked: list[dict] = []  # failure injections the vehicle did not accept (refused or unanswered)

    def enable_failure_injection(self) -> None:
        from sitl.mavlink_endpoint import encode_param_int  # integer parameters travel bytewise, as PX4's

        self._cmd_mav.param_set_send(1, 1, b"SYS_FAILURE_EN", encode_param_int(1), M.MAV_PARAM_TYPE_INT32)

    def begin(self, f: Fault) -> None:
        s = self.stack
        if f.kind == "link-loss":
            s.offboard_relay.set_faults(LinkFaults(loss=1.0))
        elif f.kind == "link-delay":
            s.offboard_relay.set_faults(LinkFaults(delay_s=0.15, jitter_s=0.05))
        elif f.kind == "link-reorder":
            s.offboard_relay.set_faults(LinkFaults(reorder=0.3, duplicate=0.2, loss=0.1))
        elif f.kind == "zenoh-stall":
            s.fc_relay.set_faults(LinkFaults(stalled=True))
        elif f.kind in ("router-kill", "fc-kill", "traffic-kill"):
            s.kill(f.kind.removesuffix("-kill"))
            if f.kind == "traffic-kill":
                s.kill_encounters()
        elif f.kind == "fc-freeze":
            s.signal("fc", signal.SIGSTOP)
        elif f.kind == "vehicle-restart":
            s.kill("sitl", signal.SIGTERM)
            s.start("sitl")
        elif f.kind == "traffic-flood":
            self._input(self._traffic_flood, f.duration_s)
        elif f.kind == "clock-skew":
            self._input(self._skewed_reports, f.duration_s)
        elif f.kind == "mavlink-flood":
            self._busy.append(mavlink_flood([s.offboard_bind, s.gcs_bind], f.duration_s, self.rng.randrange(1 << 30)))
        elif f.kind == "cpu-load":
            self._busy += cpu_load(os.cpu_count() or 1)
        elif f.kind == "inject-failure":
            self._inject(M.FAILURE_TYPE_OFF)

    def end(self, f: Fault) -> None:
        s = self.stack
        if f.kind.startswith("link-"):
            s.offboard_relay.set_faults(LinkFaults())
        elif f.kind == "zenoh-stall":
            s.fc_relay.set_faults(LinkFaults())
        elif f.kind in ("router-kill", "fc-kill", "traffic-kill"):
            s.start(f.kind.removesuffix("-kill"))
        elif f.kind == "fc-freeze":
            s.signal("fc", signal.SIGCONT)
        elif f.kind in ("traffic-flood", "clock-skew"):
            self._stop_input.set()
            for t in self._threads:
                t.join(timeout=5)
            self._threads.clear()
            self._stop_input.clear()
        elif f.kind in ("mavlink-flood", "cpu-load"):
            for p in self._busy:
                p.kill()
                p.wait()
            self._busy.clear()
        elif f.kind == "inject-failure":
            self._inject(M.FAILURE_TYPE_OK)

    def _inject(self, ftype: int) -> None:
        """MAV_CMD_INJECT_FAILURE for the GPS, sent again while unanswered (3 tries, 0.5 s each); one
        the vehicle does not accept is kept in :attr:`unacked`."""
        self.enable_failure_injection()  # again: a restarted vehicle has its defaults
        time.sleep(0.1)
        obs, result = self.stack.observer, None
        for _ in range(3):
            sent = time.monotonic()
            self._cmd_mav.command_long_send(1, 1, M.MAV_CMD_INJECT_FAILURE, 0, M.FAILURE_UNIT_SENSOR_GPS, ftype, 0,
                                            0, 0, 0, 0)
            while result is None and time.monotonic() < sent + 0.5:
                time.sleep(0.02)
                with obs.lock:
                    result = next((r for t, c, r in obs.acks if t >= sent and c == M.MAV_CMD_INJECT_FAILURE), None)
            if result is not None:
                break
        if result != M.MAV_RESULT_ACCEPTED:
            self.unacked.append({"t_s": round(time.monotonic() - self.stack.t0, 2), "failure_type": ftype,
                                 "result": result})
            log.warning("soak: GPS failure %d not accepted by the vehicle (%s)", ftype,
                        "no answer" if result is None else f"result {result}")

    def _input(self, fn, seconds: float) -> None:
        t = threading.Thread(target=fn, args=(time.monotonic() + seconds,), daemon=True)
        self._threads.append(t)
        t.start()

    def _traffic_flood(self, until: float) -> None:
        """10k reports a second, half garbage, half valid ones of far-away aircraft."""
        rng, bus, ns = random.Random(self.rng.random()), self.bus, self.stack.ns
        lat, lon, alt = ned_to_geodetic((300.0, 300.0, -10.0), self.stack.origin)
        k = 0
        while time.monotonic() < until and not self._stop_input.is_set():
            t_batch = time.monotonic()
            for _ in range(100):
                k += 1
                aid = f"flood-{k % 500}"
                if k % 2:
                    bus.put(wire.traffic_key(ns, aid), rng.randbytes(rng.randint(1, 200)))
                else:
                    state = wire.TrafficState(aid, int(time.time() * 1e6), lat, lon, alt, (0.0, 0.0, 0.0), 0.3)
                    bus.put(wire.traffic_key(ns, aid), state.encode())
            time.sleep(max(0.0, 0.01 - (time.monotonic() - t_batch)))

    def _skewed_reports(self, until: float) -> None:
        """An aircraft 12 m away whose clock is 2 s ahead, then 2 s behind."""
        lat, lon, alt = ned_to_geodetic((12.0, 0.0, -10.0), self.stack.origin)
        start = time.monotonic()
        while time.monotonic() < until and not self._stop_input.is_set():
            skew = 2.0 if time.monotonic() - start < (until - start) / 2 else -2.0
            state = wire.TrafficState("skewed-1", int((time.time() + skew) * 1e6), lat, lon, alt, (0.0, 0.0, 0.0), 0.3)
            self.bus.put(wire.traffic_key(self.stack.ns, "skewed-1"), state.encode())
            time.sleep(0.05)

    def close(self) -> None:
        for p in self._busy:
            p.kill()
            p.wait()
        self._stop_input.set()
        for t in self._threads:
            t.join(timeout=5)
        self._cmd.close()


class _Out:
    def __init__(self, sock: socket.socket, port: int):
        self.sock, self.port = sock, port

    def write(self, buf: bytes) -> None:
        self.sock.sendto(buf, ("127.0.0.1", self.port))


def _rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _fds(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return -1


def _heard_ok(name: str, stack: Stack) -> bool:
    if name == "router":
        with socket.socket() as s:
            s.settimeout(1.0)
            return s.connect_ex(("127.0.0.1", stack.router_port)) == 0
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{stack.http_port}/", timeout=2.0) as r:
            return r.status == 200
    except OSError:
        return False


def run(duration_s: float, seed: int, out: Path, classes: tuple[str, ...] = KINDS,
        progress: Progress | None = None) -> dict:
    from broadcast.bus import ZenohBus

    out.mkdir(parents=True, exist_ok=True)
    faults = schedule(duration_s, seed, classes)
    stack = Stack(out, seed, duration_s)
    runner = FaultRunner(stack, seed)
    obs = stack.observer
    for relay in (stack.offboard_relay, stack.fc_relay, stack.traffic_relay, stack.gcs_tap):
        relay.start()
    bus = None
    done: list[dict] = []
    unresponsive: set[str] = set()
    try:
        stack.start("router")
        time.sleep(1.5)
        for name in ("sitl", "monitor", "traffic", "fc"):
            stack.start(name)
        bus = ZenohBus(stack.ns, "peer", [f"tcp/127.0.0.1:{stack.router_port}"], ["tcp/127.0.0.1:0"]).open()
        bus.subscribe(wire.traffic_selector(stack.ns), obs.on_traffic)
        bus.subscribe(wire.plan_selector(stack.ns), obs.on_plan)
        runner.bus = bus
        _wait_until_flying(stack)
        log.info("the stack flies: %.0f s of faults begin", duration_s)
        runner.enable_failure_injection()
        stack.t0 = t0 = time.monotonic()
        if progress is not None:
            progress.started = t0  # the time left is the soak's, not the start-up's
        obs.counting = (time.time(), math.inf)
        pending, active = list(faults), []
        last_sample = last_probe = 0.0
        next_encounter = 1
        while (now := time.monotonic()) - t0 < duration_s:
            t = now - t0
            while pending and pending[0].t_s <= t:
                f = pending.pop(0)
                log.info("t=%.1f s: %s (%s) for %.1f s", t, f.kind, f.target, f.duration_s)
                obs.calm_since = None
                began = time.monotonic()
                runner.begin(f)
                active.append((f, began))
            for f, began in list(active):
                if time.monotonic() - began >= f.duration_s:
                    runner.end(f)
                    active.remove((f, began))
                    done.append({"fault": f, "began": began, "ended": time.monotonic()})
                    if not active:
                        obs.calm_since = time.monotonic()
            if t >= next_encounter * ENCOUNTER_EVERY_S:
                stack.fly_encounter(next_encounter)
                next_encounter += 1
            stack.check()
            if now - last_sample >= max(SAMPLE_EVERY_S, duration_s / MAX_SAMPLES):
                stack.sample()
                last_sample = now
            if now - last_probe >= 5.0:
                last_probe = now
                for name in ("router", "monitor"):
                    if _heard_ok(name, stack):
                        obs.heard[name] = now
                for name in ("sitl", "fc", "traffic", "router", "monitor"):
                    if now - max(obs.heard[name], t0) > QUIET_S and not _in_fault_window(now, done, active):
                        unresponsive.add(name)
            if progress is not None:
                progress(t / duration_s, f"{len(done)}/{len(faults)} faults")
            time.sleep(0.1)
        for f, began in active:  # the last one, cut short by the end
            runner.end(f)
            done.append({"fault": f, "began": began, "ended": time.monotonic()})
        time.sleep(FAILSAFE_WINDOW_S)
        obs.counting = (obs.counting[0], time.time())
    finally:  # every step, whatever the one before it did: no process outlives the soak
        codes = {}
        for step in (runner.close, lambda: bus is not None and bus.close(), lambda: codes.update(stack.stop_all()),
                     *(relay.close for relay in (stack.offboard_relay, stack.fc_relay, stack.traffic_relay,
                                                 stack.gcs_tap))):
            try:
                step()
            except Exception:  # noqa: BLE001 - logged; the next step still runs
                log.exception("soak: while stopping")
    write_samples(stack, out / "samples.csv")
    return report(stack, done, codes, sorted(unresponsive), duration_s, seed, runner.unacked)


def write_samples(stack: Stack, path: Path) -> None:
    """Every process's memory and descriptors, each run apart: what the growth is read from."""
    with open(path, "w") as f:
        f.write("t_s,process,run,pid,rss_kib,fds\n")
        for name, runs in stack.runs.items():
            for k, r in enumerate(runs, 1):
                for t, rss, fds in r["samples"]:
                    f.write(f"{t - stack.t0:.1f},{name},{k},{r['pid']},{rss},{fds}\n")


def _wait_until_flying(stack: Stack) -> None:
    """Until the vehicle flies Offboard, the fc's plans and the beacon are heard and the monitor
    answers (a first start compiles what a later one loads: up to a minute); StartError after
    START_TIMEOUT_S, naming what was missing."""
    obs, deadline = stack.observer, time.monotonic() + START_TIMEOUT_S
    while True:
        with obs.lock:
            missing = [what for what, ok in (("the vehicle in Offboard", obs.mode == OFFBOARD),
                                             ("the fc's plans", obs.heard["fc"] > 0),
                                             ("the beacon's reports", obs.heard["traffic"] > 0)) if not ok]
        if not missing and _heard_ok("monitor", stack):
            return
        stack.check()
        if time.monotonic() > deadline:
            raise StartError(f"the stack did not start within {START_TIMEOUT_S:.0f} s: no "
                            + ", ".join(missing or ["answer from the monitor"]) + f" (logs in {stack.out})")
        time.sleep(0.2)


def _in_fault_window(now: float, done: list[dict], active: list) -> bool:
    return bool(active) or any(d["began"] <= now <= d["ended"] + QUIET_S for d in done)


def report(stack: Stack, done: list[dict], codes: dict, unresponsive: list[str], duration_s: float, seed: int,
           unacked: list[dict] = ()) -> dict:
    obs, t0 = stack.observer, stack.t0
    modes = list(obs.modes)
    faults, late = [], []
    for d in done:
        f, began, ended = d["fault"], d["began"], d["ended"]
        window = ended + FAILSAFE_WINDOW_S + (RESTART_WINDOW_S if f.kind == "vehicle-restart" else 0.0)
        left = next(((t, m) for t, m in modes if began <= t <= window and m != OFFBOARD), None)
        mode_at_start = next((m for t, m in reversed(modes) if t <= began), None)
        if left is None or mode_at_start != OFFBOARD:
            outcome = "flew on" if mode_at_start == OFFBOARD else "not in offboard when it began"
            recovered = 0.0 if mode_at_start == OFFBOARD else None
        else:
            back = next((t for t, m in modes if t >= left[0] and m == OFFBOARD), None)
            outcome = f"left offboard: {_mode_name(left[1])} after {left[0] - began:.2f} s"
            recovered = None if back is None else round(max(0.0, back - ended), 2)
        faults.append({"t_s": round(began - t0, 2), "kind": f.kind, "target": f.target, "duration_s": f.duration_s,
                       "outcome": outcome, "recovered_s": recovered})
        if f.kind in CUTS_SETPOINTS and mode_at_start == OFFBOARD and (
                left is None or left[0] - began > COM_OF_LOSS_T_S + FAILSAFE_SLACK_S):
            late.append(faults[-1])
    collisions = [c for c in obs.collisions if c["t"] >= t0]
    result = {
        "duration_s": duration_s, "seed": seed, "faults": faults,
        "crashes": len(stack.crashes), "crash_list": stack.crashes,
        "collisions": len(collisions), "collisions_controllable": sum(c["controllable"] for c in collisions),
        "collision_list": [{"t_s": round(c["t"] - t0, 2), "intruder": c["intruder"], "controllable": c["controllable"]}
                           for c in collisions],
        "failsafes_late": late,  # setpoints cut, and no failsafe within COM_OF_LOSS_T + 0.5 s
        "injections_unaccepted": list(unacked),
        "memory_growth_pct": {}, "fd_growth": {}, "records_lost_s": None, "unresponsive": unresponsive,
        "exit_codes": codes,
    }
    for name, runs in stack.runs.items():
        longest = max(runs, key=lambda r: len(r["samples"]))
        samples = [s for s in longest["samples"] if s[0] >= longest["start"] + WARM_UP_S] or longest["samples"]
        if len(samples) >= 2:
            window = min(GROWTH_WINDOW_S, (samples[-1][0] - samples[0][0]) / 4)  # a short run: its quarters
            first = [s for s in samples if s[0] < samples[0][0] + window]
            last = [s for s in samples if s[0] > samples[-1][0] - window]
            rss0, rss1 = min(s[1] for s in first), min(s[1] for s in last)
            result["memory_growth_pct"][name] = round(100.0 * (rss1 - rss0) / rss0, 1)
            result["fd_growth"][name] = min(s[2] for s in last) - min(s[2] for s in first)
    if obs.counting is not None:
        result["records_lost_s"] = _records_lost_s(sorted(stack.out.glob("recording-*/flight.tlog")),
                                                   obs.positions, obs.counting)
    return result


def _records_lost_s(tlogs: list[Path], sent: int, window: tuple[float, float]) -> float | None:
    """Seconds of the vehicle's LOCAL_POSITION_NED (sent within ``window``) in none of the tlogs."""
    from pymavlink import mavutil

    if not tlogs:
        return None
    got = 0
    for tlog in tlogs:
        conn = mavutil.mavlink_connection(str(tlog), dialect="common")
        while (m := conn.recv_match(type="LOCAL_POSITION_NED")) is not None:
            got += m.get_srcSystem() == 1 and window[0] <= m._timestamp <= window[1]
        conn.close()
    return round(max(0, sent - got) / 30.0, 2)  # the GCS link's 30 Hz


PX4_MODES = {(3, 0): "Position", (4, 2): "Takeoff", (4, 3): "Hold", (4, 6): "Land", (6, 0): "Offboard"}


def _mode_name(custom: int) -> str:
    return PX4_MODES.get(((custom >> 16) & 0xFF, (custom >> 24) & 0xFF), f"mode {custom:#x}")


def markdown(r: dict) -> str:
    lines = [f"# Soak: {r['duration_s']:g} s, seed {r['seed']}", "",
             f"* crashes: {r['crashes']}; collisions: {r['collisions']} ({r['collisions_controllable']} while the "
             f"CMPC had control); unresponsive: {', '.join(r['unresponsive']) or 'none'}",
             f"* faults that cut the setpoints without a failsafe within {COM_OF_LOSS_T_S + FAILSAFE_SLACK_S:g} s: "
             f"{len(r['failsafes_late'])}",
             f"* failure injections the vehicle did not accept: {len(r['injections_unaccepted'])}",
             f"* records the monitor lost: {r['records_lost_s']} s",
             "* memory growth after warm-up: "
             + ", ".join(f"{k} {v:+.1f} %" for k, v in r["memory_growth_pct"].items()),
             "* descriptor growth: " + ", ".join(f"{k} {v:+d}" for k, v in r["fd_growth"].items()), "",
             "| t s | fault | target | held s | outcome | control back s after its end |", "|---|---|---|---|---|---|"]
    for f in r["faults"]:
        back = "-" if f["recovered_s"] is None else f"{f['recovered_s']:.2f}"
        lines.append(f"| {f['t_s']:.1f} | {f['kind']} | {f['target']} | {f['duration_s']:g} | {f['outcome']} "
                     f"| {back} |")
    by_kind = defaultdict(list)
    for f in r["faults"]:
        by_kind[f["kind"]].append(f)
    lines += ["", "| fault | times | left offboard | worst time to leave s | worst recovery s |",
              "|---|---|---|---|---|"]
    for kind, fs in sorted(by_kind.items()):
        delays = [float(f["outcome"].split()[-2]) for f in fs if f["outcome"].startswith("left offboard")]
        backs = [f["recovered_s"] for f in fs if f["recovered_s"] is not None]
        never = sum(f["recovered_s"] is None for f in fs)
        lines.append(f"| {kind} | {len(fs)} | {len(delays)} | {max(delays, default=0):.2f} | "
                     f"{max(backs, default=0):.2f}{f' ({never} never)' if never else ''} |")
    return "\n".join(lines) + "\n"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=1800.0, metavar="S",
                   help="seconds of flight under faults after the start-up (default 1800; at least 120)")
    p.add_argument("--seed", type=int, default=0, metavar="N",
                   help="seed of the fault schedule and the traffic (default 0)")
    p.add_argument("--faults", metavar="A,B", default=",".join(KINDS),
                   help=f"the fault classes to inject (default all: {', '.join(KINDS)})")
    p.add_argument("--out", default="runs/soak", metavar="DIR",
                   help="output directory: soak.json, soak.md, logs and the recording (default runs/soak)")


def main(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.duration) and 120.0 <= args.duration <= 7 * 86400):
        raise SoakError(f"--duration must be within [120, 604800] s, got {args.duration}")
    if args.seed < 0:
        raise SoakError(f"--seed must be >= 0, got {args.seed}")
    classes = tuple(k.strip() for k in args.faults.split(",") if k.strip())
    unknown = [k for k in classes if k not in KINDS]
    if unknown or not classes:
        raise SoakError(f"--faults: {unknown[0] if unknown else 'none given'}: not a fault class "
                        f"(one of {', '.join(KINDS)})")
    out = Path(args.out)
    if (out / "soak.json").exists() or any(out.glob("recording-*")):
        raise SoakError(f"--out {out}: holds an earlier soak; choose another directory")
    from ground.signals import unwind_on_sigterm

    unwind_on_sigterm()  # its processes are stopped on the way out
    slots = len(schedule(args.duration, args.seed, classes))
    if slots < len(classes):
        log.warning("--duration %g s holds %d faults: %d of the %d classes asked will not be injected "
                    "(every class needs %.0f s)", args.duration, slots, len(classes) - slots, len(classes),
                    WARM_UP_S + SLOT_S * (len(classes) + 0.5))
    progress = Progress("soak", eta=True, lines=20)
    try:
        result = run(args.duration, args.seed, out, classes, progress)
    except StartError as e:
        log.error("%s", e)
        return 1
    (out / "soak.json").write_text(json.dumps(result, indent=1, default=str) + "\n")
    (out / "soak.md").write_text(markdown(result))
    progress.done(f"{out / 'soak.md'}: {result['crashes']} crashes, {result['collisions']} collisions, "
                  f"{len(result['faults'])} faults")
    return 0

