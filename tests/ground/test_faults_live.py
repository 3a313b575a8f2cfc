"""The fault relays between real processes: MAVSDK and `cmpc sitl` over a lossy link, Zenoh
traffic through a relay that resets."""

import asyncio
import threading
import time

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import Attitude
from mavsdk.plugins.telemetry import FlightMode

from broadcast import wire
from broadcast.bus import ZenohBus
from ground.ports import free_udp_ports
from ground.soak.faults import LinkFaults, TcpRelay, UdpRelay
from tests.gcs import GroundStation
from tests.sitl_process import sitl_process
from tests.zenoh_procs import process, router, unique_ns, wait_for

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

LOSSY = LinkFaults(loss=0.2, delay_s=0.02, jitter_s=0.01, duplicate=0.05, reorder=0.05)


def test_mavsdk_flies_offboard_over_a_lossy_link_and_a_cut_link_fails_safe():
    (mavsdk_port,) = free_udp_ports(1)
    relay = UdpRelay(("127.0.0.1", 0), ("127.0.0.1", mavsdk_port), seed=3, faults=LOSSY).start()
    try:
        with sitl_process("--offboard-port", str(relay.listen[1])) as sitl, GroundStation(sitl.gcs) as gcs:
            async def fly():
                mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
                await mavsdk.add_any_connection(f"udpin://127.0.0.1:{mavsdk_port}")
                try:
                    system = await mavsdk.first_autopilot(timeout_s=15.0)
                    assert system is not None
                    tel, offboard = TelemetryAsync(system), OffboardAsync(system)
                    async for health in tel.subscribe_health():  # PX4 refuses Offboard without a position
                        if health.is_local_position_ok:
                            break
                    await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.25))
                    await asyncio.sleep(0.5)  # ... and without setpoints heard lately: some are lost here
                    await offboard.start()
                    async for mode in tel.subscribe_flight_mode():
                        if mode == FlightMode.OFFBOARD:
                            break
                    await asyncio.sleep(2.0)  # 20 % lost, delayed, duplicated, reordered: still flying
                    assert gcs.wait_type("HEARTBEAT", 2.0).custom_mode == (6 << 16)  # OFFBOARD
                    t_cut = time.monotonic()
                    relay.set_faults(LinkFaults(loss=1.0))  # the link is cut
                    return t_cut
                finally:
                    mavsdk.destroy()

            t_cut = asyncio.run(asyncio.wait_for(fly(), 60))
            hb = gcs.wait_mode(main=4, sub=3, timeout_s=5.0, since=t_cut)  # Hold, over the GCS link
            assert hb.received_at - t_cut <= 1.0 + 0.5  # COM_OF_LOSS_T + 0.5 s
        counters = relay.counters
        assert counters["lost"] > 0 and counters["duplicated"] > 0 and counters["reordered"] > 0
    finally:
        relay.close()


def test_zenoh_traffic_comes_back_after_the_relay_resets_its_connection():
    ns = unique_ns()
    heard = []
    lock = threading.Lock()

    def on_sample(key, payload):
        with lock:
            heard.append(time.monotonic())

    with router() as (endpoint, _):
        host, port = endpoint.removeprefix("tcp/").split(":")
        with TcpRelay(("127.0.0.1", 0), (host, int(port)), faults=LinkFaults(delay_s=0.01)) as relay, \
                ZenohBus(ns, connect=[endpoint]) as sub:
            sub.subscribe(wire.traffic_selector(ns), on_sample)
            # As a client: a peer would meet the subscriber directly (gossip), around the relay.
            with process("traffic", "--id", "intruder-1", "--behavior", "hold", "--at", "5,0,-10", "--rate", "20",
                         "--zenoh-connect", f"tcp/127.0.0.1:{relay.listen[1]}", "--zenoh-mode", "client",
                         "--ns", ns, "--duration", "30"):
                wait_for(lambda: len(heard) > 20, 15.0, "traffic through the relay")
                relay.reset(refuse_s=1.0)
                t_reset = time.monotonic()
                time.sleep(0.3)
                with lock:
                    quiet_from = len(heard)
                wait_for(lambda: relay.counters["accepted"] >= 2 and len(heard) > quiet_from + 20, 20.0,
                         "traffic after the reset")
                with lock:
                    resumed = next(t for t in heard[quiet_from:] if t > t_reset + 0.3)
        assert relay.counters["resets"] == 1  # (reconnections inside the 1 s are refused: counted, not required)
        assert 1.0 <= resumed - t_reset <= 10.0  # not before the relay carries it again, and then soon
