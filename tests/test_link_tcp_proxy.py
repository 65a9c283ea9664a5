"""The delaying HTTP proxy against a plain HTTP server on loopback."""

from __future__ import annotations

import http.server
import threading
import time
import urllib.request

import pytest

from services.link.profiles import symmetric
from services.link.tcp_proxy import TcpProxyError, parse_host_port, start_proxy

BODY = b"x" * 200_000


class Handler(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        body = BODY if self.path == "/big" else b"ok"
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args) -> None:
        pass


@pytest.fixture(scope="module")
def upstream():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


def fetch(url: str) -> tuple[bytes, float]:
    t0 = time.monotonic()
    with urllib.request.urlopen(url, timeout=20) as r:
        body = r.read()
    return body, time.monotonic() - t0


def test_http_round_trip_is_delayed(upstream):
    proxy = start_proxy(symmetric("t", "", delay_ms=40.0), upstream)
    try:
        body, direct = fetch(upstream + "/")
        body_via, elapsed = fetch(proxy.url + "/")
    finally:
        proxy.stop()
    assert body_via == body == b"ok"
    # request up (40 ms) then response down (40 ms); connecting is local
    assert elapsed >= 0.08
    assert elapsed < 0.08 + direct + 0.3


def test_bandwidth_limits_throughput(upstream):
    proxy = start_proxy(symmetric("slow", "", delay_ms=1.0, bandwidth_kbps=4000.0), upstream)
    try:
        body, elapsed = fetch(proxy.url + "/big")
    finally:
        proxy.stop()
    assert body == BODY
    # 200 kB at 500 kB/s: >= 0.4 s (headers add a little)
    assert elapsed >= 0.4
    assert elapsed < 2.0


def test_bad_addresses():
    with pytest.raises(TcpProxyError, match="--http-bind"):
        parse_host_port("localhost", "--http-bind")
    with pytest.raises(TcpProxyError, match="--http-upstream"):
        start_proxy(symmetric("t", ""), "ftp://x")


def test_stopping_with_a_connection_open_finishes_its_handlers(upstream):
    """stop() while a connection is open: its handler must run to the end inside the loop,
    not be left to the garbage collector after the loop closed (it then closed its writers
    on a closed loop: 'Exception ignored ... Event loop is closed')."""
    import gc
    import socket
    import sys

    proxy = start_proxy(symmetric("t", "", delay_ms=5.0), upstream)
    client = socket.create_connection(("127.0.0.1", proxy.port), timeout=5)
    client.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")  # keep-alive: stays open
    time.sleep(0.2)
    assert proxy.counters["connections"] == 1
    caught = []
    hook, sys.unraisablehook = sys.unraisablehook, caught.append
    try:
        proxy.stop()
        gc.collect()
    finally:
        sys.unraisablehook = hook
        client.close()
    assert not caught, [f"{u.exc_type.__name__}: {u.exc_value}" for u in caught]
