"""Healthchecks of the compose services, light enough to run every few seconds.

    python docker/health.py snapshot PORT    # a site or link: answers a snapshot_request
    python docker/health.py http PORT [PATH] # the tessellation service (/healthz), the viewer (/)

Plain pyzmq + msgpack + urllib (no project imports: a check must not cost seconds of CPU on a
busy machine); exit status 0 when healthy, 1 with one line otherwise.
"""

import sys
import time
import urllib.request


def snapshot(port: int) -> None:
    import msgpack
    import zmq

    sock = zmq.Context.instance().socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 8000)
    sock.connect(f"tcp://127.0.0.1:{port}")
    hello = {"type": "snapshot_request", "version": 1, "sender": "health", "seq": 1}
    sock.send(msgpack.packb({**hello, "sent": time.time()}))
    reply = msgpack.unpackb(sock.recv())
    if reply.get("type") != "snapshot":
        raise RuntimeError(f"answered {reply.get('type')!r}, not a snapshot")


def http(port: int, path: str = "/") -> None:
    urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=8).read(64)


if __name__ == "__main__":
    kind, port, *rest = sys.argv[1:]
    try:
        {"snapshot": snapshot, "http": http}[kind](int(port), *rest)
    except Exception as exc:  # any failure is "unhealthy", in one line for docker inspect
        print(f"unhealthy: {type(exc).__name__}: {exc}", file=sys.stderr)
        sys.exit(1)
