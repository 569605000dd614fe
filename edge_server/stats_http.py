"""``GET /stats``: the daemon's ``Stats`` as JSON, on a ThreadingHTTPServer in a daemon thread."""

from __future__ import annotations

import json
import logging
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from edge_server.stats import Stats
from livemap.config import ConfigError

log = logging.getLogger("livemap.edge")


def parse_host_port(text: str, key: str = "endpoints.stats_http") -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{key}: expected host:port (or '' to disable), got {text!r}")
    return host, int(port)


class _StatsHandler(BaseHTTPRequestHandler):
    server_version = "livemap-edge"

    def do_GET(self) -> None:
        if self.path.split("?", 1)[0] != "/stats":
            self.send_error(404, "only GET /stats is served")
            return
        body = json.dumps(self.server.stats.as_dict()).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, fmt: str, *args) -> None:
        log.debug("stats http: " + fmt, *args)


class StatsServer:
    def __init__(self, host: str, port: int, stats: Stats):
        self.httpd = ThreadingHTTPServer((host, port), _StatsHandler)
        self.httpd.daemon_threads = True
        self.httpd.stats = stats
        self.address = self.httpd.server_address[:2]
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                       name="stats-http", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(2.0)
