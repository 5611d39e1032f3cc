"""A site's PKI for PIN: one X.509 identity per process, a Zenoh config for each, the router's access control.

``pin-monitor pki init DIR --robot r1 --station s1 [--observer o1] [--imager r1]`` writes, for every
identity NAME (``device.r1``, ``station.s1``, ``observer.o1``, ``imager.r1``, ``router``, and with
``--edge h1=r1`` an edge router ``router.h1``):

- ``DIR/ca.pem`` (and ``DIR/ca.key`` when this tool made the CA; keep it offline),
- ``DIR/NAME.pem`` and ``DIR/NAME.key`` (mode 0600), the identity in the certificate's common name,
- ``DIR/NAME.json5``: a complete Zenoh config for that process (a client of the router over mutual TLS,
  scouting off, PIN's lease, no listening socket),
- ``DIR/router.json5``: the router's, with the access-control policy of every identity enrolled,
- ``DIR/pki.json``: what was enrolled, so ``pin-monitor pki add`` can extend it later.

The policy (default deny, enforced on the router; a subject matches only a client connected to it
directly, so secure processes are clients and nobody peers around it, zenoh#2137 and #2065):

- ``device.R`` publishes R's telemetry (``pin/R/<topic>``), answers ``pin/R/cmd/*`` and ``pin/R/info``,
  holds ``pin/R/alive/device``; it receives R's commands, R's imaging, and every station's token.
  ``device.r2`` can neither publish nor answer under ``pin/r1``.
- ``station.S`` sends commands only on its own key ``pin/*/cmd/S`` (the device takes the issuer from the
  key), holds only its own token ``pin/*/alive/monitor/S``, and may do what an observer does.
- ``observer.O`` subscribes, queries ``info``, watches liveliness; it publishes nothing a device reads.
  It may replay a recording under a ``replay-*`` robot id only.
- ``imager.R`` puts ``pin/R/imaging`` only.
- Abort: every station may abort every robot (a station is an operator console: stopping must never
  wait for the right console). The device obeys abort from any station and runs every other command
  only from the station that armed it. A dedicated e-stop role would need its own key, since the ACL
  cannot look inside a payload: not built.

**Edge routers** (``--edge h1=r1,r3``): a fleet puts a router on each robot PC, joined to the site router
(issue 15's topology). ``router.h1`` listens on the robot PC's loopback (``tls/127.0.0.1:7447``) for the
devices and imagers of the robots behind it, whose configs then point there, and connects to the site
router over mutual TLS with its own certificate. Access control holds hop by hop, and each router
checks only the links it has:

- the edge router holds its local devices and imagers to their rules (as above) and takes from the
  site router only what stations may send those robots (subscriptions, commands, ``info`` queries,
  station tokens), and sends it only those robots' telemetry, answers and tokens;
- the site router holds ``router.h1`` to the rules of the devices and imagers behind it: h1 can never
  publish or answer for a robot it does not host. Devices behind an edge are no subjects of the site
  router; stations and observers stay the site router's clients.

ACL changes need a router restart (zenoh#2169). To revoke an identity, remove it from ``pki.json`` with
``pin-monitor pki revoke DIR NAME`` (which rewrites ``router.json5``) and restart the router: a
certificate whose common name is in no subject connects but every message it sends is denied.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from monitor.errors import MonitorError
from protocol import keys, transport

ROLES = ("device", "station", "observer", "imager", "router")
#: The data topics a device publishes (what observers and stations receive).
_DEVICE_TOPICS = tuple(t.value for t in (*keys.PERIODIC_TOPICS, keys.Topic.EVENTS))
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
DEFAULT_ENDPOINT = "tls/127.0.0.1:7447"
#: Where an edge router listens: its robot PC's own processes only.
EDGE_ENDPOINT = "tls/127.0.0.1:7447"
DEFAULT_DAYS = 365


class PkiError(MonitorError):
    """A PKI directory or identity that cannot be made or used (the path or name is in the message)."""


@dataclass(frozen=True, order=True)
class Identity:
    role: str
    name: str = ""  # empty for the router

    @property
    def common_name(self) -> str:
        return f"{self.role}.{self.name}" if self.name else self.role

    @classmethod
    def parse(cls, common_name: str) -> Identity:
        role, _, name = common_name.partition(".")
        if role not in ROLES or (role != "router" and name == "") or (name and not _NAME.match(name)):
            raise PkiError(f"{common_name!r} is not a PIN identity (device.R, station.S, observer.O, imager.R, "
                           "router, router.EDGE)")
        return cls(role, name)


# --- certificates ----------------------------------------------------------------------------------


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def make_ca(directory: Path, *, days: int = 3650, common_name: str = "PIN site CA") -> None:
    """A new self-signed CA in ``directory/ca.pem`` and ``ca.key`` (0600)."""
    key = _key()
    now = dt.datetime.now(dt.UTC)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    (directory / "ca.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_private(directory / "ca.key", _pem_key(key))


def _load_ca(directory: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    try:
        cert = x509.load_pem_x509_certificate((directory / "ca.pem").read_bytes())
        key = serialization.load_pem_private_key((directory / "ca.key").read_bytes(), password=None)
    except FileNotFoundError as exc:
        raise PkiError(f"{exc.filename}: missing (the CA's key is needed to issue identities)") from exc
    except ValueError as exc:
        raise PkiError(f"{directory}: unreadable CA certificate or key: {exc}") from exc
    return cert, key  # type: ignore[return-value]  # any signing key the site's CA uses


def _sans(hosts: Iterable[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def issue(directory: Path, identity: Identity, *, hosts: Sequence[str] = (), days: int = DEFAULT_DAYS,
          not_before: dt.datetime | None = None, not_after: dt.datetime | None = None) -> Path:
    """Issue ``identity`` a certificate from the CA in ``directory``; returns the certificate's path.

    ``hosts`` go into the subject alternative names (a router's: every IP and name clients connect by,
    since Zenoh cannot be told which name to verify when connecting by address, zenoh#2433).
    """
    ca_cert, ca_key = _load_ca(directory)
    key = _key()
    now = dt.datetime.now(dt.UTC)
    start = not_before or now - dt.timedelta(minutes=5)
    end = not_after or now + dt.timedelta(days=days)
    cn = identity.common_name
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
               .issuer_name(ca_cert.subject).public_key(key.public_key())
               .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.SubjectAlternativeName([x509.DNSName(cn), *_sans(hosts)]), critical=False)
               .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                     ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                              critical=False))
    cert = builder.sign(ca_key, hashes.SHA256())
    pem = directory / f"{cn}.pem"
    pem.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    os.chmod(pem, 0o600)
    _write_private(directory / f"{cn}.key", _pem_key(key))
    return pem


def identity_of_certificate(path: Path) -> Identity | None:
    """The PIN identity in a certificate's common name, or None if it names none."""
    try:
        cert = x509.load_pem_x509_certificate(path.read_bytes())
    except (OSError, ValueError):
        return None
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names:
        return None
    try:
        return Identity.parse(str(names[0].value))
    except PkiError:
        return None


def identity_of_config(path: Path) -> Identity | None:
    """The identity a Zenoh config file connects as (its ``connect_certificate``), or None."""
    import zenoh

    try:
        cert = json.loads(zenoh.Config.from_file(str(path)).get_json("transport/link/tls/connect_certificate"))
    except (zenoh.ZError, ValueError):
        return None
    if not isinstance(cert, str):
        return None
    return identity_of_certificate(Path(cert) if Path(cert).is_absolute() else path.parent / cert)


# --- the access-control policy ------------------------------------------------------------------

DECLARATIONS = "declarations-out"


def _rule(rule_id: str, flows: list[str], messages: list[str], key_exprs: list[str]) -> dict[str, object]:
    return {"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": key_exprs}


def _watch_rules(prefix: str) -> list[dict[str, object]]:
    """What every identity that watches may do: subscribe to the data topics and liveliness, query info."""
    data = [f"pin/*/{t}" for t in (*_DEVICE_TOPICS, keys.Topic.IMAGING.value)]
    return [
        _rule(f"{prefix}-subscribe", ["ingress"], ["declare_subscriber"], ["pin/**"]),
        _rule(f"{prefix}-receive", ["egress"], ["put", "delete"], data),
        _rule(f"{prefix}-info", ["ingress"], ["query"], ["pin/*/info"]),
        _rule(f"{prefix}-info-reply", ["egress"], ["reply"], ["pin/*/info"]),
        _rule(f"{prefix}-liveliness", ["ingress"], ["declare_liveliness_subscriber", "liveliness_query"],
              ["pin/**"]),
        _rule(f"{prefix}-liveliness-out", ["egress"], ["liveliness_token", "reply"], ["pin/*/alive/**"]),
    ]


def _replay_rules(prefix: str) -> list[dict[str, object]]:
    """Publishing a recording under a ``replay-*`` robot id, never a live robot's."""
    return [_rule(f"{prefix}-replay", ["ingress"], ["put", "delete"], ["pin/replay-$*/*"])]


def _device_rules(sid: str, n: str) -> list[dict[str, object]]:
    """What robot ``n``'s device may do, as subject ``sid`` (its own identity, or the edge router it is behind)."""
    return [
        _rule(f"{sid}-{n}-publish", ["ingress"], ["put", "delete"], [f"pin/{n}/{t}" for t in _DEVICE_TOPICS]),
        _rule(f"{sid}-{n}-serve", ["ingress"], ["declare_queryable"], [f"pin/{n}/cmd/*", f"pin/{n}/info"]),
        _rule(f"{sid}-{n}-queries", ["egress"], ["query"], [f"pin/{n}/cmd/*", f"pin/{n}/info"]),
        _rule(f"{sid}-{n}-answer", ["ingress"], ["reply"], [f"pin/{n}/cmd/*", f"pin/{n}/info"]),
        _rule(f"{sid}-{n}-inputs", ["ingress"], ["declare_subscriber"], [f"pin/{n}/cmd/*", f"pin/{n}/imaging"]),
        _rule(f"{sid}-{n}-input-data", ["egress"], ["put"], [f"pin/{n}/cmd/*", f"pin/{n}/imaging"]),
        _rule(f"{sid}-{n}-token", ["ingress"], ["liveliness_token"], [f"pin/{n}/alive/device"]),
        _rule(f"{sid}-{n}-stations", ["ingress"], ["declare_liveliness_subscriber", "liveliness_query"],
              ["pin/*/alive/monitor/*"]),
        _rule(f"{sid}-{n}-stations-out", ["egress"], ["liveliness_token", "reply"],
              [f"pin/{n}/alive/monitor/*", "pin/*/alive/monitor/*"]),
    ]


def _imager_rules(sid: str, n: str) -> list[dict[str, object]]:
    return [_rule(f"{sid}-{n}-imaging", ["ingress"], ["put"], [f"pin/{n}/imaging"])]


def _upstream_rules(sid: str, n: str) -> list[dict[str, object]]:
    """On an edge router, what the site router may bring robot ``n`` (what its stations, observers and
    imagers may send it, each checked by the site router) and take from it (``n``'s telemetry,
    answers and tokens)."""
    return [
        _rule(f"{sid}-{n}-watchers", ["ingress"], ["declare_subscriber", "declare_liveliness_subscriber",
                                                   "liveliness_query"], ["pin/**"]),
        _rule(f"{sid}-{n}-commands", ["ingress"], ["query", "put"], [f"pin/{n}/cmd/*"]),
        _rule(f"{sid}-{n}-info", ["ingress"], ["query"], [f"pin/{n}/info"]),
        _rule(f"{sid}-{n}-imaging", ["ingress"], ["put"], [f"pin/{n}/imaging"]),
        _rule(f"{sid}-{n}-station-tokens", ["ingress"], ["liveliness_token", "reply"], ["pin/*/alive/monitor/*"]),
        _rule(f"{sid}-{n}-telemetry", ["egress"], ["put", "delete"], [f"pin/{n}/{t}" for t in _DEVICE_TOPICS]),
        _rule(f"{sid}-{n}-answers", ["egress"], ["reply"], [f"pin/{n}/cmd/*", f"pin/{n}/info", f"pin/{n}/alive/**"]),
        _rule(f"{sid}-{n}-token", ["egress"], ["liveliness_token"], [f"pin/{n}/alive/device"]),
        _rule(f"{sid}-{n}-station-watch", ["egress"], ["declare_liveliness_subscriber", "liveliness_query"],
              ["pin/*/alive/monitor/*"]),
    ]


def _policy(rules: list[dict[str, object]], subjects: list[dict[str, object]], policies: list[dict[str, object]],
            sid: str, mine: list[dict[str, object]]) -> None:
    rules += mine
    subjects.append({"id": sid, "cert_common_names": [sid]})
    policies.append({"id": f"{sid}-policy", "rules": [DECLARATIONS, *(r["id"] for r in mine)], "subjects": [sid]})


def _with_declarations(rules: list[dict[str, object]], subjects: list[dict[str, object]],
                       policies: list[dict[str, object]]) -> dict[str, object]:
    # Every enrolled identity learns who subscribes and who answers where: a publisher or querier sends
    # nothing until it knows of a subscriber or queryable (Zenoh's writer-side filtering), and a
    # declaration arrives with its own, often wider, key (a station's pin/r1/* subscription, the
    # device's pin/r1/cmd/* queryable). Declarations carry no data.
    rules.insert(0, _rule(DECLARATIONS, ["egress"], ["declare_subscriber", "declare_queryable"], ["pin/**"]))
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def edge_access_control(robots: Iterable[str], identities: Iterable[Identity]) -> dict[str, object]:
    """An edge router's ``access_control``: its local devices and imagers (of ``robots``), and the site
    router upstream (``router``) held to what may pass to and from those robots."""
    hosted = set(robots)
    rules: list[dict[str, object]] = []
    subjects: list[dict[str, object]] = []
    policies: list[dict[str, object]] = []
    for ident in sorted(set(identities)):
        if ident.role == "device" and ident.name in hosted:
            _policy(rules, subjects, policies, ident.common_name, _device_rules(ident.common_name, ident.name))
        elif ident.role == "imager" and ident.name in hosted:
            _policy(rules, subjects, policies, ident.common_name, _imager_rules(ident.common_name, ident.name))
    _policy(rules, subjects, policies, "router", [r for n in sorted(hosted) for r in _upstream_rules("router", n)])
    return _with_declarations(rules, subjects, policies)


def access_control(identities: Iterable[Identity], edges: dict[str, list[str]] | None = None) -> dict[str, object]:
    """The site router's ``access_control`` section: default deny, one subject per identity; a device or
    imager behind an edge router (``edges``: edge name -> its robots) is reached through that router's
    subject, held to those robots' rules."""
    edges = edges or {}
    behind = {r for robots in edges.values() for r in robots}
    idents = sorted(set(identities))
    rules: list[dict[str, object]] = []
    subjects: list[dict[str, object]] = []
    policies: list[dict[str, object]] = []
    for edge, robots in sorted(edges.items()):
        sid = Identity("router", edge).common_name
        mine = [r for n in sorted(robots) for r in _device_rules(sid, n)]
        mine += [r for i in idents if i.role == "imager" and i.name in robots for r in _imager_rules(sid, i.name)]
        _policy(rules, subjects, policies, sid, mine)
    for ident in idents:
        if ident.role == "router" or (ident.role in ("device", "imager") and ident.name in behind):
            continue
        sid = ident.common_name
        mine: list[dict[str, object]] = []
        n = ident.name
        if ident.role == "device":
            mine = _device_rules(sid, n)
        elif ident.role == "station":
            mine = [
                *_watch_rules(sid),
                _rule(f"{sid}-command", ["ingress"], ["query", "put"], [f"pin/*/cmd/{n}"]),
                _rule(f"{sid}-ack", ["egress"], ["reply"], [f"pin/*/cmd/{n}"]),
                _rule(f"{sid}-token", ["ingress"], ["liveliness_token"], [f"pin/*/alive/monitor/{n}"]),
                *_replay_rules(sid),
            ]
        elif ident.role == "observer":
            mine = [*_watch_rules(sid), *_replay_rules(sid)]
        elif ident.role == "imager":
            mine = _imager_rules(sid, n)
        _policy(rules, subjects, policies, sid, mine)
    return _with_declarations(rules, subjects, policies)


# --- Zenoh configs -------------------------------------------------------------------------------


def _tls(directory: Path, cn: str, *, listen: bool, connect: bool) -> dict[str, object]:
    d = directory.resolve()
    tls: dict[str, object] = {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
                              "verify_name_on_connect": True, "close_link_on_expiration": True}
    if listen:
        tls |= {"listen_certificate": str(d / f"{cn}.pem"), "listen_private_key": str(d / f"{cn}.key")}
    if connect:
        tls |= {"connect_certificate": str(d / f"{cn}.pem"), "connect_private_key": str(d / f"{cn}.key")}
    return tls


def _common(tls: dict[str, object]) -> dict[str, object]:
    return {
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": tls, "tx": {"lease": transport.LEASE_MS, "keep_alive": transport.KEEP_ALIVE,
                                                  "queue": {"size": transport.TX_QUEUE_SIZE}}}},
    }


