"""`cmpc bench --only monitor`: `cmpc monitor`'s CPU share and the page's latency in headless chromium."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from ground.bench.section import CHROMIUM, Section, Size
from ground.launch import Monitor, Router, Sitl, Supervisor, Traffic, cpu_seconds
from ground.ports import free_udp_ports
from sitl.config import VehicleConfig


def bench_monitor(cfg: VehicleConfig, size: Size) -> Section:
    """`cmpc monitor` with 1 `cmpc sitl` vehicle and 20 intruders (real processes): its CPU share
    without and with a dashboard page open, and vehicle message -> page latency in headless chromium."""
    import tempfile
    import uuid

    from playwright.sync_api import sync_playwright

    from ground.ports import free_tcp_port

    n_intruders, rate_hz = 20, 10
    s = Section(f"monitor: cmpc monitor with 1 cmpc sitl vehicle and {n_intruders} intruders at {rate_hz} Hz "
                "(real processes, Debian's chromium)")
    if not os.path.exists(CHROMIUM):
        s.rows.append(("skipped", f"no {CHROMIUM} (apt-get install chromium)"))
        return s
    window = size.pick(20.0, 10.0, 2.0)
    with tempfile.TemporaryDirectory() as tmp:
        zport, http = free_tcp_port(), free_tcp_port()
        ep, ns = f"tcp/127.0.0.1:{zport}", f"bench-{uuid.uuid4().hex[:8]}"
        offboard, offboard_bind, gcs, gcs_bind = free_udp_ports(4)
        scenario = f"{tmp}/traffic.toml"
        with open(scenario, "w") as f:  # ten fly across the vehicle's position (slowly), ten hold 5 m around it
            for k in range(n_intruders):
                c, si = np.cos(2 * np.pi * k / n_intruders), np.sin(2 * np.pi * k / n_intruders)
                if k % 2:
                    f.write(f'[[intruders]]\nid = "intr-{k}"\nbehavior = "line"\nfrom = [{8 * c}, {8 * si}, -10.0]\n'
                            f"to = [{-8 * c}, {-8 * si}, -10.0]\nspeed_m_s = 0.3\n")
                else:
                    f.write(f'[[intruders]]\nid = "intr-{k}"\nbehavior = "hold"\nat = [{5 * c}, {5 * si}, -10.0]\n')
                f.write(f"rate_hz = {rate_hz}\n")
        procs = Supervisor(Path(tmp))
        procs.start("router", Router(ep))
        procs.start("sitl", Sitl((0.0, 0.0, -10.0), offboard, offboard_bind, gcs, gcs_bind))
        try:
            time.sleep(1.0)
            procs.start("traffic", Traffic(ns, ep, scenario=Path(scenario), duration_s=600.0))
            monitor = procs.start("monitor", Monitor(gcs, ("127.0.0.1", http), ns, ep, record=Path(tmp) / "rec"))
            time.sleep(4.0)  # all started, every intruder heard

            def cpu_share(seconds: float) -> float:
                c0, t0 = cpu_seconds(monitor.pid), time.monotonic()
                time.sleep(seconds)
                return (cpu_seconds(monitor.pid) - c0) / (time.monotonic() - t0)

            idle = cpu_share(window)
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM,
                                             args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"])
                page = browser.new_page(viewport={"width": 1500, "height": 950})
                page.goto(f"http://127.0.0.1:{http}/")
                page.wait_for_function("window.cmpcStats && window.cmpcStats.updates > 20", timeout=20_000)
                page.evaluate("window.cmpcStats.latencies.length = 0")
                u0 = page.evaluate("window.cmpcStats.updates")
                watched = cpu_share(window)
                stats = page.evaluate("[window.cmpcStats.latencies, window.cmpcStats.updates, "
                                      "window.cmpcStats.snapshot.traffic.length]")
                browser.close()
        finally:
            procs.stop_all()
    lat_ms = np.array(stats[0]) * 1e3
    s.add("cpu_share_idle", "monitor CPU share, no page open (1 = one core)", idle, "{:.3f}")
    s.add("cpu_share_page", "monitor CPU share, one dashboard page open", watched, "{:.3f}")
    s.add("intruders_shown", "intruders on the page", float(stats[2]), "{:.0f}")
    s.add("update_rate_hz", "page updates per second", (stats[1] - u0) / window, "{:.1f}")
    s.add("latency_p50_ms", "vehicle message at the monitor -> page drawn, p50 ms", float(np.percentile(lat_ms, 50)),
          "{:.1f}")
    s.add("latency_p99_ms", "  ... p99 ms", float(np.percentile(lat_ms, 99)), "{:.1f}")
    s.add("latency_max_ms", "  ... max ms", float(lat_ms.max()), "{:.1f}")
    return s
