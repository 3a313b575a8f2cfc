"""Flight recordings that a killed process loses at most the last second of, and that never stop a
live link: a write or flush error is logged once, counted, and turns that recording off.

* :class:`TlogWriter`: MAVLink as QGroundControl records it (``.tlog``: UNIX microseconds, big-endian,
  then the raw frame), which ``mavlogdump.py`` reads.
* :class:`JsonlWriter`: one JSON object a line.

Files are created, never overwritten: an earlier recording is not lost to a new start.
"""

from __future__ import annotations

import json
import logging
import struct
import threading
import time
from pathlib import Path

log = logging.getLogger(__name__)
FLUSH_EVERY_S = 1.0


class _Recording:
    def __init__(self, path: Path, binary: bool):
        self.path = path
        try:
            self._file = open(path, "xb" if binary else "x")
        except FileExistsError:
            raise FileExistsError(f"{path} exists: record into a new directory (nothing is overwritten)") from None
        self._lock = threading.Lock()
        self._next_flush = time.monotonic() + FLUSH_EVERY_S
        self.error: str | None = None  # why recording stopped, if it did

    def _write(self, data) -> None:
        with self._lock:
            if self.error is not None:
                return
            try:
                self._file.write(data)
                if time.monotonic() >= self._next_flush:
                    self._file.flush()
                    self._next_flush = time.monotonic() + FLUSH_EVERY_S
            except (OSError, ValueError) as e:  # a full disk, a closed file: the flight goes on
                self._fail(e)

    def flush(self) -> None:
        with self._lock:
            if self.error is None:
                try:
                    self._file.flush()
                except (OSError, ValueError) as e:
                    self._fail(e)

    def close(self) -> None:
        with self._lock:
            try:
                self._file.close()
            except OSError as e:
                self._fail(e)

    def _fail(self, e: Exception) -> None:
        self.error = f"{self.path}: {e}"
        log.error("recording stopped: %s", self.error)


class TlogWriter(_Recording):
    def __init__(self, path: Path):
        super().__init__(path, binary=True)

    def write(self, frame: bytes, t_unix_s: float) -> None:
        self._write(struct.pack(">Q", int(t_unix_s * 1e6)) + frame)


class JsonlWriter(_Recording):
    def __init__(self, path: Path):
        super().__init__(path, binary=False)

    def write(self, obj: dict) -> None:
        self._write(json.dumps(obj, separators=(",", ":")) + "\n")
