"""A small pool of worker processes for long batches of independent runs (studies, campaigns).

``imap(func, items, workers)`` yields ``(index, result)`` as each item ends. Workers are spawned
(a clean interpreter each: no inherited sockets or threads) and ignore Ctrl-C; the caller decides.
A worker that dies yields :class:`WorkerDied` for the item it held, and a replacement takes its
place; leaving the loop early (Ctrl-C, SIGTERM, an exception) terminates them all.
``multiprocessing.Pool`` hangs when a worker dies, and ``concurrent.futures`` cannot stop running
workers, so neither fits a batch that must stop on Ctrl-C and survive a crash.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import signal
from collections.abc import Callable, Iterator
from dataclasses import dataclass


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


def _worker(func: Callable, tasks, results) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent decides
    while (item := tasks.get()) is not None:
        k, arg = item
        results.put(("start", os.getpid(), k, None))
        results.put(("done", os.getpid(), k, func(arg)))
