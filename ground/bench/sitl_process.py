"""`cmpc bench --only sitl`: the `cmpc sitl` process's telemetry timing and the speed-up it sustains."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from ground.bench.section import Section, Size
from ground.launch import CMPC, Sitl
from ground.ports import free_udp_ports
from sitl.config import VehicleConfig

START_TIMEOUT_S = 30.0


def _listen_local_position(port: int, seconds: float) -> list[tuple[float, int]]:
    """(arrival wall time, time_boot_ms) of every LOCAL_POSITION_NED arriving on ``port`` for
    ``seconds`` from the first (the process's start-up, up to START_TIMEOUT_S, is not counted)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.05)
    mav = mavlink.MAVLink(None, 255, 190)
    out = []
    end = time.monotonic() + START_TIMEOUT_S
    try:
        while time.monotonic() < end:
            try:
                data = sock.recv(65535)
            except TimeoutError:
                continue
            now = time.monotonic()
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "LOCAL_POSITION_NED":
                    if not out:
                        end = now + seconds
                    out.append((now, m.time_boot_ms))
    finally:
        sock.close()
    return out


def _sitl(speed: float, listen_s: float) -> tuple[list[tuple[float, int]], str]:
    offboard, offboard_bind, gcs, gcs_bind = free_udp_ports(4)
    cmd = [*CMPC, *Sitl((0.0, 0.0, -10.0), offboard, offboard_bind, gcs, gcs_bind, speed=speed).argv()]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        samples = _listen_local_position(offboard, listen_s)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    settled = samples[0][0] + 1.0 if samples else 0.0
    kept = [x for x in samples if x[0] >= settled]  # the first second is start-up
    if len(kept) < 2:
        raise RuntimeError(f"cmpc sitl --speed {speed:g}: {len(samples)} LOCAL_POSITION_NED in {listen_s:g} s "
                           f"(rc {proc.returncode}): {err.strip()[-300:]}")
    return kept, err


def bench_sitl(cfg: VehicleConfig, size: Size) -> Section:
    """Telemetry timing of the `cmpc sitl` process, and the speed-up it sustains."""
    s = Section("sitl process: LOCAL_POSITION_NED at 50 Hz on the offboard link; --speed")
    samples, _ = _sitl(1.0, size.pick(16.0, 5.0, 5.0))
    periods_ms = np.diff([t for t, _ in samples]) * 1e3
    nominal = 20.0
    s.add("lpn_period_p50_ms", "period p50 (ms, nominal 20)", float(np.percentile(periods_ms, 50)), "{:.2f}")
    s.add("lpn_period_p99_ms", "period p99 (ms)", float(np.percentile(periods_ms, 99)), "{:.2f}")
    jitter = np.abs(periods_ms - nominal)
    s.add("lpn_jitter_p50_ms", "|period - nominal| p50 (ms)", float(np.percentile(jitter, 50)), "{:.2f}")
    s.add("lpn_jitter_p99_ms", "|period - nominal| p99 (ms)", float(np.percentile(jitter, 99)), "{:.2f}")
    s.add("lpn_p99_over_nominal", "ratio: period p99 / nominal", float(np.percentile(periods_ms, 99)) / nominal,
          "{:.2f}")
    best = 0.0
    for speed in size.pick((5.0, 10.0, 20.0, 35.0, 50.0, 75.0, 100.0), (5.0, 10.0, 20.0, 50.0), (10.0,)):
        samples, err = _sitl(speed, size.pick(5.0, 3.0))
        wall = samples[-1][0] - samples[0][0]
        achieved = (samples[-1][1] - samples[0][1]) / 1000.0 / wall
        lag = re.search(r"lag_events (\d+)", err)
        s.add(f"speed_{speed:g}_achieved", f"--speed {speed:g}: achieved x real time (lag events "
              f"{lag.group(1) if lag else 0})", achieved, "{:.1f}")
        if achieved >= 0.95 * speed:
            best = speed
    s.add("speed_max_held", "highest --speed held within 5%", best, "{:g}")
    return s
