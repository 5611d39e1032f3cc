"""How every PIN process reaches the Zenoh network: shared CLI flags and session settings.

Kept free of the zenoh import (the contract has no runtime dependencies but pydantic): each process
turns :func:`session_settings` into a ``zenoh.Config`` with ``insert_json5``.

Defaults are the safe ones for a hospital LAN and for CI: multicast scouting off (nothing is
discovered that was not named), no listening socket unless one is named (a Zenoh peer otherwise
listens on every interface), and a 1 s lease with 4 keep-alives so a hung peer is noticed in under
a second (middleware.md measured 0.76 s) while a crashed one is noticed in milliseconds, and deep
transmit queues for telemetry (see ``TX_QUEUE_SIZE``).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass

DEMO_ENDPOINT = "tcp/127.0.0.1:7447"
#: Transmit queue depth per priority, in batches (Zenoh default 2, max 16). Telemetry (DATA_HIGH)
#: gets the deepest queue: with the default, a 2-core machine busy starting a process dropped every
#: key for 2-3 control periods at once (seen in the demo); 16 batches ride that out.
TX_QUEUE_SIZE = {"control": 2, "real_time": 4, "interactive_high": 4, "interactive_low": 2,
                 "data_high": 16, "data": 4, "data_low": 2, "background": 2}
LEASE_MS = 1000
KEEP_ALIVE = 4
#: A client keeps trying its endpoints this long at start (a device may boot before the router).
CONNECT_TIMEOUT_MS = 15_000


@dataclass(frozen=True, kw_only=True)
class ZenohArgs:
    mode: str = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    lease_ms: int = LEASE_MS


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--mode``, ``--connect``, ``--listen`` and ``--zenoh-config`` to a command's parser."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--mode", choices=("peer", "client", "router"), default=None,
        help="Zenoh mode (default: peer with --listen, else client)",
    )
    group.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447 (repeatable)"
    )
    group.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on")
    group.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file (flags override it)")


def resolve_mode(mode: str | None, listen: Sequence[str]) -> str:
    """The Zenoh mode to run in when none is named.

    A process that only connects is a client: Zenoh 1.10 peers that connect to one router without
    listening themselves do not receive each other's data (reproduced here), clients always do.
    A process that listens is a peer (it routes for the clients that connect to it).
    """
    if mode is not None:
        return mode
    return "peer" if listen else "client"


def zenoh_args_from(ns: argparse.Namespace) -> ZenohArgs:
    """Build :class:`ZenohArgs` from the flags of :func:`add_zenoh_arguments`.

    Raises:
        ValueError: If the result cannot reach anybody (a client with nothing to connect to).
    """
    mode = resolve_mode(ns.mode, ns.listen)
    if ns.zenoh_config is None and mode == "client" and not ns.connect:
        raise ValueError("a Zenoh client needs --connect ENDPOINT (or --listen to run as a peer, or --zenoh-config)")
    return ZenohArgs(mode=mode, connect=tuple(ns.connect), listen=tuple(ns.listen), config_file=ns.zenoh_config)


def session_settings(args: ZenohArgs) -> list[tuple[str, str]]:
    """The ``(path, json5 value)`` pairs to insert into a Zenoh config, in order.

    With a config file the file decides everything but what is named on the command line.
    """
    pairs: list[tuple[str, str]] = []
    if args.config_file is None:
        pairs += [
            ("mode", json.dumps(args.mode)),
            ("scouting/multicast/enabled", "false"),
            ("transport/link/tx/lease", str(args.lease_ms)),
            ("transport/link/tx/keep_alive", str(KEEP_ALIVE)),
            ("transport/link/tx/queue/size", json.dumps(TX_QUEUE_SIZE)),
            ("listen/endpoints", json.dumps(list(args.listen))),
            ("connect/endpoints", json.dumps(list(args.connect))),
        ]
        if args.mode == "client":
            pairs.append(("connect/timeout_ms", str(CONNECT_TIMEOUT_MS)))
    else:
        if args.listen:
            pairs.append(("listen/endpoints", json.dumps(list(args.listen))))
        if args.connect:
            pairs.append(("connect/endpoints", json.dumps(list(args.connect))))
    return pairs


def describe(args: ZenohArgs) -> str:
    """One line saying how a session reaches the network, for the start-up log."""
    if args.config_file:
        return f"zenoh config {args.config_file}"
    parts = [f"mode={args.mode}"]
    if args.listen:
        parts.append("listen=" + ",".join(args.listen))
    if args.connect:
        parts.append("connect=" + ",".join(args.connect))
    return "zenoh " + " ".join(parts)

