"""SIGTERM for the commands that start other processes (`cmpc scenario`, `cmpc bench`)."""

from __future__ import annotations

import signal


class Terminated(KeyboardInterrupt):
    """Raised in the main thread on SIGTERM, so a run unwinds as on Ctrl-C and its ``finally``
    blocks stop every process it started (``cmpc`` exits 143)."""


def _raise(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: the unwinding must not be cut short
    raise Terminated


def unwind_on_sigterm() -> None:
    signal.signal(signal.SIGTERM, _raise)