def client_config(directory: Path, identity: Identity, endpoints: Sequence[str]) -> dict[str, object]:
    """A process's Zenoh config: a client of the router(s) at ``endpoints`` over mutual TLS."""
    return {"mode": "client", "connect": {"endpoints": list(endpoints), "timeout_ms": transport.CONNECT_TIMEOUT_MS},
            "listen": {"endpoints": []}, **_common(_tls(directory, identity.common_name, listen=False, connect=True))}


def router_config(directory: Path, endpoints: Sequence[str], identities: Iterable[Identity],
                  edges: dict[str, list[str]] | None = None) -> dict[str, object]:
    """The site router's Zenoh config: listens on ``endpoints`` (mutual TLS) and enforces the policy."""
    return {"mode": "router", "listen": {"endpoints": list(endpoints)}, "connect": {"endpoints": []},
            **_common(_tls(directory, "router", listen=True, connect=False)),
            "access_control": access_control(identities, edges)}


def edge_router_config(directory: Path, edge: str, robots: Sequence[str], site_endpoints: Sequence[str],
                       identities: Iterable[Identity]) -> dict[str, object]:
    """An edge router's Zenoh config: listens on the robot PC's loopback (:data:`EDGE_ENDPOINT`) for the
    local processes and connects to the site router, both over mutual TLS as ``router.<edge>``."""
    return {"mode": "router", "listen": {"endpoints": [EDGE_ENDPOINT]},
            "connect": {"endpoints": list(site_endpoints), "timeout_ms": -1},
            **_common(_tls(directory, Identity("router", edge).common_name, listen=True, connect=True)),
            "access_control": edge_access_control(robots, identities)}


