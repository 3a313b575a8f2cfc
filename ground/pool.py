"""A small pool of worker processes for long batches of independent runs (studies, campaigns).

``imap(func, items, workers)`` yields ``(index, result)`` as each item ends. Workers are spawned
(a clean interpreter each: no inherited sockets or threads) and ignore Ctrl-C; the caller decides.
A worker that dies yields :class:`WorkerDied` for the item it held, and a replacement takes its
place; leaving the loop early (Ctrl-C, SIGTERM, an exception) terminates them all.
``multiprocessing.Pool`` hangs when a worker dies, and ``concurrent.futures`` cannot stop running
workers, so neither fits a batch that must stop on Ctrl-C and survive a crash.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import queue
import signal
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("cmpc.pool")


@dataclass(frozen=True)
class WorkerDied:
    """The item's worker process ended without a result (killed, or crashed in native code)."""

    exitcode: int | None


def imap(func: Callable, items: list, workers: int) -> Iterator[tuple[int, object]]:
    """``(k, func(items[k]))`` for every item, in the order they end; in this process if
    ``workers`` <= 1. ``func`` and the items must pickle (a module-level function)."""
    if workers <= 1 or len(items) <= 1:
        for k, item in enumerate(items):
            yield k, func(item)
        return
    ctx = multiprocessing.get_context("spawn")
    tasks, results = ctx.Queue(), ctx.Queue()
    for k, item in enumerate(items):
        tasks.put((k, item))
    procs: dict[int, multiprocessing.Process] = {}
    holding: dict[int, int] = {}  # worker pid -> the item it works on
    ended: set[int] = set()

    def start() -> None:
        tasks.put(None)  # its stop, after every item
        p = ctx.Process(target=_worker, args=(func, tasks, results), daemon=True)
        p.start()
        procs[p.pid] = p

    for _ in range(min(workers, len(items))):
        start()
    try:
        while len(ended) < len(items):
            try:
                kind, pid, k, result = results.get(timeout=0.5)
            except queue.Empty:
                for pid, p in list(procs.items()):
                    if p.is_alive():
                        continue
                    del procs[pid]
                    if pid in holding:
                        k = holding.pop(pid)
                        ended.add(k)
                        yield k, WorkerDied(p.exitcode)
                        start()
                if not procs:  # every worker gone, items unaccounted for: taken by one that died at once
                    for k in sorted(set(range(len(items))) - ended):
                        ended.add(k)
                        yield k, WorkerDied(None)
                continue
            if kind == "start":
                holding[pid] = k
            else:
                holding.pop(pid, None)
                ended.add(k)
                yield k, result
    finally:
        for p in procs.values():
            p.terminate()
        for p in procs.values():
            p.join(timeout=10)
        for q in (tasks, results):
            # Items no worker took stay in the queue's buffer: its feeder thread, blocked on the full
            # pipe nobody reads now, must not hold up this process's exit.
            q.cancel_join_thread()
            q.close()


def _worker(func: Callable, tasks, results) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent decides
    while (item := tasks.get()) is not None:
        k, arg = item
        results.put(("start", os.getpid(), k, None))
        results.put(("done", os.getpid(), k, func(arg)))


class RunLog:
    """A batch's records on disk: ``runs.jsonl`` (one JSON record a line, appended as each run ends,
    so a stopped batch keeps what finished) and ``failures.jsonl`` (failed runs, with tracebacks).

    ``valid(rec)`` raises KeyError, TypeError or ValueError for what is not a whole record."""

    def __init__(self, out: Path, valid: Callable[[dict], object], runs: str = "runs.jsonl",
                 failures: str = "failures.jsonl"):
        self.runs_path, self.failures_path, self.valid = out / runs, out / failures, valid
        self._runs = self._failures = None

    def read(self) -> list[dict]:
        """The whole records; a line that is not one (cut short by a kill mid-write, say) is skipped,
        so its run is flown again."""
        out = []
        if not self.runs_path.exists():
            return out
        for n, line in enumerate(self.runs_path.read_bytes().splitlines(), 1):
            try:
                rec = json.loads(line.decode())
                self.valid(rec)
                out.append(rec)
            except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError):
                log.warning("%s:%d: not a complete record; that run is flown again", self.runs_path, n)
        return out

    def __enter__(self) -> RunLog:
        cut = self.runs_path.exists() and self.runs_path.stat().st_size and \
            not self.runs_path.read_bytes().endswith(b"\n")
        self._runs = self.runs_path.open("a")
        self._failures = self.failures_path.open("a")
        if cut:
            self._runs.write("\n")  # the next record starts on a line of its own
        return self

    def __exit__(self, *exc) -> None:
        self._runs.close()
        self._failures.close()

    def add(self, rec: dict) -> None:
        self._runs.write(json.dumps(rec) + "\n")
        self._runs.flush()

    def fail(self, rec: dict) -> None:
        self._failures.write(json.dumps(rec) + "\n")
        self._failures.flush()


def finish(stopped: str, failures: int, kept: int, total: int, failures_path: Path, resume: str) -> int:
    """Say how a batch ended and give its exit code: 0, 1 with failed runs, 130 when Ctrl-C stopped it;
    SIGTERM re-raises :class:`ground.signals.Terminated` (exit 143)."""
    import sys

    from ground.signals import Terminated

    if failures:
        print(f"{failures} runs failed (their tracebacks: {failures_path}); --resume flies them again",
              file=sys.stderr)
    if stopped:
        print(f"{stopped}: {kept} of {total} runs kept; `{resume}` continues", file=sys.stderr)
        if stopped == "terminated":
            raise Terminated
        return 130
    return 1 if failures else 0
