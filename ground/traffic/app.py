"""`cmpc traffic`: simulated intruders that broadcast their state over Zenoh like real aircraft.

One intruder from the command line, or several from a scenario file's ``[[intruders]]`` tables;
both go through :func:`intruder_from_spec`, which validates every field and names the bad one.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import threading
import time

import numpy as np

from broadcast import wire
from broadcast.bus import ZenohBus
from broadcast.options import add_zenoh_arguments, bus_from_args, fleet_key_from_args
from fc.frames import Origin, geodetic_to_ned
from fc.options import add_origin_argument, origin_from_args
from ground.traffic.sim import LEAD_IN_S, STEP_S, TrafficSim, encode_report
from ground.traffic.spec import BEHAVIORS, Aircraft, TrafficError, aircraft_from_scenario, intruder_from_spec

log = logging.getLogger("cmpc.traffic")
PROGRESS_S = 5.0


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
            for a, pos, vel, age_s in self.sim.step(t_s, dict(self._targets)):  # stamped when measured
                self.bus.put(*encode_report(a, pos, vel, int((time.time() - age_s) * 1e6), self.origin, self.bus.ns,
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
    p.add_argument("--bridge-mavlink", metavar="URL",
                   help="instead of simulating: publish the ADSB_VEHICLE traffic of a MAVLink source (an ADS-B "
                        "receiver: udpin:HOST:PORT, tcp:HOST:PORT or a serial device) as Zenoh traffic, each "
                        "aircraft as icao-XXXXXX (--radius, default 0.3 m), implausible reports refused "
                        "(--max-speed, default 350 m/s)")
    p.add_argument("--bridge-baud", type=int, default=57600, metavar="BAUD",
                   help="serial speed of --bridge-mavlink (default 57600)")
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
    if args.bridge_mavlink:
        return _bridge(args)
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
    proc = TrafficProcess(aircraft, bus, origin, args.duration, fleet_key, args.start_at)
    signal.signal(signal.SIGINT, proc.stop)  # before the session opens: a signal meanwhile stops it too
    signal.signal(signal.SIGTERM, proc.stop)
    try:
        bus.open()
    except OSError as e:
        log.error("%s", e)
        return 1
    log.info("flying %s on %s/traffic/*/state", ", ".join(f"{a.intruder.id} ({a.intruder.behavior.name})"
                                                          for a in aircraft), bus.ns)
    try:
        sent, dropped = proc.run()
    finally:
        bus.close()
    log.info("stopped: sent %d, dropped %d", sent, dropped)
    return 0


def _bridge(args: argparse.Namespace) -> int:
    from ground.traffic.bridge import MavlinkBridge, open_source

    given = [f for f in _FLAG_KEYS if f not in ("seed", "radius", "max_speed") and getattr(args, f) is not None]
    if args.scenario or given:
        raise TrafficError(f"--bridge-mavlink takes no intruder options but --radius and --max-speed "
                           f"(got --{(given or ['scenario'])[0].rstrip('_').replace('_', '-')})")
    radius = 0.3 if args.radius is None else args.radius
    max_speed = wire.MAX_SPEED_M_S if args.max_speed is None else args.max_speed
    if not (math.isfinite(radius) and 0 < radius <= 1000 and math.isfinite(max_speed) and 0 < max_speed):
        raise TrafficError(f"--radius and --max-speed must be positive, got {radius}, {max_speed}")
    fleet_key = fleet_key_from_args(args)
    bus = bus_from_args(args)
    try:
        conn = open_source(args.bridge_mavlink, args.bridge_baud)
    except OSError as e:
        log.error("%s", e)
        return 1
    bridge = MavlinkBridge(conn, bus, fleet_key, args.duration, max_speed, radius)
    signal.signal(signal.SIGINT, bridge.stop)
    signal.signal(signal.SIGTERM, bridge.stop)
    try:
        bus.open()
    except OSError as e:
        conn.close()
        log.error("%s", e)
        return 1
    log.info("bridging ADSB_VEHICLE from %s to %s/traffic/*/state", args.bridge_mavlink, bus.ns)
    try:
        bridge.run()
    finally:
        bus.close()
        conn.close()
    refused = ", ".join(f"{k} {v}" for k, v in sorted(bridge.refused.items()))
    log.info("stopped: published %d, refused %d%s", bridge.published, sum(bridge.refused.values()),
             f" ({refused})" if refused else "")
    return 0
