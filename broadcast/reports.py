"""The latest report of every other aircraft, from Zenoh, ADS-B and Remote ID, with the checks every
receiver applies (the controller's track table, the vehicle's simulated ADS-B receiver, the monitor,
the ADS-B bridge).

Reports arrive on other threads (Zenoh's callbacks, a MAVSDK stream) and readers take consistent
snapshots; a lock hands them over. A refused report is counted by reason and never stored:

* a Zenoh payload that does not decode (:mod:`broadcast.wire`), unsigned or badly signed with a
  fleet key, or whose id differs from its key's ("id-mismatch"); our own broadcast is ignored and
  counted apart (``ignored_own``);
* as old as or older than the aircraft's last report from the same source ("duplicate",
  "out-of-order"); further in the future than ``future_tolerance_us`` ("future");
* the table full of live aircraft ("capacity"); a Zenoh report may take the place of an ADS-B-only
  aircraft, so that made-up ADS-B addresses cannot crowd the broadcasting aircraft out.

ADS-B and Remote ID are unauthenticated (anyone can transmit any ADSB_VEHICLE or OPEN_DRONE_ID_*), so
their reports are held to the same rules; here for ADS-B: an ADS-B report must also be
plausible: refused when it moves faster than ``max_speed_m_s`` ("too-fast"), when it lies further
from the aircraft's last ADS-B report than that speed allows since ("jump"; the ``jump_tolerance_m``
of slack is scaled by the time between them, so that many small steps cannot add up to a fast
one), when it is older than the staleness allows ("stale"), and, with a fleet key, when it is away
from a live signed Zenoh report of the aircraft ("disagrees-signed"). An ADS-B report has no time
stamp of its own: its time is its arrival less its ``tslc`` (whole seconds), and it counts as
received then. A Remote ID report has its own time stamp (seconds after the hour, to 0.1 s), and
its aircraft is the one its transmitter's basic ID names (``rid-<address>`` until one is heard).

One aircraft is one entry, whichever source reports it (the ICAO address of a Zenoh id is
:func:`broadcast.adsb.icao_address`). While the aircraft's Zenoh broadcast is live it is preferred,
its time stamps being exact where ADS-B's are known to a second: an ADS-B report then is not needed
("superseded", counted apart from the refusals' causes); ADS-B keeps the aircraft when its broadcast
stops, or when it has none.

An aircraft with no report for ``stale_us`` (``adsb_stale_us`` when ADS-B gave its last, which comes
at 1 Hz from many receivers) is lost: it leaves the snapshot, and is forgotten after ``forget_us``.
Time is passed in (microseconds), never read here. Standard library only.
"""

from __future__ import annotations

import math
import threading
from collections import Counter
from dataclasses import dataclass

from broadcast import adsb, remote_id, wire

ZENOH, ADSB, REMOTE_ID = "zenoh", "adsb", "remote-id"
UNSIGNED = (ADSB, REMOTE_ID)    # the sources held to the plausibility rules, and staleness of adsb_stale_us
TIME_UNCERTAINTY_S = {ADSB: 1.0,  # an ADS-B report's age is known to the second (tslc) at best
                      REMOTE_ID: remote_id.TIME_RESOLUTION_S}


