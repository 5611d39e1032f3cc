"""Hosts for tests as Linux network namespaces joined by veth pairs, made and removed by the test (root).

    with Hosts(("st", "h1", "h2")) as net:
        a, b = net.link("st", "h1")          # addresses of st and h1 on their own /24
        net.link("root", "st")                # the test process's own namespace is "root"
        subprocess.run([*net.run("h1"), "ip", "addr"])
        net.cut("st", "h1")                   # the cable pulled (both ends down)

Names carry the test process's pid, so parallel runs do not meet; everything goes with the namespaces
when they are deleted, whatever the test did.
"""

from __future__ import annotations

import os
import subprocess
from types import TracebackType


class NetnsUnavailable(RuntimeError):
    """This machine cannot make network namespaces (not root, or no ``ip``): the test fails with why."""


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise NetnsUnavailable(f"ip {' '.join(args)}: {done.stderr.strip()}")


class Hosts:
    def __init__(self, hosts: tuple[str, ...]) -> None:
        if os.geteuid() != 0:
            raise NetnsUnavailable("network namespaces need root")
        self._tag = f"{os.getpid() % 100000}"
        self._octet = 100 + os.getpid() % 100
        self.hosts = hosts
        self._links: dict[frozenset[str], tuple[str, str]] = {}  # (a, b) -> their veth ends
        self._made: list[str] = []

    def ns(self, host: str) -> str:
        return f"pin{self._tag}-{host}"

    def __enter__(self) -> Hosts:
        try:
            for host in self.hosts:
                _ip("netns", "add", self.ns(host))
                self._made.append(self.ns(host))
                _ip("-n", self.ns(host), "link", "set", "lo", "up")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *_exc: type[BaseException] | BaseException | TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        for a, _b in self._links.values():
            if a.startswith("root:"):
                subprocess.run(["ip", "link", "del", a.split(":", 1)[1]], capture_output=True, check=False)
        for ns in self._made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)
        self._made.clear()

    def run(self, host: str) -> list[str]:
        """The prefix that runs a command on ``host`` (nothing for "root")."""
        return [] if host == "root" else ["ip", "netns", "exec", self.ns(host)]

    def link(self, a: str, b: str) -> tuple[str, str]:
        """A cable between ``a`` and ``b`` on a /24 of its own; their addresses."""
        index = len(self._links) + 1
        va, vb = f"v{self._tag}{index}a", f"v{self._tag}{index}b"
        addr_a, addr_b = f"10.{self._octet}.{index}.1", f"10.{self._octet}.{index}.2"
        _ip("link", "add", va, "type", "veth", "peer", "name", vb)
        for host, veth, addr in ((a, va, addr_a), (b, vb, addr_b)):
            if host != "root":
                _ip("link", "set", veth, "netns", self.ns(host))
            where = [] if host == "root" else ["-n", self.ns(host)]
            _ip(*where, "addr", "add", f"{addr}/24", "dev", veth)
            _ip(*where, "link", "set", veth, "up")
        self._links[frozenset((a, b))] = (f"{a}:{va}", f"{b}:{vb}")
        return addr_a, addr_b

    def cut(self, a: str, b: str, *, up: bool = False) -> None:
        """Both ends of the a-b cable down (``up=True``: back up)."""
        for end in self._links[frozenset((a, b))]:
            host, veth = end.split(":", 1)
            where = [] if host == "root" else ["-n", self.ns(host)]
            _ip(*where, "link", "set", veth, "up" if up else "down")
