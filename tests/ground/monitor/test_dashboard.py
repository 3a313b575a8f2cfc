"""The monitor's dashboard in a real headless browser, over a real vehicle, intruder and Zenoh router:
the operator sees the vehicle's mode, the intruder's distance and an alert when it comes close, and
Hold / Land act on the vehicle. A screenshot is kept in test-artifacts/."""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import time

import pytest

from broadcast import wire
from broadcast.bus import ZenohBus
from ground.ports import free_tcp_port
from tests.browser import ARTIFACTS, launch
from tests.sitl_process import sitl_process
from tests.zenoh_procs import CMPC, process, router, unique_ns, wait_for

pytestmark = pytest.mark.integration  # real processes, sockets or a browser

sync_playwright = pytest.importorskip("playwright.sync_api").sync_playwright


@contextlib.contextmanager
def monitor_process(*args: str):
    http = free_tcp_port()
    proc = subprocess.Popen([*CMPC, "monitor", "--http", f"127.0.0.1:{http}", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        def up():
            assert proc.poll() is None, proc.communicate()[1]
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", http)) == 0

        wait_for(up, 20.0, "the dashboard to listen")
        yield f"http://127.0.0.1:{http}/", proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.stderr_text = proc.communicate(timeout=5)[1]
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            raise AssertionError("cmpc monitor did not stop within 5 s of SIGTERM") from None
    assert proc.returncode == 0, proc.stderr_text


def _cell(page, table: str, key: str, value, column: str) -> str:
    loc = page.locator(f"#{table} tr[{key}='{value}'] td.{column}")
    return loc.text_content(timeout=1000) if loc.count() else ""


def test_dashboard_shows_vehicle_intruder_alert_and_commands_the_vehicle(tmp_path, chromium):
    ns = unique_ns()
    with router() as (endpoint, _), sitl_process() as sitl, \
            process("traffic", "--id", "intr-1", "--behavior", "line", "--from", "15,0.8,-10", "--to", "-15,0.8,-10",
                    "--speed", "1.5", "--ns", ns, "--zenoh-connect", endpoint), \
            monitor_process("--mavlink", f"udpin:127.0.0.1:{sitl.gcs}", "--ns", ns, "--zenoh-connect", endpoint,
                            "--record", str(tmp_path)) as (url, _mon), \
            sync_playwright() as pw:
        browser = launch(pw, chromium)
        page = browser.new_page(viewport={"width": 1500, "height": 950})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)

        # the vehicle and its mode, from its MAVLink heartbeats
        wait_for(lambda: _cell(page, "veh-table", "data-sysid", 1, "mode") == "Hold", 15.0, "mode Hold on the page")
        assert _cell(page, "veh-table", "data-sysid", 1, "armed") == "armed"
        # the intruder, its distance shrinking as it closes, then the alert when close
        first = wait_for(lambda: _cell(page, "traffic-table", "data-id", "intr-1", "distance"), 15.0, "the intruder")
        assert first.endswith(" m")
        wait_for(lambda: "level-warning" in (page.get_attribute("#alert-banner", "class") or ""), 15.0,
                 "a separation warning")
        banner = page.text_content("#alert-banner")
        assert "WARNING" in banner and "intr-1" in banner and "ownship-0" in banner
        assert "intr-1" in page.text_content("#alerts")
        # closest approach 0.8 m, 10 s after the intruder set off
        wait_for(lambda: float(_cell(page, "traffic-table", "data-id", "intr-1", "distance").split()[0]) < 2.0,
                 20.0, "the intruder within 2 m")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "dashboard.png"))

        # the page keeps being updated (the rate itself, 20/s, is measured by `make bench`: a timed
        # assertion here could fail on a busy machine, so this one only needs it to be alive and steady)
        n0 = page.evaluate("window.cmpcStats.updates")
        time.sleep(2.0)
        rate = (page.evaluate("window.cmpcStats.updates") - n0) / 2.0
        assert rate >= 5, f"{rate} updates/s"

        # malformed input is counted and shown; the page and the server go on
        pub = ZenohBus(ns, connect=[endpoint]).open()
        try:
            def rejected_shown():  # put again until the new peer's route has reached the monitor
                pub.put(wire.traffic_key(ns, "intr-9"), b'{"v": 1, "id": "intr-9", "t_us": "soon"}')
                return "traffic:missing-field" in page.text_content("#counters")

            wait_for(rejected_shown, 10.0, "the rejection shown", period_s=0.3)
            # a controller's plan: its row says the solver, the proven gap and the QPs it took
            plan = wire.PlanMessage("ownship-0", int(time.time() * 1e6), "optimal", None, 3.5, (0.0, 0.0, 0.25),
                                    (2.0, 2.0, -10.0), 1.5, (("nominal", ((0.0, 0.0, -10.0), (0.1, 0.1, -10.0))),),
                                    "exact", 0.0, 37)

            def plan_shown():
                pub.put(wire.plan_key(ns, "ownship-0"), plan.encode())
                return _cell(page, "plan-table", "data-id", "ownship-0", "nodes") == "37"

            wait_for(plan_shown, 10.0, "the plan's row", period_s=0.3)
            assert _cell(page, "plan-table", "data-id", "ownship-0", "solver") == "exact"
            assert _cell(page, "plan-table", "data-id", "ownship-0", "gap") == "0.0e+0"
        finally:
            pub.close()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"not MAVLink at all; " * 20, ("127.0.0.1", sitl.gcs))
        wait_for(lambda: "MAVLink bad data 0" not in page.text_content("#counters"), 5.0, "the bad MAVLink shown")

        # Hold and Land, each after a confirmation; Cancel sends nothing
        page.click("#btn-land")
        assert page.is_visible("#confirm") and "Land vehicle 1" in page.text_content("#confirm-text")
        page.click("#confirm-no")
        assert not page.is_visible("#confirm") and page.text_content("#action-result") == "cancelled"
        time.sleep(1.0)  # the monitor heard of no action, and the vehicle holds on
        assert page.evaluate("window.cmpcStats.snapshot.actions.length") == 0
        assert _cell(page, "veh-table", "data-sysid", 1, "mode") == "Hold"
        page.click("#btn-land")
        page.click("#confirm-yes")
        wait_for(lambda: "ACCEPTED" in page.text_content("#action-result"), 5.0, "Land accepted")
        wait_for(lambda: _cell(page, "veh-table", "data-sysid", 1, "mode") == "Land", 5.0, "mode Land")
        page.click("#btn-hold")
        assert "Hold" in page.text_content("#confirm-text")
        page.click("#confirm-yes")
        wait_for(lambda: "hold vehicle 1: ACCEPTED" in page.text_content("#action-result"), 5.0, "Hold accepted")
        wait_for(lambda: _cell(page, "veh-table", "data-sysid", 1, "mode") == "Hold", 5.0, "mode Hold again")
        page.screenshot(path=str(ARTIFACTS / "dashboard-after-hold.png"))
        assert errors == [] and page.evaluate("window.cmpcStats.badMessages") == 0
        browser.close()
    # the flight was recorded: the mode changes are in the tlog
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    modes = []
    while (m := log.recv_match(type="HEARTBEAT")) is not None:
        if m.get_srcSystem() == 1 and (not modes or modes[-1] != m.custom_mode):
            modes.append(m.custom_mode)
    hold, land = (4 << 16) | (3 << 24), (4 << 16) | (6 << 24)
    assert modes[:3] == [hold, land, hold], modes
    assert "intr-1" in (tmp_path / "traffic.jsonl").read_text()


