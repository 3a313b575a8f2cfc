"""The ground station's MAVLink link: one UDP port, as QGroundControl listens on 14550.

Every vehicle that sends to the port is told apart by its system id and answered at the address it
sends from (each source address gets its own parser, so interleaved streams never corrupt each
other). A GCS heartbeat goes to every vehicle once a second. Bytes that do not parse are counted,
never raised. Every message in and out can be written to a ``.tlog`` (UNIX microseconds, big-endian,
then the raw frame: what ``mavlogdump.py`` and QGroundControl read).

A vehicle is identified by its autopilot (component 1): only the autopilot's messages move its
address and state, so a companion computer or camera with the same system id cannot redirect the
ground station's commands.
"""

from __future__ import annotations

import collections
import logging
import math
import re
import socket
import threading
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from ground.monitor.airspace import px4_mode_name
from ground.monitor.recording import TlogWriter

log = logging.getLogger(__name__)
M = mavlink
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = M.MAV_COMP_ID_MISSIONPLANNER  # 190, as QGroundControl
URL = re.compile(r"^udpin:(?://)?(?P<host>[0-9.]+|localhost):(?P<port>\d{1,5})$")
SEVERITY = ("emergency", "alert", "critical", "error", "warning", "notice", "info", "debug")
PX4_HOLD = (4, 3)  # AUTO.LOITER
MAX_SOURCES = 256  # source addresses with a parser; the idlest is forgotten past this


def aircraft_id(system_id: int) -> str:
    """The Zenoh id of vehicle ``system_id``, as `cmpc fc --instance I` names it (system id 1 + I)."""
    return f"ownship-{system_id - 1}"


def parse_url(url: str) -> tuple[str, int]:
    """``udpin:HOST:PORT`` (``udpin://HOST:PORT`` too) -> (host, port)."""
    m = URL.match(url or "")
    if not m or not 0 < int(m["port"]) < 65536:
        raise ValueError(f"--mavlink: expected udpin:HOST:PORT (e.g. udpin:0.0.0.0:14550), got {url!r}")
    return m["host"], int(m["port"])


@dataclass
class VehicleView:
    """What the ground station knows of one vehicle."""

    system_id: int
    addr: tuple[str, int]
    statustexts: collections.deque
    last_rx: float = 0.0
    mode: str = "?"
    armed: bool = False
    system_status: int = 0
    battery_pct: int | None = None
    voltage_v: float | None = None
    pos_ned_m: tuple[float, float, float] | None = None
    vel_ned_m_s: tuple[float, float, float] | None = None
    position_rx: float = 0.0          # UNIX time the latest LOCAL_POSITION_NED arrived
    landed: str = "?"
    messages: int = 0

    @property
    def failsafe(self) -> bool:
        return self.system_status in (M.MAV_STATE_CRITICAL, M.MAV_STATE_EMERGENCY)

    def to_dict(self, now: float) -> dict:
        speed = math.hypot(*self.vel_ned_m_s) if self.vel_ned_m_s else None
        return {"system_id": self.system_id, "id": aircraft_id(self.system_id), "mode": self.mode,
                "armed": self.armed, "failsafe": self.failsafe, "landed": self.landed,
                "battery_pct": self.battery_pct, "voltage_v": self.voltage_v,
                "link_age_s": round(now - self.last_rx, 3), "pos_ned_m": self.pos_ned_m,
                "vel_ned_m_s": self.vel_ned_m_s, "speed_m_s": speed, "position_rx": self.position_rx,
                "messages": self.messages, "statustexts": list(self.statustexts)}


class _Sender:
    """pymavlink's writer: frames go to one vehicle and, when recording, into the tlog."""

    def __init__(self, link: GcsLink):
        self.link, self.addr = link, None

    def write(self, buf: bytes) -> None:
        if self.addr is None:
            return
        try:
            self.link.sock.sendto(buf, self.addr)
        except OSError as e:  # no route, a firewall: counted, and the link goes on
            self.link.count("send_error")
            log.debug("MAVLink send to %s:%d failed: %s", *self.addr, e)
            return
        if self.link.tlog is not None:
            self.link.tlog.write(bytes(buf), time.time())


_LANDED = {0: "?", 1: "on ground", 2: "in air", 3: "taking off", 4: "landing"}