@dataclass(frozen=True)
class Heard:
    """One aircraft's latest report: the state, when it counts as received, and from which source."""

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
                 fleet_key: bytes | None = None, max_speed_m_s: float = wire.MAX_SPEED_M_S,
                 jump_tolerance_m: float = 1.0, adsb_radius_m: float = 0.3):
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
        self.superseded = 0   # ADS-B reports of an aircraft whose broadcast is live: expected too
        self.rejected: Counter[str] = Counter()
        self._entries: dict[str, tuple[Heard, object]] = {}  # id -> (the latest report, what readers get)
        self._last: dict[tuple[str, str], Heard] = {}        # (id, source) -> its latest accepted report
        self._ids_by_icao: dict[int, str] = {}               # the Zenoh ids heard, by ICAO address
        self._ids_by_transmitter: dict[tuple, str] = {}      # the ids Remote ID basic IDs named, by transmitter
        self._own_icao = adsb.icao_address(own_id) if own_id else None
        self._lock = threading.Lock()

    # --- offering ---------------------------------------------------------------------------

    def offer(self, key: str, payload: bytes, now_us: int) -> Heard | wire.Rejected:
        """One Zenoh report (from any thread): what was stored, or why not (falsy)."""
        key_id = wire.id_from_key(key)
        if key_id is None:
            return self._reject("bad-key")
        state = wire.decode_traffic(payload, key_id, self.fleet_key)
        if not state:
            return self._reject(state.reason)
        if state.id == self.own_id:
            return self._ignore_own()
        if state.t_us > now_us + self.future_tolerance_us:
            return self._reject("future")
        heard = Heard(state, now_us, ZENOH, signed=self.fleet_key is not None)
        view = self._view(heard)
        icao = adsb.icao_address(state.id)
        with self._lock:
            last = self._last.get((state.id, ZENOH))
            if last is not None and (why := _order(heard, last)):
                return self._reject(why, locked=True)
            if state.id not in self._entries and not self._room(now_us, for_zenoh=True):
                return self._reject("capacity", locked=True)
            self._ids_by_icao.setdefault(icao, state.id)
            self._drop(adsb.bridged_id(icao))  # heard on ADS-B before its broadcast
            return self._store(heard, view)

    def offer_adsb(self, report: adsb.AdsbReport, now_us: int) -> Heard | wire.Rejected:
        """One ADS-B report (from any thread), checked for plausibility: what was stored, or why not."""
        bad = adsb.check_report(report)
        if bad is not None:
            return self._reject(bad.reason)
        if report.tslc_s * 1_000_000 > self.adsb_stale_us:
            return self._reject("stale")
        if math.hypot(report.ground_speed_m_s, report.climb_rate_m_s) > self.max_speed_m_s:
            return self._reject("too-fast")
        if report.icao == self._own_icao:
            return self._ignore_own()
        heard_us = now_us - report.tslc_s * 1_000_000
        with self._lock:
            aircraft_id = self._ids_by_icao.get(report.icao) or adsb.bridged_id(report.icao)
            heard = Heard(adsb.traffic_state(report, aircraft_id, heard_us, self.adsb_radius_m), heard_us, ADSB)
            return self._offer_unsigned(heard, now_us)

    def offer_basic_id(self, fields: dict) -> str | wire.Rejected:
        """An OPEN_DRONE_ID_BASIC_ID's fields: the aircraft its transmitter's reports are of."""
        named = remote_id.basic_id(fields)
        if isinstance(named, wire.Rejected):
            return self._reject(named.reason)
        mac, aircraft_id = named
        with self._lock:
            if len(self._ids_by_transmitter) >= 4 * self.max_tracks and mac not in self._ids_by_transmitter:
                del self._ids_by_transmitter[next(iter(self._ids_by_transmitter))]  # a flood: the oldest goes
            self._ids_by_transmitter[mac] = aircraft_id
            if aircraft_id != remote_id.bridged_id(mac):  # named: not by its transmitter
                self._drop(remote_id.bridged_id(mac))     # heard before its basic ID
                icao = adsb.icao_address(aircraft_id)     # its ADS-B reports are of the same aircraft
                if self._ids_by_icao.setdefault(icao, aircraft_id) == aircraft_id:
                    self._drop(adsb.bridged_id(icao))
        return aircraft_id

    def offer_remote_id(self, fields: dict, now_us: int) -> Heard | wire.Rejected:
        """An OPEN_DRONE_ID_LOCATION's fields (from any thread), checked as ADS-B is."""
        report = remote_id.location_report(fields)
        if isinstance(report, wire.Rejected):
            return self._reject(report.reason)
        if math.hypot(*report.vel_ned_m_s) > self.max_speed_m_s:
            return self._reject("too-fast")
        t_us = report.time_us(now_us)
        if t_us > now_us + self.future_tolerance_us:
            return self._reject("future")
        if now_us - t_us > self.adsb_stale_us:
            return self._reject("stale")
        with self._lock:
            aircraft_id = self._ids_by_transmitter.get(report.transmitter) or remote_id.bridged_id(report.transmitter)
            if aircraft_id == self.own_id:
                self.ignored_own += 1
                return wire.Rejected("own")
            heard = Heard(remote_id.traffic_state(report, aircraft_id, t_us, self.adsb_radius_m), now_us, REMOTE_ID)
            return self._offer_unsigned(heard, now_us)

    def _offer_unsigned(self, heard: Heard, now_us: int) -> Heard | wire.Rejected:
        """The rules an unauthenticated report is held to, after its own checks (the lock held)."""
        aircraft_id, view = heard.id, self._view(heard)
        last = self._last.get((aircraft_id, heard.source))
        if last is not None and (why := _order(heard, last) or self._jump(heard, last)):
            return self._reject(why, locked=True)
        broadcast = self._last.get((aircraft_id, ZENOH))
        if broadcast is not None and now_us - broadcast.received_us <= self.stale_us:
            why = self._disagrees(heard, broadcast) if broadcast.signed else None
            if why is None:  # plausible, and not needed while the broadcast is live
                self._last[(aircraft_id, heard.source)] = heard
                self.superseded += 1
                return wire.Rejected("superseded")
            return self._reject(why, locked=True)
        if aircraft_id not in self._entries and not self._room(now_us, for_zenoh=False):
            return self._reject("capacity", locked=True)
        return self._store(heard, view)

    def reject(self, reason: str) -> wire.Rejected:
        """A report refused before it reached the table (e.g. one that did not parse): counted."""
        return self._reject(reason)

    def _store(self, heard: Heard, view) -> Heard:
        """(the lock held)"""
        self._last[(heard.id, heard.source)] = heard
        self._entries[heard.id] = (heard, view)
        self.accepted += 1
        self.accepted_by_source[heard.source] += 1
        self._stored(heard, view)
        return heard

    def _stored(self, heard: Heard, view) -> None:
        """A report was taken (the lock held): for a subclass that keeps more than the latest."""

    def _jump(self, heard: Heard, last: Heard) -> str | None:
        dt_s = (heard.t_us - last.t_us) * 1e-6
        allowed = self.max_speed_m_s * dt_s + self.jump_tolerance_m * min(1.0, dt_s)
        return "jump" if _distance_m(heard.state, last.state) > allowed else None

    def _disagrees(self, heard: Heard, signed: Heard) -> str | None:
        """Whether an ADS-B report is away from the signed report, given the aircraft's own speed
        and how little an ADS-B report's time is known."""
        speed = math.hypot(*signed.state.vel_ned_m_s)
        dt_s = abs(heard.t_us - signed.t_us) * 1e-6 + TIME_UNCERTAINTY_S[heard.source]
        allowed = speed * dt_s + self.jump_tolerance_m
        return "disagrees-signed" if _distance_m(heard.state, signed.state) > allowed else None

    def _view(self, heard: Heard):
        """What readers get of a report (a subclass gives its own view, e.g. in local NED)."""
        return heard

    # --- reading ----------------------------------------------------------------------------

    def live(self, now_us: int) -> list:
        """The views of the live aircraft (reported within their staleness), by id; forgets very old ones."""
        with self._lock:
            self._forget(now_us)
            return [v for _, (h, v) in sorted(self._entries.items()) if not self._is_lost(h, now_us)]

    def heard(self, now_us: int) -> list[Heard]:
        """The live aircraft's reports themselves, by id."""
        with self._lock:
            self._forget(now_us)
            return [h for _, (h, _v) in sorted(self._entries.items()) if not self._is_lost(h, now_us)]

    def lost(self, now_us: int) -> list[str]:
        with self._lock:
            return sorted(h.id for h, _ in self._entries.values() if self._is_lost(h, now_us))

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {"accepted": self.accepted,
                    **{f"accepted_{k}": v for k, v in sorted(self.accepted_by_source.items())},
                    **({"superseded": self.superseded} if self.superseded else {}),
                    **{f"rejected_{k}": v for k, v in sorted(self.rejected.items())}}

    # --- housekeeping (the lock held) ------------------------------------------------------

    def _is_lost(self, heard: Heard, now_us: int) -> bool:
        return now_us - heard.received_us > (self.adsb_stale_us if heard.source in UNSIGNED else self.stale_us)

    def _forget(self, now_us: int) -> None:
        old = {aid for aid, (h, _) in self._entries.items() if now_us - h.received_us > self.forget_us}
        for aid in old:
            self._drop(aid)
        if old:
            self._ids_by_icao = {icao: aid for icao, aid in self._ids_by_icao.items() if aid not in old}
            self._ids_by_transmitter = {m: aid for m, aid in self._ids_by_transmitter.items() if aid not in old}

    def _room(self, now_us: int, for_zenoh: bool) -> bool:
        """Room for one more aircraft: free, or made by dropping the longest-lost one (or, for a
        Zenoh report, the least recently heard aircraft known only by ADS-B)."""
        if len(self._entries) < self.max_tracks:
            return True
        lost = [h for h, _ in self._entries.values() if self._is_lost(h, now_us)]
        if not lost and for_zenoh:
            lost = [h for h, _ in self._entries.values() if h.source in UNSIGNED and h.id.startswith(("icao-", "rid-"))]
        if not lost:
            return False
        self._drop(min(lost, key=lambda h: h.received_us).id)
        return True

    def _drop(self, aircraft_id: str) -> None:
        self._entries.pop(aircraft_id, None)
        for source in (ZENOH, *UNSIGNED):
            self._last.pop((aircraft_id, source), None)

    def _ignore_own(self) -> wire.Rejected:
        with self._lock:
            self.ignored_own += 1
        return wire.Rejected("own")

    def _reject(self, reason: str, locked: bool = False) -> wire.Rejected:
        if locked:
            self.rejected[reason] += 1
        else:
            with self._lock:
                self.rejected[reason] += 1
        return wire.Rejected(reason)


def _order(heard: Heard, last: Heard) -> str | None:
    """Why a report cannot follow the last one of the same source."""
    if heard.t_us == last.t_us:
        return "duplicate"
    return "out-of-order" if heard.t_us < last.t_us else None


_A, _B = 6378137.0, 6356752.31424518  # WGS-84 semi-axes (m)


def _ecef(s: wire.TrafficState) -> tuple[float, float, float]:
    lat, lon = math.radians(s.lat_deg), math.radians(s.lon_deg)
    n = _A**2 / math.hypot(_A * math.cos(lat), _B * math.sin(lat))
    return ((n + s.alt_m) * math.cos(lat) * math.cos(lon), (n + s.alt_m) * math.cos(lat) * math.sin(lon),
            (n * (_B / _A) ** 2 + s.alt_m) * math.sin(lat))


def _distance_m(a: wire.TrafficState, b: wire.TrafficState) -> float:
    """The straight-line distance between two reported positions."""
    return math.dist(_ecef(a), _ecef(b))
