"""The stack's process descriptions write command lines the real `cmpc` parser reads back; the
supervisor runs them."""

import signal
import socket
import time
from pathlib import Path

import pytest

from fc.frames import Origin
from ground.cli import build_parser, glue_negative_vectors
from ground.launch import AdsbOut, Aircraft, Fc, Monitor, Router, Sitl, Supervisor, Traffic
from ground.ports import free_tcp_port
from tests.zenoh_procs import wait_for


def listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def parsed(what):
    argv = glue_negative_vectors(what.argv())
    return build_parser(argv[0]).parse_args(argv)


def test_each_description_parses_as_its_command_and_its_values_land():
    origin = Origin(47.397742, 8.545594, 488.0)
    s = parsed(Sitl((1.5, -2.0, -10.0), 14540, 14580, 14550, 14560, origin=origin, instance=2, speed=5.0,
                    adsb=AdsbOut("ownship-0", "ns1", "tcp/127.0.0.1:7447")))
    assert (s.command, s.airborne, s.instance, s.speed, s.offboard_port, s.gcs_bind_port, s.adsb, s.id) == \
        ("sitl", True, 2, 5.0, 14540, 14560, True, "ownship-0")
    f = parsed(Fc(14540, (2.0, 2.0, -10.0), "cmpc", "ballistic", "me", "ns1", "tcp/127.0.0.1:7447", "client",
                  log=Path("/tmp/fc.jsonl"), traffic_source="both", solver="fast", duration_s=3.5,
                  connect_timeout_s=30.0, extra=("--adsb-radius", "150")))
    assert (f.command, f.mavlink, f.controller, f.contingency, f.id, f.zenoh_mode, f.traffic_source, f.solver,
            f.duration, f.adsb_radius) == ("fc", "udpin://127.0.0.1:14540", "cmpc", "ballistic", "me", "client",
                                           "zenoh,mavlink",
                                           "fast", 3.5, 150.0)
    t = parsed(Traffic("ns1", "tcp/127.0.0.1:7447", aircraft=Aircraft("i1", "line", start=(6, 6, -10),
                                                                       end=(-4, -4, -10), speed_m_s=1.0, rate_hz=20.0),
                       duration_s=16.0, start_at_s=1_700_000_000.25))
    assert (t.command, t.id, t.behavior, t.rate, t.duration, t.start_at) == \
        ("traffic", "i1", "line", 20.0, 16.0, 1_700_000_000.25)
    m = parsed(Monitor(14550, ("127.0.0.1", 8080), "ns1", "tcp/127.0.0.1:7447", record=Path("/tmp/rec")))
    assert (m.command, m.mavlink, m.http, m.record) == ("monitor", "udpin:127.0.0.1:14550", "127.0.0.1:8080",
                                                          "/tmp/rec")
    assert parsed(Router("tcp/127.0.0.1:7447")).listen == ["tcp/127.0.0.1:7447"]


def test_an_option_left_at_none_is_left_to_the_command():
    argv = Fc(14540, (0.0, 0.0, -10.0)).argv()
    assert argv == ["fc", "--mavlink", "udpin://127.0.0.1:14540", "--goal", "0.0,0.0,-10.0"]
    assert "--airborne" not in Sitl((0, 0, 0), 1, 2, 3, 4, airborne=False).argv()


@pytest.mark.integration
def test_the_supervisor_tells_a_crash_from_an_exit_it_asked_for_and_stops_every_process(tmp_path):
    class NoId:  # cmpc traffic without --id exits 2 at once
        def argv(self):
            return ["traffic", "--behavior", "line"]

    sup = Supervisor(tmp_path)
    port = free_tcp_port()
    sup.start("router", Router(f"tcp/127.0.0.1:{port}"))
    sup.start("bad", NoId())
    wait_for(lambda: listening(port), 30, "the router to listen")  # up: its SIGTERM handler is set
    deadline = time.monotonic() + 30
    crashed = []
    while not crashed and time.monotonic() < deadline:
        crashed = sup.exited()
        time.sleep(0.05)
    assert crashed == [("bad", 2)] and sup.exited() == []  # each counted once
    assert sup.kill("router", signal.SIGTERM) == 0 and sup.exited() == []  # asked for: no crash
    port = free_tcp_port()
    first = sup.start("router", Router(f"tcp/127.0.0.1:{port}"))  # a restart under the same name
    wait_for(lambda: listening(port), 30, "the router to listen")  # up: its SIGTERM handler is set
    codes = sup.stop_all(order=["bad"])  # the named first, then every other one
    assert codes == {"bad": 2, "router": 0} and first.poll() == 0 and not sup.procs
    assert "give --id and --behavior" in (tmp_path / "bad.log").read_text()
