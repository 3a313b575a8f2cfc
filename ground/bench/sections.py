"""`cmpc bench`: benchmarks that print ratios measured side by side in one run.

Each section measures our implementation next to a reference on the same machine, in the same
process, so the ratios mean something even when absolute times vary with load.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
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


OSQP_RHO, OSQP_RHO_TOLERANCE = 10.0, 20.0  # OSQP's start and adaptation on these QPs: 3-5x faster than its defaults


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


def converging_intruders(n_intruders: int) -> list:
    """Intruders converging on the ownship's path (0,0,0) -> (2,2,0): head-on first, then crossers."""
    from fc.cmpc.predictors import Intruder

    starts = [([2.0, 2.0, 0.0], [-0.7, -0.7, 0.0]), ([2.0, 0.0, 0.0], [-0.5, 0.5, 0.0]),
              ([0.0, 2.0, 0.0], [0.5, -0.5, 0.0]), ([1.0, 1.0, -1.6], [0.0, 0.0, 0.6])]
    return [Intruder(f"i{j}", np.array(p), np.array(v), 0.3, 2.0) for j, (p, v) in enumerate(starts[:n_intruders])]


def _closed_loop_solve_times(controller, n_intruders: int, ticks: int) -> tuple[np.ndarray, int]:
    """Solve times (ms) along a closed-loop encounter on the controller's own model, each step with
    the deadline `cmpc fc` gives it (the configuration's solve budget)."""
    m = controller.model
    x = np.zeros(8)
    intruders = converging_intruders(n_intruders)
    times = []
    budget_s = controller.cfg.solve_budget_ms * 1e-3
    for _ in range(ticks):
        d = controller.step(x, np.array([2.0, 2.0, 0.0]), tuple(intruders), time.perf_counter() + budget_s)
        times.append(d.plan.stats.solve_ms)
        x = m.step(x, d.u)
        intruders = [type(i)(i.id, i.pos_ned_m + 0.1 * i.vel_ned_m_s, i.vel_ned_m_s, i.radius_m, i.max_speed_m_s)
                     for i in intruders]
    return np.array(times), controller.fallbacks


