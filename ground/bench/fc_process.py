"""`cmpc bench --only fc`: `cmpc fc` flying `cmpc sitl` over real processes, and a full garbage collection's pause."""

from __future__ import annotations

import json
import socket
import subprocess
import time
from pathlib import Path

import numpy as np

from ground.bench.section import Section, Size, timed
from ground.launch import CMPC, Fc, Router, Sitl, Supervisor, Traffic
from ground.ports import free_udp_ports
from sitl.config import VehicleConfig


def bench_fc(cfg: VehicleConfig, size: Size) -> Section:
    """`cmpc fc` flying `cmpc sitl` (real processes): latency, deadline share, head-on separation."""
    import tempfile
    import uuid

    s = Section("fc: cmpc fc flying cmpc sitl with head-on intruders every 15 s (real processes)")
    duration, first_s = size.pick(60.0, 30.0, 12.0), size.pick(3.0, 3.0, 1.0)
    with tempfile.TemporaryDirectory() as tmp, socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        zport = probe.getsockname()[1]
        probe.close()
        ep, ns = f"tcp/127.0.0.1:{zport}", f"bench-{uuid.uuid4().hex[:8]}"
        offboard, offboard_bind, gcs, gcs_bind = free_udp_ports(4)
        log_path = f"{tmp}/fc.jsonl"
        scenario = f"{tmp}/traffic.toml"
        with open(scenario, "w") as f:
            for k in range(max(1, int(duration // 15))):
                f.write(f'[[intruders]]\nid = "headon-{k}"\nbehavior = "line"\nfrom = [6.0, 6.0, -10.0]\n'
                        f'to = [-4.0, -4.0, -10.0]\nspeed_m_s = 1.0\nrate_hz = 20\n'
                        f'start_delay_s = {first_s + 15 * k}\n')
        procs = Supervisor(Path(tmp))
        procs.start("router", Router(ep))
        procs.start("sitl", Sitl((0.0, 0.0, -10.0), offboard, offboard_bind, gcs, gcs_bind))
        try:
            time.sleep(1.0)
            procs.start("traffic", Traffic(ns, ep, scenario=Path(scenario)))
            fc = Fc(offboard, (2.0, 2.0, -10.0), ns=ns, zenoh_connect=ep, log=Path(log_path), duration_s=duration)
            subprocess.run([*CMPC, *fc.argv()], capture_output=True, text=True, timeout=duration + 60)
        finally:
            procs.stop_all()
        rows = [json.loads(line) for line in open(log_path)]
    age = np.array([r["telemetry_age_ms"] for r in rows])
    st = {k: np.array([r["stages_ms"][k] for r in rows]) for k in rows[0]["stages_ms"]}
    with_solve = age + st["read"] + st["tracks"] + st["solve"] + st["send"]
    without = age + st["read"] + st["tracks"] + st["send"]
    tick_ms = sum(st.values())
    seps = [np.linalg.norm(np.array(r["planned_from_ned_m"]) - np.array(i["pos_ned_m"]))  # both at the plan's instant
            for r in rows for i in r["intruders"]]
    s.add("latency_p50_ms", "telemetry arrival -> setpoint sent, p50 / p99 ms", float(np.percentile(with_solve, 50)),
          "{:.2f}")
    s.rows[-1] = (s.rows[-1][0], f"{np.percentile(with_solve, 50):.2f} / {np.percentile(with_solve, 99):.2f}")
    s.values["latency_p99_ms"] = float(np.percentile(with_solve, 99))
    s.add("latency_nosolve_p50_ms", "  ... without the solve, p50 / p99 ms", float(np.percentile(without, 50)),
          "{:.2f}")
    s.rows[-1] = (s.rows[-1][0], f"{np.percentile(without, 50):.2f} / {np.percentile(without, 99):.2f}")
    s.values["latency_nosolve_p99_ms"] = float(np.percentile(without, 99))
    s.add("deadline_share", f"ticks within the 100 ms deadline ({len(rows)} ticks, {duration:g} s)",
          float(np.mean(tick_ms < 100.0)), "{:.4f}")
    s.add("min_separation_m", "head-on passes: min centre distance m (collision below 0.6)",
          float(min(seps)) if seps else float("nan"), "{:.3f}")
    s.add("fallbacks", "fallback ticks", float(sum(r["fallback"] is not None for r in rows)), "{:.0f}")
    _bench_gc_pause(s)
    return s


def _bench_gc_pause(s: Section) -> None:
    """A full garbage collection in a process holding a warmed controller (and MAVSDK's plugins, as
    `cmpc fc` does), with start-up's objects left to the collector and frozen out of it."""
    import gc

    import mavsdk.asyncio.plugins.offboard  # noqa: F401 - what the fc holds too
    import mavsdk.asyncio.plugins.telemetry  # noqa: F401

    from fc.cmpc.config import load_cmpc_config
    from fc.core import ControlCore

    core = ControlCore(load_cmpc_config(), "cmpc", ("constant-velocity",))
    core.controller.warm_up()

    def full_ms() -> float:
        return float(np.median([timed(gc.collect) * 1e3 for _ in range(5)]))

    kept = full_ms()
    gc.freeze()
    try:
        frozen = full_ms()
    finally:
        gc.unfreeze()
    s.add("gc_full_ms", "a full collection with start-up's objects: ms (the deadline is 90 ms)", kept, "{:.1f}")
    s.add("gc_full_frozen_ms", "  ... frozen after start-up, as cmpc fc and cmpc sitl do: ms", frozen, "{:.2f}")
    s.add("gc_ratio", "ratio: kept / frozen", kept / max(frozen, 1e-3), "{:.0f}x")
