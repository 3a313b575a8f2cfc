"""The vehicle's UDP link under floods: what one poll reads, and the wall-clock heartbeat."""

import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from ground.ports import free_udp_ports
from sitl import mavlink_link
from sitl.autopilot import Autopilot
from sitl.config import load_field_origin
from sitl.mavlink_endpoint import GCS_RATES_HZ, HEARTBEAT_MAX_GAP_S, MavlinkEndpoint
from sitl.mavlink_link import Link
from sitl.vehicle import Vehicle

M = mavlink


@pytest.fixture
def link():
    bind, remote = free_udp_ports(2)
    lk = Link("gcs", ("127.0.0.1", bind), ("127.0.0.1", remote), 1, 1, GCS_RATES_HZ)
    lk.open()
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield lk, lambda data: out.sendto(data, lk.bind)
    out.close()
    lk.close()


def heartbeat_frame() -> bytes:
    return M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(M.MAVLink(None, 255, 190))


def receive_all(lk: Link, expected: int, timeout_s: float = 2.0) -> list:
    got, end = [], time.monotonic() + timeout_s
    while len(got) < expected and time.monotonic() < end:
        got += lk.receive()
        time.sleep(0.001)
    return got


def test_a_datagram_that_does_not_start_a_frame_is_refused_without_parsing(link, monkeypatch):
    lk, send = link
    parsed = []
    real = lk.mav.parse_buffer
    monkeypatch.setattr(lk.mav, "parse_buffer", lambda data: parsed.append(data) or real(data))
    send(b"\x00garbage" + heartbeat_frame())  # a frame after junk: not how a MAVLink peer sends UDP
    send(b"")
    send(heartbeat_frame())
    assert [m.get_type() for m in receive_all(lk, 1)] == ["HEARTBEAT"]
    time.sleep(0.05)
    lk.receive()
    assert lk.counters["rx_malformed"] == 2
    assert parsed == [heartbeat_frame()]  # only the real frame reached pymavlink's parser


def test_one_poll_stops_once_its_parsing_budget_is_spent(link, monkeypatch):
    lk, send = link
    monkeypatch.setattr(mavlink_link, "MAX_POLL_S", 0.0)
    for _ in range(3):
        send(heartbeat_frame())
    time.sleep(0.05)
    assert [len(lk.receive()) for _ in range(4)] == [1, 1, 1, 0]  # at least one a poll, then the budget


def test_a_heartbeat_goes_out_on_wall_time_when_simulated_time_lags(link, cfg):
    lk, _ = link
    ep = MavlinkEndpoint(Autopilot(Vehicle(cfg, spawn_ned_m=(0, 0, -10), airborne=True)), [lk],
                         load_field_origin(), 1)
    ep.send_telemetry(0)  # every stream's first message, the heartbeat among them
    sent = lk.counters["tx_messages"]
    now = lk.heartbeat_sent_s
    ep.keep_alive(0, now + 0.5 * HEARTBEAT_MAX_GAP_S)
    assert lk.counters["tx_messages"] == sent  # heard recently: nothing extra
    ep.keep_alive(0, now + HEARTBEAT_MAX_GAP_S + 0.01)  # simulated time stood still for over a second
    assert lk.counters["tx_messages"] == sent + 1
    assert lk.heartbeat_sent_s > now
    lk.set_interval(M.MAVLINK_MSG_ID_HEARTBEAT, -1)  # a stream turned off stays off
    ep.keep_alive(0, lk.heartbeat_sent_s + 10.0)
    assert lk.counters["tx_messages"] == sent + 1