def _write_json5(path: Path, header: str, body: dict[str, object]) -> None:
    text = "".join(f"// {line}\n" for line in header.splitlines()) + json.dumps(body, indent=2) + "\n"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(text)
    os.chmod(tmp, 0o600)
    tmp.replace(path)


# --- the directory ---------------------------------------------------------------------------------


@dataclass
class Site:
    """What ``DIR/pki.json`` holds."""

    directory: Path
    endpoints: list[str]
    router_hosts: list[str]
    identities: set[Identity]
    edges: dict[str, list[str]] = field(default_factory=dict)  # edge router name -> the robots behind it

    @classmethod
    def load(cls, directory: Path) -> Site:
        try:
            data = json.loads((directory / "pki.json").read_text())
            return cls(directory, list(data["endpoints"]), list(data["router_hosts"]),
                       {Identity.parse(cn) for cn in data["identities"]},
                       {str(k): [str(r) for r in v] for k, v in data.get("edges", {}).items()})
        except FileNotFoundError as exc:
            raise PkiError(f"{directory}: no pki.json (run `pin-monitor pki init {directory} ...` first)") from exc
        except (ValueError, KeyError, TypeError) as exc:
            raise PkiError(f"{directory / 'pki.json'}: unreadable ({exc})") from exc

    def save(self) -> None:
        body = {"endpoints": self.endpoints, "router_hosts": self.router_hosts,
                "identities": sorted(i.common_name for i in self.identities), "edges": self.edges}
        tmp = self.directory / "pki.json.tmp"
        tmp.write_text(json.dumps(body, indent=2) + "\n")
        tmp.replace(self.directory / "pki.json")

    def edge_of(self, robot: str) -> str | None:
        """The edge router robot ``robot`` is behind, or None (a client of the site router)."""
        return next((e for e, robots in self.edges.items() if robot in robots), None)

    def write_configs(self) -> None:
        for ident in sorted(self.identities):
            if ident.role == "router":
                continue
            edge = self.edge_of(ident.name) if ident.role in ("device", "imager") else None
            where = f"its robot PC's edge router router.{edge}" if edge else "the site router"
            _write_json5(self.directory / f"{ident.common_name}.json5",
                         f"PIN {ident.common_name}: pass this file as --zenoh-config (connects to {where})",
                         client_config(self.directory, ident, [EDGE_ENDPOINT] if edge else self.endpoints))
        _write_json5(self.directory / "router.json5",
                     "PIN router: `pin-monitor router --zenoh-config router.json5`; restart it after any change "
                     "of the policy (zenoh#2169)",
                     router_config(self.directory, self.endpoints, self.identities, self.edges))
        for edge, robots in sorted(self.edges.items()):
            name = Identity("router", edge).common_name
            _write_json5(self.directory / f"{name}.json5",
                         f"PIN edge router {name} on the PC of {', '.join(robots)}: `pin-monitor router "
                         f"--zenoh-config {name}.json5`; restart it after any change of the policy (zenoh#2169)",
                         edge_router_config(self.directory, edge, robots, self.endpoints, self.identities))


