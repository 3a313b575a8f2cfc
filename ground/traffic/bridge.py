"""`cmpc traffic --bridge-mavlink URL`: real (or recorded) ADS-B traffic into the Zenoh airspace.

It reads ``ADSB_VEHICLE`` from a MAVLink source (an ADS-B receiver on a serial port, a UDP stream,
an autopilot that forwards its receiver's reports), refuses what the controller's rules refuse
(:mod:`broadcast.reports`: invalid fields, pressure altitude, implausible jumps and speeds; counted
by reason) and publishes each accepted report as that aircraft's traffic state, id ``icao-XXXXXX``
(ADS-B does not carry our ids), time-stamped when it arrived less its ``tslc``. With a fleet key the
bridge signs what it publishes: readers then trust the bridge's checks, not the aircraft, which
ADS-B cannot authenticate.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import time

from broadcast import adsb, wire
from broadcast.reports import ReportTable

log = logging.getLogger("cmpc.traffic")

POLL_S = 0.2


class MavlinkBridge:
    """Construct with an open MAVLink connection (pymavlink's) and an open bus; :meth:`run`."""

    def __init__(self, conn, bus, fleet_key: bytes | None = None, duration_s: float | None = None,
                 max_speed_m_s: float = wire.MAX_SPEED_M_S, radius_m: float = 0.3):
        self.conn, self.bus, self.fleet_key, self.duration_s = conn, bus, fleet_key, duration_s
        self.rules = ReportTable(max_tracks=256, max_speed_m_s=max_speed_m_s, adsb_radius_m=radius_m)
        self.published = 0
        self.refused: collections.Counter[str] = collections.Counter()
        self._stop = False

    def stop(self, *_args) -> None:
        self._stop = True

    def run(self) -> int:
        t0 = time.monotonic()
        while not self._stop and (self.duration_s is None or time.monotonic() - t0 < self.duration_s):
            try:
                msg = self.conn.recv_match(type="ADSB_VEHICLE", blocking=True, timeout=POLL_S)
            except Exception:  # noqa: BLE001 - pymavlink raises many types on garbage; count, never crash
                self.refused["bad-data"] += 1
                continue
            if msg is not None:
                self.take(msg, int(time.time() * 1e6))
        return self.published

    def take(self, msg, now_us: int) -> bool:
        """One ADSB_VEHICLE: published if the rules accept it."""
        report = adsb.report_from_message(msg)
        heard = report and self.rules.offer_adsb(report, now_us)
        if not heard:
            self.refused[heard.reason] += 1
            return False
        state = dataclasses.replace(heard.state, seq=self.published)  # increasing per aircraft too
        self.bus.put(wire.traffic_key(self.bus.ns, state.id), state.encode(self.fleet_key))
        self.published += 1
        return True


def open_source(url: str, baud: int):
    """A pymavlink connection: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` or a
    serial device (``/dev/ttyUSB0``) at ``baud``."""
    from pymavlink import mavutil

    try:
        return mavutil.mavlink_connection(url, baud=baud, dialect="common", source_system=255,
                                          source_component=190)
    except Exception as e:  # noqa: BLE001 - pymavlink raises OSError, ValueError, serial errors...
        raise OSError(f"--bridge-mavlink {url}: {e}") from None
