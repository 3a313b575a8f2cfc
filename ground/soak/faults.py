"""Link faults between the real processes: seeded UDP and TCP relays on loopback.

This kernel has no ``netem`` qdisc, so faults are made in the path: a process is pointed at a
relay through its existing address options (``cmpc sitl --offboard-port``, ``--zenoh-connect``),
and the relay forwards to the real peer, losing, delaying, duplicating, reordering, stalling or
resetting as its :class:`LinkFaults` say. The faults can change while the relay runs (a soak's
schedule switches them on and off). Everything is counted; queues are bounded; only loopback
addresses are accepted.

UDP (MAVLink): the relay listens on ``listen`` for one side (the vehicle sends its telemetry there)
and forwards to ``target`` (e.g. MAVSDK's ``udpin`` port) from a socket of its own; replies to that
socket go back to wherever the first side last sent from. Loss, delay and jitter, duplication and
reordering act on each datagram, in both directions, from one seeded generator.

TCP (Zenoh): each connection accepted on ``listen`` is joined to a new one to ``target``; bytes are
passed on in both directions after the delay; a stall holds them (the connection stays open, as a
frozen peer's would, until a backlog of MAX_BACKLOG_BYTES cuts it); a FIN is passed on after the
bytes before it, and the other direction carries on until its own (a half-close); a peer's RST
resets the other side; a reset closes every connection with an RST (SO_LINGER 0) and refuses new
ones for as long as asked.
"""

from __future__ import annotations

import heapq
import ipaddress
import random
import selectors
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass

MAX_QUEUED = 4096        # datagrams waiting for their release time; more are dropped, counted
MAX_BACKLOG_BYTES = 4 << 20  # bytes a TCP direction may hold back; past it the connection is cut, counted
MAX_CONNECTIONS = 64     # TCP connections one relay carries at once
CHUNK = 65536
REORDER_HOLD_S = 0.03    # a reordered datagram is held this much longer: the next ones overtake it


@dataclass(frozen=True)
class LinkFaults:
    """What a relay does to what passes through it (probabilities in [0, 1], times in seconds)."""

    loss: float = 0.0        # each datagram is dropped with this probability (UDP)
    delay_s: float = 0.0     # every datagram or chunk is held this long...
    jitter_s: float = 0.0    # ...plus a uniform draw in [0, jitter_s) (UDP; reorders when large)
    duplicate: float = 0.0   # each datagram is sent twice with this probability (UDP)
    reorder: float = 0.0     # each datagram is held back REORDER_HOLD_S with this probability (UDP)
    stalled: bool = False    # nothing is passed on (held for later, bounded) while set

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {v}")
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not 0.0 <= v <= 60.0:
                raise ValueError(f"{name} must be within [0, 60] s, got {v}")


NONE = LinkFaults()


def loopback(addr: tuple[str, int], what: str) -> tuple[str, int]:
    """``addr`` if it is a loopback (host, port); ValueError otherwise: a relay never leaves the machine."""
    host, port = addr
    try:
        ok = ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = False
    if not ok or not 0 <= int(port) <= 65535:
        raise ValueError(f"{what}: {host}:{port} is not a loopback address (127.0.0.0/8)")
    return host, int(port)


class _Relay:
    """A relay's thread, faults and counters."""

    def __init__(self, seed: int, faults: LinkFaults):
        self.faults = faults
        self.counters: Counter[str] = Counter()
        self._rng = random.Random(seed)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)
        self._lock = threading.Lock()

    def set_faults(self, faults: LinkFaults) -> None:
        self.faults = faults

    def start(self):
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.ident is None:  # never started: its sockets are closed here, not by its loop
            for sock in self._sockets():
                sock.close()
            return
        self._thread.join(timeout=5.0)

    def _sockets(self) -> list[socket.socket]:
        raise NotImplementedError

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        raise NotImplementedError


