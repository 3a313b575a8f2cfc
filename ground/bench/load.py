"""`cmpc bench load`: the vehicle's heartbeat and telemetry schedule with both cores busy.

`cmpc sitl` is measured as a ground station sees it, idle and then with one busy process per core,
with and without a flood of hostile MAVLink at both links (frames that start like MAVLink 2, so
each costs a full parse). Arrival times are the kernel's receive time stamps (``SO_TIMESTAMPNS``),
so the listening process's own scheduling under the load does not enter the figures.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import struct
import subprocess
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from ground.bench.section import Section, Size
from ground.launch import CMPC, Sitl
from ground.ports import free_udp_ports
from ground.soak.faults import cpu_load, mavlink_flood

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; Python names it only on some builds
STARTUP_S = 60.0  # at most, for the vehicle's first HEARTBEAT
GCS_LPN_PERIOD_S = 1 / 30  # LOCAL_POSITION_NED on the GCS link (sitl.mavlink_endpoint.GCS_RATES_HZ)


def _listen(sock: socket.socket, seconds: float, until_heard: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Kernel arrival times (s) of every HEARTBEAT and LOCAL_POSITION_NED on ``sock`` for ``seconds``
    (``until_heard``: or until the first HEARTBEAT)."""
    mav = mavlink.MAVLink(None, 255, 190)
    mav.robust_parsing = True
    arrivals: dict[str, list[float]] = {"HEARTBEAT": [], "LOCAL_POSITION_NED": []}
    end = time.monotonic() + seconds
    while time.monotonic() < end and not (until_heard and arrivals["HEARTBEAT"]):
        try:
            data, anc, _, _ = sock.recvmsg(65535, 256)
        except TimeoutError:
            continue
        stamp = next((struct.unpack("qq", d[:16]) for lvl, typ, d in anc if typ == SO_TIMESTAMPNS), None)
        t = stamp[0] + stamp[1] * 1e-9 if stamp else time.time()
        for m in mav.parse_buffer(data) or []:
            if m.get_type() in arrivals:
                arrivals[m.get_type()].append(t)
    return np.array(arrivals["HEARTBEAT"]), np.array(arrivals["LOCAL_POSITION_NED"])


def _measure(busy: int, flood: bool, seconds: float) -> tuple[float, float, int]:
    """(heartbeat max gap s, LOCAL_POSITION_NED period p99 s, lag events) over ``seconds``."""
    offboard, offboard_bind, gcs, gcs_bind = free_udp_ports(4)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", gcs))
    sock.settimeout(0.05)
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    sitl = subprocess.Popen([*CMPC, *Sitl((0.0, 0.0, -10.0), offboard, offboard_bind, gcs, gcs_bind).argv()],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    others = cpu_load(busy)
    try:
        _listen(sock, STARTUP_S, until_heard=True)  # start-up: as long as a loaded machine takes
        _listen(sock, 1.0)
        if flood:
            others.append(mavlink_flood([gcs_bind, offboard_bind], seconds))
        hb, lpn = _listen(sock, seconds)
    finally:
        for p in others:
            p.kill()
        sitl.send_signal(signal.SIGTERM)
        _, err = sitl.communicate(timeout=10)
        for p in others:
            p.wait()
        sock.close()
    lag = re.search(r"lag_events (\d+)", err)
    return (float(np.diff(hb).max()) if len(hb) > 1 else float("inf"),
            float(np.percentile(np.diff(lpn), 99)) if len(lpn) > 1 else float("inf"), int(lag.group(1)) if lag else 0)


def bench_load(cfg, size: Size) -> Section:
    cores = os.cpu_count() or 1
    s = Section(f"load: cmpc sitl's HEARTBEAT and LOCAL_POSITION_NED at a GCS, {cores} busy processes "
                f"(one a core), hostile MAVLink at both links")
    seconds = size.pick(20.0, 8.0, 2.0)
    for key, label, busy, flood in (("idle", "idle", 0, False), ("busy", "cores busy", cores, False),
                                    ("flood", "cores busy + flood", cores, True)):
        gap, p99, lag = _measure(busy, flood, seconds)
        s.add(f"{key}_heartbeat_max_gap_s", f"{label}: heartbeat max gap s (target <= 1.5)", gap, "{:.3f}")
        s.add(f"{key}_lpn_p99_over_period", f"{label}: LOCAL_POSITION_NED period p99 / nominal 33 ms "
              f"(target <= 2; lag events {lag})", p99 / GCS_LPN_PERIOD_S, "{:.2f}")
    return s
