"""The track table: the latest state of every other aircraft, in local NED, for the controller.

Reports arrive on Zenoh's callback thread (:meth:`TrackTable.offer`) and the control loop reads a
consistent snapshot (:meth:`TrackTable.snapshot`); a lock hands them over. Every report is
validated; a refused one is counted by reason and never reaches a track:

* the payload does not decode (see :mod:`fc.wire`), or is unsigned / badly signed with a fleet key;
* the key's id and the payload's id differ ("id-mismatch"); our own broadcast is ignored, and
  counted apart (``ignored_own``);
* it is older than or as old as the track's last report ("out-of-order", "duplicate");
* its time is further in the future than ``future_tolerance_us`` ("future");
* the table is full of live tracks ("capacity").

A track with no report for ``stale_us`` is lost: it leaves the snapshot (so the predictions) and
is forgotten after ``forget_us``. Time is passed in (microseconds), never read here.
"""

from __future__ import annotations

import threading
from collections import Counter
from dataclasses import dataclass

import numpy as np

from fc import wire
from fc.frames import Origin, geodetic_to_ned


@dataclass(frozen=True)
class Track:
    id: str
    t_us: int                 # the report's own time stamp
    received_us: int          # when we got it
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    radius_m: float
    seq: int | None


class TrackTable:
    def __init__(self, origin: Origin, own_id: str | None = None, *, max_tracks: int = 32,
                 stale_us: int = 1_500_000, forget_us: int = 30_000_000, future_tolerance_us: int = 500_000,
                 fleet_key: bytes | None = None):
        self.origin = origin
        self.own_id = own_id
        self.max_tracks = max_tracks
        self.stale_us = stale_us
        self.forget_us = forget_us
        self.future_tolerance_us = future_tolerance_us
        self.fleet_key = fleet_key
        self.accepted = 0
        self.ignored_own = 0  # our own broadcasts: expected, not an error
        self.rejected: Counter[str] = Counter()
        self._tracks: dict[str, Track] = {}
        self._lock = threading.Lock()

    def offer(self, key: str, payload: bytes, now_us: int) -> bool:
        """Take one report (from any thread); True if it updated a track."""
        key_id = wire.id_from_key(key)
        if key_id is None:
            return self._reject("bad-key")
        state = wire.decode_traffic(payload, key_id, self.fleet_key)
        if not state:
            return self._reject(state.reason)
        if state.id == self.own_id:
            with self._lock:
                self.ignored_own += 1
            return False
        if state.t_us > now_us + self.future_tolerance_us:
            return self._reject("future")
        pos = geodetic_to_ned(state.lat_deg, state.lon_deg, state.alt_m, self.origin)
        track = Track(state.id, state.t_us, now_us, pos, np.array(state.vel_ned_m_s), state.radius_m, state.seq)
        with self._lock:
            last = self._tracks.get(state.id)
            if last is not None:
                if state.t_us == last.t_us:
                    return self._reject("duplicate", locked=True)
                if state.t_us < last.t_us:
                    return self._reject("out-of-order", locked=True)
            elif len(self._tracks) >= self.max_tracks and not self._evict(now_us):
                return self._reject("capacity", locked=True)
            self._tracks[state.id] = track
            self.accepted += 1
        return True

    def snapshot(self, now_us: int) -> list[Track]:
        """Live tracks (reported within ``stale_us``), nearest-id order; forgets very old ones."""
        with self._lock:
            for tid in [t.id for t in self._tracks.values() if now_us - t.received_us > self.forget_us]:
                del self._tracks[tid]
            return sorted((t for t in self._tracks.values() if now_us - t.received_us <= self.stale_us),
                          key=lambda t: t.id)

    def lost(self, now_us: int) -> list[str]:
        with self._lock:
            return sorted(t.id for t in self._tracks.values() if now_us - t.received_us > self.stale_us)

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {"accepted": self.accepted, **{f"rejected_{k}": v for k, v in sorted(self.rejected.items())}}

    def _evict(self, now_us: int) -> bool:
        """Make room by dropping the longest-lost track; False if every track is live."""
        lost = [t for t in self._tracks.values() if now_us - t.received_us > self.stale_us]
        if not lost:
            return False
        del self._tracks[min(lost, key=lambda t: t.received_us).id]
        return True

    def _reject(self, reason: str, locked: bool = False) -> bool:
        if locked:
            self.rejected[reason] += 1
        else:
            with self._lock:
                self.rejected[reason] += 1
        return False
