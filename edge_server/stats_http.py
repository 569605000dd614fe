"""The management endpoint's address (``endpoints.stats_http``), checked; the server is ``edge_server.web``."""

from __future__ import annotations

from livemap.config import ConfigError


def parse_host_port(text: str, key: str = "endpoints.stats_http") -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{key}: expected host:port (or '' to disable), got {text!r}")
    return host, int(port)