def identities_from(*, robots: Sequence[str] = (), stations: Sequence[str] = (), observers: Sequence[str] = (),
                    imagers: Sequence[str] = ()) -> set[Identity]:
    out = set()
    for role, names in (("device", robots), ("station", stations), ("observer", observers), ("imager", imagers)):
        for name in names:
            if not _NAME.match(name):
                raise PkiError(f"{role} name {name!r}: 1-64 characters of [A-Za-z0-9_-]")
            out.add(Identity(role, name))
    return out


def _router_hosts(endpoints: Sequence[str], extra: Sequence[str]) -> list[str]:
    hosts = ["localhost", "127.0.0.1", *extra]
    for e in endpoints:
        host = e.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
        if host and host not in ("0.0.0.0", "::"):
            hosts.append(host)
    return list(dict.fromkeys(hosts))


def init(directory: Path, identities: set[Identity], *, endpoints: Sequence[str] = (DEFAULT_ENDPOINT,),
         router_hosts: Sequence[str] = (), ca_cert: Path | None = None, ca_key: Path | None = None,
         days: int = DEFAULT_DAYS, edges: dict[str, list[str]] | None = None) -> Site:
    """A new site in ``directory`` (which must not hold one): the CA (new, or the site's own), the router
    and every identity, their configs and the policy."""
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    if (directory / "pki.json").exists():
        raise PkiError(f"{directory} already holds a PKI (pki.json); use `pin-monitor pki add`")
    for e in endpoints:
        if not e.startswith("tls/"):
            raise PkiError(f"router endpoint {e!r}: must be tls/HOST:PORT")
    if (ca_cert is None) != (ca_key is None):
        raise PkiError("an existing CA needs both --ca-cert and --ca-key")
    if ca_cert is not None and ca_key is not None:
        try:
            (directory / "ca.pem").write_bytes(ca_cert.read_bytes())
            _write_private(directory / "ca.key", ca_key.read_bytes())
        except OSError as exc:
            raise PkiError(f"cannot read the site CA: {exc}") from exc
        _load_ca(directory)
    else:
        make_ca(directory)
    site = Site(directory, list(endpoints), _router_hosts(endpoints, router_hosts), set())
    add(site, {Identity("router"), *identities}, days=days, edges=edges)
    return site


