"""`cmpc router`: a Zenoh router for this machine (a Python session in router mode; no zenohd needed).

Processes of one flight connect to it (configs/zenoh.json5 points at tcp/127.0.0.1:7447); other
machines join by pointing their ``--zenoh-connect`` at its listen endpoint.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from broadcast.bus import ZenohBus

log = logging.getLogger("cmpc.router")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", action="append", metavar="EP",
                   help="endpoint to listen on, repeatable (default tcp/127.0.0.1:7447: this machine only)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (default configs/zenoh.json5)")


def main(args: argparse.Namespace) -> int:
    listen = args.listen or ["tcp/127.0.0.1:7447"]
    # before the session opens: peers can use the port while zenoh.open is still returning, and a
    # signal then must stop the router cleanly too
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        bus = ZenohBus("cmpc", mode="router", connect=[], listen=listen, config_path=args.zenoh_config)
        bus.open()
    except (ValueError, OSError) as e:
        log.error("%s", e)
        return 1
    log.info("Zenoh router listening on %s (multicast scouting off)", ", ".join(listen))
    try:
        stop.wait()
    finally:
        bus.close()
    log.info("router stopped")
    return 0
