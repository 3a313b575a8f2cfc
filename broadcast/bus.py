"""The Zenoh bus of one process: a session, publishers declared once, subscribers with callbacks.

Zenoh 1.x has no asyncio API: subscriber callbacks run on Zenoh's own threads, so they must only
hand data over (e.g. to a track table, which locks). Multicast scouting and shared memory are
forced off whatever the configuration file says: nothing is sent to a multicast address, and no
receiver keeps a dead sender's shared-memory pool mapped (Zenoh 1.10 does; docs/decisions.md).
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from broadcast import wire
from configschema import CONFIG_DIR

log = logging.getLogger(__name__)
DEFAULT_ZENOH_CONFIG = CONFIG_DIR / "zenoh.json5"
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
    cfg.insert_json5("transport/shared_memory/enabled", "false")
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