def bench_cmpc(cfg: VehicleConfig, quick: bool) -> Section:
    """CMPC solve times: both solvers by structure along closed-loop encounters, one branch-and-bound
    node against DAQP and OSQP on the same QP, exact against SCIP and CPLEX."""
    from fc.cmpc.config import load_cmpc_config
    from fc.cmpc.controller import Controller

    s = Section("cmpc: fast and exact along closed-loop encounters (exact with the loop's deadline); one node's QP "
                "against DAQP and OSQP; exact against independent MIQP solvers")
    ccfg = load_cmpc_config()
    ticks = 40 if quick else 60
    structures = {1: ("mpc", ("constant-velocity",)), 2: ("cmpc", ("constant-velocity",)),
                  3: ("cmpc", ("constant-velocity", "ballistic"))}
    for k, (name, conts) in structures.items():
        for n in (1, 2, 4):
            for solver in ("fast", "exact"):
                ctl = Controller(ccfg.replace({"max_intruders": 4}), name, conts, solver)
                ctl.warm_up()
                times, fallbacks = _closed_loop_solve_times(ctl, n, ticks)
                key = f"{solver}_K{k}_n{n}"
                s.add(f"{key}_p50_ms", f"{solver} K={k} ({name}), {n} intruder(s): p50 / p99 ms, fallbacks",
                      float(np.percentile(times, 50)), "{:.2f}")
                p50, p99 = np.percentile(times, 50), np.percentile(times, 99)
                s.rows[-1] = (s.rows[-1][0], f"{p50:.2f} / {p99:.2f}  ({fallbacks})")
                s.values[f"{key}_p99_ms"] = float(p99)
                s.values[f"{key}_fallbacks"] = fallbacks
    s.rows.append(("target", "K=2, 1 intruder: p50 <= 5 ms, p99 <= 50 ms"))
    _bench_node(s, ccfg, quick)

    # Exact against SCIP and CPLEX on N = 30 collision instances.
    from ground.bench.miqp_reference import cplex_optimum, scip_optimum

    instances = _exact_instances()[: 2 if quick else 4]
    scip_limit = 10.0 if quick else 60.0
    for k, (name, conts) in ((1, structures[1]), (2, structures[2])):
        ours_t, ours_nodes, scip_t, cplex_t, cplex_nodes, agree, gaps = [], [], [], [], [], [], []
        for problem in instances:
            ctl = Controller(ccfg, name, conts)
            ctl.warm_up()
            fast = ctl.solver.solve(problem, solver="fast")
            t0 = time.perf_counter()
            exact = ctl.solver.solve(problem)
            ours_t.append(time.perf_counter() - t0)
            ours_nodes.append(exact.stats.nodes)
            gaps.append((fast.cost - exact.cost) / exact.cost if fast.found else float("nan"))
            t0 = time.perf_counter()
            scip_value, scip_status = scip_optimum(ctl.solver, problem, scip_limit)
            scip_t.append(time.perf_counter() - t0)
            try:
                value, status, nodes, wall = cplex_optimum(ctl.solver, problem, 60.0)
                cplex_t.append(wall)
                cplex_nodes.append(nodes)
                agree.append(abs(value - exact.cost) <= 1e-4 * abs(exact.cost))
            except Exception as e:  # noqa: BLE001 - e.g. the Community Edition's size limit
                s.rows.append((f"cplex K={k}", f"failed: {str(e)[:60]}"))
        s.add(f"exact_K{k}_ours_median_s", f"exact K={k}: ours median s (nodes)", float(np.median(ours_t)), "{:.4f}")
        s.rows[-1] = (s.rows[-1][0], f"{np.median(ours_t):.4f}  ({int(np.median(ours_nodes))})")
        if cplex_t:
            s.add(f"exact_K{k}_cplex_median_s", f"exact K={k}: CPLEX median s (nodes)", float(np.median(cplex_t)),
                  "{:.3f}")
            s.rows[-1] = (s.rows[-1][0], f"{np.median(cplex_t):.3f}  ({int(np.median(cplex_nodes))})")
            s.add(f"exact_K{k}_ratio_cplex_over_ours", f"ratio: CPLEX / ours, K={k}",
                  float(np.median(cplex_t) / np.median(ours_t)), "{:.0f}x")
            s.add(f"exact_K{k}_same_optimum", f"same optimum as CPLEX (within 1e-4), K={k}", float(all(agree)),
                  "{:.0f}")
        s.add(f"exact_K{k}_scip_median_s", f"exact K={k}: SCIP median s (limit {scip_limit:g} s)",
              float(np.median(scip_t)), "{:.2f}")
        s.add(f"fast_K{k}_cost_gap", f"fast cost above exact, K={k}: median / max",
              float(np.nanmedian(gaps)), "{:.4f}")
        s.rows[-1] = (s.rows[-1][0], f"{np.nanmedian(gaps):.4f} / {np.nanmax(gaps):.4f}")
    return s


def _fly_headon(vcfg: VehicleConfig, ccfg, ticks: int = 50) -> tuple[int, float, int]:
    """The paper's head-on encounter flown by the simulated vehicle (nonlinear, 400 Hz inner loops)
    under the CMPC at 10 Hz: (fallback ticks, minimum centre distance m, infeasible solves)."""
    from fc.cmpc.controller import Controller
    from fc.cmpc.predictors import Intruder
    from fc.core import attitude_command, measured_state
    from sitl import quat

    base = np.array([0.0, 0.0, -10.0])
    v = Vehicle(vcfg, spawn_ned_m=base, airborne=True)
    ctl = Controller(ccfg, "cmpc", ("constant-velocity",))
    ctl.warm_up()
    pos, vel = base + [2.0, 2.0, 0.0], np.array([-0.7, -0.7, 0.0])
    steps = int(round(ccfg.dt_s * vcfg.simulation.physics_rate_hz))
    min_dist, infeasible = np.inf, 0
    for _ in range(ticks):
        x0 = measured_state(v.position, v.velocity, v.euler)
        d = ctl.step(x0, base + [2.0, 2.0, 0.0], (Intruder("i", pos.copy(), vel, 0.3, 2.0),))
        infeasible += d.plan.status == "infeasible" or (d.fallback is not None and d.plan.status == "fallback")
        roll, pitch, yaw, thrust = attitude_command(d.u, ccfg.hover_thrust, vcfg.hover_thrust)  # as cmpc fc sends it
        v.set_attitude_target(quat.from_euler(*np.radians([roll, pitch, yaw])), thrust)
        for _ in range(steps):
            v.step(1)
            pos = pos + vel / vcfg.simulation.physics_rate_hz
            min_dist = min(min_dist, float(np.linalg.norm(v.position - pos)))
    return ctl.fallbacks, min_dist, infeasible


