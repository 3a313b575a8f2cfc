"""`cmpc sitl` flown by MAVSDK 4.x over real UDP, as a user's offboard program would."""

import asyncio
import contextlib
import math
import time

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import Attitude
from mavsdk.plugins.telemetry import FlightMode

from tests.gcs import GroundStation
from tests.sitl_process import sitl_process

pytestmark = pytest.mark.integration  # real processes, sockets or a browser


def run(coro, timeout_s):
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


async def connect(url):
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await mavsdk.add_any_connection(url)
    system = await mavsdk.first_autopilot(timeout_s=10.0)
    assert system is not None, "no autopilot found"
    return mavsdk, system


@contextlib.asynccontextmanager
async def autopilot(url):
    """The autopilot on ``url``, its MAVSDK instance destroyed on the way out."""
    mavsdk, system = await connect(url)
    try:
        yield system
    finally:
        mavsdk.destroy()


async def first(gen, predicate=lambda _: True, timeout_s=15.0):
    async def scan():
        async for item in gen:
            if predicate(item):
                return item

    return await asyncio.wait_for(scan(), timeout_s)


async def ned(tel):
    return (await first(tel.subscribe_position_velocity_ned()))


def test_connect_arm_takeoff_offboard_hold_land():
    async def flight(url):
        async with autopilot(url) as system:
            tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            param = ParamAsync(system)
            health = await first(tel.subscribe_health(),
                                 lambda h: h.is_local_position_ok and h.is_home_position_ok and h.is_armable)
            assert health.is_global_position_ok
            assert await param.get_param_float("MPC_THR_HOVER") == pytest.approx(0.25)
            assert await param.get_param_int("COM_OBL_RC_ACT") == 5
            assert await first(tel.subscribe_in_air()) is False

            await action.arm()
            await first(tel.subscribe_armed(), lambda a: a)
            await action.takeoff()
            await first(tel.subscribe_in_air(), lambda a: a)
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, timeout_s=15)
            pos = await first(tel.subscribe_position())
            assert pos.relative_altitude_m == pytest.approx(2.5, abs=0.2)

            # Offboard attitude: above hover climbs, below descends, roll right moves east.
            await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.25))
            await offboard.start()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
            await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.30))
            await asyncio.sleep(1.0)
            assert (await ned(tel)).velocity.down_m_s < -0.3
            await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.21))
            await asyncio.sleep(1.5)
            assert (await ned(tel)).velocity.down_m_s > 0.3
            await offboard.set_attitude(Attitude(8.0, 0.0, 0.0, 0.253))
            await asyncio.sleep(1.0)
            v = (await ned(tel)).velocity
            assert v.east_m_s > 0.5 and abs(v.north_m_s) < 0.1

            # Hold stops offboard and holds where it is.
            await action.hold()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            await asyncio.sleep(3.0)
            assert abs((await ned(tel)).velocity.east_m_s) < 0.3

            await action.land()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND)
            await first(tel.subscribe_armed(), lambda a: not a, timeout_s=30)
            assert await first(tel.subscribe_in_air()) is False

    with sitl_process(airborne=False, spawn="0,0,0") as sitl:
        run(flight(sitl.mavsdk_url), 90)
    assert sitl.proc.returncode == 0, sitl.stderr
    assert "Traceback" not in sitl.stderr


def test_offboard_loss_puts_the_vehicle_in_hold_within_com_of_loss_t():
    async def fly_then_vanish(url):
        mavsdk, system = await connect(url)
        offboard, tel = OffboardAsync(system), TelemetryAsync(system)
        await first(tel.subscribe_health(), lambda h: h.is_local_position_ok)
        await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.25))
        await offboard.start()
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
        await asyncio.sleep(1.0)
        t_before = time.monotonic()
        mavsdk.destroy()  # the offboard computer dies: setpoints stop now
        return t_before, time.monotonic()

    with sitl_process() as sitl, GroundStation(sitl.gcs) as gcs:
        gcs.wait_heartbeat()
        t_before, t_after = run(fly_then_vanish(sitl.mavsdk_url), 40)
        hb = gcs.wait_mode(main=4, sub=3, timeout_s=5.0, since=t_before)  # AUTO.LOITER: Hold
        # The last setpoint left at most one MAVSDK resend period (50 ms) before destroy() began,
        # and no later than destroy() returned; the failsafe comes COM_OF_LOSS_T = 1 s after it.
        early, late = hb.received_at - t_before, hb.received_at - t_after
        assert early >= 1.0 - 0.1 and late <= 1.0 + 0.3, (
            f"Hold {early:.2f} s after destroy() began, {late:.2f} s after it returned")
        assert hb.system_status == 5  # MAV_STATE_CRITICAL while the failsafe holds
        assert any("offboard control lost" in t for t in gcs.statustexts)


def test_offboard_position_setpoints_fly_to_a_point():
    from mavsdk.plugins.offboard import PositionNedYaw, VelocityNedYaw

    async def fly(url):
        async with autopilot(url) as system:
            offboard, tel = OffboardAsync(system), TelemetryAsync(system)
            await first(tel.subscribe_health(), lambda h: h.is_local_position_ok)
            await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -10.0, 0.0))
            await offboard.start()
            await offboard.set_position_ned(PositionNedYaw(2.0, -1.0, -11.0, 45.0))
            reached = await first(tel.subscribe_position_velocity_ned(),
                                  lambda pv: abs(pv.position.north_m - 2.0) < 0.1
                                  and abs(pv.position.east_m + 1.0) < 0.1 and abs(pv.position.down_m + 11.0) < 0.1,
                                  timeout_s=20)
            assert reached
            assert (await first(tel.subscribe_attitude_euler())).yaw_deg == pytest.approx(45.0, abs=3.0)
            # Velocity setpoints (position ignored) move the vehicle at that velocity.
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 45.0))
            await asyncio.sleep(4.0)
            v = (await ned(tel)).velocity
            assert v.east_m_s == pytest.approx(1.0, abs=0.1) and abs(v.down_m_s) < 0.1

    with sitl_process() as sitl:
        run(fly(sitl.mavsdk_url), 60)
    assert "Traceback" not in sitl.stderr