class GcsLink:
    """Bind, then :meth:`start`; :meth:`stop` joins the thread and closes the socket."""

    def __init__(self, url: str, tlog: TlogWriter | None = None, statustext_keep: int = 50):
        host, port = parse_url(url)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as e:
            self.sock.close()
            raise OSError(f"cannot listen for MAVLink on udp {host}:{port}: {e.strerror}") from None
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.tlog = tlog
        self.statustext_keep = statustext_keep
        self.vehicles: dict[int, VehicleView] = {}
        self.counters = collections.Counter()  # messages, bad_data, unknown_sender...
        self.on_adsb = None  # on_adsb(msg, now): each ADSB_VEHICLE from a known vehicle
        self.on_remote_id = None  # on_remote_id(msg, now): each OPEN_DRONE_ID_BASIC_ID / _LOCATION from one
        self._parsers: dict[tuple[str, int], mavlink.MAVLink] = {}
        self._sender = _Sender(self)
        self._out = mavlink.MAVLink(self._sender, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self._lock = threading.Lock()        # vehicles, counters
        self._send_lock = threading.Lock()   # the one outgoing MAVLink instance (its sequence number)
        self._acks: dict[tuple[int, int], threading.Event] = {}
        self._ack_results: dict[tuple[int, int], int] = {}
        self._command_locks: dict[tuple[int, int], threading.Lock] = {}  # one of each command in flight
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-link", daemon=True)

    def count(self, what: str) -> None:
        with self._lock:
            self.counters[what] += 1

    def start(self) -> GcsLink:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._halt.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.sock.close()

    # --- receiving ------------------------------------------------------------------------------

    def _run(self) -> None:
        next_heartbeat = time.monotonic()
        while not self._halt.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                data = None
            except OSError as e:  # e.g. ICMP errors surfacing on the socket: count, keep listening
                if self._halt.is_set():
                    break
                self.count("receive_error")
                log.debug("MAVLink receive failed: %s", e)
                time.sleep(0.01)
                continue
            if data:
                self._receive(data, addr)
            if time.monotonic() >= next_heartbeat:
                next_heartbeat = time.monotonic() + 1.0
                self._heartbeat()

    def _receive(self, data: bytes, addr) -> None:
        now = time.time()
        parser = self._parsers.pop(addr, None)  # re-inserted last: the dict is ordered by last use
        if parser is None:
            if len(self._parsers) >= MAX_SOURCES:  # a flood of addresses must not grow memory forever
                self._parsers.pop(next(iter(self._parsers)))
                self.count("sources_forgotten")
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
        self._parsers[addr] = parser
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink raises many types on garbage; count, never crash
            self.count("bad_data")
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.count("bad_data")
                continue
            if self.tlog is not None:
                self.tlog.write(bytes(msg.get_msgbuf()), now)
            try:
                self._handle(msg, addr, now)
            except (ValueError, TypeError, UnicodeError, OverflowError):
                self.count("bad_field")

    def _handle(self, msg, addr, now: float) -> None:
        sysid, compid, kind = msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type()
        if kind == "ADSB_VEHICLE" and self.on_adsb is not None and sysid in self.vehicles \
                and compid in (M.MAV_COMP_ID_AUTOPILOT1, M.MAV_COMP_ID_ADSB):
            self.on_adsb(msg, now)  # traffic a vehicle's ADS-B receiver hears (relayed, or its own component)
        if kind in ("OPEN_DRONE_ID_BASIC_ID", "OPEN_DRONE_ID_LOCATION") and self.on_remote_id is not None \
                and sysid in self.vehicles and compid in (M.MAV_COMP_ID_AUTOPILOT1, M.MAV_COMP_ID_ODID_TXRX_1):
            self.on_remote_id(msg, now)  # Remote ID its receiver relays
        with self._lock:
            self.counters["messages"] += 1
            if compid != M.MAV_COMP_ID_AUTOPILOT1 or sysid == 0:
                self.counters["ignored"] += 1  # other components, broadcast ids: not a vehicle's state
                return
            if kind == "COMMAND_ACK":
                key = (sysid, msg.command)
                # ours: addressed to this ground station (or to no one, as some autopilots do)
                if key in self._acks and getattr(msg, "target_system", 0) in (0, GCS_SYSTEM_ID):
                    self._ack_results[key] = msg.result
                    self._acks[key].set()
                return
            v = self.vehicles.get(sysid)
            if v is None:
                # a vehicle is what sends an autopilot heartbeat; other ground stations are ignored
                if kind != "HEARTBEAT" or msg.type == M.MAV_TYPE_GCS:
                    self.counters["ignored"] += 1
                    return
                v = self.vehicles[sysid] = VehicleView(sysid, addr, collections.deque(maxlen=self.statustext_keep))
                log.debug("vehicle %d at %s:%d", sysid, *addr)
            if v.addr != addr:
                self.counters["address_changes"] += 1
            v.addr, v.last_rx = addr, now
            v.messages += 1
            if kind == "HEARTBEAT":
                custom = int(msg.custom_mode)
                v.mode = px4_mode_name(custom) if msg.autopilot == M.MAV_AUTOPILOT_PX4 else str(custom)
                v.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
                v.system_status = int(msg.system_status)
            elif kind == "LOCAL_POSITION_NED":
                v.pos_ned_m = _finite3(msg.x, msg.y, msg.z)
                v.vel_ned_m_s = _finite3(msg.vx, msg.vy, msg.vz)
                v.position_rx = now
            elif kind == "SYS_STATUS":
                if msg.battery_remaining >= 0:
                    v.battery_pct = int(msg.battery_remaining)
                if msg.voltage_battery != 65535:
                    v.voltage_v = msg.voltage_battery / 1000.0
            elif kind == "BATTERY_STATUS":
                if msg.battery_remaining >= 0:
                    v.battery_pct = int(msg.battery_remaining)
            elif kind == "EXTENDED_SYS_STATE":
                v.landed = _LANDED.get(int(msg.landed_state), "?")
            elif kind == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
                sev = SEVERITY[msg.severity] if 0 <= msg.severity < len(SEVERITY) else str(msg.severity)
                v.statustexts.append({"t": now, "severity": sev, "text": text.rstrip("\x00")})
                log.debug("vehicle %d: [%s] %s", sysid, sev, text)

    # --- sending --------------------------------------------------------------------------------

    def _heartbeat(self) -> None:
        with self._lock:
            addrs = [v.addr for v in self.vehicles.values()]
        for addr in addrs:
            with self._send_lock:
                self._sender.addr = addr
                self._out.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)

    def command(self, system_id: int, command: int, params: tuple = (), timeout_s: float = 1.5,
                retries: int = 1) -> str:
        """Send COMMAND_LONG and wait for its ACK: the MAV_RESULT name (ACCEPTED, DENIED, ...) or
        TIMEOUT; retransmitted like QGroundControl does when no ACK comes, and waited for longer while
        the vehicle says IN_PROGRESS. The same command to the same vehicle goes one at a time (an
        ACK does not say which of two it answers)."""
        key = (system_id, command)
        with self._lock:
            if system_id not in self.vehicles:
                raise KeyError(f"no vehicle with system id {system_id}")
            in_flight = self._command_locks.setdefault(key, threading.Lock())
        p = (list(params) + [0.0] * 7)[:7]
        with in_flight:
            with self._lock:
                addr = self.vehicles[system_id].addr
                event = self._acks[key] = threading.Event()
            try:
                for attempt in range(retries + 1):
                    with self._send_lock:
                        self._sender.addr = addr
                        self._out.command_long_send(system_id, M.MAV_COMP_ID_AUTOPILOT1, command, attempt, *p)
                    while event.wait(timeout_s):
                        with self._lock:
                            result = self._ack_results.pop(key)
                            event.clear()
                        if result != M.MAV_RESULT_IN_PROGRESS:
                            return _result_name(result)
                return "TIMEOUT"
            finally:
                with self._lock:
                    self._acks.pop(key, None)

    def hold(self, system_id: int) -> str:
        main, sub = PX4_HOLD
        return self.command(system_id, M.MAV_CMD_DO_SET_MODE,
                            (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub))

    def land(self, system_id: int) -> str:
        return self.command(system_id, M.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, math.nan))

    def snapshot(self, now: float | None = None) -> tuple[list[dict], dict]:
        now = time.time() if now is None else now
        with self._lock:
            return [v.to_dict(now) for v in sorted(self.vehicles.values(), key=lambda v: v.system_id)], \
                dict(self.counters)


def _result_name(result: int) -> str:
    names = M.enums["MAV_RESULT"]
    return names[result].name.removeprefix("MAV_RESULT_") if result in names else str(result)


def _finite3(a, b, c) -> tuple[float, float, float] | None:
    values = (float(a), float(b), float(c))
    return values if all(math.isfinite(x) for x in values) else None
