"""One MAVLink 2 link over UDP, as PX4 SITL runs them: a bound local port and a fixed remote port.

The link owns its socket (non-blocking), its pymavlink codec (which numbers, signs and parses
frames), its telemetry schedule (message id -> interval, settable by MAV_CMD_SET_MESSAGE_INTERVAL)
and its counters of what it received and rejected. It never raises on bad input: malformed
frames, bad signatures and unsigned messages (when signing is on) are counted and dropped.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import math
import socket
import time
from collections import Counter
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

MAX_DATAGRAMS_PER_POLL = 200  # bounds the work one poll can take, so a flood cannot stall physics...
MAX_POLL_S = 0.003            # ...and so does this much parsing (hostile bytes cost ~0.1 ms each)
MAGIC = (mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2)  # every datagram starts with a frame
SIGNING_EPOCH = 1420070400  # 2015-01-01T00:00:00Z
UNSIGNED_ALLOWED = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS})


def read_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file: 64 hex digits, or else a passphrase that is
    hashed with SHA-256 (as MAVProxy's ``signing setup`` does)."""
    text = Path(path).read_text().strip()
    if not text:
        raise ValueError(f"{path}: the signing key file is empty")
    try:
        key = bytes.fromhex(text)
        if len(key) == 32:
            return key
    except ValueError:
        pass
    return hashlib.sha256(text.encode()).digest()


class _Sender:
    """File-like object pymavlink writes packed frames to."""

    def __init__(self, link: Link):
        self._link = link

    def write(self, buf: bytes) -> None:
        self._link.transmit(buf)


class Link:
    """A MAVLink 2 UDP link.

    Args:
        name: for logs and counters ("offboard", "gcs").
        bind: local (host, port) to receive on.
        remote: (host, port) every message is sent to.
        system_id, component_id: our MAVLink address.
        default_rates_hz: message id -> stream rate when nothing else was asked.
        signing_key: when set, outgoing frames are signed and incoming unsigned ones rejected
            (except HEARTBEAT and RADIO_STATUS, as PX4 allows).
    """

    def __init__(self, name: str, bind: tuple[str, int], remote: tuple[str, int], system_id: int,
                 component_id: int, default_rates_hz: dict[int, float], signing_key: bytes | None = None):
        self.name = name
        self.bind = bind
        self.remote = remote
        self.counters: Counter[str] = Counter()
        self.mav = mavlink.MAVLink(_Sender(self), srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.link_id = 0
            self.mav.signing.sign_outgoing = True
            # The MAVLink 2 signing clock: 10 us units since 2015-01-01; peers drop older stamps.
            self.mav.signing.timestamp = int((time.time() - SIGNING_EPOCH) * 100_000)
            self.mav.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in UNSIGNED_ALLOWED
        self._defaults = {mid: _interval_us(hz) for mid, hz in default_rates_hz.items()}
        self.intervals_us: dict[int, int] = dict(self._defaults)  # -1 = off
        self._next_due_us: dict[int, int] = {mid: 0 for mid in self.intervals_us}
        self.sock: socket.socket | None = None
        self.heartbeat_sent_s = -math.inf  # monotonic wall time of the last HEARTBEAT sent
        self.cut = False  # an injected link loss (sitl.failures): nothing in or out, counted

    # --- socket -----------------------------------------------------------------------------

    def open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(self.bind)
        except OSError as e:
            sock.close()
            raise OSError(e.errno, f"{self.name} link: cannot bind udp {self.bind[0]}:{self.bind[1]}: "
                                   f"{e.strerror}") from None
        sock.setblocking(False)
        self.sock = sock

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def transmit(self, buf: bytes) -> None:
        if self.cut:
            self.counters["tx_cut"] += 1
            return
        try:
            self.sock.sendto(buf, self.remote)
            self.counters["tx_messages"] += 1
        except OSError as e:
            # Nobody listening (ECONNREFUSED) or a full buffer: telemetry is best effort.
            self.counters[f"tx_error_{errno.errorcode.get(e.errno, e.errno)}"] += 1

    def receive(self) -> list:
        """Every valid message waiting on the socket, bounded in count and parsing time (the rest
        waits for the next poll, or overflows the socket's buffer in a flood); bad frames are
        counted and dropped."""
        out = []
        end = time.perf_counter() + MAX_POLL_S
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                self.counters[f"rx_error_{errno.errorcode.get(e.errno, e.errno)}"] += 1
                break
            if self.cut:
                self.counters["rx_cut"] += 1
            else:
                out.extend(self._parse(data))
            if time.perf_counter() > end:
                break
        return out

    def _parse(self, data: bytes) -> list:
        if not data or data[0] not in MAGIC:  # garbage: not worth pymavlink's byte-by-byte scan
            self.counters["rx_malformed"] += 1
            return []
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception as e:  # noqa: BLE001 - pymavlink raises assorted errors on hostile bytes
            self.counters["rx_malformed"] += 1
            log.debug("%s: unparsable datagram: %s", self.name, e)
            msgs = []
        if self.mav.buf_len() > 0:
            # On UDP a datagram ends every frame: a partial frame left over is truncated, and must
            # not swallow the start of the next datagram.
            self.counters["rx_truncated"] += 1
            self._reset_parser()
        good = []
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                reason = str(getattr(msg, "reason", ""))
                self.counters["rx_rejected_signature" if "signature" in reason.lower() else "rx_malformed"] += 1
                continue
            if msg.get_type().startswith("UNKNOWN"):
                self.counters["rx_unknown_message"] += 1
                continue
            self.counters["rx_messages"] += 1
            good.append(msg)
        return good

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        self.mav.have_prefix_error = False

    # --- telemetry schedule -----------------------------------------------------------------

    def set_interval(self, msg_id: int, interval_us: int) -> None:
        """-1 disables, 0 restores the default, > 0 sets the period."""
        if interval_us == 0:
            interval_us = self._defaults.get(msg_id, -1)
        self.intervals_us[msg_id] = interval_us
        self._next_due_us[msg_id] = 0

    def due(self, t_us: int) -> list[int]:
        """Message ids whose next transmission is due at ``t_us``; advances their schedule."""
        out = []
        for msg_id, interval in self.intervals_us.items():
            if interval <= 0:
                continue
            due = self._next_due_us.get(msg_id, 0)
            if t_us >= due:
                out.append(msg_id)
                # Keep the nominal phase, but never queue a burst after a stall.
                nxt = due + interval
                self._next_due_us[msg_id] = nxt if nxt > t_us else t_us + interval
        return out

    def next_due_us(self) -> int | None:
        times = [self._next_due_us.get(m, 0) for m, i in self.intervals_us.items() if i > 0]
        return min(times) if times else None


def _interval_us(rate_hz: float) -> int:
    return -1 if rate_hz <= 0 else int(round(1e6 / rate_hz))
