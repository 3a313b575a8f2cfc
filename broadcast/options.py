"""The Zenoh options every process shares (``--ns``, ``--zenoh-connect``, ``--zenoh-listen``,
``--zenoh-config``, ``--zenoh-mode``, ``--fleet-key``), with their checks; no Zenoh is loaded until a bus is made."""

from __future__ import annotations

import argparse

from broadcast import wire


class OptionError(ValueError):
    """A bad command-line option; the message names it."""


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ns", default="cmpc", metavar="NS", help="Zenoh key namespace (default cmpc)")
    p.add_argument("--zenoh-connect", action="append", metavar="EP",
                   help="Zenoh endpoint to connect to, repeatable (default tcp/127.0.0.1:7447, the local router)")
    p.add_argument("--zenoh-listen", action="append", metavar="EP",
                   help="Zenoh endpoint to listen on, repeatable (default tcp/127.0.0.1:0)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (default configs/zenoh.json5)")
    p.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                   help="peer (default): also meets the other peers directly, as the router tells of them; "
                        "client: only through the endpoints it connects to (a process behind one uplink, "
                        "or behind a fault relay)")
    p.add_argument("--fleet-key", metavar="FILE",
                   help="shared fleet key: sign what is sent, accept only correctly signed reports")


def bus_from_args(args):
    """The :class:`broadcast.bus.ZenohBus` the options ask for (imported here: the modules that only need
    this file's option parsing stay free of Zenoh)."""
    from broadcast.bus import ZenohBus

    try:
        return ZenohBus(args.ns, args.zenoh_mode, args.zenoh_connect, args.zenoh_listen, args.zenoh_config)
    except ValueError as e:
        raise OptionError(str(e)) from None


def fleet_key_from_args(args) -> bytes | None:
    if not args.fleet_key:
        return None
    try:
        return wire.read_fleet_key(args.fleet_key)
    except (OSError, ValueError) as e:
        raise OptionError(f"--fleet-key: {e}") from None