def bench_gamma(cfg: VehicleConfig, quick: bool) -> Section:
    """Is the paper's radius growth (gamma) still needed when the one-step reachability check is on?"""
    from fc.cmpc.config import load_cmpc_config

    s = Section("gamma and the reachability check: head-on, CMPC flying the simulated vehicle (fallback ticks, "
                "min distance; collision below 0.6 m)")
    ccfg = load_cmpc_config()
    for label, over in (("gamma 1.1, check off (default)", {}), ("gamma 1.0, check off", {"gamma": 1.0}),
                        ("gamma 1.0, check on", {"gamma": 1.0, "reachability_margin": True}),
                        ("gamma 1.1, check on", {"reachability_margin": True}),
                        ("gamma 1.0, l1 clearance, check off", {"gamma": 1.0, "clearance": "l1"}),
                        ("gamma 1.1, l1 clearance (the paper)", {"clearance": "l1"})):
        fallbacks, dist, _ = _fly_headon(cfg, ccfg.replace(over), 40 if quick else 60)
        key = label.split(" (")[0].replace(" ", "_").replace(",", "").replace(".", "")
        s.add(f"{key}_fallbacks", f"{label}: fallbacks, min distance m", fallbacks, "{:.0f}")
        s.rows[-1] = (s.rows[-1][0], f"{fallbacks}, {dist:.3f}")
        s.values[f"{key}_min_distance_m"] = dist
    return s