class UdpRelay(_Relay):
    """A UDP relay: ``listen`` (host, port) faces one side, ``target`` is the other side's address."""

    def __init__(self, listen: tuple[str, int], target: tuple[str, int], seed: int = 0, faults: LinkFaults = NONE,
                 tap=None):
        """``tap(data)``, if given, sees every datagram from the ``listen`` side as it arrives, before
        any fault (in the relay's thread): an observer on the link."""
        super().__init__(seed, faults)
        self.tap = tap
        self.listen, self.target = loopback(listen, "listen"), loopback(target, "target")
        self._near = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._far = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._near.bind(self.listen)
            self._far.bind((self.target[0], 0))
        except OSError:
            self._near.close()
            self._far.close()
            raise
        self._near.setblocking(False)
        self._far.setblocking(False)
        self.listen = self._near.getsockname()
        self._near_peer: tuple[str, int] | None = None
        self._queue: list[tuple[float, int, socket.socket, bytes, tuple]] = []
        self._seq = 0

    def _sockets(self) -> list[socket.socket]:
        return [self._near, self._far]

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._near, selectors.EVENT_READ, "near")
        sel.register(self._far, selectors.EVENT_READ, "far")
        try:
            while not self._stop.is_set():
                due = self._queue[0][0] - time.monotonic() if self._queue and not self.faults.stalled else 0.05
                timeout = max(0.0, min(0.05, due))
                for key, _ in sel.select(timeout):
                    self._receive(key.fileobj, key.data)
                self._release()
        finally:
            sel.close()
            self._near.close()
            self._far.close()

    def _receive(self, sock: socket.socket, side: str) -> None:
        for _ in range(256):
            try:
                data, src = sock.recvfrom(CHUNK)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ECONNREFUSED from an earlier send: nothing to read
                self.counters["rx_error"] += 1
                return
            if side == "near":
                self._near_peer = src
                if self.tap is not None:
                    try:
                        self.tap(data)
                    except Exception:  # noqa: BLE001 - an observer's bug must not cut the link it watches
                        self.counters["tap_error"] += 1
                self._pass(self._far, data, self.target)
            elif self._near_peer is not None:
                self._pass(self._near, data, self._near_peer)
            else:
                self.counters["dropped_no_peer"] += 1

    def _pass(self, out: socket.socket, data: bytes, dst: tuple) -> None:
        f, rng = self.faults, self._rng
        self.counters["received"] += 1
        if f.loss and rng.random() < f.loss:
            self.counters["lost"] += 1
            return
        copies = 2 if f.duplicate and rng.random() < f.duplicate else 1
        self.counters["duplicated"] += copies - 1
        held = f.reorder and rng.random() < f.reorder
        self.counters["reordered"] += held
        for _ in range(copies):
            if len(self._queue) >= MAX_QUEUED:
                self.counters["overflow"] += 1
                continue
            release = (time.monotonic() + f.delay_s + (rng.random() * f.jitter_s if f.jitter_s else 0.0)
                       + (REORDER_HOLD_S if held else 0.0))
            self._seq += 1
            heapq.heappush(self._queue, (release, self._seq, out, data, dst))

    def _release(self) -> None:
        now = time.monotonic()
        if self.faults.stalled:
            return
        while self._queue and self._queue[0][0] <= now:
            _, _, out, data, dst = heapq.heappop(self._queue)
            try:
                out.sendto(data, dst)
                self.counters["forwarded"] += 1
            except OSError:
                self.counters["tx_error"] += 1