def parse_edges(specs: Sequence[str]) -> dict[str, list[str]]:
    """``["h1=r1,r3", "h2=r2"]`` -> ``{"h1": ["r1", "r3"], "h2": ["r2"]}``, every name checked."""
    edges: dict[str, list[str]] = {}
    for spec in specs:
        edge, sep, robots = spec.partition("=")
        names = [r.strip() for r in robots.split(",") if r.strip()]
        if not sep or not _NAME.match(edge) or not names or not all(_NAME.match(r) for r in names):
            raise PkiError(f"--edge {spec!r}: EDGE=ROBOT[,ROBOT...], each 1-64 characters of [A-Za-z0-9_-]")
        if edge in edges:
            raise PkiError(f"--edge {edge}: given twice")
        edges[edge] = names
    return edges


def _hosts_of(site: Site, identity: Identity) -> Sequence[str]:
    """The names a router's certificate must carry: the site router's every address, an edge router's
    robot-PC loopback only; none for a client."""
    if identity.role != "router":
        return ()
    if identity.name:
        return ["localhost", "127.0.0.1", identity.common_name]
    return site.router_hosts


def add(site: Site, identities: set[Identity], *, days: int = DEFAULT_DAYS,
        edges: dict[str, list[str]] | None = None) -> list[Identity]:
    """Issue the identities not enrolled yet, and an edge router for each of ``edges`` (with a device
    identity for each robot behind it), rewrite every config and the policy; returns the new ones."""
    for edge, robots in (edges or {}).items():
        for robot in robots:
            other = site.edge_of(robot)
            if other is not None and other != edge:
                raise PkiError(f"robot {robot} is behind edge router {other} already, not also {edge}")
        identities = identities | {Identity("router", edge)} | {Identity("device", r) for r in robots}
    new = sorted(identities - site.identities)
    for ident in new:
        issue(site.directory, ident, hosts=_hosts_of(site, ident), days=days)
    for edge, robots in (edges or {}).items():
        site.edges[edge] = sorted(set(site.edges.get(edge, [])) | set(robots))
    site.identities |= set(new)
    site.save()
    site.write_configs()
    return new


def renew(site: Site, identity: Identity, *, days: int = DEFAULT_DAYS) -> None:
    """A fresh key and certificate for an enrolled identity (same name, so the policy is unchanged)."""
    if identity not in site.identities:
        raise PkiError(f"{identity.common_name} is not enrolled in {site.directory}")
    issue(site.directory, identity, hosts=_hosts_of(site, identity), days=days)


def revoke(site: Site, identity: Identity) -> None:
    """Remove an identity from the policy and delete its files; the router must be restarted."""
    if identity == Identity("router") or identity not in site.identities:
        raise PkiError(f"{identity.common_name} is not a revocable identity of {site.directory}")
    site.identities.discard(identity)
    if identity.role == "router":  # an edge: its robots become clients of the site router again
        site.edges.pop(identity.name, None)
    for suffix in (".pem", ".key", ".json5"):
        (site.directory / f"{identity.common_name}{suffix}").unlink(missing_ok=True)
    site.save()
    site.write_configs()