def bench_traffic(cfg: VehicleConfig, quick: bool) -> Section:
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
    router = subprocess.Popen([sys.executable, "-m", "ground.cli", "router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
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
            n = 500 if quick else 2000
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


def bench_fc(cfg: VehicleConfig, quick: bool) -> Section:
    """`cmpc fc` flying `cmpc sitl` (real processes): latency, deadline share, head-on separation."""
    import tempfile
    import uuid

    s = Section("fc: cmpc fc flying cmpc sitl with head-on intruders every 15 s (real processes)")
    duration = 30.0 if quick else 60.0
    with tempfile.TemporaryDirectory() as tmp, socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        zport = probe.getsockname()[1]
        probe.close()
        ep, ns = f"tcp/127.0.0.1:{zport}", f"bench-{uuid.uuid4().hex[:8]}"
        offboard, offboard_bind, gcs, gcs_bind = free_udp_ports(4)
        log_path = f"{tmp}/fc.jsonl"
        scenario = f"{tmp}/traffic.toml"
        with open(scenario, "w") as f:
            for k in range(int(duration // 15)):
                f.write(f'[[intruders]]\nid = "headon-{k}"\nbehavior = "line"\nfrom = [6.0, 6.0, -10.0]\n'
                        f'to = [-4.0, -4.0, -10.0]\nspeed_m_s = 1.0\nrate_hz = 20\nstart_delay_s = {3.0 + 15 * k}\n')
        cli = [sys.executable, "-m", "ground.cli"]
        procs = [subprocess.Popen([*cli, "router", "--listen", ep], stderr=subprocess.DEVNULL),
                 subprocess.Popen([*cli, "sitl", "--airborne", "--spawn", "0,0,-10", "--offboard-port", str(offboard),
                                   "--offboard-bind-port", str(offboard_bind), "--gcs-port", str(gcs),
                                   "--gcs-bind-port", str(gcs_bind)], stderr=subprocess.DEVNULL)]
        try:
            time.sleep(1.0)
            procs.append(subprocess.Popen([*cli, "traffic", "--scenario", scenario, "--zenoh-connect", ep, "--ns", ns],
                                          stderr=subprocess.DEVNULL))
            subprocess.run([*cli, "fc", "--mavlink", f"udpin://127.0.0.1:{offboard}", "--goal", "2,2,-10",
                                 "--zenoh-connect", ep, "--ns", ns, "--log", log_path, "--duration", str(duration)],
                                capture_output=True, text=True, timeout=duration + 60)
        finally:
            for p in procs:
                p.send_signal(signal.SIGTERM)
            for p in procs:
                p.wait(10)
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
        return float(np.median([_timed(gc.collect) * 1e3 for _ in range(5)]))

    kept = full_ms()
    gc.freeze()
    try:
        frozen = full_ms()
    finally:
        gc.unfreeze()
    s.add("gc_full_ms", "a full collection with start-up's objects: ms (the deadline is 90 ms)", kept, "{:.1f}")
    s.add("gc_full_frozen_ms", "  ... frozen after start-up, as cmpc fc and cmpc sitl do: ms", frozen, "{:.2f}")
    s.add("gc_ratio", "ratio: kept / frozen", kept / max(frozen, 1e-3), "{:.0f}x")


CHROMIUM = "/usr/bin/chromium"  # Debian's; Playwright drives it (no browser download here)


def _stop_all(procs: list[subprocess.Popen]) -> None:
    """SIGTERM to each, then wait; whatever does not stop within 10 s is killed."""
    for p in procs:
        p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc, no extra dependency)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_monitor(cfg: VehicleConfig, quick: bool) -> Section:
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
    window = 10.0 if quick else 20.0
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
        cli = [sys.executable, "-m", "ground.cli"]
        quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
        procs = [subprocess.Popen([*cli, "router", "--listen", ep], **quiet),
                 subprocess.Popen([*cli, "sitl", "--airborne", "--spawn", "0,0,-10", "--offboard-port", str(offboard),
                                   "--offboard-bind-port", str(offboard_bind), "--gcs-port", str(gcs),
                                   "--gcs-bind-port", str(gcs_bind)], **quiet)]
        try:
            time.sleep(1.0)
            procs.append(subprocess.Popen([*cli, "traffic", "--scenario", scenario, "--zenoh-connect", ep, "--ns", ns,
                                           "--duration", "600"], **quiet))
            monitor = subprocess.Popen([*cli, "monitor", "--http", f"127.0.0.1:{http}", "--mavlink",
                                        f"udpin:127.0.0.1:{gcs}", "--ns", ns, "--zenoh-connect", ep,
                                        "--record", f"{tmp}/rec"], **quiet)
            procs.append(monitor)
            time.sleep(4.0)  # all started, every intruder heard

            def cpu_share(seconds: float) -> float:
                c0, t0 = _cpu_s(monitor.pid), time.monotonic()
                time.sleep(seconds)
                return (_cpu_s(monitor.pid) - c0) / (time.monotonic() - t0)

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
            _stop_all(procs)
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


def bench_scenario(cfg: VehicleConfig, quick: bool) -> Section:
    """`cmpc scenario`: the lockstep fast mode's real-time factor next to the physics alone, and
    the head-on encounter in fast mode next to the real process stack."""
    import tempfile
    from pathlib import Path

    from fc.cmpc.config import load_cmpc_config
    from ground.scenario import metrics
    from ground.scenario import spec as scenario
    from ground.scenario.lockstep import run_fast
    from ground.scenario.stack import run_sitl
    from ground.traffic.sim import STEP_S
    from sitl.autopilot import Autopilot, Mode

    s = Section("scenario: lockstep fast mode (real-time factor = simulated s / wall s) and fast vs sitl")
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    v.warm_up()
    ap = Autopilot(v)
    ap.offboard_attitude(0, [1.0, 0.0, 0.0, 0.0], cfg.hover_thrust)  # as in lockstep: OFFBOARD, attitude
    ap.set_mode(0, *Mode.OFFBOARD.value)
    chunk, sim_s = round(cfg.simulation.physics_rate_hz * STEP_S), 20.0
    best = math.inf
    for _ in range(3):  # best of 3, as the runs below
        t0 = time.perf_counter()
        for k in range(int(sim_s / STEP_S)):  # the lockstep loop's vehicle part: physics, commander
            if k % 5 == 0:
                ap.offboard_attitude(v.clock.t_us, [1.0, 0.0, 0.0, 0.0], cfg.hover_thrust)
            v.step(chunk)
            ap.update(v.clock.t_us)
        best = min(best, time.perf_counter() - t0)
    physics = sim_s / best
    s.add("physics_rtf", "physics only (vehicle + autopilot, 400 Hz): real-time factor", physics, "{:.0f}x")
    ccfg = load_cmpc_config()
    names = ("headon", "hold-line") if quick else ("headon", "headon-divert", "hold-pass", "hold-ballistic",
                                                   "hold-line")
    # A run is deterministic, so it is timed as the best of 3 (as timeit does: this VM's neighbours
    # slow single runs by up to 2x). The encounters are chaotic at the millimetre level and the cost
    # follows the path, so each CMPC run is also flown with seeded measurement noise (2 mm, 5 mm/s),
    # each noisy run timed the same way: the median of the clean run and the noisy ones says more
    # than one path does.
    noisy = dataclasses.replace(cfg, noise=dataclasses.replace(cfg.noise, position_m=0.002, velocity_m_s=0.005))
    worst = worst_median = np.inf
    for name in names:
        scn = scenario.load(name)
        for variant in (scenario.Variant("none", "none", "constant-velocity"), *scn.variants):
            def best(seed: int = 0, scn=scn, variant=variant) -> float:
                return max(run_fast(scn, variant, cmpc_cfg=ccfg, vehicle_cfg=noisy if seed else None, seed=seed)
                           .real_time_factor for _ in range(1 if quick else 3))

            rtf = best()
            key = f"{name}_{variant.slug}_rtf"
            s.add(key, f"{name}, {variant.slug}: real-time factor", rtf, "{:.1f}x")
            if variant.controller == "cmpc":
                band = [rtf] + [best(k) for k in range(1, 2 if quick else 5)]
                median = float(np.median(band))
                s.rows[-1] = (s.rows[-1][0], f"{rtf:.1f}x (and {len(band) - 1} with noise: median "
                              f"{median:.1f}x, {min(band):.1f}-{max(band):.1f}x)")
                worst, worst_median = min(worst, rtf), min(worst_median, median)
    s.add("cmpc_rtf_worst", "worst with the CMPC in the loop (target >= 20x), worst median / physics only",
          worst / physics, "{:.3f}")
    s.rows[-1] = (s.rows[-1][0], f"{worst:.1f}x, {worst_median:.1f}x / {physics:.0f}x "
                  f"({'met' if worst >= 20 else 'NOT met'})")
    scn = scenario.load("headon")
    variant = scn.variant("cmpc")
    fast = metrics.compute(run_fast(scn, variant, cmpc_cfg=ccfg).trajectory, ccfg.ownship_radius_m,
                           scenario="headon", controller=variant.slug, mode="fast")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(1 if quick else 3):
            run = run_sitl(scn, variant, Path(tmp) / str(k))
            rows.append(metrics.compute(run.trajectory, ccfg.ownship_radius_m, scenario="headon",
                                        controller=variant.slug, mode="sitl")
                        | {"starved": run.starved, "overruns": run.overruns})
    s.add("headon_fast_min_sep_m", f"headon CMPC fast ({ccfg.solver}): min separation m, time to goal s",
          fast["min_separation_m"], "{:.3f}")
    s.rows[-1] = (s.rows[-1][0], f"{fast['min_separation_m']:.3f}, {_s(fast['time_to_goal_s'])}")
    for k, m in enumerate(rows):
        dsep = abs(m["min_separation_m"] - fast["min_separation_m"])
        dttg = abs(m["time_to_goal_s"] - fast["time_to_goal_s"]) if None not in (
            m["time_to_goal_s"], fast["time_to_goal_s"]) else float("inf")
        agree = dsep <= 0.15 and dttg <= 0.1
        s.add(f"headon_sitl{k}_dsep_m", f"headon CMPC sitl run {k + 1}: min sep, to goal (diff to fast; "
              "target <= 0.15 m, <= 0.1 s); overruns, certified share", dsep, "{:.3f}")
        s.rows[-1] = (s.rows[-1][0], f"{m['min_separation_m']:.3f}, {_s(m['time_to_goal_s'])} "
                      f"({dsep:.3f} m, {dttg:.2f} s: {'agree' if agree else 'DISAGREE'}"
                      + ("; starved: the machine did not keep it in real time" if m["starved"] else "")
                      + f"); {m['overruns']}, {m['certified_fraction']:.3f}")
        s.values[f"headon_sitl{k}_dttg_s"] = dttg
        s.values[f"headon_sitl{k}_overruns"] = m["overruns"]
        s.values[f"headon_sitl{k}_certified"] = m["certified_fraction"]
    return s


def _bench_node(s: Section, ccfg, quick: bool) -> None:
    """One branch-and-bound node: the head-on's optimal facets less one (the parent), then that
    facet added (the child), solved by our dual active set from the parent's working set, by DAQP
    (C, warm-started from the same working set through its sense flags) and by OSQP on the sparse
    layout (warm-started from the parent's solution), each the same QP."""
    import daqp
    import osqp

    from fc.cmpc.controller import horizons_for
    from fc.cmpc.qp import QpLayout
    from fc.cmpc.solver import CmpcSolver, Problem

    sv = CmpcSolver(ccfg, horizons_for("cmpc", ("constant-velocity",), ccfg))
    sv.warm_up()
    problem = Problem(np.zeros(8), np.array([2.0, 2.0, 0.0]), tuple(converging_intruders(1)))
    plan = sv.solve(problem)
    tick, lay, node = sv.tick_qp(problem), sv.layout, sv.search.node
    child = plan.warm_start.facets
    parent = child.copy()
    path = np.stack([plan.horizons[h].x[1:, :3] - tick.origin for h in sv.obstacle_horizons])
    parent.ravel()[int(np.argmin(tick.margins(path, child)))] = -1  # free the most binding step
    node.solve(tick, parent)
    warm = node.ws.working_set()
    reps = 200 if quick else 1000

    def timed(fn) -> float:
        fn()
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        return (time.perf_counter() - t0) / reps * 1e3

    ours_warm = timed(lambda: node.solve(tick, child, warm))
    ours_cold = timed(lambda: node.solve(tick, child))
    lo, hi = tick.bounds(child)
    scale = lay.scale
    big = 1e30
    lo_d, hi_d = np.where(np.isfinite(lo), lo / scale, -big), np.where(np.isfinite(hi), hi / scale, big)
    model = daqp.Model()
    model.setup(lay.H, tick.f, np.ascontiguousarray(lay.A[lay.n:]), hi_d, lo_d, np.zeros(lay.m, np.intc))
    sense = np.zeros(lay.m, np.intc)
    W, sign, _ = warm
    sense[W] = np.where(sign > 0, 1, 3)  # active; 2 = at the lower bound

    def daqp_warm():
        model.update(bupper=hi_d, blower=lo_d, sense=sense)
        return model.solve()

    daqp_ms = timed(daqp_warm)
    same = abs(daqp_warm()[1] + tick.const - plan.cost) <= 1e-6 * plan.cost
    sparse = QpLayout(sv.model, len(sv.horizons), ccfg.horizon_steps, sv.obstacle_horizons, 1,
                      tuple(h.weight for h in sv.horizons), ccfg.state_weights, ccfg.input_weights)
    q, _ = sparse.linear_cost(tick.x_ref, tick.u_ref)
    slo, shi = sparse.l0.copy(), sparse.u0.copy()
    sparse.dynamics_bounds(slo, shi, tick.x0)
    sparse.state_upper(shi, 2, tick.floor)
    plo, phi_ = slo.copy(), shi.copy()
    sparse.obstacle_bounds(plo, phi_, parent, tick.rhs)
    sparse.obstacle_bounds(slo, shi, child, tick.rhs)
    bare = osqp.OSQP()
    bare.setup(sparse.P, q, sparse.A, plo, phi_, eps_abs=1e-5, eps_rel=1e-5, max_iter=20000, polishing=False,
               verbose=False, rho=OSQP_RHO, adaptive_rho_tolerance=OSQP_RHO_TOLERANCE)
    res = bare.solve(raise_error=False)
    zx, zy = res.x.copy(), res.y.copy()

    def osqp_warm():
        bare.update(l=slo, u=shi)
        bare.update_settings(rho=OSQP_RHO)
        bare.warm_start(x=zx, y=zy)
        return bare.solve(raise_error=False)

    osqp_ms = timed(osqp_warm)
    s.add("node_ours_ms", "one node (child of the head-on's optimum): ours from the parent's working set, ms",
          ours_warm, "{:.4f}")
    s.add("node_ours_cold_ms", "  ... ours from an empty working set, ms", ours_cold, "{:.4f}")
    s.add("node_daqp_ms", "  ... DAQP from the same working set (update + solve), ms"
          + ("" if same else " -- a DIFFERENT optimum"), daqp_ms, "{:.4f}")
    s.add("node_osqp_ms", "  ... OSQP, sparse layout, warm from the parent's solution (eps 1e-5), ms", osqp_ms,
          "{:.4f}")
    s.add("node_ratio_daqp", "ratio: DAQP / ours", daqp_ms / ours_warm, "{:.1f}x")
    s.add("node_ratio_osqp", "ratio: OSQP / ours", osqp_ms / ours_warm, "{:.0f}x")


def bench_exact(cfg: VehicleConfig, quick: bool) -> Section:
    from ground.bench.solver import bench_exact_loop

    return bench_exact_loop(cfg, quick)


def bench_load(cfg: VehicleConfig, quick: bool) -> Section:
    from ground.bench.load import bench_load

    return bench_load(cfg, quick)


def _s(v) -> str:
    return "never" if v is None else f"{v:.2f}"


def _exact_instances() -> list:
    from fc.cmpc.predictors import Intruder
    from fc.cmpc.solver import Problem

    x0 = np.zeros(8)
    goal = np.array([2.0, 2.0, 0.0])
    cases = [([2.0, 2.0, 0.0], [-0.7, -0.7, 0.0]), ([2.0, 1.6, 0.0], [-0.8, -0.5, 0.0]),
             ([2.2, 0.0, 0.0], [-0.4, 0.6, 0.0]), ([2.0, 2.0, -0.3], [-0.6, -0.6, 0.1])]
    return [Problem(x0, goal, (Intruder("i", np.array(p), np.array(v), 0.3, 2.0),)) for p, v in cases]


def bench_campaign(cfg: VehicleConfig, quick: bool) -> Section:
    from ground.bench.campaign import bench_campaign

    return bench_campaign(cfg, quick)


def bench_fleet(cfg: VehicleConfig, quick: bool) -> Section:
    """Several ownships in lockstep: the cooperative CMPC, the CMPC and the MPC side by side on one
    swap (seed 0): NMAC pairs, the path over the straight line, the real-time factor. Over 50 seeds:
    `cmpc scenario fleet --scenarios swap-8 --seeds 50` (docs/benchmarks.md)."""
    from ground.scenario import metrics
    from ground.scenario import spec as scenarios
    from ground.scenario.fleet import run_fleet

    name = "swap-4" if quick else "swap-8"
    scn = scenarios.load(name)
    ccfg = scn.controller_config()  # with the scenario's [controller], as `cmpc scenario fleet` flies it
    s = Section(f"fleet: {name} in lockstep, seed 0, each controller (target: 0 NMAC for the cooperative CMPC)")
    ratios = {}
    for v in scn.variants:
        run = run_fleet(scn, v, vehicle_cfg=cfg, cmpc_cfg=ccfg)
        per = {o: metrics.compute(t, ccfg.ownship_radius_m, scenario=name, controller=v.slug, mode="fast")
               for o, t in run.trajectories.items()}
        m = metrics.fleet(per, run.trajectories, ccfg.ownship_radius_m, scenario=name, controller=v.slug, mode="fast")
        ratios[v.controller] = m["path_ratio_mean"]
        s.add(f"{v.controller}_nmac_pairs", f"{v.controller}: NMAC pairs", m["nmac_count"], "{:d}")
        s.add(f"{v.controller}_path_ratio", f"{v.controller}: path over straight line (mean)", m["path_ratio_mean"],
              "{:.3f}")
        s.add(f"{v.controller}_real_time_factor", f"{v.controller}: real-time factor ({len(scn.ownships)} vehicles)",
              run.real_time_factor, "{:.2f}")
    s.add("path_ratio_cmpc_over_cooperative", "path ratio: CMPC / cooperative CMPC",
          ratios["cmpc"] / ratios["cmpc-cooperative"], "{:.2f}x")
    return s


SECTIONS: dict[str, Callable[[VehicleConfig, bool], Section]] = {
    "physics": bench_physics,
    "sitl": bench_sitl,
    "cmpc": bench_cmpc,
    "exact-loop": bench_exact,
    "gamma": bench_gamma,
    "traffic": bench_traffic,
    "fc": bench_fc,
    "scenario": bench_scenario,
    "monitor": bench_monitor,
    "campaign": bench_campaign,
    "fleet": bench_fleet,
    "load": bench_load,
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
