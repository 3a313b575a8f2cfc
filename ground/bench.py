"""`cmpc bench`: benchmarks that print ratios measured side by side in one run.

Each section measures our implementation next to a reference on the same machine, in the same
process, so the ratios mean something even when absolute times vary with load.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from scipy.integrate import solve_ivp

from ground.ports import free_udp_ports
from sitl import dynamics
from sitl.config import VehicleConfig, load_vehicle_config
from sitl.vehicle import Vehicle


@dataclass
class Section:
    title: str
    rows: list[tuple[str, str]] = field(default_factory=list)
    values: dict[str, float] = field(default_factory=dict)

    def add(self, key: str, label: str, value: float, fmt: str) -> None:
        self.values[key] = value
        self.rows.append((label, fmt.format(value)))


def _timed(fn: Callable[[], None]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def bench_physics(cfg: VehicleConfig, quick: bool) -> Section:
    """Real-time factor of the fixed-step core against a per-step ``solve_ivp`` of the same model."""
    s = Section(f"physics: one vehicle at {cfg.simulation.physics_rate_hz} Hz")
    rate = cfg.simulation.physics_rate_hz
    dt = cfg.physics_dt_s
    p = dynamics.param_vector(cfg)
    hover_w = np.full(4, np.sqrt(cfg.hover_thrust) * cfg.rotor_speed_max_rad_s)
    x0 = dynamics.initial_state([0.0, 0.0, -10.0], rotor_speed_rad_s=hover_w[0])
    sim_s = 5.0 if quick else 30.0
    ivp_s = 0.5 if quick else 2.0

    def vehicle(mode: str) -> Vehicle:
        v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
        if mode == "attitude":
            v.set_attitude_target([1.0, 0.0, 0.0, 0.0], cfg.hover_thrust)
        v.step(rate)  # compile and settle outside the timing
        return v

    v = vehicle("attitude")
    rtf_batch = sim_s / _timed(lambda: v.step(int(sim_s * rate)))
    v = vehicle("attitude")

    def one_by_one() -> None:
        for _ in range(int(sim_s * rate)):
            v.step(1)

    rtf_single = sim_s / _timed(one_by_one)
    v = vehicle("position")
    rtf_position = sim_s / _timed(lambda: v.step(int(sim_s * rate)))

    # The bare model, no controller: our RK4 kernel and solve_ivp on the same derivative.
    dynamics.rk4_step(x0, hover_w, p, dt)

    def rk4_loop() -> None:
        x = x0
        for _ in range(int(sim_s * rate)):
            x, _ = dynamics.rk4_step(x, hover_w, p, dt)

    rtf_rk4 = sim_s / _timed(rk4_loop)

    def ivp_loop() -> None:
        x = x0
        for _ in range(int(ivp_s * rate)):
            x = solve_ivp(lambda _t, y: dynamics.derivative(y, hover_w, p), (0.0, dt), x).y[:, -1]

    rtf_ivp = ivp_s / _timed(ivp_loop)

    s.add("rtf_core_batch", "fixed-step core + inner loop, batched steps (x real time)", rtf_batch, "{:.0f}")
    s.add("rtf_core_single", "fixed-step core + inner loop, one step per call (x real time)", rtf_single,
          "{:.0f}")
    s.add("rtf_core_position", "  ... in position hold (100 Hz hold controller) (x real time)", rtf_position,
          "{:.0f}")
    s.add("rtf_rk4_model", "bare model, our RK4 step per call (x real time)", rtf_rk4, "{:.0f}")
    s.add("rtf_solve_ivp_model", "bare model, scipy solve_ivp per step (x real time)", rtf_ivp, "{:.2f}")
    s.add("ratio_rk4_vs_solve_ivp", "ratio: our RK4 step / solve_ivp step", rtf_rk4 / rtf_ivp, "{:.0f}x")
    s.add("ratio_core_single_vs_solve_ivp", "ratio: closed-loop core (one step per call) / solve_ivp",
          rtf_single / rtf_ivp, "{:.0f}x")
    s.rows.append(("target", "core >= 200x real time"))
    return s


def _listen_local_position(port: int, seconds: float) -> list[tuple[float, int]]:
    """(arrival wall time, time_boot_ms) of every LOCAL_POSITION_NED arriving on ``port``."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.05)
    mav = mavlink.MAVLink(None, 255, 190)
    out = []
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            try:
                data = sock.recv(65535)
            except TimeoutError:
                continue
            now = time.monotonic()
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "LOCAL_POSITION_NED":
                    out.append((now, m.time_boot_ms))
    finally:
        sock.close()
    return out


def _sitl(speed: float, listen_s: float) -> tuple[list[tuple[float, int]], str]:
    offboard, offboard_bind, gcs, gcs_bind = free_udp_ports(4)
    cmd = [sys.executable, "-m", "ground.cli", "sitl", "--airborne", "--spawn", "0,0,-10", "--speed", str(speed),
           "--offboard-port", str(offboard), "--offboard-bind-port", str(offboard_bind),
           "--gcs-port", str(gcs), "--gcs-bind-port", str(gcs_bind)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        samples = _listen_local_position(offboard, listen_s)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    settled = samples[0][0] + 1.0 if samples else 0.0
    return [x for x in samples if x[0] >= settled], err  # the first second is start-up


def bench_sitl(cfg: VehicleConfig, quick: bool) -> Section:
    """Telemetry timing of the `cmpc sitl` process, and the speed-up it sustains."""
    s = Section("sitl process: LOCAL_POSITION_NED at 50 Hz on the offboard link; --speed")
    samples, _ = _sitl(1.0, 5.0 if quick else 16.0)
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
    for speed in (5.0, 10.0, 20.0, 50.0) if quick else (5.0, 10.0, 20.0, 35.0, 50.0, 75.0, 100.0):
        samples, err = _sitl(speed, 3.0 if quick else 5.0)
        wall = samples[-1][0] - samples[0][0]
        achieved = (samples[-1][1] - samples[0][1]) / 1000.0 / wall
        lag = re.search(r"lag_events (\d+)", err)
        s.add(f"speed_{speed:g}_achieved", f"--speed {speed:g}: achieved x real time (lag events "
              f"{lag.group(1) if lag else 0})", achieved, "{:.1f}")
        if achieved >= 0.95 * speed:
            best = speed
    s.add("speed_max_held", "highest --speed held within 5%", best, "{:g}")
    return s


SECTIONS: dict[str, Callable[[VehicleConfig, bool], Section]] = {
    "physics": bench_physics,
    "sitl": bench_sitl,
}


def run(only: list[str] | None, quick: bool, json_path: str | None, out=print) -> dict:
    cfg = load_vehicle_config()
    results = {}
    for name, fn in SECTIONS.items():
        if only and name not in only:
            continue
        section = fn(cfg, quick)
        out(f"\n== {section.title}")
        width = max(len(label) for label, _ in section.rows)
        for label, value in section.rows:
            out(f"  {label:<{width}}  {value}")
        results[name] = section.values
    if json_path:
        with open(json_path, "w") as f:
            json.dump(results, f, indent=2)
        out(f"\nwrote {json_path}")
    return results