def _overlap(a, b) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def test_the_page_reads_at_a_glance_at_1400_by_900(tmp_path, chromium):
    """A laptop's window: every column of the tables in view, no two aircraft labels on top of each
    other (three intruders at the ownship's altitude, side by side), one status in the header."""
    ns = unique_ns()
    traffic = tmp_path / "three.toml"
    traffic.write_text("".join(f'[[intruders]]\nid = "intruder-{k}"\nbehavior = "hold"\n'
                               f'at = [3.0, {0.4 * k}, -10.0]\n\n' for k in range(3)))
    with router() as (endpoint, _), sitl_process() as sitl, \
            process("traffic", "--scenario", str(traffic), "--ns", ns, "--zenoh-connect", endpoint), \
            monitor_process("--mavlink", f"udpin:127.0.0.1:{sitl.gcs}", "--ns", ns, "--zenoh-connect", endpoint) \
            as (url, _mon), sync_playwright() as pw:
        browser = launch(pw, chromium)
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(url)
        wait_for(lambda: _cell(page, "veh-table", "data-sysid", 1, "mode") == "Hold", 15.0, "the vehicle")
        wait_for(lambda: all(_cell(page, "traffic-table", "data-id", f"intruder-{k}", "level") for k in range(3)),
                 15.0, "the three intruders")
        time.sleep(1.0)  # a few pushes drawn
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "dashboard-1400x900.png"))
        for table in ("veh-table", "traffic-table", "plan-table"):
            box = page.locator(f"#{table} th:last-child").bounding_box()
            assert box is not None and box["x"] + box["width"] <= 1400, (table, box)
        assert page.evaluate("document.documentElement.scrollWidth") <= 1400  # nothing off to the side
        for view in ("map", "alt"):
            labels = page.evaluate(f"JSON.parse(document.getElementById('{view}').dataset.labels || '[]')")
            assert len(labels) == 4, (view, labels)  # the ownship and three intruders
            assert not any(_overlap(a, b) for i, a in enumerate(labels) for b in labels[i + 1:]), (view, labels)
        status = page.text_content("#link-state")
        assert status.startswith("live, ") and status.endswith("/s") and page.locator("#rate").count() == 0
        browser.close()
