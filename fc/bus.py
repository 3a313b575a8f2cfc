"""The Zenoh bus of one process: a session, publishers declared once, subscribers with callbacks.

Zenoh 1.x has no asyncio API: subscriber callbacks run on Zenoh's own threads, so they must only
hand data over (e.g. to :class:`fc.tracks.TrackTable`, which locks). Multicast scouting is forced
off whatever the configuration file says.
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from fc import wire
from fc.frames import Origin, ned_to_geodetic

log = logging.getLogger(__name__)
DEFAULT_ZENOH_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "zenoh.json5"
CONNECT_WAIT_S = 3.0
ENDPOINT = re.compile(r"^(tcp|udp|quic|tls)/[^\s/]+:\d{1,5}$")


def check_endpoint(ep: str) -> str:
    if not isinstance(ep, str) or not ENDPOINT.match(ep):
        raise ValueError(f"a Zenoh endpoint looks like tcp/127.0.0.1:7447, got {ep!r}")
    return ep


def zenoh_config(mode: str = "peer", connect: list[str] | None = None, listen: list[str] | None = None,
                 path: str | Path | None = None) -> zenoh.Config:
    """The configuration file (default ``configs/zenoh.json5``) with endpoint overrides applied."""
    path = Path(path) if path else DEFAULT_ZENOH_CONFIG
    try:
        cfg = zenoh.Config.from_file(str(path))
    except Exception as e:  # noqa: BLE001 - zenoh raises its own error types
        raise ValueError(f"{path}: not a usable Zenoh configuration: {e}") from None
    cfg.insert_json5("mode", json.dumps(mode))
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


class ZenohBus:
    """Construct, then :meth:`open`; :meth:`close` undeclares everything and closes the session."""

    def __init__(self, ns: str, mode: str = "peer", connect: list[str] | None = None,
                 listen: list[str] | None = None, config_path: str | Path | None = None):
        self.ns = wire.check_ns(ns)
        self.mode = mode
        self._config = zenoh_config(mode, connect, listen, config_path)
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list = []

    def open(self, connect_wait_s: float = CONNECT_WAIT_S) -> ZenohBus:
        """Open the session; a peer then waits (at most ``connect_wait_s``) until it is connected to
        a router or peer, so that what it publishes first is not lost for certain."""
        try:
            self._session = zenoh.open(self._config)
        except Exception as e:  # noqa: BLE001
            raise OSError(f"cannot open the Zenoh session: {e}") from None
        if self.mode == "peer":
            deadline = time.monotonic() + connect_wait_s
            info = self._session.info
            while not (list(info.routers_zid()) or list(info.peers_zid())) and time.monotonic() < deadline:
                time.sleep(0.01)
            if not (list(info.routers_zid()) or list(info.peers_zid())):
                log.warning("Zenoh: not connected to any router or peer yet (publishing anyway)")
        return self

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        self._subscribers.clear()
        self._publishers.clear()
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> ZenohBus:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def put(self, key: str, payload: bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self._session.declare_publisher(key)
        pub.put(payload)

    def subscribe(self, selector: str, on_sample: Callable[[str, bytes], None]) -> None:
        """``on_sample(key, payload)`` for every sample; it runs on a Zenoh thread."""

        def callback(sample: zenoh.Sample) -> None:
            try:
                on_sample(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # noqa: BLE001 - a bad sample must never kill Zenoh's thread
                log.exception("error handling a sample on %s", sample.key_expr)

        self._subscribers.append(self._session.declare_subscriber(selector, callback))


class OwnshipBroadcaster:
    """Publishes our own state as every aircraft does, at most ``rate_hz`` times a second."""

    def __init__(self, bus: ZenohBus, own_id: str, origin: Origin, radius_m: float, rate_hz: float = 20.0,
                 fleet_key: bytes | None = None):
        self.bus, self.id, self.origin, self.radius_m = bus, wire.check_id(own_id), origin, radius_m
        self.period_us = int(1e6 / rate_hz)
        self.fleet_key = fleet_key
        self.key = wire.traffic_key(bus.ns, own_id)
        self.seq = 0
        self._last_us: int | None = None

    def maybe_publish(self, t_us: int, pos_ned_m, vel_ned_m_s) -> bool:
        if self._last_us is not None and (t_us - self._last_us < self.period_us or t_us <= self._last_us):
            return False
        lat, lon, alt = ned_to_geodetic(pos_ned_m, self.origin)
        state = wire.TrafficState(self.id, int(t_us), lat, lon, alt, tuple(float(v) for v in vel_ned_m_s),
                                  self.radius_m, 0.5, 0.8, 0.2, self.seq)
        self.bus.put(self.key, state.encode(self.fleet_key))
        self.seq += 1
        self._last_us = t_us
        return True
