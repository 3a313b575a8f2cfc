"""`cmpc fc`: the offboard flight controller. MAVSDK to the vehicle, Zenoh to the other aircraft.

Start-up follows MAVSDK's offboard examples: connect -> wait for the autopilot and a local
position -> read the hover thrust -> take off if landed (or take over if airborne) -> send a first
setpoint -> start offboard. Then :meth:`FlightController.tick` runs at 10 Hz of the vehicle's own
clock (ATTITUDE.time_boot_ms; wall time if the vehicle sends none), one visible order:

    read telemetry -> track table -> CMPC (predict, fill QP, solve) -> plan or fallback
    -> attitude setpoint -> broadcast our state -> publish the plan -> log the tick

Traffic (``--traffic-source``): the Zenoh broadcasts (default), the vehicle's ADS-B receiver
through MAVSDK's Transponder plugin (``mavlink``, as a companion computer hears traffic), its Remote ID
receiver (``remote-id``: OPEN_DRONE_ID_BASIC_ID and _LOCATION through MAVSDK's MAVLink-direct plugin,
on the same connection, as MAVSDK has no Remote ID reader), or several of them joined by commas
(``both`` = zenoh,mavlink), one track per aircraft; the rules are the report table's
(:mod:`broadcast.reports`).

Link health: telemetry older than 0.5 s is not trusted; the controller stops the setpoint stream
(so the vehicle's offboard-loss failsafe acts, as it would if this computer died) and restarts
offboard when telemetry returns. SIGINT/SIGTERM command Hold, then exit 0 with a summary.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from broadcast import adsb, wire
from broadcast.bus import ZenohBus
from broadcast.options import add_zenoh_arguments, fleet_key_from_args
from fc.broadcaster import OwnshipBroadcaster
from fc.cmpc.config import PRESETS, ConfigError, load_cmpc_config
from fc.cmpc.controller import CONTROLLERS
from fc.cmpc.predictors import PREDICTORS, contingency_names
from fc.cmpc.solver import SOLVERS
from fc.core import AttitudeCommand, ControlCore, HeardPlan, measured_state, plan_message
from fc.frames import Origin
from fc.options import OptionError, add_origin_argument, origin_from_args, parse_ned, traffic_sources
from fc.tracks import TrackTable

log = logging.getLogger("cmpc.fc")

PERIOD_S = 0.1
ADSB_RATE_HZ = 10.0        # asked of the vehicle (SET_MESSAGE_INTERVAL of ADSB_VEHICLE)
TELEMETRY_STALE_S = 0.5
RESUME_WINDOW_S = 3.0     # after a gap in our own setpoints, how long a failsafe may take to show
CONNECT_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class FcOptions:
    instance: int = 0
    config_file: str | None = None
    controller: str = "cmpc"
    contingency: str = "constant-velocity"
    goal_ned_m: tuple[float, float, float] | None = None
    mavlink_url: str | None = None
    aircraft_id: str | None = None
    ns: str = "cmpc"
    zenoh_connect: list[str] | None = None
    zenoh_listen: list[str] | None = None
    zenoh_config: str | None = None
    origin: Origin | None = None
    fleet_key: bytes | None = None
    log_file: str | None = None
    duration_s: float | None = None
    connect_timeout_s: float = CONNECT_TIMEOUT_S
    solver: str | None = None  # exact | fast; None: the configuration's
    traffic_source: str = "zenoh"
    adsb_radius_m: float = 0.3          # ADS-B carries no size
    traffic_max_speed_m_s: float = wire.MAX_SPEED_M_S  # an ADS-B report faster than this is refused
    zenoh_mode: str = "peer"
    preset: str | None = None

    @property
    def url(self) -> str:
        return self.mavlink_url or f"udpin://0.0.0.0:{14540 + self.instance}"

    @property
    def id(self) -> str:
        return self.aircraft_id or f"ownship-{self.instance}"


@dataclass
class Telemetry:
    """The latest telemetry, written by the MAVSDK stream tasks, with its arrival (monotonic s)."""

    pos_ned_m: np.ndarray | None = None
    vel_ned_m_s: np.ndarray | None = None
    euler_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t_position: float = -math.inf
    in_air: bool | None = None  # None until the vehicle has said (EXTENDED_SYS_STATE)
    flight_mode: str = "?"
    vehicle_time_us: int | None = None  # the vehicle's clock (ATTITUDE.time_boot_ms x 1000), if it sends one
    rejected: int = 0  # position or attitude samples that were not numbers (an invalid estimate): not used

    def age_s(self, now: float) -> float:
        return now - self.t_position


class FlightController:
    def __init__(self, opts: FcOptions):
        self.opts = opts
        self.sources = set(traffic_sources(opts.traffic_source).split(","))
        self.cfg = load_cmpc_config(opts.config_file, opts.preset)
        self.core = ControlCore(self.cfg, opts.controller, tuple(opts.contingency.split(",")), solver=opts.solver,
                                own_id=opts.id)
        self.controller = self.core.controller
        self.origin = opts.origin or Origin.load()
        self.tracks = TrackTable(self.origin, own_id=opts.id, tracker=self.cfg.tracker_config(),
                                 fleet_key=opts.fleet_key, adsb_radius_m=opts.adsb_radius_m,
                                 max_speed_m_s=opts.traffic_max_speed_m_s)
        self.bus = ZenohBus(opts.ns, opts.zenoh_mode, opts.zenoh_connect, opts.zenoh_listen, opts.zenoh_config)
        self.telemetry = Telemetry()
        self.goal = np.asarray(opts.goal_ned_m, float) if opts.goal_ned_m is not None else None
        self._goal_lock = threading.Lock()
        self._pending_goal: np.ndarray | None = None
        self.goal_rejected = 0
        self._plans: dict[str, HeardPlan] = {}  # the others' published nominal horizons (Zenoh's thread writes)
        self._plans_lock = threading.Lock()
        self.plans_rejected = 0
        self.receiver_errors = 0  # the vehicle's ADS-B or Remote ID stream failed to read (subscribed again)
        self.stop_event = asyncio.Event()
        self.stale_ticks = 0
        self._last_setpoint_s: float | None = None  # monotonic time of the last setpoint sent
        self._resume_until = 0.0  # after a gap in our setpoints, a failsafe seen before this restarts offboard
        self._log_file = None
        self._system = None
        self._offboard_active = False
        self._next_tick_us: int | None = None  # next tick on the vehicle's clock
        self._tick_due = asyncio.Event()
        self._time_rate = 1.0                  # vehicle seconds per wall second (a --speed'ed SITL)

    # --- the process --------------------------------------------------------------------------

    async def run(self) -> int:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        self.bus.open()
        if "zenoh" in self.sources:
            self.bus.subscribe(wire.traffic_selector(self.opts.ns), self._on_traffic)
        self.bus.subscribe(wire.goal_key(self.opts.ns, self.opts.id), self._on_goal)
        if self.opts.controller == "cmpc-cooperative":
            self.bus.subscribe(wire.plan_selector(self.opts.ns), self._on_plan)
        self.broadcaster = OwnshipBroadcaster(self.bus, self.opts.id, self.origin, self.cfg.ownship_radius_m,
                                              20.0, self.opts.fleet_key)
        if self.opts.log_file:
            self._log_file = open(self.opts.log_file, "w", buffering=1)  # line-buffered: a kill loses <= 1 line
        mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        tasks: list[asyncio.Task] = []
        try:
            await mavsdk.add_any_connection(self.opts.url)
            # MAVSDK discovers the vehicle on its own threads, at the vehicle's next heartbeat (up to
            # a second), while the controller builds its workspaces (0.4 s)
            self.controller.warm_up()
            log.info("waiting for a vehicle on %s", self.opts.url)
            system = await mavsdk.first_autopilot(timeout_s=self.opts.connect_timeout_s)
            if system is None:
                log.error("no vehicle on %s within %.0f s", self.opts.url, self.opts.connect_timeout_s)
                return 1
            self._system = system
            tasks = self._start_telemetry(system)
            if "mavlink" in self.sources or "remote-id" in self.sources:
                tasks.append(asyncio.create_task(self._adsb_traffic(system)))
            if "remote-id" in self.sources:
                tasks += [asyncio.create_task(self._remote_id_traffic(system, name))
                          for name in ("OPEN_DRONE_ID_BASIC_ID", "OPEN_DRONE_ID_LOCATION")]
            if not await self._take_control(system):
                return 1
            # What start-up made (the QP workspaces, compiled kernels, MAVSDK's plugins) lives as long
            # as the process: kept out of the collector, a full collection walks only what came after
            # (measured: 50-65 ms with them, a tick's deadline is 90 ms; `cmpc bench --only fc`).
            gc.collect()  # start-up's garbage first, so that none of it is kept for good
            gc.freeze()
            await self._loop(system)
            return 0
        finally:
            await self._shutdown(system=self._system)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            mavsdk.destroy()
            self.bus.close()
            if self._log_file:
                self._log_file.close()
            self._summary()

    def _start_telemetry(self, system) -> list[asyncio.Task]:
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        tel = TelemetryAsync(system)
        t = self.telemetry

        async def position():
            async for pv in tel.subscribe_position_velocity_ned():
                p, v = pv.position, pv.velocity
                pos, vel = np.array([p.north_m, p.east_m, p.down_m]), np.array([v.north_m_s, v.east_m_s, v.down_m_s])
                if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
                    t.rejected += 1  # the position goes stale: the setpoints stop, the vehicle's failsafe acts
                    continue
                t.pos_ned_m, t.vel_ned_m_s = pos, vel
                t.t_position = time.monotonic()

        # The attitude carries the vehicle's clock too (time_boot_ms, 50 Hz). ODOMETRY's time_usec is
        # finer, but a subscription to it in MAVSDK 4.1 leaks ~190 B a message (its covariances).
        async def attitude():
            async for e in tel.subscribe_attitude_euler():
                if e.timestamp_us > 0:  # the clock runs on whether or not the angles are usable
                    t.vehicle_time_us = int(e.timestamp_us)
                    if self._next_tick_us is not None and t.vehicle_time_us >= self._next_tick_us:
                        self._tick_due.set()
                euler = np.radians([e.roll_deg, e.pitch_deg, e.yaw_deg])
                if not np.all(np.isfinite(euler)):
                    t.rejected += 1
                    continue
                t.euler_rad = euler

        async def in_air():
            async for a in tel.subscribe_in_air():
                t.in_air = bool(a)

        async def mode():
            async for m in tel.subscribe_flight_mode():
                t.flight_mode = getattr(m, "name", str(m))

        return [asyncio.create_task(f()) for f in (position, attitude, in_air, mode)]

    async def _adsb_traffic(self, system) -> None:
        """Traffic from the vehicle's ADS-B receiver into the track table (and the receiver's rate
        asked, which its Remote ID relays follow too)."""
        from mavsdk.asyncio.plugins.transponder import TransponderAsync

        transponder = TransponderAsync(system)
        try:
            await transponder.set_rate_transponder(ADSB_RATE_HZ)
        except Exception as e:  # noqa: BLE001 - a receiver that streams at its own rate is fine
            log.warning("ADS-B rate not set (%s): taking what the vehicle sends", e)
        while True:
            try:
                async for a in transponder.subscribe_transponder():
                    if "mavlink" in self.sources:
                        self.tracks.offer_adsb(_adsb_report(a), int(time.time() * 1e6))
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001 - a bad report must not leave the sky empty
                self.receiver_errors += 1
                log.exception("ADS-B traffic: reading the transponder failed; subscribing again")
                await asyncio.sleep(0.5)

    async def _remote_id_traffic(self, system, message: str) -> None:
        """Remote ID heard by the vehicle's receiver, one message type: basic IDs name the aircraft,
        locations place it."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync

        direct = MavlinkDirectAsync(system)
        while True:
            try:
                async for m in direct.subscribe_message(message):
                    try:
                        fields = json.loads(m.fields_json)
                    except (TypeError, ValueError):
                        self.tracks.reject("bad-json")
                        continue
                    if message == "OPEN_DRONE_ID_BASIC_ID":
                        self.tracks.offer_basic_id(fields)
                    else:
                        self.tracks.offer_remote_id(fields, int(time.time() * 1e6))
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001 - a bad message must not leave the sky empty
                self.receiver_errors += 1
                log.exception("Remote ID traffic: reading %s failed; subscribing again", message)
                await asyncio.sleep(0.5)

    async def _take_control(self, system) -> bool:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.param import ParamAsync

        action = ActionAsync(system)
        deadline = time.monotonic() + CONNECT_TIMEOUT_S
        tel = self.telemetry
        # Decide take-off or take-over only once the vehicle has said whether it is flying.
        while tel.pos_ned_m is None or tel.age_s(time.monotonic()) > TELEMETRY_STALE_S or tel.in_air is None:
            if time.monotonic() > deadline:
                log.error("no local position from the vehicle" if tel.pos_ned_m is None or tel.in_air is not None
                          else "the vehicle does not say whether it is in the air")
                return False
            await asyncio.sleep(0.05)
        try:
            self.core.vehicle_hover_thrust = await ParamAsync(system).get_param_float("MPC_THR_HOVER")
        except Exception as e:  # noqa: BLE001 - a PX4 without it: fly the model's hover
            log.warning("MPC_THR_HOVER not readable (%s); using %.3f", e, self.core.vehicle_hover_thrust)
        if self.goal is None:
            self.goal = self.telemetry.pos_ned_m.copy()
        if not self.telemetry.in_air:
            log.info("landed: arming and taking off")
            try:
                await action.arm()
                await action.takeoff()
            except Exception as e:  # noqa: BLE001
                log.error("arm/takeoff refused: %s", e)
                return False
            while not self.telemetry.in_air or self.telemetry.flight_mode != "HOLD":
                if time.monotonic() > deadline + CONNECT_TIMEOUT_S:
                    log.error("takeoff did not complete")
                    return False
                await asyncio.sleep(0.1)
        return await self._start_offboard(system)

    async def _start_offboard(self, system) -> bool:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError

        off = OffboardAsync(system)
        await off.set_attitude(self._attitude(self.core.command(self.controller.model.u_hover)))
        try:
            await off.start()
        except OffboardError as e:
            log.error("offboard refused: %s; holding", e)
            try:
                await ActionAsync(system).hold()
            except Exception:  # noqa: BLE001
                pass
            return False
        self._offboard_active = True
        log.info("offboard started; goal N,E,D %s", ",".join(f"{g:g}" for g in self.goal))
        return True

    async def _loop(self, system) -> None:
        """Tick every PERIOD_S of the vehicle's time (ATTITUDE.time_boot_ms), or of wall time when the
        vehicle sends no clock; a slot that was missed is skipped, not made up in a burst."""
        from mavsdk.asyncio.plugins.offboard import OffboardAsync

        off = OffboardAsync(system)
        t0 = time.monotonic()
        period_us = int(PERIOD_S * 1e6)
        n = 0
        last_clock = None  # (vehicle us, wall s) at the last tick, for the time rate
        while not self.stop_event.is_set():
            if self.opts.duration_s is not None and time.monotonic() - t0 >= self.opts.duration_s:
                break
            await self.tick(off, system)
            vt = self.telemetry.vehicle_time_us
            if vt is not None:
                now = time.monotonic()
                # a clock that went back (a restarted vehicle, time_boot_ms's wrap) gives no rate
                if last_clock is not None and now > last_clock[1] and vt >= last_clock[0]:
                    rate = (vt - last_clock[0]) * 1e-6 / (now - last_clock[1])
                    self._time_rate = float(np.clip(0.8 * self._time_rate + 0.2 * rate, 0.05, 200.0))
                last_clock = (vt, now)
                self._next_tick_us = (vt // period_us + 1) * period_us
                self._tick_due.clear()
                waiter = self._tick_due.wait()
                timeout = 2 * PERIOD_S / max(self._time_rate, 0.05)
            else:
                n = max(n + 1, int((time.monotonic() - t0) / PERIOD_S))
                waiter = self.stop_event.wait()
                timeout = max(0.0, t0 + n * PERIOD_S - time.monotonic())
            done, pending = await asyncio.wait([asyncio.ensure_future(waiter),
                                                asyncio.ensure_future(self.stop_event.wait())],
                                               timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            for task in pending:
                task.cancel()

    # --- one tick ---------------------------------------------------------------------------

    async def tick(self, off, system) -> None:
        t_start = time.perf_counter()
        now, now_us = time.monotonic(), int(time.time() * 1e6)
        tel = self.telemetry
        # 1. read telemetry; stale telemetry is not flown on
        if tel.pos_ned_m is None or tel.age_s(now) > TELEMETRY_STALE_S:
            self.stale_ticks += 1
            if self._offboard_active:
                log.warning("telemetry stale (%.2f s): stopping setpoints, the vehicle's failsafe takes over",
                            tel.age_s(now))
                await self._stop_stream(off)
            return
        if self._last_setpoint_s is not None and now - self._last_setpoint_s > TELEMETRY_STALE_S:
            # Our own stream stopped (this process was stopped, or starved): the vehicle may have
            # failed safe meanwhile, which its mode shows once telemetry catches up. PX4 does not
            # return to Offboard by itself. A mode changed while we stream (a pilot's Hold) is left alone.
            log.warning("no setpoint sent for %.2f s: watching for a failsafe", now - self._last_setpoint_s)
            self._resume_until = now + RESUME_WINDOW_S
        if self._offboard_active and now < self._resume_until and tel.flight_mode not in ("OFFBOARD", "?"):
            log.warning("the vehicle left offboard (%s) while our setpoints stopped: restarting offboard",
                        tel.flight_mode)
            self._offboard_active = False
            self._resume_until = 0.0
        if not self._offboard_active:
            log.info("telemetry back: restarting offboard")
            if not await self._start_offboard(system):
                return
        self._apply_pending_goal()
        age_s = tel.age_s(now)  # now: at read time; later stream updates must not make it negative
        measured = measured_state(tel.pos_ned_m, tel.vel_ned_m_s, tel.euler_rad)
        # 2.-4. track table, CMPC, plan or fallback (planned from where the vehicle will be when
        # this tick's command lands)
        t_read = time.perf_counter()
        tracks = self.tracks.snapshot(now_us)
        t_tracks = time.perf_counter()
        delay_s = self.core.delay_s(age_s, self._time_rate)
        plan_at_us = now_us + round((delay_s / self._time_rate - age_s) * 1e6)  # when the command lands
        with self._plans_lock:
            plans = dict(self._plans)
        measured_at_s = (now_us * 1e-6 - age_s) * self._time_rate  # vehicle seconds, for the disturbance estimate
        result = self.core.tick(measured, self.goal, tracks, delay_s, plan_at_us, plans, measured_at_s)
        t_solve = time.perf_counter()
        # 5. setpoint
        await off.set_attitude(self._attitude(result.command))
        self._last_setpoint_s = time.monotonic()
        t_send = time.perf_counter()
        # 6.-7. broadcast and plan
        x0 = result.x0
        self.broadcaster.maybe_publish(now_us, x0[:3], x0[3:6])
        msg = plan_message(self.opts.id, now_us, plan_at_us, result, self.cfg.dt_s, self.opts.controller)
        self.bus.put(wire.plan_key(self.opts.ns, self.opts.id), msg.encode(self.opts.fleet_key))
        t_pub = time.perf_counter()
        self._log_tick(now_us, result, {
            "read": (t_read - t_start) * 1e3, "tracks": (t_tracks - t_read) * 1e3, "solve": (t_solve - t_tracks) * 1e3,
            "send": (t_send - t_solve) * 1e3, "publish": (t_pub - t_send) * 1e3}, age_s)

    @staticmethod
    def _attitude(c: AttitudeCommand):
        from mavsdk.plugins.offboard import Attitude

        return Attitude(c.roll_deg, c.pitch_deg, c.yaw_deg, c.thrust)

    async def _stop_stream(self, off) -> None:
        self._offboard_active = False
        try:
            await asyncio.wait_for(off.stop(), timeout=1.0)
        except Exception:  # noqa: BLE001 - the link may be down: the stream stops all the same
            pass

    def _log_tick(self, now_us: int, result, stages: dict, age_s: float) -> None:
        if self._log_file is None:
            return
        tel, x0, decision = self.telemetry, result.x0, result.decision
        stats = decision.plan.stats
        line = {"t_us": now_us, "vehicle_time_us": tel.vehicle_time_us, "tick": self.core.ticks,
                "mode": tel.flight_mode, "pos_ned_m": tel.pos_ned_m.tolist(), "planned_from_ned_m": x0[:3].tolist(),
                "vel_ned_m_s": tel.vel_ned_m_s.tolist(), "roll_rad": float(x0[6]), "pitch_rad": float(x0[7]),
                "goal_ned_m": self.goal.tolist(),
                "intruders": [{"id": i.id, "pos_ned_m": i.pos_ned_m.tolist(), "vel_ned_m_s": i.vel_ned_m_s.tolist(),
                               "radius_m": i.radius_m} for i in result.intruders],
                "u0": decision.u.tolist(), "status": decision.plan.status, "fallback": decision.fallback,
                "solver": stats.solver, "gap": stats.gap, "nodes": stats.nodes, "solve_ms": stats.solve_ms,
                "overrun": result.overrun, "stages_ms": stages,
                "telemetry_age_ms": age_s * 1e3, "nearest_intruder_m": result.nearest_m}
        if result.disturbance is not None:
            line["disturbance_m_s2"] = result.disturbance.tolist()
        self._log_file.write(json.dumps(line) + "\n")

    # --- Zenoh callbacks (Zenoh's threads: hand over only) -------------------------------------

    def _on_traffic(self, key: str, payload: bytes) -> None:
        self.tracks.offer(key, payload, int(time.time() * 1e6))

    def _on_plan(self, key: str, payload: bytes) -> None:
        msg = wire.decode_plan(payload, wire.id_from_key(key, "fc"), self.opts.fleet_key)
        if not msg:
            with self._plans_lock:
                self.plans_rejected += 1
            return
        if msg.id == self.opts.id:
            return
        heard = HeardPlan.from_message(msg)
        with self._plans_lock:
            if heard is None:  # no nominal plan now (a fallback, an MPC): its last one is not to be flown around
                self._plans.pop(msg.id, None)
            else:
                self._plans[msg.id] = heard

    def _on_goal(self, key: str, payload: bytes) -> None:
        goal = wire.decode_goal(payload, self.opts.id, self.opts.fleet_key)
        with self._goal_lock:
            if goal:
                self._pending_goal = np.array(goal.goal_ned_m)
            else:
                self.goal_rejected += 1
                log.warning("goal rejected: %s %s", goal.reason, goal.detail)

    def _apply_pending_goal(self) -> None:
        with self._goal_lock:
            if self._pending_goal is not None:
                self.goal, self._pending_goal = self._pending_goal, None
                log.info("new goal N,E,D %s", ",".join(f"{g:g}" for g in self.goal))

    # --- shutdown -----------------------------------------------------------------------------

    async def _shutdown(self, system) -> None:
        if system is None or not self._offboard_active:
            return
        from mavsdk.asyncio.plugins.action import ActionAsync

        try:
            await asyncio.wait_for(ActionAsync(system).hold(), timeout=3.0)
            log.info("vehicle commanded to Hold")
        except Exception as e:  # noqa: BLE001
            log.warning("could not command Hold: %s", e)

    def _summary(self) -> None:
        s = self.core.solve_ms
        rejected = {k: v for k, v in self.tracks.counters().items() if k.startswith("rejected_")}
        print(json.dumps({"ticks": self.core.ticks, "solve_ms_p50": round(s.percentile(50), 3),
                          "solve_ms_p99": round(s.percentile(99), 3), "fallbacks": self.controller.fallbacks,
                          "overruns": self.core.overruns, "stale_ticks": self.stale_ticks,
                          "traffic_accepted": self.tracks.accepted,
                          "traffic_by_source": dict(self.tracks.accepted_by_source), "traffic_rejected": rejected,
                          "traffic_superseded": self.tracks.superseded, "receiver_errors": self.receiver_errors,
                          "goals_rejected": self.goal_rejected, "plans_heard": len(self._plans),
                          "plans_rejected": self.plans_rejected, "telemetry_rejected": self.telemetry.rejected,
                          "controller_rejected": dict(self.controller.rejected)}), flush=True)


def _adsb_report(a) -> adsb.AdsbReport:
    """MAVSDK's AdsbVehicle (SI units already; no flags) as our report."""
    return adsb.AdsbReport(
        icao=int(a.icao_address), lat_deg=a.latitude_deg, lon_deg=a.longitude_deg, alt_m=a.absolute_altitude_m,
        course_deg=a.heading_deg, ground_speed_m_s=a.horizontal_velocity_m_s, climb_rate_m_s=a.vertical_velocity_m_s,
        callsign=str(a.callsign), emitter_type=int(a.emitter_type.value), tslc_s=int(a.tslc_s), squawk=int(a.squawk),
        altitude_type=int(a.altitude_type.value))


def _contingencies(text: str) -> str:
    try:
        return contingency_names(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--instance", type=int, default=0, metavar="I", help="vehicle instance (default 0)")
    p.add_argument("--config", metavar="FILE", help="controller TOML (default configs/cmpc.toml)")
    p.add_argument("--preset", choices=sorted(PRESETS),
                   help="keys over the controller TOML: robust = the tracker, regions that grow with what is "
                        "not known, the disturbance estimate and the thrust delay (default: the file, the "
                        "paper's CMPC)")
    p.add_argument("--controller", choices=CONTROLLERS, default="cmpc",
                   help="cmpc (default), mpc, none, or cmpc-cooperative (the others' published plans in its "
                        "nominal horizon, priority by id)")
    p.add_argument("--contingency", type=_contingencies, default="constant-velocity", metavar="NAME[,NAME]",
                   help="what the contingency horizon assumes of intruders: one of "
                        f"{', '.join(sorted(PREDICTORS))}, or several joined by commas for one contingency "
                        "horizon each (default constant-velocity)")
    p.add_argument("--solver", choices=SOLVERS,
                   help="exact: the certified optimum each tick, the best found by the tick's budget when the "
                        "search runs out of time (its gap said); fast: the same search cut at a fixed number of "
                        "QPs (default: configs/cmpc.toml, exact)")
    p.add_argument("--traffic-source", type=traffic_sources, default="zenoh", metavar="SOURCE[,SOURCE]",
                   help="where other aircraft are heard: zenoh (their broadcasts, default), mavlink (the vehicle's "
                        "ADS-B receiver, through MAVSDK's Transponder plugin), remote-id (its Remote ID receiver, "
                        "through MAVSDK's MAVLink-direct plugin), or several joined by commas (both = "
                        "zenoh,mavlink); one track per aircraft, a live Zenoh broadcast preferred")
    p.add_argument("--adsb-radius", type=float, default=0.3, metavar="M",
                   help="the radius assumed of an aircraft heard on ADS-B, which carries no size (default 0.3 m)")
    p.add_argument("--traffic-max-speed", type=float, default=wire.MAX_SPEED_M_S, metavar="M_S",
                   help="ADS-B reports faster than this, or further from the last than it allows, are refused "
                        f"(default {wire.MAX_SPEED_M_S:g} m/s, as fast as aircraft fly; lower it where only "
                        "small drones fly)")
    p.add_argument("--goal", metavar="N,E,D", help="goal, metres NED about the field origin (default: where it is)")
    p.add_argument("--mavlink", metavar="URL", help="MAVSDK connection (default udpin://0.0.0.0:14540+I)")
    p.add_argument("--id", metavar="ID", help="our aircraft id on Zenoh (default ownship-I)")
    p.add_argument("--log", metavar="FILE", help="per-tick JSONL log (time, state, intruders, u0, status, timings)")
    p.add_argument("--duration", type=float, metavar="S", help="stop (and Hold) after S seconds")
    p.add_argument("--connect-timeout", type=float, default=CONNECT_TIMEOUT_S, metavar="S",
                   help=f"give up if no vehicle answers within S seconds (default {CONNECT_TIMEOUT_S:g})")
    add_zenoh_arguments(p)
    add_origin_argument(p)


def main(args: argparse.Namespace) -> int:
    if args.instance < 0 or args.instance > 200:
        raise ConfigError(f"--instance must be within [0, 200], got {args.instance}")
    for name in ("adsb_radius", "traffic_max_speed"):
        value = getattr(args, name)
        if not (math.isfinite(value) and 0 < value <= 1000):
            raise ConfigError(f"--{name.replace('_', '-')} must be within (0, 1000], got {value}")
    for name in ("duration", "connect_timeout"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ConfigError(f"--{name.replace('_', '-')} must be a positive number of seconds, got {value}")
    goal = parse_ned(args.goal, "--goal") if args.goal else None
    try:
        aircraft_id = wire.check_id(args.id) if args.id else None
        opts = FcOptions(args.instance, args.config, args.controller, args.contingency, goal, args.mavlink,
                         aircraft_id, wire.check_ns(args.ns), args.zenoh_connect, args.zenoh_listen, args.zenoh_config,
                         origin_from_args(args), fleet_key_from_args(args), args.log, args.duration,
                         args.connect_timeout, args.solver, args.traffic_source, args.adsb_radius,
                         args.traffic_max_speed, args.zenoh_mode, args.preset)
        fcp = FlightController(opts)
    except ValueError as e:
        raise OptionError(str(e)) from None

    async def run() -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, fcp.stop_event.set)
        return await fcp.run()

    try:
        return asyncio.run(run())
    except OSError as e:
        log.error("%s", e)
        return 1
