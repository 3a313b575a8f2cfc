"""The latest report of every other aircraft, from Zenoh and from ADS-B, with the checks every
receiver applies (the controller's track table, the vehicle's simulated ADS-B receiver, the monitor).

Reports arrive on other threads (Zenoh's callbacks, a MAVSDK stream) and readers take consistent
snapshots; a lock hands them over. A refused report is counted by reason and never stored:

* a Zenoh payload that does not decode (:mod:`broadcast.wire`), unsigned or badly signed with a
  fleet key, or whose id differs from its key's ("id-mismatch"); our own broadcast is ignored and
  counted apart (``ignored_own``);
* older than or as old as the aircraft's last report ("out-of-order", "duplicate"), or further in
  the future than ``future_tolerance_us`` ("future");
* the table full of live aircraft ("capacity").

ADS-B is unauthenticated (anyone can transmit any ADSB_VEHICLE), so an ADS-B report must also be
plausible: refused when it moves faster than ``max_speed_m_s`` ("too-fast"), lies further from the
aircraft's last report than it could have flown since ("jump"), or, with a fleet key, disagrees with
a live signed Zenoh report of the same aircraft ("disagrees-signed"). An ADS-B report has no time
stamp of its own: its time is when it was received, less its ``tslc``. One aircraft is one entry,
whichever source reports it (the ICAO address of a Zenoh id is :func:`broadcast.adsb.icao_address`);
the freshest report wins and the entry says which source gave it.

An aircraft with no report for ``stale_us`` (``adsb_stale_us`` when ADS-B gave its last, which comes
at 1 Hz from many receivers) is lost: it leaves the snapshot, and is forgotten after ``forget_us``.
Time is passed in (microseconds), never read here. Standard library only.
"""

from __future__ import annotations

import math
import threading
from collections import Counter
from dataclasses import dataclass

from broadcast import adsb, wire

ZENOH, ADSB = "zenoh", "adsb"


@dataclass(frozen=True)
class Heard:
    """One aircraft's latest report: the state, when it arrived and from which source."""

    state: wire.TrafficState
    received_us: int
    source: str
    signed: bool = False

    @property
    def id(self) -> str:
        return self.state.id

    @property
    def t_us(self) -> int:
        return self.state.t_us


