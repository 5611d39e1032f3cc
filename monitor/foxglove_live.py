"""``pin-monitor record --foxglove-port PORT``: the session's channels served live to Foxglove.

A Foxglove WebSocket server (``foxglove-sdk``, subprotocol ``foxglove.sdk.v1``) fed by the recorder
with every message it writes, as written: the same topics, schema names, schemas and JSON bytes as
the MCAP, the telemetry's own channels and the derived Foxglove scene, transforms and log alike. So
a live Foxglove layout works unchanged on the recorded file afterwards.

Read-only: the server advertises no capability by which a client may publish, call a service or
set parameters, so a Foxglove connection can never reach the robot. It binds to 127.0.0.1 unless
told otherwise; on any other address it must be given a TLS certificate and key (the telemetry is
patient data), and refuses to start without them.
"""

from __future__ import annotations

import ipaddress
import logging
import threading
from pathlib import Path

import foxglove
from foxglove.channel import Channel

from monitor.errors import ConfigError

logger = logging.getLogger(__name__)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class FoxgloveLive:
    """A live Foxglove server; :meth:`submit` is the recorder's channel sink (writer thread only).

    Example::

        live = FoxgloveLive(port=8765)
        recorder.add_channel_sink(live.submit)
        ...
        live.close()
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 8765, name: str = "pin-monitor",
                 tls_cert: Path | None = None, tls_key: Path | None = None) -> None:
        """Raises:
            ConfigError: If the port is out of range, taken, or the address needs TLS it was not given.
        """
        if not 0 <= port <= 65535:
            raise ConfigError(f"--foxglove-port {port}: a TCP port is 0..65535")
        if (tls_cert is None) != (tls_key is None):
            raise ConfigError("--foxglove-tls-cert and --foxglove-tls-key go together")
        if not _is_loopback(host) and tls_cert is None:
            raise ConfigError(f"--foxglove-host {host} is not loopback: the live server there needs "
                              "--foxglove-tls-cert and --foxglove-tls-key (telemetry is patient data)")
        try:
            cert = tls_cert.read_bytes() if tls_cert is not None else None
            key = tls_key.read_bytes() if tls_key is not None else None
        except OSError as exc:
            raise ConfigError(f"Foxglove TLS file: {exc.strerror or exc} ({exc.filename})") from exc
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._context,
                                                 capabilities=[], tls_cert=cert, tls_key=key)
        except Exception as exc:  # the SDK's own error types: a taken port, a bad address or certificate
            raise ConfigError(f"cannot serve Foxglove on {host}:{port}: {exc}") from exc
        self.host = host
        self._channels: dict[str, Channel] = {}
        self._lock = threading.Lock()
        self.sent = 0
        logger.info("Foxglove live on ws%s://%s:%d", "s" if cert else "", host, self.port)

    @property
    def port(self) -> int:
        """The port it listens on (the one the OS chose, for port 0)."""
        return int(self._server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def submit(self, topic: str, schema_name: str, schema_data: bytes, data: bytes, log_time_ns: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            with self._lock:
                channel = Channel(topic, message_encoding="json", context=self._context,
                                  schema=foxglove.Schema(name=schema_name, encoding="jsonschema", data=schema_data))
                self._channels[topic] = channel
        channel.log(data, log_time=log_time_ns)
        self.sent += 1

    def close(self) -> None:
        self._server.stop()
