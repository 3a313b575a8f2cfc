"""`cmpc bench --only traffic`: traffic reports over Zenoh through `cmpc router`, and decode throughput."""

from __future__ import annotations

import json
import socket
import subprocess
import time

import numpy as np

from ground.bench.section import Section, Size
from ground.launch import CMPC, Router
from sitl.config import VehicleConfig


def bench_traffic(cfg: VehicleConfig, size: Size) -> Section:
    """Traffic reports over Zenoh: publish -> track table latency through a router, decode throughput."""
    import uuid

    from broadcast import wire
    from broadcast.bus import ZenohBus
    from fc.frames import Origin, ned_to_geodetic
    from fc.tracks import TrackTable

    s = Section("traffic: Zenoh publish -> track table, two peers that met through `cmpc router`; decode throughput")
    origin = Origin.load()
    lat, lon, alt = ned_to_geodetic([2.0, 2.0, -10.0], origin)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([*CMPC, *Router(endpoint).argv()], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ns = f"bench-{uuid.uuid4().hex[:8]}"
    try:
        deadline = time.monotonic() + 15
        while True:
            with socket.socket() as probe:
                if probe.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if time.monotonic() > deadline:
                raise RuntimeError("cmpc router did not start")
            time.sleep(0.05)
        table = TrackTable(origin, max_tracks=64)
        arrivals: dict[int, float] = {}

        def on_sample(key, payload):
            t = time.perf_counter()
            table.offer(key, payload, int(time.time() * 1e6))
            arrivals[json.loads(payload)["seq"]] = t

        with ZenohBus(ns, connect=[endpoint]) as rx, ZenohBus(ns, connect=[endpoint]) as tx:
            rx.subscribe(wire.traffic_selector(ns), on_sample)
            time.sleep(1.0)
            sent: dict[int, float] = {}
            n = size.pick(2000, 500, 50)
            for k in range(n):
                state = wire.TrafficState("i1", int(time.time() * 1e6), lat, lon, alt, (0.0, 0.0, 0.0), 0.3, 0, 0, 0, k)
                payload = state.encode()
                sent[k] = time.perf_counter()
                tx.put(wire.traffic_key(ns, "i1"), payload)
                time.sleep(0.002)
            time.sleep(0.5)
        lat_ms = np.array([(arrivals[k] - sent[k]) * 1e3 for k in sent if k in arrivals])
        s.add("latency_p50_ms", "publish -> track table latency p50 (ms)", float(np.percentile(lat_ms, 50)), "{:.3f}")
        s.add("latency_p99_ms", "publish -> track table latency p99 (ms)", float(np.percentile(lat_ms, 99)), "{:.3f}")
        s.add("lost", f"reports lost of {len(sent)}", float(len(sent) - len(lat_ms)), "{:.0f}")
    finally:
        router.terminate()
        router.wait(10)
    payloads = [wire.TrafficState(f"i{k % 20}", 1_700_000_000_000_000 + k, lat, lon, alt, (0.5, 0.1, 0.0), 0.3,
                                  0.5, 0.8, 0.2, k).encode() for k in range(5000)]
    t0 = time.perf_counter()
    for p in payloads:
        wire.decode_traffic(p)
    decode_s = time.perf_counter() - t0
    table = TrackTable(origin, max_tracks=64)
    t0 = time.perf_counter()
    for k, p in enumerate(payloads):
        table.offer(f"cmpc/traffic/i{k % 20}/state", p, 1_700_000_000_000_000 + 10**7)
    offer_s = time.perf_counter() - t0
    s.add("decode_per_s", "decode throughput (messages/s)", len(payloads) / decode_s, "{:.0f}")
    s.add("offer_per_s", "decode + validate + to NED + track update (messages/s)", len(payloads) / offer_s, "{:.0f}")
    return s