class ReportTable:
    def __init__(self, own_id: str | None = None, *, max_tracks: int = 32, stale_us: int = 1_500_000,
                 adsb_stale_us: int = 3_000_000, forget_us: int = 30_000_000, future_tolerance_us: int = 500_000,
                 fleet_key: bytes | None = None, max_speed_m_s: float = 30.0, jump_tolerance_m: float = 1.0,
                 adsb_radius_m: float = 0.3):
        self.own_id = own_id
        self.max_tracks = max_tracks
        self.stale_us = stale_us
        self.adsb_stale_us = adsb_stale_us
        self.forget_us = forget_us
        self.future_tolerance_us = future_tolerance_us
        self.fleet_key = fleet_key
        self.max_speed_m_s = max_speed_m_s
        self.jump_tolerance_m = jump_tolerance_m
        self.adsb_radius_m = adsb_radius_m
        self.accepted = 0
        self.accepted_by_source: Counter[str] = Counter()
        self.ignored_own = 0  # our own broadcasts: expected, not an error
        self.rejected: Counter[str] = Counter()
        self._entries: dict[str, tuple[Heard, object]] = {}  # id -> (the report, what readers get)
        self._ids_by_icao: dict[int, str] = {} if own_id is None else {adsb.icao_address(own_id): own_id}
        self._lock = threading.Lock()

    # --- offering ---------------------------------------------------------------------------

    def offer(self, key: str, payload: bytes, now_us: int) -> bool | wire.Rejected:
        """One Zenoh report (from any thread): True if it updated an aircraft, else why not (falsy)."""
        key_id = wire.id_from_key(key)
        if key_id is None:
            return self._reject("bad-key")
        state = wire.decode_traffic(payload, key_id, self.fleet_key)
        if not state:
            return self._reject(state.reason)
        return self._offer(state, now_us, ZENOH, signed=self.fleet_key is not None)

    def offer_adsb(self, report: adsb.AdsbReport, now_us: int) -> bool | wire.Rejected:
        """One ADS-B report (from any thread), checked for plausibility: True if it updated an aircraft,
        else why not (falsy)."""
        bad = adsb.check_report(report)
        if bad is not None:
            return self._reject(bad.reason)
        aircraft_id = self.id_of(report.icao)
        state = adsb.traffic_state(report, aircraft_id, now_us - report.tslc_s * 1_000_000, self.adsb_radius_m)
        if math.hypot(*state.vel_ned_m_s) > self.max_speed_m_s:
            return self._reject("too-fast")
        return self._offer(state, now_us, ADSB)

    def id_of(self, icao: int) -> str:
        """The id of the aircraft with this ICAO address: as heard on Zenoh, else ``icao-XXXXXX``."""
        with self._lock:
            return self._ids_by_icao.get(icao) or adsb.bridged_id(icao)

    def _offer(self, state: wire.TrafficState, now_us: int, source: str, signed: bool = False) -> bool | wire.Rejected:
        if state.id == self.own_id:
            with self._lock:
                self.ignored_own += 1
            return wire.Rejected("own")
        if state.t_us > now_us + self.future_tolerance_us:
            return self._reject("future")
        heard = Heard(state, now_us, source, signed)
        view = self._view(heard)
        with self._lock:
            if source == ZENOH and state.id not in self._entries:
                self._ids_by_icao.setdefault(adsb.icao_address(state.id), state.id)
                self._entries.pop(adsb.bridged_id(adsb.icao_address(state.id)), None)  # heard on ADS-B first
            last = self._entries.get(state.id, (None,))[0]
            if last is not None:
                if source == ADSB and (why := self._implausible(state, last, now_us)):
                    return self._reject(why, locked=True)
                if state.t_us == last.t_us:
                    return self._reject("duplicate", locked=True)
                if state.t_us < last.t_us:
                    return self._reject("out-of-order" if last.source == source else "superseded", locked=True)
            elif len(self._entries) >= self.max_tracks and not self._evict(now_us):
                return self._reject("capacity", locked=True)
            self._entries[state.id] = (heard, view)
            self.accepted += 1
            self.accepted_by_source[source] += 1
        return True

    def _implausible(self, state: wire.TrafficState, last: Heard, now_us: int) -> str | None:
        """Why an ADS-B report cannot be the aircraft of ``last`` (called with the lock held)."""
        dt_s = abs(state.t_us - last.t_us) * 1e-6
        distance = _distance_m(state, last.state)
        if distance > self.max_speed_m_s * dt_s + self.jump_tolerance_m:
            return "jump"
        if last.signed and now_us - last.received_us <= self.stale_us:
            speed = max(math.hypot(*state.vel_ned_m_s), math.hypot(*last.state.vel_ned_m_s))
            if distance > speed * dt_s + self.jump_tolerance_m:
                return "disagrees-signed"
        return None

    def _view(self, heard: Heard):
        """What readers get of a report (a subclass gives its own view, e.g. in local NED)."""
        return heard

    # --- reading ----------------------------------------------------------------------------

    def live(self, now_us: int) -> list:
        """The views of the live aircraft (reported within their staleness), by id; forgets very old ones."""
        with self._lock:
            for aid in [h.id for h, _ in self._entries.values() if now_us - h.received_us > self.forget_us]:
                del self._entries[aid]
            return [v for aid, (h, v) in sorted(self._entries.items()) if not self._is_lost(h, now_us)]

    def heard(self, now_us: int) -> list[Heard]:
        """The live aircraft's reports themselves, by id."""
        with self._lock:
            return [h for _, (h, _v) in sorted(self._entries.items()) if not self._is_lost(h, now_us)]

    def lost(self, now_us: int) -> list[str]:
        with self._lock:
            return sorted(h.id for h, _ in self._entries.values() if self._is_lost(h, now_us))

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {"accepted": self.accepted,
                    **{f"accepted_{k}": v for k, v in sorted(self.accepted_by_source.items())},
                    **{f"rejected_{k}": v for k, v in sorted(self.rejected.items())}}

    def _is_lost(self, heard: Heard, now_us: int) -> bool:
        return now_us - heard.received_us > (self.adsb_stale_us if heard.source == ADSB else self.stale_us)

    def _evict(self, now_us: int) -> bool:
        """Make room by dropping the longest-lost aircraft; False if every one is live."""
        lost = [h for h, _ in self._entries.values() if self._is_lost(h, now_us)]
        if not lost:
            return False
        del self._entries[min(lost, key=lambda h: h.received_us).id]
        return True

    def _reject(self, reason: str, locked: bool = False) -> wire.Rejected:
        if locked:
            self.rejected[reason] += 1
        else:
            with self._lock:
                self.rejected[reason] += 1
        return wire.Rejected(reason)


_A, _B = 6378137.0, 6356752.31424518  # WGS-84 semi-axes (m)


def _ecef(s: wire.TrafficState) -> tuple[float, float, float]:
    lat, lon = math.radians(s.lat_deg), math.radians(s.lon_deg)
    n = _A**2 / math.hypot(_A * math.cos(lat), _B * math.sin(lat))
    return ((n + s.alt_m) * math.cos(lat) * math.cos(lon), (n + s.alt_m) * math.cos(lat) * math.sin(lon),
            (n * (_B / _A) ** 2 + s.alt_m) * math.sin(lat))


def _distance_m(a: wire.TrafficState, b: wire.TrafficState) -> float:
    """The straight-line distance between two reported positions."""
    return math.dist(_ecef(a), _ecef(b))
