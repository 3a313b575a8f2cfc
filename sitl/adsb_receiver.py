"""A simulated ADS-B receiver on the vehicle (a pingRX, as PX4 and ArduPilot take one): it hears the
traffic broadcast on Zenoh and hands each aircraft to the links as MAVLink ``ADSB_VEHICLE`` (and,
optionally, as Remote ID: ``OPEN_DRONE_ID_BASIC_ID`` and ``OPEN_DRONE_ID_LOCATION``).

Reports are taken by the same rules as the controller's track table (:mod:`broadcast.reports`:
decoding, signing, order, our own id ignored). Each link gets an aircraft at most ``rate_hz``
times a second, as soon as a new report of it has been heard (so the message is as fresh as the
report), like a receiver would:

* beyond ``range_m`` from the vehicle an aircraft is not heard (counted ``out_of_range``);
* a report is held ``latency_s`` before it is passed on;
* each message is lost with probability ``drop_probability`` (seeded; counted ``dropped``).

Field units and identity: :mod:`broadcast.adsb`, :mod:`broadcast.remote_id`. Time here is wall-clock
UNIX microseconds, the clock of the traffic reports.
"""

from __future__ import annotations

import math
import random
from collections import Counter, deque
from dataclasses import dataclass

import pymap3d

from broadcast.reports import Heard, ReportTable
from broadcast.wire import TrafficState
from sitl.config import FieldOrigin

MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 10.0


@dataclass(frozen=True)
class AdsbOptions:
    rate_hz: float = 2.0
    range_m: float = 10_000.0
    latency_s: float = 0.0
    drop_probability: float = 0.0
    seed: int = 0

    def __post_init__(self):
        checks = (("rate_hz", "--adsb-rate", MIN_RATE_HZ <= self.rate_hz <= MAX_RATE_HZ, "within [1, 10] Hz"),
                  ("range_m", "--adsb-range", self.range_m > 0, "a positive number of metres"),
                  ("latency_s", "--adsb-latency", 0 <= self.latency_s <= 10, "within [0, 10] s"),
                  ("drop_probability", "--adsb-drop", 0 <= self.drop_probability < 1, "within [0, 1)"),
                  ("seed", "--adsb-seed", 0 <= self.seed < 2**63, "an integer >= 0"))
        for name, option, ok, what in checks:
            if not (math.isfinite(getattr(self, name)) and ok):
                raise ValueError(f"{option} must be {what}, got {getattr(self, name)!r}")


class AdsbReceiver:
    def __init__(self, own_id: str, origin: FieldOrigin, opts: AdsbOptions = AdsbOptions(),
                 fleet_key: bytes | None = None):
        self.opts = opts
        self.origin = origin
        self.table = ReportTable(own_id, fleet_key=fleet_key, max_tracks=64)
        self.counters: Counter[str] = Counter()
        self._rng = random.Random(opts.seed)
        self._pending: dict[str, deque[Heard]] = {}      # aircraft -> reports not yet passed on
        self._passed: dict[str, Heard] = {}              # aircraft -> the report links get now
        self._interval_us: dict[str, int] = {}           # link -> period per aircraft
        self._last_sent: dict[tuple[str, str], tuple[int, int]] = {}  # (link, aircraft) -> (t_us, sent at)
        self._onboard_seen: dict[str, int] = {}          # aircraft -> the report the autopilot got last

    def on_sample(self, key: str, payload: bytes, now_us: int) -> None:
        """A Zenoh sample (on Zenoh's thread: the table locks)."""
        self.table.offer(key, payload, now_us)

    def set_interval(self, link: str, interval_us: int) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for ADSB_VEHICLE on ``link``: -1 off, 0 the default, else the
        period per aircraft, held within the receiver's 1 to 10 Hz."""
        if interval_us == 0:
            self._interval_us.pop(link, None)
        else:
            self._interval_us[link] = -1 if interval_us < 0 else int(min(max(interval_us, 1e6 / MAX_RATE_HZ),
                                                                         1e6 / MIN_RATE_HZ))

    def due(self, link: str, now_us: int, vehicle_ned_m) -> list[tuple[TrafficState, float]]:
        """The reports ``link`` should pass on now, each with its time since heard (s)."""
        interval = self._interval_us.get(link, round(1e6 / self.opts.rate_hz))
        if interval < 0:
            return []
        self._advance(now_us)
        out = []
        for aid, heard in self._passed.items():
            last = self._last_sent.get((link, aid))
            if last is not None and (heard.t_us == last[0] or now_us - last[1] < interval):
                continue
            self._last_sent[(link, aid)] = (heard.t_us, now_us)
            s = heard.state
            n, e, d = pymap3d.geodetic2ned(s.lat_deg, s.lon_deg, s.alt_m, self.origin.lat_deg, self.origin.lon_deg,
                                           self.origin.alt_m)
            if math.dist((n, e, d), tuple(vehicle_ned_m)) > self.opts.range_m:
                self.counters["out_of_range"] += 1
                continue
            if self.opts.drop_probability and self._rng.random() < self.opts.drop_probability:
                self.counters["dropped"] += 1
                continue
            out.append((s, (now_us - heard.received_us) * 1e-6))
            self.counters["sent"] += 1
        return out

    def onboard(self, now_us: int, vehicle_ned_m) -> list[tuple[TrafficState, float]]:
        """Each report passed on (after the latency) once, for the vehicle's own traffic avoidance, with
        its time since heard (s): within range, but not through the links' drops, rates or counters."""
        self._advance(now_us)
        out = []
        for aid, heard in self._passed.items():
            if self._onboard_seen.get(aid) == heard.t_us:
                continue
            self._onboard_seen[aid] = heard.t_us
            s = heard.state
            n, e, d = pymap3d.geodetic2ned(s.lat_deg, s.lon_deg, s.alt_m, self.origin.lat_deg, self.origin.lon_deg,
                                           self.origin.alt_m)
            if math.dist((n, e, d), tuple(vehicle_ned_m)) <= self.opts.range_m:
                out.append((s, (now_us - heard.received_us) * 1e-6))
        for aid in [a for a in self._onboard_seen if a not in self._passed]:
            del self._onboard_seen[aid]
        return out

    def _advance(self, now_us: int) -> None:
        """Queue the reports heard since the last call; pass on those older than the latency."""
        live = {h.id: h for h in self.table.heard(now_us)}
        for table in (self._passed, self._pending):
            for aid in [a for a in table if a not in live]:
                del table[aid]
        for key in [k for k in self._last_sent if k[1] not in live]:
            del self._last_sent[key]
        latency_us = self.opts.latency_s * 1e6
        for aid, heard in live.items():
            queue = self._pending.setdefault(aid, deque(maxlen=256))
            if not queue or queue[-1].t_us != heard.t_us:
                if self._passed.get(aid) is None or self._passed[aid].t_us != heard.t_us:
                    queue.append(heard)
            while queue and now_us - queue[0].received_us >= latency_us:
                self._passed[aid] = queue.popleft()
