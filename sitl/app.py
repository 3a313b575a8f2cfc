"""`cmpc sitl`: the simulated vehicle as a process, paced in real time (or ``--speed`` times it).

One thread, one loop: wait on both sockets until the next physics step is due, handle what
arrived, advance the physics to where wall time says the simulated clock should be (stopping at
every telemetry and commander deadline on the way), send what is due. Simulated time drives
everything the vehicle reports (``time_boot_ms``) and every timeout the autopilot applies.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import logging
import math
import select
import signal
import time
import types
from collections import Counter
from dataclasses import dataclass

from broadcast import adsb, remote_id, wire
from broadcast.options import add_zenoh_arguments, fleet_key_from_args
from sitl import traffic_avoidance as daa
from sitl.adsb_receiver import AdsbOptions, AdsbReceiver
from sitl.autopilot import Autopilot
from sitl.config import ConfigError, FieldOrigin, Wind, load_field_origin, load_vehicle_config, parse_origin
from sitl.mavlink_endpoint import GCS_RATES_HZ, OFFBOARD_RATES_HZ, MavlinkEndpoint
from sitl.mavlink_link import Link, read_signing_key
from sitl.vehicle import Vehicle
from sitl.wind import INTENSITY_W20_M_S

log = logging.getLogger("cmpc.sitl")

HOST = "127.0.0.1"
COMMANDER_PERIOD_US = 20_000   # autopilot update at 50 Hz of simulated time
MAX_LAG_S = 0.25               # behind wall time by more than this, the simulation slows down instead
ADSB_POLL_S = 0.005            # how often the ADS-B receiver is asked what to send (wall time)


@dataclass(frozen=True)
class SitlOptions:
    instance: int = 0
    vehicle_file: str | None = None
    spawn_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    airborne: bool = False
    speed: float = 1.0
    origin: FieldOrigin | None = None
    offboard_bind_port: int | None = None
    offboard_remote_port: int | None = None
    gcs_bind_port: int | None = None
    gcs_port: int = 14550
    signing_key_file: str | None = None
    duration_s: float | None = None
    wind: Wind | None = None  # replaces the vehicle file's [wind]
    adsb: AdsbOptions | None = None  # the simulated ADS-B receiver, off when None
    remote_id: bool = False          # the receiver also passes traffic on as Remote ID
    aircraft_id: str | None = None   # our id on Zenoh, whose reports the receiver ignores
    ns: str = "cmpc"
    zenoh_connect: list[str] | None = None
    zenoh_listen: list[str] | None = None
    zenoh_config: str | None = None
    zenoh_mode: str = "peer"
    fleet_key: bytes | None = None

    @property
    def system_id(self) -> int:
        return 1 + self.instance

    @property
    def id(self) -> str:
        return self.aircraft_id or f"ownship-{self.instance}"


class Sitl:
    """The vehicle process: construct, then :meth:`run` (which opens and always closes the sockets)."""

    def __init__(self, opts: SitlOptions):
        self.opts = opts
        cfg = load_vehicle_config(opts.vehicle_file)
        if opts.wind is not None:
            cfg = dataclasses.replace(cfg, wind=opts.wind)
        origin = opts.origin or load_field_origin()
        key = read_signing_key(opts.signing_key_file) if opts.signing_key_file else None
        i = opts.instance
        self.vehicle = Vehicle(cfg, spawn_ned_m=opts.spawn_ned_m, airborne=opts.airborne)
        self.autopilot = Autopilot(self.vehicle)
        sysid = opts.system_id
        self.links = [
            Link("offboard", (HOST, _port(opts.offboard_bind_port, 14580 + i)),
                 (HOST, _port(opts.offboard_remote_port, 14540 + i)), sysid, 1, OFFBOARD_RATES_HZ, key),
            Link("gcs", (HOST, _port(opts.gcs_bind_port, 18570 + i)), (HOST, opts.gcs_port), sysid, 1,
                 GCS_RATES_HZ, key),
        ]
        self.adsb = AdsbReceiver(opts.id, origin, opts.adsb, opts.fleet_key) if opts.adsb else None
        self.endpoint = MavlinkEndpoint(self.autopilot, self.links, origin, sysid, self.adsb)
        self._bus = None
        if self.adsb:
            from broadcast.bus import ZenohBus  # Zenoh only with a receiver

            self._bus = ZenohBus(opts.ns, opts.zenoh_mode, opts.zenoh_connect, opts.zenoh_listen, opts.zenoh_config)
        self.vehicle.warm_up()  # before the clock starts, so pacing starts on time
        self.lag_events = 0
        self._stop = False
        rate = cfg.simulation.physics_rate_hz
        self._steps_per_s = rate * opts.speed
        self._end_steps = math.inf if opts.duration_s is None else opts.duration_s * rate
        self._wall0 = 0.0               # wall time (monotonic) of simulated time 0, moved on by lags
        self._next_commander_us = 0

    def stop(self, *_args) -> None:
        self._stop = True

    def run(self) -> Counter:
        """Fly until :meth:`stop` (or ``duration_s`` of simulated time); returns the counters."""
        try:
            for link in self.links:
                link.open()
            if self._bus is not None:
                self._bus.open()
                self._bus.subscribe(wire.traffic_selector(self.opts.ns),
                                    lambda key, payload: self.adsb.on_sample(key, payload, int(time.time() * 1e6)))
            self._announce()
            gc.collect()  # see fc.app: start-up's objects are not walked by every full collection
            gc.freeze()
            self._loop()
        finally:
            if self._bus is not None:
                self._bus.close()
            for link in self.links:
                link.close()
        return self.counters()

    def counters(self) -> Counter:
        total = Counter()
        for link in self.links:
            total.update({f"{link.name}.{k}": v for k, v in link.counters.items()})
        total["lag_events"] = self.lag_events
        if self.adsb is not None:
            total.update({f"adsb.{k}": v for k, v in self.adsb.counters.items()})
            total.update({f"adsb.{k}": v for k, v in self.adsb.table.counters().items()})
        return total

    def _announce(self) -> None:
        o, lk = self.opts, self.links
        state = "airborne in Hold" if o.airborne else "landed, disarmed"
        w = self.vehicle.cfg.wind
        wind = (f"; wind {w.speed_m_s:g} m/s from {w.direction_deg:g} deg, turbulence W20 {w.turbulence_w20_m_s:g} m/s"
                if w.on else "")
        a = o.adsb
        receiver = (f"; ADS-B receiver on Zenoh {o.ns}: {a.rate_hz:g} Hz per aircraft, range {a.range_m:g} m"
                    f"{f', latency {a.latency_s:g} s' if a.latency_s else ''}"
                    f"{f', drops {a.drop_probability:g}' if a.drop_probability else ''}"
                    f"{', also as Remote ID' if o.remote_id else ''}" if a else "")
        log.info("vehicle sysid %d %s at N,E,D %s; offboard udp %s:%d -> %d, GCS udp %s:%d -> %d; speed %gx%s%s%s",
                 o.system_id, state, ",".join(f"{x:g}" for x in o.spawn_ned_m), HOST, lk[0].bind[1],
                 lk[0].remote[1], HOST, lk[1].bind[1], lk[1].remote[1], o.speed,
                 "; MAVLink 2 signing on" if o.signing_key_file else "", wind, receiver)

    def _loop(self) -> None:
        clock = self.vehicle.clock
        self._wall0 = time.monotonic()
        self._next_commander_us = 0
        next_adsb_s = 0.0
        socks = {link.sock: link for link in self.links}
        while not self._stop and clock.steps < self._end_steps:
            if self.adsb is not None and time.monotonic() >= next_adsb_s:
                next_adsb_s = time.monotonic() + ADSB_POLL_S
                self._send_adsb()
            self._advance()
            wait = (clock.steps + 1) / self._steps_per_s - (time.monotonic() - self._wall0)
            readable, _, _ = select.select(list(socks), [], [], max(0.0, min(wait, 0.05)))
            for sock in readable:
                self.endpoint.poll(socks[sock], clock.t_us)
                self._advance()  # a flooded link must not hold back the other's telemetry

    def _advance(self) -> None:
        """Step the physics to where wall time says the simulated clock should be, stopping at every
        commander and telemetry deadline on the way to run the autopilot and send what is due."""
        clock, rate = self.vehicle.clock, self.vehicle.cfg.simulation.physics_rate_hz
        target = min(int((time.monotonic() - self._wall0) * self._steps_per_s), self._end_steps)
        if target - clock.steps > MAX_LAG_S * self._steps_per_s:
            # Too far behind (a stall, an overloaded machine): slow down rather than jump.
            self.lag_events += 1
            self._wall0 += (target - clock.steps) / self._steps_per_s
            target = clock.steps
        while clock.steps < target:
            due_us = min(self._next_commander_us, self.endpoint.next_due_us() or self._next_commander_us)
            due_step = max(clock.steps + 1, -(-due_us * rate // 1_000_000))
            self.vehicle.step(int(min(target, due_step) - clock.steps))
            t_us = clock.t_us
            if t_us >= self._next_commander_us:
                self.autopilot.update(t_us)
                self._next_commander_us = t_us + COMMANDER_PERIOD_US
            self.endpoint.send_telemetry(t_us)
        self.endpoint.keep_alive(clock.t_us, time.monotonic())

    def _send_adsb(self) -> None:
        if self.endpoint.failures.now.receiver_off:
            return
        now_us, pos = int(time.time() * 1e6), self.vehicle.position
        for state, age_s in self.adsb.onboard(now_us, pos):  # the onboard traffic avoidance's feed
            report = adsb.report_from_message(types.SimpleNamespace(**adsb.message_fields(state, 0.0)))
            heard_us = self.vehicle.clock.t_us - int(age_s * self.opts.speed * 1e6)  # its age on the vehicle's clock
            self.autopilot.hear_traffic(daa.heard(report, state.id, self.adsb.origin, heard_us))
        for link in self.links:
            for state, tslc_s in self.adsb.due(link.name, now_us, pos):
                link.mav.adsb_vehicle_send(**adsb.message_fields(state, tslc_s))
                if self.opts.remote_id:
                    link.mav.open_drone_id_basic_id_send(**remote_id.basic_id_fields(state))
                    link.mav.open_drone_id_location_send(**remote_id.location_fields(state))


def _port(value: int | None, default: int) -> int:
    return default if value is None else value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--instance", type=int, default=0, metavar="I",
                   help="vehicle instance: system id 1+I, ports shifted by I (default 0)")
    p.add_argument("--vehicle", metavar="FILE", help="vehicle TOML (default: configs/vehicle.toml)")
    p.add_argument("--spawn", default="0,0,0", metavar="N,E,D",
                   help="start position, metres NED about the field origin (default 0,0,0)")
    p.add_argument("--airborne", action="store_true",
                   help="start armed and hovering in Hold at the spawn point (D must be below 0)")
    p.add_argument("--speed", type=float, default=1.0, metavar="K",
                   help="simulated seconds per wall second, 0.1 to 100 (default 1)")
    p.add_argument("--origin", metavar="LAT,LON,ALT",
                   help="field origin: degrees, degrees, metres above the WGS-84 ellipsoid "
                        "(default: configs/field.toml)")
    p.add_argument("--gcs-port", type=int, default=14550, metavar="P",
                   help="UDP port on 127.0.0.1 the GCS link sends to (default 14550)")
    p.add_argument("--gcs-bind-port", type=int, metavar="P", help="UDP port the GCS link binds (default 18570+I)")
    p.add_argument("--offboard-port", type=int, metavar="P",
                   help="UDP port the offboard link sends to, where MAVSDK listens (default 14540+I)")
    p.add_argument("--offboard-bind-port", type=int, metavar="P",
                   help="UDP port the offboard link binds (default 14580+I)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key: 64 hex digits, or a passphrase (SHA-256, as MAVProxy); "
                        "unsigned commands and setpoints are then rejected")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S simulated seconds (default: run)")
    p.add_argument("--wind", metavar="SPEED,FROM[,TURB]",
                   help="wind: mean speed (m/s), the direction it blows from (deg, clockwise from north) and, "
                        "optionally, Dryden turbulence: light, moderate, severe or its W20 in m/s (e.g. 3,270,light); "
                        "the controller does not know it (default: the vehicle file's [wind], off)")
    p.add_argument("--wind-seed", type=int, default=0, metavar="N", help="seed of the turbulence (default 0)")
    g = p.add_argument_group("simulated ADS-B receiver", "hears the traffic on Zenoh and sends ADSB_VEHICLE on both "
                             "links, as a pingRX on an autopilot does")
    g.add_argument("--adsb", action="store_true", help="turn the receiver on (default off)")
    g.add_argument("--adsb-rate", type=float, default=2.0, metavar="HZ",
                   help="messages per aircraft per second, 1 to 10 (default 2)")
    g.add_argument("--adsb-range", type=float, default=10_000.0, metavar="M",
                   help="aircraft further than this are not heard (default 10000 m)")
    g.add_argument("--adsb-latency", type=float, default=0.0, metavar="S",
                   help="each report is passed on this late (default 0 s)")
    g.add_argument("--adsb-drop", type=float, default=0.0, metavar="P",
                   help="probability that a message is lost, seeded by --adsb-seed (default 0)")
    g.add_argument("--adsb-seed", type=int, default=0, metavar="N", help="seed of the losses (default 0)")
    g.add_argument("--remote-id", action="store_true",
                   help="also pass each aircraft on as Remote ID (OPEN_DRONE_ID_BASIC_ID and _LOCATION; needs --adsb)")
    g.add_argument("--id", metavar="ID", help="our aircraft id on Zenoh, not reported back (default ownship-I)")
    add_zenoh_arguments(g)


def options_from_args(args: argparse.Namespace) -> SitlOptions:
    """Validated options; raises ConfigError with the option's name on bad values."""
    if args.instance < 0 or args.instance > 200:
        raise ConfigError(f"--instance must be within [0, 200], got {args.instance}")
    if not (math.isfinite(args.speed) and 0.1 <= args.speed <= 100.0):
        raise ConfigError(f"--speed must be within [0.1, 100], got {args.speed}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
    for name in ("gcs_port", "gcs_bind_port", "offboard_port", "offboard_bind_port"):
        value = getattr(args, name)
        if value is not None and not 1 <= value <= 65535:
            raise ConfigError(f"--{name.replace('_', '-')} must be a UDP port (1-65535), got {value}")
    spawn = parse_ned(args.spawn, "--spawn")
    if args.airborne and spawn[2] >= 0.0:
        raise ConfigError(f"--airborne needs a spawn point above the ground (D < 0), got {args.spawn}")
    return SitlOptions(
        instance=args.instance, vehicle_file=args.vehicle, spawn_ned_m=spawn, airborne=args.airborne,
        speed=args.speed, origin=parse_origin(args.origin) if args.origin else None,
        offboard_bind_port=args.offboard_bind_port, offboard_remote_port=args.offboard_port,
        gcs_bind_port=args.gcs_bind_port, gcs_port=args.gcs_port, signing_key_file=args.signing_key,
        duration_s=args.duration, wind=parse_wind(args.wind, args.wind_seed) if args.wind else None,
        adsb=parse_adsb(args), remote_id=args.remote_id,
        aircraft_id=args.id, ns=args.ns,
        zenoh_connect=args.zenoh_connect, zenoh_listen=args.zenoh_listen, zenoh_config=args.zenoh_config,
        zenoh_mode=args.zenoh_mode, fleet_key=fleet_key_from_args(args))


def parse_adsb(args: argparse.Namespace) -> AdsbOptions | None:
    """The receiver's options with ``--adsb``, else None (and none of the options it alone uses)."""
    needing = [o for o, v in (("--remote-id", args.remote_id), ("--zenoh-connect", args.zenoh_connect),
                              ("--zenoh-listen", args.zenoh_listen), ("--fleet-key", args.fleet_key),
                              ("--zenoh-mode", args.zenoh_mode != "peer"),
                              ("--id", args.id)) if v]
    if needing and not args.adsb:
        raise ConfigError(f"{needing[0]} needs --adsb (the receiver that hears the traffic on Zenoh)")
    if not args.adsb:
        return None
    try:
        if args.id is not None:
            wire.check_id(args.id)
        wire.check_ns(args.ns)
        return AdsbOptions(args.adsb_rate, args.adsb_range, args.adsb_latency, args.adsb_drop, args.adsb_seed)
    except ValueError as e:
        raise ConfigError(str(e)) from None


def parse_wind(text: str, seed: int = 0) -> Wind:
    """``--wind SPEED,FROM[,TURB]`` (TURB: light | moderate | severe | W20 in m/s)."""
    parts = [p.strip() for p in text.split(",")]
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        speed, from_deg = float(parts[0]), float(parts[1])
        w20 = 0.0 if len(parts) == 2 else INTENSITY_W20_M_S.get(parts[2]) or float(parts[2])
    except ValueError:
        raise ConfigError(f"--wind: expected SPEED,FROM[,TURB] (m/s, deg, light|moderate|severe|W20 m/s), "
                          f"got {text!r}") from None
    if not 0.0 <= seed < 2**63:
        raise ConfigError(f"--wind-seed must be an integer >= 0, got {seed}")
    values = {"speed_m_s": speed, "direction_deg": from_deg, "turbulence_w20_m_s": w20, "seed": seed}
    rules = {f.name: f.metadata["rule"] for f in dataclasses.fields(Wind)}
    return Wind(**{k: rules[k].check(v, f"--wind: {k}", ConfigError) for k, v in values.items()})


def parse_ned(text: str, option: str) -> tuple[float, float, float]:
    try:
        n, e, d = (float(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(f"{option}: expected N,E,D in metres, got {text!r}") from None
    if not all(math.isfinite(x) for x in (n, e, d)):
        raise ConfigError(f"{option}: values must be finite, got {text!r}")
    return n, e, d


def main(args: argparse.Namespace) -> int:
    opts = options_from_args(args)
    try:
        sitl = Sitl(opts)
    except (OSError, ValueError) as e:
        if isinstance(e, ConfigError):
            raise
        log.error("%s", e)
        return 2
    signal.signal(signal.SIGINT, sitl.stop)
    signal.signal(signal.SIGTERM, sitl.stop)
    try:
        counters = sitl.run()
    except OSError as e:
        log.error("%s", e)
        return 1
    summary = ", ".join(f"{k} {v}" for k, v in sorted(counters.items()) if v)
    log.info("stopped at t=%.1f s; %s", sitl.vehicle.clock.t_s, summary or "no traffic")
    return 0