def test_mavsdk_failure_plugin_injects_a_gps_loss_the_vehicle_lands_on():
    from mavsdk.asyncio.plugins.failure import FailureAsync
    from mavsdk.plugins.failure import FailureError, FailureResult, FailureType, FailureUnit

    async def fail_gps(url):
        async with autopilot(url) as system:
            param, tel = ParamAsync(system), TelemetryAsync(system)
            await first(tel.subscribe_health(), lambda h: h.is_global_position_ok)
            with pytest.raises(FailureError) as refused:  # SYS_FAILURE_EN = 0, PX4's default
                await FailureAsync(system).inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
            # MAVSDK reads SYS_FAILURE_EN when the plugin starts and refuses by itself (DISABLED).
            assert refused.value.result in (FailureResult.DISABLED, FailureResult.DENIED)
            await param.set_param_int("SYS_FAILURE_EN", 1)
            failure = FailureAsync(system)
            await failure.inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND)
            await first(tel.subscribe_health(), lambda h: not h.is_global_position_ok)
            await failure.inject(FailureUnit.SENSOR_GPS, FailureType.OK, 0)
            await first(tel.subscribe_health(), lambda h: h.is_global_position_ok)
            with pytest.raises(FailureError) as unsupported:
                await failure.inject(FailureUnit.SENSOR_BARO, FailureType.OFF, 0)
            assert unsupported.value.result is FailureResult.UNSUPPORTED

    with sitl_process() as sitl, GroundStation(sitl.gcs) as gcs:
        run(fail_gps(sitl.mavsdk_url), 60)
        assert any("no local position" in t for t in gcs.statustexts)
    assert sitl.proc.returncode == 0, sitl.stderr


def test_a_mission_uploaded_and_flown_through_mavsdk_then_a_goto_each_end_within_the_acceptance_radius():
    """MAVSDK's Mission plugin: a plan of four waypoints uploaded, downloaded back, flown with its
    progress watched, paused and resumed; then Action's goto_location. Acceptance radii 1 m (the
    items' own; MAVSDK's default would be 3 m)."""
    import pymap3d
    from mavsdk.asyncio.plugins.mission import MissionAsync
    from mavsdk.plugins.mission import MissionItem, MissionPlan

    origin = (47.397742, 8.545594, 488.0)  # configs/vehicle.toml's field origin
    square = [(4.0, 0.0), (4.0, 4.0), (0.0, 4.0), (0.0, 0.0)]

    def geodetic(n, e, d=0.0):
        return pymap3d.ned2geodetic(n, e, d, *origin)

    def item(n, e, speed=5.0):
        lat, lon, _ = geodetic(n, e)
        return MissionItem(lat, lon, 10.0, speed, True, math.nan, math.nan, MissionItem.CameraAction.NONE,
                           math.nan, math.nan, 1.0, math.nan, math.nan, MissionItem.VehicleAction.NONE)

    async def where(tel):
        p = (await ned(tel)).position
        return np.array([p.north_m, p.east_m, p.down_m])

    async def fly(url):
        async with autopilot(url) as system:
            mission, action, tel = MissionAsync(system), ActionAsync(system), TelemetryAsync(system)
            await first(tel.subscribe_health(), lambda h: h.is_global_position_ok)
            await mission.upload_mission(MissionPlan([item(n, e) for n, e in square]))
            back = await mission.download_mission()
            assert len(back.mission_items) == 4
            assert back.mission_items[1].latitude_deg == pytest.approx(geodetic(4.0, 4.0)[0], abs=1e-7)
            await mission.start_mission()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.MISSION)
            progress = await first(mission.subscribe_mission_progress(), lambda p: p.current >= 1, timeout_s=20)
            assert progress.total == 4
            await mission.pause_mission()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            await first(tel.subscribe_position_velocity_ned(),  # paused: it stops and holds
                        lambda pv: math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s) < 0.1, timeout_s=10)
            await mission.start_mission()
            for _ in range(300):
                if await mission.is_mission_finished():
                    break
                await asyncio.sleep(0.1)
            assert await mission.is_mission_finished()
            end = await where(tel)
            assert np.hypot(*end[:2]) <= 1.0 and abs(end[2] + 10.0) <= 0.8

            lat, lon, alt = geodetic(-3.0, 2.0, -11.0)
            await action.goto_location(lat, lon, alt, 0.0)
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            for _ in range(150):
                pos = await where(tel)
                if np.linalg.norm(pos - [-3.0, 2.0, -11.0]) <= 0.2:
                    break
                await asyncio.sleep(0.1)
            assert np.hypot(pos[0] + 3.0, pos[1] - 2.0) <= 1.0 and abs(pos[2] + 11.0) <= 0.8, pos

    with sitl_process() as sitl, GroundStation(sitl.gcs) as gcs:
        run(fly(sitl.mavsdk_url), 90)
        reached = [m.seq for m in gcs.received if m.get_type() == "MISSION_ITEM_REACHED"]
        assert sorted(set(reached)) == list(range(8))  # MAVSDK sends each waypoint with its DO_CHANGE_SPEED
    assert "Traceback" not in sitl.stderr
