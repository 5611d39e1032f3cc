"""How every PIN process reaches the Zenoh network: shared CLI flags and session settings.

Kept free of the zenoh import (the contract has no runtime dependencies but pydantic): each process
builds its ``zenoh.Config`` with :func:`build_config`, handing in the ``zenoh.Config`` class.

Defaults are the safe ones for a hospital LAN and for CI: multicast scouting off (nothing is
discovered that was not named), no listening socket unless one is named (a Zenoh peer otherwise
listens on every interface), and a 0.75 s lease with 4 keep-alives so a hung peer is noticed within
a second while a crashed one is noticed in milliseconds, and deep transmit queues for telemetry (see
``TX_QUEUE_SIZE``).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, TypeVar

from protocol.errors import TransportError

DEMO_ENDPOINT = "tcp/127.0.0.1:7447"
#: Transmit queue depth per priority, in batches (Zenoh default 2, max 16). Telemetry (DATA_HIGH)
#: gets the deepest queue: with the default, a 2-core machine busy starting a process dropped every
#: key for 2-3 control periods at once (seen in the demo); 16 batches ride that out.
TX_QUEUE_SIZE = {"control": 2, "real_time": 4, "interactive_high": 4, "interactive_low": 2,
                 "data_high": 16, "data": 4, "data_low": 2, "background": 2}
#: The lease: a peer silent this long is dropped, its liveliness tokens with it. A hung (SIGSTOPped)
#: client was dropped 0.76-0.96 s after it stopped with a 1 s lease, 0.58-0.71 s with 0.75 s (8 each,
#: loopback, this machine kind): only the shorter one leaves the device's HOLD inside 1 s (issue 11).
#: Host stalls here reach 15 ms (bench.host_latency), far below it.
LEASE_MS = 750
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


def session_settings(args: ZenohArgs, *, file_listen_json: str | None = None) -> list[tuple[str, str]]:
    """The ``(path, json5 value)`` pairs to insert into a Zenoh config, in order.

    With a config file the file decides its transport (TLS, endpoints, mode, access control), but PIN's
    safe defaults still hold on top of it: the lease and its keep-alives, multicast scouting off, the
    transmit queues; and no listening socket unless the file or the command line names one (a file that
    names none would otherwise listen on every interface). ``file_listen_json`` is the file's
    ``listen/endpoints`` as ``zenoh.Config.get_json`` gives it: Zenoh's default is a per-mode object, a
    list means the file named its own.
    """
    safe = [
        ("scouting/multicast/enabled", "false"),
        ("transport/link/tx/lease", str(args.lease_ms)),
        ("transport/link/tx/keep_alive", str(KEEP_ALIVE)),
        ("transport/link/tx/queue/size", json.dumps(TX_QUEUE_SIZE)),
    ]
    pairs: list[tuple[str, str]] = []
    if args.config_file is None:
        pairs += [
            ("mode", json.dumps(args.mode)),
            *safe,
            ("listen/endpoints", json.dumps(list(args.listen))),
            ("connect/endpoints", json.dumps(list(args.connect))),
        ]
        if args.mode == "client":
            pairs.append(("connect/timeout_ms", str(CONNECT_TIMEOUT_MS)))
    else:
        pairs += safe
        file_named_listen = file_listen_json is not None and file_listen_json.lstrip().startswith("[")
        if args.listen or not file_named_listen:
            pairs.append(("listen/endpoints", json.dumps(list(args.listen))))
        if args.connect:
            pairs.append(("connect/endpoints", json.dumps(list(args.connect))))
    return pairs


class ZenohConfigLike(Protocol):
    """What this module needs of a ``zenoh.Config`` (the contract does not import Zenoh)."""

    def get_json(self, key: str) -> str: ...

    def insert_json5(self, key: str, value: str) -> None: ...


C = TypeVar("C", bound=ZenohConfigLike)


def build_config(config_type: Callable[[], C], args: ZenohArgs) -> C:
    """The session's config: ``config_type`` is ``zenoh.Config``; its ``from_file`` reads
    ``args.config_file`` if there is one, then :func:`apply_settings` puts PIN's settings on top.

    Raises:
        TransportError: If Zenoh refuses a setting. A config file Zenoh cannot read raises its own
            ``zenoh.ZError``.
    """
    conf = config_type.from_file(args.config_file) if args.config_file else config_type()  # type: ignore[attr-defined]
    apply_settings(conf, args)
    return conf


def apply_settings(conf: ZenohConfigLike, args: ZenohArgs) -> None:
    """Insert :func:`session_settings` into ``conf`` (a ``zenoh.Config``, fresh or from ``args.config_file``).

    Raises:
        TransportError: If Zenoh refuses a setting (the path named).
    """
    listen = conf.get_json("listen/endpoints") if args.config_file is not None else None
    for path, value in session_settings(args, file_listen_json=listen):
        try:
            conf.insert_json5(path, value)
        except Exception as exc:  # zenoh.ZError: the contract does not import zenoh
            raise TransportError(f"zenoh config {args.config_file or ''}: {path} = {value}: {exc}") from exc


def require_tls(conf: ZenohConfigLike) -> None:
    """Raise unless ``conf`` is a mutual-TLS session (``security.require_tls`` on a device).

    Raises:
        TransportError: Naming every way the config falls short.
    """
    problems = tls_problems(conf.get_json)
    if problems:
        raise TransportError("mutual TLS is required, but " + "; ".join(problems)
                             + " (give --zenoh-config this process's file from `pin-monitor pki init`)")


def tls_problems(get_json: Callable[[str], str]) -> list[str]:
    """Why a session's config is not mutual TLS, empty if it is; ``get_json`` reads one key as JSON
    (``zenoh.Config.get_json``). Every endpoint must be ``tls/``, mutual TLS enabled, and the CA and
    this process's own certificate and key named."""
    def endpoints(what: str) -> list[str] | None:  # None: Zenoh's per-mode default, not a named list
        raw = json.loads(get_json(f"{what}/endpoints") or "[]")
        return [str(e) for e in raw] if isinstance(raw, list) else None

    problems = []
    connect, listen = endpoints("connect"), endpoints("listen")
    for what, named in (("connect", connect), ("listen", listen)):
        plain = [e for e in named or [] if not e.startswith("tls/")]
        if plain:
            problems.append(f"{what} endpoints {plain} are not tls/")
    if not connect and listen is None:
        problems.append("no endpoint named")
    tls = "transport/link/tls/"
    if json.loads(get_json(tls + "enable_mtls") or "null") is not True:
        problems.append("transport/link/tls/enable_mtls is not true")
    for name in ("root_ca_certificate", "connect_certificate", "connect_private_key"):
        if json.loads(get_json(tls + name) or "null") is None and \
                json.loads(get_json(tls + name + "_base64") or "null") is None:
            problems.append(f"transport/link/tls/{name} is not set")
    return problems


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

