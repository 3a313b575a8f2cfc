"""The stack's processes as typed descriptions, and the one supervisor that runs them.

A description (:class:`Router`, :class:`Sitl`, :class:`Fc`, :class:`Traffic`, :class:`Monitor`)
holds what its command line says, typed, and writes that command line (``argv``); the scenarios'
stack, the soak, the benchmarks and the tests start processes from them, so each command line is
written once. :class:`Supervisor` runs them by name (``cmpc <argv>`` in this interpreter, its output
in ``<name>.log``), tells an exit it did not ask for from one it did, restarts one on demand and
stops them all in reverse order however a run ends.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from fc.frames import Origin

log = logging.getLogger("cmpc.launch")
STOP_TIMEOUT_S = 10.0
CMPC = (sys.executable, "-m", "ground.cli")


def _point(v: Sequence[float]) -> str:
    return ",".join(repr(float(x)) for x in v)


def _origin(o: Origin | None) -> list[str]:
    return [] if o is None else ["--origin", f"{o.lat_deg!r},{o.lon_deg!r},{o.alt_m!r}"]


def _opt(flag: str, value) -> list[str]:
    """``[flag, value]``, or nothing for None (the command's own default); a float in full."""
    if value is None:
        return []
    if isinstance(value, float):
        return [flag, str(int(value)) if value.is_integer() else repr(value)]
    return [flag, str(value)]


def _zenoh(ns: str | None, connect: str | None, mode: str | None) -> list[str]:
    return [*_opt("--ns", ns), *_opt("--zenoh-connect", connect), *_opt("--zenoh-mode", mode)]


@dataclass(frozen=True)
class Router:
    """`cmpc router`: a Zenoh session in router mode the others connect to."""

    listen: str  # tcp/127.0.0.1:PORT

    def argv(self) -> list[str]:
        return ["router", "--listen", self.listen]


@dataclass(frozen=True)
class AdsbOut:
    """The vehicle's simulated ADS-B receiver: the traffic it hears on Zenoh as ADSB_VEHICLE."""

    own_id: str
    ns: str
    zenoh_connect: str
    rate_hz: float = 10.0


@dataclass(frozen=True)
class Sitl:
    """`cmpc sitl`: the simulated vehicle, its offboard and GCS links on the given loopback ports."""

    spawn_ned_m: Sequence[float]
    offboard_port: int       # where MAVSDK listens (udpin)
    offboard_bind_port: int  # where the vehicle's offboard link listens
    gcs_port: int            # where a ground station listens
    gcs_bind_port: int
    airborne: bool = True
    origin: Origin | None = None
    instance: int | None = None
    speed: float | None = None
    adsb: AdsbOut | None = None
    extra: tuple[str, ...] = ()  # any other option, as written

    def argv(self) -> list[str]:
        adsb = [] if self.adsb is None else ["--adsb", "--adsb-rate", f"{self.adsb.rate_hz:g}", "--id",
                                             self.adsb.own_id, "--ns", self.adsb.ns, "--zenoh-connect",
                                             self.adsb.zenoh_connect]
        return ["sitl", *_opt("--instance", self.instance), *(["--airborne"] if self.airborne else []),
                "--spawn", _point(self.spawn_ned_m), *_origin(self.origin), *_opt("--speed", self.speed),
                "--offboard-port", str(self.offboard_port), "--offboard-bind-port", str(self.offboard_bind_port),
                "--gcs-port", str(self.gcs_port), "--gcs-bind-port", str(self.gcs_bind_port), *adsb, *self.extra]


@dataclass(frozen=True)
class Fc:
    """`cmpc fc`: the offboard controller on the vehicle's offboard link (MAVSDK listens there)."""

    mavlink_port: int
    goal_ned_m: Sequence[float]
    controller: str | None = None
    contingency: str | None = None
    own_id: str | None = None
    ns: str | None = None
    zenoh_connect: str | None = None
    zenoh_mode: str | None = None
    origin: Origin | None = None
    log: Path | None = None
    traffic_source: str | None = None
    solver: str | None = None
    config: Path | None = None
    instance: int | None = None
    duration_s: float | None = None
    connect_timeout_s: float | None = None
    extra: tuple[str, ...] = ()  # any other option, as written

    def argv(self) -> list[str]:
        return ["fc", *_opt("--instance", self.instance), "--mavlink", f"udpin://127.0.0.1:{self.mavlink_port}",
                "--goal", _point(self.goal_ned_m), *_opt("--controller", self.controller),
                *_opt("--contingency", self.contingency), *_opt("--id", self.own_id),
                *_zenoh(self.ns, self.zenoh_connect, self.zenoh_mode), *_origin(self.origin),
                *_opt("--log", self.log), *_opt("--traffic-source", self.traffic_source),
                *_opt("--solver", self.solver), *_opt("--config", self.config),
                *_opt("--duration", self.duration_s), *_opt("--connect-timeout", self.connect_timeout_s),
                *self.extra]


@dataclass(frozen=True)
class Aircraft:
    """One aircraft of `cmpc traffic` from the command line (behaviour hold at, or line from-to)."""

    id: str
    behavior: str
    at: Sequence[float] | None = None
    start: Sequence[float] | None = None
    end: Sequence[float] | None = None
    speed_m_s: float | None = None
    rate_hz: float | None = None

    def argv(self) -> list[str]:
        points = [(flag, p) for flag, p in (("--at", self.at), ("--from", self.start), ("--to", self.end))
                  if p is not None]
        return ["--id", self.id, "--behavior", self.behavior, *(x for f, p in points for x in (f, _point(p))),
                *_opt("--speed", self.speed_m_s), *_opt("--rate", self.rate_hz)]


@dataclass(frozen=True)
class Traffic:
    """`cmpc traffic`: intruders from a scenario file, or one aircraft, reported on Zenoh."""

    ns: str
    zenoh_connect: str
    scenario: Path | None = None
    aircraft: Aircraft | None = None
    origin: Origin | None = None
    duration_s: float | None = None
    start_at_s: float | None = None  # UNIX time of t = 0 (reported waiting at their start before)
    zenoh_mode: str | None = None

    def argv(self) -> list[str]:
        return ["traffic", *_opt("--scenario", self.scenario), *(self.aircraft.argv() if self.aircraft else []),
                *_zenoh(self.ns, self.zenoh_connect, self.zenoh_mode), *_origin(self.origin),
                *_opt("--duration", self.duration_s),
                *([] if self.start_at_s is None else ["--start-at", f"{self.start_at_s:.6f}"])]


@dataclass(frozen=True)
class Monitor:
    """`cmpc monitor`: the ground station's link, the dashboard, a recording."""

    mavlink_port: int
    http: tuple[str, int]
    ns: str
    zenoh_connect: str
    record: Path | None = None

    def argv(self) -> list[str]:
        return ["monitor", "--mavlink", f"udpin:127.0.0.1:{self.mavlink_port}", "--http",
                f"{self.http[0]}:{self.http[1]}", *_opt("--record", self.record), "--zenoh-connect",
                self.zenoh_connect, "--ns", self.ns]


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a process so far (/proc, no extra dependency); None if it is gone
    or this is not Linux."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


class ProcessError(RuntimeError):
    """A supervised process exited when it was not asked to; the message says which and where its log is."""


class Supervisor:
    """Processes by name, started from their descriptions, stopped in reverse order of their first start.
    ``append``: a log is added to rather than started afresh (a soak's restarts of one name always
    add to its log)."""

    def __init__(self, log_dir: Path, append: bool = False):
        self.log_dir, self.append = log_dir, append
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: dict[str, object] = {}
        self._asked: set[str] = set()  # names whose exit we asked for (or expect)

    def start(self, name: str, what, stdout=None) -> subprocess.Popen:
        """Start ``what`` (a description) as ``name``, stopping a copy that still runs: never two of
        one name. Its output goes to ``log_dir/<name>.log`` (one file across its restarts) unless
        ``stdout`` is given."""
        self.kill(name)
        if stdout is None:
            stdout = self._logs.get(name) or open(self.log_dir / f"{name}.log", "a" if self.append else "w")
            self._logs[name] = stdout
        proc = subprocess.Popen([*CMPC, *what.argv()], stdout=stdout, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
        self.procs[name] = proc
        self._asked.discard(name)
        return proc

    def kill(self, name: str, sig: int = signal.SIGKILL, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """Stop ``name`` with ``sig`` (continued first, if stopped; SIGKILL after ``timeout_s``): an
        exit asked for. Its exit code, or None if it had to be killed."""
        self._asked.add(name)
        proc = self.procs.get(name)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.send_signal(sig)
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            log.error("cmpc %s did not stop within %.0f s of signal %d: killed", name, timeout_s, sig)
            return None

    def signal(self, name: str, sig: int) -> None:
        proc = self.procs.get(name)
        if proc is not None and proc.poll() is None:
            proc.send_signal(sig)

    def exited(self) -> list[tuple[str, int]]:
        """The processes that exited by themselves since the last call: (name, exit code); each
        counted once."""
        out = [(n, p.returncode) for n, p in self.procs.items() if n not in self._asked and p.poll() is not None]
        self._asked |= {n for n, _ in out}
        return out

    def check_alive(self) -> None:
        """Raise :class:`ProcessError` if any process exited by itself."""
        for name, code in self.exited():
            raise ProcessError(f"cmpc {name} exited early with code {code}; see {self.log_dir / (name + '.log')}")

    def cpu_share(self, wall_s: float) -> dict[str, float]:
        """CPU seconds (user and system) each running process used per second of ``wall_s``."""
        used = {name: cpu_seconds(proc.pid) for name, proc in self.procs.items()}
        return {name: round(s / max(wall_s, 1e-9), 3) for name, s in used.items() if s is not None}

    def stop_all(self, order: Sequence[str] | None = None, timeout_s: float = STOP_TIMEOUT_S) -> dict[str, int | None]:
        """SIGTERM to each (those in ``order`` first, then the rest in the reverse of their first
        start), each waited for; the exit codes (None: did not stop on SIGTERM, killed). The logs
        are closed."""
        names = [n for n in order or () if n in self.procs]
        names += [n for n in reversed(self.procs) if n not in names]
        codes = {n: self.kill(n, signal.SIGTERM, timeout_s) for n in names if n in self.procs}
        for f in self._logs.values():
            f.close()
        self._logs.clear()
        self.procs.clear()
        return codes
