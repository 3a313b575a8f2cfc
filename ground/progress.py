"""A progress bar for long ground work: one redrawn line on a terminal, a line per step otherwise."""

from __future__ import annotations

import sys
import time

ETA_FROM = 0.01  # no time left is estimated from less than this much done: it would be noise


class Progress:
    """``progress(fraction)`` as work goes on, ``done(text)`` at the end. On a terminal one line is
    redrawn; elsewhere (logs, CI) a line is written each time another ``1 / lines`` is done. With
    ``eta``, the time left is estimated from the rate so far."""

    def __init__(self, label: str, stream=None, *, lines: int = 4, eta: bool = False):
        self.label, self.stream = label, stream or sys.stderr
        self.tty = self.stream.isatty()
        self.lines, self.eta = lines, eta
        self._step, self.started, self.note = -1, time.monotonic(), ""

    def __call__(self, fraction: float, note: str = "") -> None:
        fraction = min(max(fraction, 0.0), 1.0)
        self.note = note
        if self.tty:
            bar = "#" * int(fraction * 30)
            self.stream.write(f"\r{self.label} [{bar:<30}] {fraction * 100:3.0f}%{self._eta(fraction)} {note}\033[K")
            self.stream.flush()
        elif int(fraction * self.lines) > self._step:
            self._step = int(fraction * self.lines)
            self.stream.write(f"{self.label}: {fraction * 100:.0f}%{self._eta(fraction)} {note}".rstrip() + "\n")
            self.stream.flush()

    def done(self, text: str = "", word: str = "done") -> None:
        took = f" in {duration_text(time.monotonic() - self.started)}" if self.eta else ""
        if self.tty:
            self.stream.write(f"\r{self.label} [{'#' * 30}] {word}{took} {text}\033[K\n")
        else:
            self.stream.write(f"{self.label}: {word}{took} {text}".rstrip() + "\n")
        self.stream.flush()

    def _eta(self, fraction: float) -> str:
        if not self.eta or fraction < ETA_FROM:
            return ""
        elapsed = time.monotonic() - self.started
        return f", {duration_text(elapsed * (1 - fraction) / fraction)} left"


def duration_text(s: float) -> str:
    """12s, 3m05s, 1h02m."""
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"


class BatchProgress:
    """The bar of a batch of runs (a study, a campaign): runs done of all, their rate, the time left."""

    def __init__(self, label: str):
        self.label, self.total, self.start = label, 0, 0
        self.bar: Progress | None = None

    def begin(self, total: int, start: int) -> None:
        """``total`` runs, ``start`` of them done before (a resumed batch)."""
        self.total, self.start = total, start
        self.bar = Progress(self.label, lines=20, eta=True)

    def step(self, done: int) -> None:
        left = self.total - self.start
        rate = (done - self.start) / max(time.monotonic() - self.bar.started, 1e-9)
        self.bar((done - self.start) / left if left else 1.0, f"{done}/{self.total} runs, {rate:.1f}/s")

    def done(self, text: str, stopped: bool = False) -> None:
        if self.bar is not None:
            self.bar.done(text, "stopped" if stopped else "done")
