"""What every benchmark section shares: its result, its size, and a few helpers.

A section is a function ``(vehicle config, size) -> Section`` that measures our implementation next
to a reference on the same machine, in the same process, so its ratios mean something even when
absolute times vary with load.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


class Size(enum.Enum):
    """How much a section measures: ``full`` for the published figures, ``quick`` for a look,
    ``tiny`` for a test that every section still runs end to end (its figures mean little)."""

    TINY = "tiny"
    QUICK = "quick"
    FULL = "full"

    def pick(self, full, quick, tiny=None):
        """The value for this size (``tiny`` falls back to ``quick``)."""
        if self is Size.FULL:
            return full
        return quick if self is Size.QUICK or tiny is None else tiny


@dataclass
class Section:
    """A section's result: rows to print (label, formatted value) and values by key (``--json``)."""

    title: str
    rows: list[tuple[str, str]] = field(default_factory=list)
    values: dict[str, float] = field(default_factory=dict)

    def add(self, key: str, label: str, value: float, fmt: str) -> None:
        self.values[key] = value
        self.rows.append((label, fmt.format(value)))


OSQP_RHO, OSQP_RHO_TOLERANCE = 10.0, 20.0  # OSQP's start and adaptation on these QPs: 3-5x faster than its defaults


def timed(fn: Callable[[], None]) -> float:
    """Wall seconds of one call."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def converging_intruders(n_intruders: int) -> list:
    """Intruders converging on the ownship's path (0,0,0) -> (2,2,0): head-on first, then crossers."""
    from fc.cmpc.predictors import Intruder

    starts = [([2.0, 2.0, 0.0], [-0.7, -0.7, 0.0]), ([2.0, 0.0, 0.0], [-0.5, 0.5, 0.0]),
              ([0.0, 2.0, 0.0], [0.5, -0.5, 0.0]), ([1.0, 1.0, -1.6], [0.0, 0.0, 0.6])]
    return [Intruder(f"i{j}", np.array(p), np.array(v), 0.3, 2.0) for j, (p, v) in enumerate(starts[:n_intruders])]


CHROMIUM = "/usr/bin/chromium"  # Debian's; Playwright drives it (no browser download here)


def never_or(v) -> str:
    """A time to goal as a row shows it: "never" when the run did not reach it."""
    return "never" if v is None else f"{v:.2f}"
