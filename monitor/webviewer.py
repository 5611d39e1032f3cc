"""The Rerun web viewer served on loopback only.

Rerun's Python API serves on 0.0.0.0 with no bind option (middleware.md); the ``rerun`` binary in
the wheel takes ``--bind``. So the monitor starts that binary directly (not the Python wrapper
script, whose death would orphan it) with ``--serve-web --bind 127.0.0.1``, and streams to its gRPC
server. Reach it from another machine through an SSH tunnel, not by opening the port.
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import tempfile
import time
from pathlib import Path

from monitor.errors import MonitorError

logger = logging.getLogger(__name__)


def _binary() -> Path:
    import rerun_cli

    path = Path(rerun_cli.__file__).parent / "rerun"
    if not path.exists():
        raise MonitorError(f"the rerun binary is not in the rerun-sdk wheel at {path}")
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class WebViewer:
    """``rerun --serve-web`` bound to 127.0.0.1 on ``web_port`` (its gRPC server on a free port)."""

    def __init__(self, *, web_port: int, grpc_port: int | None = None) -> None:
        self.web_port = web_port
        self.grpc_port = grpc_port or _free_port()
        self._proc: subprocess.Popen[bytes] | None = None
        self._config_dir = tempfile.mkdtemp(prefix="pin-rerun-")

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.web_port}"

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"

    def start(self, timeout_s: float = 20.0) -> WebViewer:
        env = {**os.environ, "XDG_CONFIG_HOME": self._config_dir}  # keeps its settings out of the home folder
        self._proc = subprocess.Popen(
            [str(_binary()), "--serve-web", "--bind", "127.0.0.1", "--port", str(self.grpc_port),
             "--web-viewer-port", str(self.web_port)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.grpc_port), timeout=0.2).close()
                break
            except OSError:
                if self._proc.poll() is not None or time.monotonic() > deadline:
                    self.close()
                    raise MonitorError(f"rerun web viewer did not start on 127.0.0.1:{self.grpc_port}") from None
                time.sleep(0.1)
        logger.info("web viewer on %s (gRPC %s)", self.url, self.grpc_url)
        return self

    def close(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._proc = None
