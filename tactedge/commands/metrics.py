"""``tactedge metrics FILE.prom``: serve the daemon's metrics file at ``/metrics`` over HTTP.

For setups that scrape rather than run node_exporter's textfile collector. The daemon
writes the file (``tactedge daemon --metrics-file``); this separate process only
reads it, so the daemon itself never opens a network socket (its unit keeps
``IPAddressDeny=any``). A file older than ``--max-age`` seconds (a daemon that has
stopped) is answered 503, so the scrape fails (``up`` 0) instead of reporting
frozen counters as live.
"""

from __future__ import annotations

import argparse
import logging
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from tactedge._cli_types import SECONDS
from tactedge.errors import ConfigError

__all__ = ["CONTENT_TYPE", "add_arguments", "make_server", "run"]

log = logging.getLogger(__name__)

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"  # the Prometheus text format


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="the daemon's --metrics-file")
    parser.add_argument("--listen", default="127.0.0.1:9811", metavar="HOST:PORT",
                        help="address to serve on (default 127.0.0.1:9811)")
    parser.add_argument("--max-age", type=SECONDS, default=10.0, metavar="S",
                        help="answer 503 when the file is older than this (default 10 s)")


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not sep or not 0 <= number <= 65535:
        raise ConfigError(f"--listen {text!r}: expected HOST:PORT")
    return host.strip("[]") or "127.0.0.1", number


def make_server(path: Path, address: tuple[str, int], max_age: float) -> ThreadingHTTPServer:
    """The HTTP server (not started); ``server_address`` has the port bound."""

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - the http.server hook's name
            if self.path.split("?")[0] != "/metrics":
                self._send(404, b"not found: the metrics are at /metrics\n")
                return
            try:
                age = time.time() - path.stat().st_mtime
                body = path.read_bytes()
            except OSError as exc:
                self._send(503, f"no metrics file {path}: {exc.strerror}\n".encode())
                return
            if age > max_age:
                self._send(503, f"{path} is {age:.0f} s old: is the daemon running?\n".encode())
                return
            self._send(200, body, CONTENT_TYPE)

        def _send(self, code: int, body: bytes, ctype: str = "text/plain; charset=utf-8"
                  ) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, format: str, *args: object) -> None:  # noqa: A002
            log.debug("%s %s", self.address_string(), format % args)

    try:
        return ThreadingHTTPServer(address, Handler)
    except OSError as exc:
        raise ConfigError(f"cannot listen on {address[0]}:{address[1]}: "
                          f"{exc.strerror or exc}") from exc


def run(args: argparse.Namespace) -> int:
    if not args.max_age > 0:
        raise ConfigError(f"--max-age must be > 0 s, got {args.max_age}")
    server = make_server(Path(args.file), _address(args.listen), args.max_age)
    host, port = server.server_address[:2]
    print(f"serving {args.file} at http://{host!s}:{port}/metrics", flush=True)
    try:
        server.serve_forever(poll_interval=0.5)
    finally:
        server.server_close()
    return 0