class TcpRelay(_Relay):
    """A TCP relay: connections accepted on ``listen`` are joined to ``target``."""

    def __init__(self, listen: tuple[str, int], target: tuple[str, int], seed: int = 0, faults: LinkFaults = NONE):
        super().__init__(seed, faults)
        self.listen, self.target = loopback(listen, "listen"), loopback(target, "target")
        self._server = socket.socket()
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._server.bind(self.listen)
        except OSError:
            self._server.close()
            raise
        self._server.listen(16)
        self._server.setblocking(False)
        self.listen = self._server.getsockname()
        self._pairs: dict[socket.socket, socket.socket] = {}
        # per destination, in order: (release time, bytes), or (release time, None): its source's FIN
        self._pending: dict[socket.socket, list[tuple[float, bytes | None]]] = {}
        self._backlog: dict[socket.socket, int] = {}  # bytes held for each destination
        self._shut: set[socket.socket] = set()         # destinations their source's FIN was passed to
        self._reset_requested = False
        self._refuse_until = 0.0

    def reset(self, refuse_s: float = 0.0) -> None:
        """Close every connection with an RST now, and refuse new ones for ``refuse_s``."""
        with self._lock:
            self._reset_requested = True
            self._refuse_until = time.monotonic() + refuse_s

    def _sockets(self) -> list[socket.socket]:
        return [self._server]

    @property
    def connections(self) -> int:
        return len(self._pairs) // 2

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._server, selectors.EVENT_READ, None)
        try:
            while not self._stop.is_set():
                with self._lock:
                    reset, self._reset_requested = self._reset_requested, False
                if reset:
                    self._close_all(sel, rst=True)
                    self.counters["resets"] += 1
                for key, _ in sel.select(0.01):
                    if key.fileobj is self._server:
                        self._accept(sel)
                    else:
                        self._read(sel, key.fileobj)
                self._flush(sel)
        finally:
            self._close_all(sel, rst=False)
            sel.close()
            self._server.close()

    def _accept(self, sel) -> None:
        try:
            near, _ = self._server.accept()
        except OSError:
            return
        if time.monotonic() < self._refuse_until or len(self._pairs) // 2 >= MAX_CONNECTIONS:
            self.counters["refused"] += 1
            _abort(near)
            return
        far = socket.socket()
        far.settimeout(1.0)
        try:
            far.connect(self.target)
        except OSError:
            self.counters["upstream_unreachable"] += 1
            _abort(near)
            far.close()
            return
        for s in (near, far):
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sel.register(s, selectors.EVENT_READ, None)
            self._pending[s], self._backlog[s] = [], 0
        self._pairs[near], self._pairs[far] = far, near
        self.counters["accepted"] += 1

    def _read(self, sel, sock: socket.socket) -> None:
        try:
            data = sock.recv(CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # reset by its peer: so is the other side
            self._close_pair(sel, sock, rst=True)
            return
        dst = self._pairs[sock]
        if not data:  # a FIN: passed on after what is held for dst (a half-close; the other way goes on)
            sel.unregister(sock)
            self._pending[dst].append((time.monotonic() + self.faults.delay_s, None))
            return
        if self._backlog[dst] + len(data) > MAX_BACKLOG_BYTES:
            self.counters["overflow"] += 1  # a stalled peer's backlog: the connection is cut
            self._close_pair(sel, sock, rst=True)
            return
        self._pending[dst].append((time.monotonic() + self.faults.delay_s, data))
        self._backlog[dst] += len(data)
        self.counters["bytes_in"] += len(data)

    def _flush(self, sel) -> None:
        if self.faults.stalled:
            return
        now = time.monotonic()
        for dst, queue in list(self._pending.items()):
            if dst not in self._pending:
                continue  # closed with its pair in this pass
            while queue and queue[0][0] <= now:
                release, data = queue[0]
                if data is None:
                    queue.pop(0)
                    self._pass_fin(sel, dst)
                    break
                try:
                    sent = dst.send(data)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    self._close_pair(sel, dst, rst=False)
                    break
                self.counters["bytes_out"] += sent
                self._backlog[dst] -= sent
                if sent < len(data):
                    queue[0] = (release, data[sent:])
                    break
                queue.pop(0)

    def _pass_fin(self, sel, dst: socket.socket) -> None:
        """Shut ``dst``'s sending side; once both ways are shut, the pair is closed."""
        try:
            dst.shutdown(socket.SHUT_WR)
        except OSError:
            self._close_pair(sel, dst, rst=False)
            return
        self._shut.add(dst)
        if self._pairs.get(dst) in self._shut:
            self._close_pair(sel, dst, rst=False)

    def _close_pair(self, sel, sock: socket.socket, rst: bool) -> None:
        other = self._pairs.pop(sock, None)
        for s in (sock, other):
            if s is None:
                continue
            self._pairs.pop(s, None)
            self._pending.pop(s, None)
            self._backlog.pop(s, None)
            self._shut.discard(s)
            try:
                sel.unregister(s)
            except (KeyError, ValueError):
                pass
            _abort(s) if rst else s.close()

    def _close_all(self, sel, rst: bool) -> None:
        for s in list(self._pairs):
            self._close_pair(sel, s, rst)


def _abort(sock: socket.socket) -> None:
    """Close with an RST, as a crashed peer or a middlebox reset would."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    except OSError:
        pass
    sock.close()



# Process and input faults that need another process: Python busy loops and a hostile MAVLink sender.
_BUSY = "while True: pass"
_MAVLINK_FLOOD = """\
import random, socket, sys, time
r, o = random.Random(int(sys.argv[1])), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
ports, end = [int(p) for p in sys.argv[3:]], time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    for port in ports:
        o.sendto(b"\\xfd" + r.randbytes(r.randint(8, 279)), ("127.0.0.1", port))
"""


def cpu_load(n: int) -> list[subprocess.Popen]:
    """``n`` processes that keep a core busy each, until killed."""
    return [subprocess.Popen([sys.executable, "-c", _BUSY]) for _ in range(n)]


def mavlink_flood(ports: list[int], seconds: float, seed: int = 0) -> subprocess.Popen:
    """A process sending hostile MAVLink (frames that start like MAVLink 2, so each costs a full
    parse) to each UDP port on 127.0.0.1 as fast as it can for ``seconds``."""
    return subprocess.Popen([sys.executable, "-c", _MAVLINK_FLOOD, str(seed), str(seconds), *map(str, ports)])
