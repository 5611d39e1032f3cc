"""Independent implementations the tests check PIN against, fetched from the package registries on first
use and cached (``PIN_TEST_CACHE``, default ``~/.cache/pin-tests``): nothing here is PIN's own code.

- Foxglove's published JSON Schemas: the npm package ``@foxglove/schemas`` (MIT, generated from the
  foxglove-sdk repository's ``schemas/``), read with Node.js.
- OpenIGTLink peers on the reference C++ library (Debian's ``libopenigtlink-dev``): the library's own
  example programs (``openigtlink-examples``), unmodified, and ``tests/igtl_peer.cxx``, which prints
  what the library decoded as JSON; both compiled here.
- A real browser: Debian's Chromium, driven by Playwright.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tarfile
from pathlib import Path

FOXGLOVE_SCHEMAS_NPM = "@foxglove/schemas@2.1.0"


class PeerUnavailable(RuntimeError):
    """A peer implementation could not be fetched or run: the test fails with this, it does not skip."""


def cache_dir() -> Path:
    path = Path(os.environ.get("PIN_TEST_CACHE", Path.home() / ".cache" / "pin-tests"))
    path.mkdir(parents=True, exist_ok=True)
    return path


def _run(args: list[str], cwd: Path, what: str) -> str:
    if shutil.which(args[0]) is None:
        raise PeerUnavailable(f"{what}: `{args[0]}` is not installed (Node.js and npm are on this machine kind)")
    done = subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=180, check=False)
    if done.returncode != 0:
        raise PeerUnavailable(f"{what}: {' '.join(args)} exited {done.returncode}: {done.stderr[-800:]}")
    return done.stdout


def foxglove_schemas() -> dict[str, dict]:
    """Foxglove's JSON Schemas by name (``foxglove.SceneUpdate`` ...), from ``@foxglove/schemas``."""
    root = cache_dir() / "foxglove-schemas"
    out = root / "schemas.json"
    if not out.exists():
        root.mkdir(parents=True, exist_ok=True)
        tgz = _run(["npm", "pack", "--silent", FOXGLOVE_SCHEMAS_NPM], root, "fetching Foxglove's schemas").strip()
        with tarfile.open(root / tgz.splitlines()[-1]) as tar:
            tar.extractall(root, filter="data")
        script = "process.stdout.write(JSON.stringify(require('./package/dist/jsonschema/index.js')))"
        dumped = _run(["node", "-e", script], root, "reading Foxglove's schemas")
        tmp = out.with_suffix(".tmp")
        tmp.write_text(dumped)
        tmp.replace(out)
    schemas = json.loads(out.read_text())
    return {s["title"]: s for s in schemas.values()}


IGTL_EXAMPLES = Path("/usr/share/doc/openigtlink-examples/examples")


def igtl_example(program: str) -> Path:
    """One of the reference library's own example programs, unmodified (Debian's
    ``openigtlink-examples``), compiled here: ``Receiver/ReceiveClient``, ``Tracker/TrackerClient``."""
    source = IGTL_EXAMPLES / f"{program}.cxx"
    if not source.exists():
        raise PeerUnavailable(f"{source} is missing: apt-get install openigtlink-examples (as "
                              "tests/install-peers.sh does)")
    return _compile(source, program.replace("/", "-"))


def igtl_peer() -> Path:
    """``tests/igtl_peer.cxx`` compiled against the reference OpenIGTLink library (Debian's
    ``libopenigtlink-dev``); rebuilt when the source changes."""
    return _compile(Path(__file__).with_name("igtl_peer.cxx"), "igtl_peer")


def _compile(source: Path, name: str) -> Path:
    """``source`` built against the reference OpenIGTLink library, cached by its content."""
    include = Path("/usr/include/openigtlink")
    if not include.is_dir():
        raise PeerUnavailable("the reference OpenIGTLink library is not installed: "
                              "apt-get install libopenigtlink-dev (as tests/install-peers.sh does)")
    digest = hashlib.sha256(source.read_bytes()).hexdigest()[:12]
    binary = cache_dir() / f"{name}-{digest}"
    if not binary.exists():
        tmp = binary.with_suffix(".tmp")
        _run(["g++", "-O1", "-std=c++17", f"-I{include}", str(source), "-lOpenIGTLink", "-o", str(tmp)],
             cache_dir(), f"compiling {source.name}")
        tmp.replace(binary)
    return binary


#: Chromium's flags on these machines: no sandbox (root), no GPU, and none of its background traffic
#: (the closed network refuses it, many connections at a time: env/machines/python.md).
CHROMIUM_ARGS = ("--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync")


def chromium() -> str:
    """Debian's Chromium, which the README's test command installs (a test tool's own browser
    download cannot reach the network here)."""
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        raise PeerUnavailable("Chromium is not installed: apt-get install chromium (as tests/install-peers.sh does)")
    return path
