"""The track table: the state of every other aircraft, in local NED, for the controller.

The rules of what is kept and refused (decoding, signing, order, staleness, capacity, ADS-B
plausibility) are every receiver's, in :mod:`broadcast.reports`; this table adds the controller's
view of each report: position and velocity in local NED about the field origin. With a tracker
(:mod:`fc.tracker`) each aircraft's reports feed a Kalman filter on their own time stamps, and a
snapshot hands out the filter's state at the snapshot's instant, with its position's 1-sigma;
without one, the latest report as it came.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from broadcast.reports import TIME_UNCERTAINTY_S, Heard, ReportTable
from fc.frames import Origin, geodetic_to_ned
from fc.tracker import KalmanTrack, TrackerConfig


@dataclass(frozen=True)
class Track:
    id: str
    t_us: int                 # the report's own time stamp
    received_us: int          # when we got it
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    radius_m: float
    seq: int | None
    source: str = "zenoh"     # zenoh | adsb | remote-id | truth
    future: np.ndarray | None = None  # (M+1, 3) NED positions at the controller's steps from received_us,
                                      # where the truth is known (lockstep's oracle, which takes it at the
                                      # tick's own instant: received_us = the tick's); None: a report
    cov: np.ndarray | None = None     # (3, 2, 2) a tracker's covariance of position and velocity per axis (N, E,
                                      # D), at received_us; None: no tracker

    @property
    def pos_sigma_m(self) -> np.ndarray | None:
        """(3,) the tracker's 1-sigma of the position per axis (None without one)."""
        return None if self.cov is None else KalmanTrack.position_sigma(self.cov)


class TrackTable(ReportTable):
    def __init__(self, origin: Origin, own_id: str | None = None, tracker: TrackerConfig | None = None, **rules):
        super().__init__(own_id, **rules)
        self.origin = origin
        self.tracker = tracker
        self._filters: dict[str, KalmanTrack] = {}
        self.late = 0  # reports older than their aircraft's filter (another source's): left out of it

    def snapshot(self, now_us: int) -> list[Track]:
        """Live tracks, by id; with a tracker, each its filter's state at ``now_us`` (received then)."""
        live = self.live(now_us)
        if self.tracker is None:
            return live
        out = []
        with self._lock:
            for aid in [a for a in self._filters if a not in self._entries]:
                del self._filters[aid]
            for t in live:
                f = self._filters.get(t.id)
                if f is None:
                    out.append(t)
                    continue
                x, P = f.at(now_us)
                out.append(dataclasses.replace(t, t_us=f.t_us, received_us=now_us, pos_ned_m=x[:, 0].copy(),
                                               vel_ned_m_s=x[:, 1].copy(), cov=P))
        return out

    def counters(self) -> dict[str, int]:
        out = super().counters()
        if self.late:
            out["late_for_tracker"] = self.late
        return out

    def _stored(self, heard: Heard, view: Track) -> None:
        if self.tracker is None:
            return
        s = heard.state
        sigmas = filter_accuracies(heard, self.tracker)
        f = self._filters.get(heard.id)
        if f is None:
            self._filters[heard.id] = KalmanTrack(self.tracker, s.t_us, view.pos_ned_m, view.vel_ned_m_s, sigmas)
        elif not f.update(s.t_us, view.pos_ned_m, view.vel_ned_m_s, sigmas):
            self.late += 1

    def _view(self, heard: Heard) -> Track:
        s = heard.state
        pos = geodetic_to_ned(s.lat_deg, s.lon_deg, s.alt_m, self.origin)
        return Track(s.id, s.t_us, heard.received_us, pos, np.array(s.vel_ned_m_s), s.radius_m, s.seq, heard.source)


def filter_accuracies(heard: Heard, cfg: TrackerConfig) -> tuple[float, float, float]:
    """A report's 1-sigma accuracies (horizontal, vertical, velocity) for the filter: an ADS-B
    report's time is known to a second, a Remote ID report's to 0.1 s, so its position is also off by
    up to its speed times that (added in quadrature to what it says, or to the unknown accuracy when it
    says none)."""
    s = heard.state
    h, v, vel = s.pos_acc_h_m, s.pos_acc_v_m, s.vel_acc_m_s
    dt_s = TIME_UNCERTAINTY_S.get(heard.source)
    if dt_s is None:
        return h, v, vel
    h, v = h or cfg.unknown_position_sigma_m, v or cfg.unknown_position_sigma_m
    vn, ve, vd = s.vel_ned_m_s
    return float(np.hypot(h, np.hypot(vn, ve) * dt_s)), float(np.hypot(v, abs(vd) * dt_s)), vel
