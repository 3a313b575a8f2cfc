"""A minimal pymavlink ground station on a loopback UDP port, as QGroundControl listens on 14550."""

from __future__ import annotations

import socket
import struct
import threading
import time

from pymavlink.dialects.v20 import common as mavlink


class _Out:
    def __init__(self, gcs):
        self.gcs = gcs

    def write(self, buf):
        if self.gcs.vehicle_addr is not None:
            self.gcs.sock.sendto(buf, self.gcs.vehicle_addr)


class GroundStation:
    """Listens on ``port`` in a background thread that timestamps every message on arrival;
    replies to wherever the vehicle's packets come from."""

    def __init__(self, port: int, system_id: int = 255, signing_key: bytes | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(_Out(self), srcSystem=system_id, srcComponent=190)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 1
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100000)
        self.vehicle_addr = None
        self.received: list = []
        self._lock = threading.Lock()
        self._running = True
        self._thread = threading.Thread(target=self._reader, daemon=True)
        self._thread.start()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._running = False
        self._thread.join(timeout=2.0)
        self.sock.close()

    @property
    def statustexts(self) -> list[str]:
        with self._lock:
            return [m.text for m in self.received if m.get_type() == "STATUSTEXT"]

    def _reader(self) -> None:
        while self._running:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            now = time.monotonic()
            self.vehicle_addr = addr
            msgs = [m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
            for m in msgs:
                m.received_at = now
            with self._lock:
                self.received.extend(msgs)

    def wait(self, predicate, timeout_s: float, what: str, since: float | None = None):
        """The first message received at or after ``since`` (default: now) that satisfies ``predicate``."""
        since = time.monotonic() if since is None else since
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                found = next((m for m in self.received if m.received_at >= since and predicate(m)), None)
            if found is not None:
                return found
            if time.monotonic() >= deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
            time.sleep(0.01)

    def wait_type(self, mtype: str, timeout_s: float = 5.0, predicate=lambda m: True, since=None):
        return self.wait(lambda m: m.get_type() == mtype and predicate(m), timeout_s, mtype, since)

    def wait_heartbeat(self, timeout_s: float = 10.0):
        return self.wait_type("HEARTBEAT", timeout_s, since=0.0)

    def wait_mode(self, main: int, sub: int = 0, timeout_s: float = 5.0, since=None):
        custom = (main << 16) | (sub << 24)
        return self.wait_type("HEARTBEAT", timeout_s, lambda m: m.custom_mode == custom, since)

    def command(self, command: int, *params: float, target_system: int = 1, timeout_s: float = 3.0) -> int:
        p = (list(params) + [0.0] * 7)[:7]
        since = time.monotonic()
        self.mav.command_long_send(target_system, 1, command, 0, *p)
        ack = self.wait_type("COMMAND_ACK", timeout_s, lambda m: m.command == command, since)
        return ack.result

    def param_read(self, name: str, timeout_s: float = 3.0):
        since = time.monotonic()
        self.mav.param_request_read_send(1, 1, name.encode(), -1)
        return self.wait(lambda m: m.get_type() in ("PARAM_VALUE", "PARAM_ERROR") and m.param_id == name,
                         timeout_s, f"param {name}", since)

    def param_set(self, name: str, value: float, param_type: int = mavlink.MAV_PARAM_TYPE_REAL32,
                  timeout_s: float = 3.0):
        since = time.monotonic()
        self.mav.param_set_send(1, 1, name.encode(), value, param_type)
        return self.wait(lambda m: m.get_type() in ("PARAM_VALUE", "PARAM_ERROR") and m.param_id == name,
                         timeout_s, f"param {name} set", since)


def int_from_param(value: float) -> int:
    """Decode PX4's byte-wise integer parameter encoding."""
    return struct.unpack("<i", struct.pack("<f", value))[0]
