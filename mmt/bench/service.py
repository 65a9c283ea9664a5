"""``mmt bench service``: the HTTP tessellation service under load, on loopback.

Starts ``mmt serve tessellation`` as a subprocess on a free 127.0.0.1 port and
drives it with asyncio httpx clients (bounded request counts, a time cap per
row). Rows:

* **cached**: the unit sphere at eps 0.002, msgpack, already in the cache,
  at 1, 8 and 32 concurrent clients; plus GET by digest with ``If-None-Match``.
* **uncached**: a new random bicubic patch on every request (~5k triangles).
* **one request**: end-to-end time (send, tessellate or hit, transfer, decode
  into arrays) of the sphere at eps 0.002 as msgpack, JSON and OBJ, cached and cold.
* **codec**: in-process encode + decode of a ~100k-triangle mesh, msgpack vs JSON.
* **/healthz during large requests**: /healthz every 20 ms on its own connection
  while one large JSON reply (``--large-triangles``) and one large JSON body
  (``--large-net``) are served: p50/p99/max.
* **RSS after a burst**: the event-loop process's RSS after 7 large requests at
  once, polled until it is within 1.5x its idle RSS (or ``--settle`` s pass).

Baselines are measured in the same run: load rows compare requests/s to the
same scenario at 1 client; format and codec rows divide the JSON time by
theirs (> 1 = faster than JSON). Peak RSS is the largest sampled sum of VmRSS
over the server and its worker processes (``/proc``, Linux).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from mmt.bench import BenchResult, Column, median_seconds
from mmt.errors import UsageError

HELP = "HTTP tessellation service: requests/s, p50/p99 latency at 1/8/32 clients, formats, RSS"

JSON, MSGPACK, OBJ = "application/json", "application/msgpack", "model/obj"
SPHERE_EPS = 0.002
CODEC_EPS = 0.0002  # unit sphere, certified grid: ~104k triangles


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clients", default="1,8,32", help="concurrency levels (1,8,32)")
    p.add_argument("--seconds", type=float, default=4.0, help="time cap of one load row (4)")
    p.add_argument(
        "--requests", type=int, default=4000, help="request cap of one cached row (4000)"
    )
    p.add_argument(
        "--uncached",
        type=int,
        default=16,
        help="uncached requests per concurrency level, at least 2 per client (16)",
    )
    p.add_argument("--workers", type=int, default=None, help="server workers (cores - 1)")
    p.add_argument(
        "--large-triangles",
        type=int,
        default=1_000_000,
        help="triangles of the large JSON reply during which /healthz is timed (1000000; "
        "the service accepts up to 2000000)",
    )
    p.add_argument(
        "--large-net",
        type=int,
        default=1000,
        help="n of the n x n control net of the large request body (1000: the 1,000,000 "
        "control-point limit, ~30 MiB of JSON)",
    )
    p.add_argument(
        "--settle",
        type=float,
        default=60.0,
        help="seconds to wait for the server's RSS to settle after the burst (60)",
    )
    p.add_argument(
        "--method",
        default="global",
        help="tessellation method asked for (global: the certified grid, cost known)",
    )


# -- the server ----------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*/children"):
            try:
                todo += [int(c) for c in task.read_text().split()]
            except OSError:
                pass
    return out


def _rss_bytes(pid: int) -> int:
    total = 0
    for p in _descendants(pid):
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) * 1024
        except OSError:
            pass
    return total


def _own_rss_bytes(pid: int) -> int:
    """VmRSS of one process (the server's event-loop process, without its workers)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


class RssSampler(threading.Thread):
    """Samples the RSS of a process tree every ``period`` seconds; ``peak`` in bytes."""

    def __init__(self, pid: int, period: float = 0.05) -> None:
        super().__init__(daemon=True)
        self.pid, self.period, self.peak = pid, period, 0
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.is_set():
            self.peak = max(self.peak, _rss_bytes(self.pid))
            self._stop_event.wait(self.period)

    def stop(self) -> None:
        self._stop_event.set()
        self.join(timeout=5)


class Server:
    """``mmt serve tessellation`` on a free loopback port, stopped on exit."""

    def __init__(self, workers: int | None) -> None:
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        args = ["serve", "tessellation", "--port", str(self.port), "--queue-depth", "128"]
        if workers:
            args += ["--workers", str(workers)]
        env = {k: v for k, v in os.environ.items() if k != "MMT_API_TOKEN"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mmt.cli", *args, "--log-level", "warning"],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.sampler = RssSampler(self.proc.pid)

    def __enter__(self) -> Server:
        import httpx

        deadline = time.monotonic() + 180
        while True:
            if self.proc.poll() is not None:
                raise UsageError(f"the server exited: {self.proc.stderr.read().strip()}")
            try:
                if httpx.get(f"{self.base}/healthz", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                self.__exit__()
                raise UsageError("the server did not answer /healthz within 180 s")
            time.sleep(0.2)
        self.sampler.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.sampler.stop()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


# -- request bodies ------------------------------------------------------------------
def random_patch(seed: int, n: int = 6, degree: int = 3, amplitude: float = 0.1) -> dict:
    """A clamped bicubic patch over the unit square with random heights (wire format)."""
    rng = np.random.default_rng(seed)
    g = np.linspace(0.0, 1.0, n)
    x, y = np.meshgrid(g, g, indexing="ij")
    ctrl = np.stack([x, y, rng.uniform(-amplitude, amplitude, (n, n))], axis=-1)
    inner = np.linspace(0.0, 1.0, n - degree + 1)[1:-1]
    knots = np.r_[np.zeros(degree + 1), inner, np.ones(degree + 1)].tolist()
    return {
        "name": f"patch-{seed}",
        "degree_u": degree,
        "degree_v": degree,
        "control_points": ctrl.tolist(),
        "knots_u": knots,
        "knots_v": knots,
    }


def sphere_body(eps: float, method: str) -> bytes:
    import json

    from tessellator.shapes import sphere

    return json.dumps({"surface": sphere().to_dict(), "eps": eps, "method": method}).encode()


# -- load ------------------------------------------------------------------------------
class Progress:
    """One status line on stderr, rewritten in place."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self._last = 0.0

    def show(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last > (0.5 if self.tty else 5.0):
            end = "\r" if self.tty else "\n"
            print(f"[bench service] {text}".ljust(78), end=end, file=sys.stderr, flush=True)
            self._last = now

    def done(self) -> None:
        if self.tty:
            print(file=sys.stderr)


class RawHttpConnection:
    """A minimal keep-alive HTTP/1.1 client over asyncio streams, for the load rows.

    The load generator shares the machine with the server, so it must cost as
    little as possible: httpx's async client adds ~1 ms per request and scales
    badly with many connections, which would be measured as server latency.
    Handles exactly what the service sends: a status line, headers and a
    Content-Length body (none for 304).
    """

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def __aenter__(self) -> RawHttpConnection:
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        return self

    async def __aexit__(self, *exc: Any) -> None:
        if self.writer is not None:
            self.writer.close()
            with contextlib.suppress(OSError):
                await self.writer.wait_closed()

    async def request(
        self, verb: str, path: str, body: bytes | None, headers: dict[str, str]
    ) -> tuple[int, bytes]:
        assert self.reader is not None and self.writer is not None
        body = body or b""
        lines = [f"{verb} {path} HTTP/1.1", f"Host: {self.host}:{self.port}"]
        lines += [f"{k}: {v}" for k, v in headers.items()]
        lines.append(f"Content-Length: {len(body)}")
        self.writer.write(("\r\n".join(lines) + "\r\n\r\n").encode() + body)
        head = await self.reader.readuntil(b"\r\n\r\n")
        status_line, *header_lines = head.decode("latin-1").split("\r\n")
        status = int(status_line.split(" ", 2)[1])
        length = 0
        for line in header_lines:
            name, _, value = line.partition(":")
            if name.lower() == "content-length":
                length = int(value)
            elif name.lower() == "transfer-encoding":
                raise RuntimeError("chunked responses are not expected from the service")
        data = await self.reader.readexactly(length) if length else b""
        return status, data


async def _load(
    port: int,
    clients: int,
    make_request: Any,
    max_requests: int,
    seconds: float,
    progress: Progress,
    label: str,
) -> dict[str, Any]:
    """``clients`` connections sending ``make_request(i)`` = (verb, path, body, headers)
    until ``max_requests`` are done or ``seconds`` have passed; latency is from
    sending the request to holding the whole response body."""
    latencies: list[float] = []
    statuses: dict[int, int] = {}
    counter = {"next": 0}
    deadline = time.perf_counter() + seconds

    async def worker() -> None:
        async with RawHttpConnection("127.0.0.1", port) as conn:
            while counter["next"] < max_requests and time.perf_counter() < deadline:
                i = counter["next"]
                counter["next"] += 1
                verb, path, body, headers = make_request(i)
                t0 = time.perf_counter()
                status, _ = await conn.request(verb, path, body, headers)
                latencies.append(time.perf_counter() - t0)
                statuses[status] = statuses.get(status, 0) + 1
                progress.show(f"{label}, {clients} clients: {len(latencies)} requests")

    start = time.perf_counter()
    await asyncio.gather(*(worker() for _ in range(clients)))
    wall = time.perf_counter() - start
    ok = sum(n for code, n in statuses.items() if code in (200, 304))
    lat = np.array(latencies) * 1e3
    return {
        "clients": clients,
        "requests": len(latencies),
        "errors": len(latencies) - ok,
        "requests_per_s": ok / wall if wall > 0 else 0.0,
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
        "statuses": {str(k): v for k, v in sorted(statuses.items())},
    }


def _scaled(rows: list[dict[str, Any]]) -> None:
    base = next((r["requests_per_s"] for r in rows if r["clients"] == 1), None)
    for r in rows:
        r["vs_baseline"] = r["requests_per_s"] / base if base else None


# -- /healthz while the service does something large -------------------------------------
async def _healthz_during(port: int, request: tuple, period: float = 0.02) -> dict[str, Any]:
    """Latency of /healthz, asked every ``period`` s on its own connection, while one
    ``request`` (verb, path, body, headers) runs on another; and that request's status
    and time."""
    latencies: list[float] = []
    done = asyncio.Event()

    async def probe() -> None:
        async with RawHttpConnection("127.0.0.1", port) as conn:
            while not done.is_set():
                t0 = time.perf_counter()
                await conn.request("GET", "/healthz", None, {})
                latencies.append(time.perf_counter() - t0)
                await asyncio.sleep(period)

    async def big() -> tuple[int, int, float]:
        async with RawHttpConnection("127.0.0.1", port) as conn:
            t0 = time.perf_counter()
            status, data = await conn.request(*request)
            seconds = time.perf_counter() - t0
        done.set()
        return status, len(data), seconds

    probing = asyncio.create_task(probe())
    status, size, seconds = await big()
    await probing
    lat = np.array(latencies) * 1e3
    return {
        "requests": len(latencies),
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
        "max_ms": float(lat.max()) if lat.size else None,
        "status": status,
        "reply_bytes": size,
        "request_s": seconds,
    }


def eps_for_triangles(triangles: int) -> float:
    """Unit-sphere eps whose certified grid has about ``triangles`` triangles (count ~ 1/eps)."""
    from tessellator import global_spacing
    from tessellator.bounds import derivative_bounds
    from tessellator.shapes import sphere

    s = sphere()
    b = derivative_bounds(s)
    eps = 0.01
    count = 2 * global_spacing.predicted_cells(s, eps, "global", b)
    for _ in range(4):  # count is close to proportional to 1 / eps
        eps *= count / triangles
        count = 2 * global_spacing.predicted_cells(s, eps, "global", b)
    return eps


def large_net_body(n: int) -> bytes:
    """A flat degree-1 n x n control net, eps 0.01: a large body cheap to tessellate."""
    import json

    g = np.linspace(0.0, 1.0, n)
    x, y = np.meshgrid(g, g, indexing="ij")
    net = np.stack([x, y, 0.01 * np.sin(7 * x) * np.cos(5 * y)], axis=-1)
    knots = np.r_[0.0, g, 1.0].tolist()
    doc = {
        "surface": {
            "degree_u": 1,
            "degree_v": 1,
            "control_points": net.round(6).tolist(),
            "knots_u": knots,
            "knots_v": knots,
        },
        "eps": 0.01,
        "method": "global",
    }
    return json.dumps(doc).encode()


async def _burst(port: int, bodies: list[bytes]) -> dict[int, int]:
    statuses: dict[int, int] = {}

    async def one(body: bytes) -> None:
        async with RawHttpConnection("127.0.0.1", port) as conn:
            status, _ = await conn.request(
                "POST", "/v1/tessellate", body, {"Content-Type": JSON, "Accept": JSON}
            )
            statuses[status] = statuses.get(status, 0) + 1

    await asyncio.gather(*(one(b) for b in bodies))
    return statuses


def _settled_rss(pid: int, idle: int, seconds: float) -> tuple[int, float]:
    """Poll the process's RSS until it is within 1.5x ``idle`` or ``seconds`` pass."""
    start = time.monotonic()
    rss = _own_rss_bytes(pid)
    while rss > 1.5 * idle and time.monotonic() - start < seconds:
        time.sleep(0.5)
        rss = _own_rss_bytes(pid)
    return rss, time.monotonic() - start


# -- one request per format --------------------------------------------------------------
def _decoder(media: str):
    from protocol.codec import decode_json, decode_msgpack
    from protocol.mesh import MeshModel

    if media == MSGPACK:
        return lambda data: decode_msgpack(data, MeshModel)
    if media == JSON:
        return lambda data: decode_json(data, MeshModel)

    def obj(data: bytes):
        import trimesh

        return trimesh.load(io.BytesIO(data), file_type="obj", force="mesh", process=False)

    return obj


def _one_request(client: Any, body: bytes, media: str) -> tuple[float, int]:
    """Seconds from sending one request to holding the decoded mesh, and the body size."""
    decode = _decoder(media)
    t0 = time.perf_counter()
    r = client.post("/v1/tessellate", content=body, headers={"Content-Type": JSON, "Accept": media})
    r.raise_for_status()
    decode(r.content)
    return time.perf_counter() - t0, len(r.content)


def _codec_rows() -> list[dict[str, Any]]:
    from protocol.codec import decode_json, decode_msgpack, encode_json, encode_msgpack
    from protocol.mesh import MeshModel
    from tessellator import sphere, tessellate

    mesh = tessellate(sphere(), CODEC_EPS, method="global")
    model = MeshModel.from_arrays(mesh.vertices, mesh.faces, mesh.normals, mesh.stats)
    pairs = {
        JSON: (encode_json, lambda b: decode_json(b, MeshModel)),
        MSGPACK: (encode_msgpack, lambda b: decode_msgpack(b, MeshModel)),
    }
    rows = []
    for media, (encode, decode) in pairs.items():
        encode_s, data = median_seconds(lambda e=encode: e(model), repeat=3)
        decode_s, back = median_seconds(lambda d=decode, b=data: d(b), repeat=3)
        assert back.faces.shape == mesh.faces.shape
        rows.append(
            {
                "scenario": f"codec {mesh.triangles // 1000}k triangles, encode+decode",
                "format": media,
                "p50_ms": (encode_s + decode_s) * 1e3,
                "encode_ms": encode_s * 1e3,
                "decode_ms": decode_s * 1e3,
                "bytes": len(data),
                "triangles": mesh.triangles,
            }
        )
    base = rows[0]["p50_ms"]
    for r in rows:
        r["vs_baseline"] = base / r["p50_ms"]
    return rows


# -- the benchmark --------------------------------------------------------------------
def run(args: argparse.Namespace) -> BenchResult:
    import json

    import httpx

    try:
        levels = [int(x) for x in str(args.clients).split(",") if x.strip()]
    except ValueError:
        raise UsageError(
            f"--clients: expected a comma-separated list of integers, got {args.clients!r}"
        ) from None
    if not levels or min(levels) < 1 or max(levels) > 256:
        raise UsageError(f"--clients: each level must be in [1, 256], got {args.clients!r}")
    if not 0 < args.seconds <= 60:
        raise UsageError(f"--seconds: must be in (0, 60], got {args.seconds}")
    if not 1 <= args.requests <= 100_000 or not 1 <= args.uncached <= 10_000:
        raise UsageError("--requests / --uncached: must be positive and bounded")
    from protocol.tessellation import available_methods

    if args.method not in available_methods():
        raise UsageError(
            f"--method: unknown method {args.method!r}; choose from "
            + ", ".join(available_methods())
        )

    progress = Progress()
    rows: list[dict[str, Any]] = []
    notes: list[str] = []
    sphere = sphere_body(SPHERE_EPS, args.method)
    progress.show("starting the server", force=True)
    with Server(args.workers) as server:
        base = server.base
        health = httpx.get(f"{base}/healthz", timeout=10).json()
        idle_rss = _rss_bytes(server.proc.pid)

        # (a) cached sphere
        first = httpx.post(
            f"{base}/v1/tessellate",
            content=sphere,
            headers={"Content-Type": JSON, "Accept": MSGPACK},
            timeout=120,
        )
        first.raise_for_status()
        digest = first.headers["x-digest"]  # the ETag also names the representation
        triangles = int(first.headers["x-triangles"])
        post_cached = (
            "POST",
            "/v1/tessellate",
            sphere,
            {"Content-Type": JSON, "Accept": MSGPACK},
        )
        cached = []
        for clients in levels:
            r = asyncio.run(
                _load(
                    server.port,
                    clients,
                    lambda i: post_cached,
                    args.requests,
                    args.seconds,
                    progress,
                    "cached sphere",
                )
            )
            r.update(scenario=f"cached sphere eps {SPHERE_EPS}", format=MSGPACK)
            r["peak_rss_mb"] = server.sampler.peak / 2**20
            cached.append(r)
        _scaled(cached)
        rows += cached
        get_304 = ("GET", f"/v1/meshes/{digest}", None, {"If-None-Match": f'"{digest}"'})
        r = asyncio.run(
            _load(
                server.port, 1, lambda i: get_304, args.requests, args.seconds / 2, progress, "304"
            )
        )
        r.update(scenario="GET by digest, If-None-Match (304)", format="-")
        rows.append(r)

        # (b) uncached random surfaces: a fresh seed per request
        seed = {"next": 1_000_000}

        def uncached_request(i: int) -> tuple:
            seed["next"] += 1
            doc = {"surface": random_patch(seed["next"]), "eps": SPHERE_EPS, "method": args.method}
            return (
                "POST",
                "/v1/tessellate",
                json.dumps(doc).encode(),
                {"Content-Type": JSON, "Accept": MSGPACK},
            )

        uncached = []
        for clients in levels:
            count = max(args.uncached, 2 * clients)
            r = asyncio.run(
                _load(
                    server.port,
                    clients,
                    uncached_request,
                    count,
                    max(args.seconds, 20.0),
                    progress,
                    "uncached patches",
                )
            )
            r.update(scenario="uncached random bicubic patch", format=MSGPACK)
            r["peak_rss_mb"] = server.sampler.peak / 2**20
            uncached.append(r)
        _scaled(uncached)
        rows += uncached

        # one request per format: cached (already computed) and cold (a new eps each time)
        progress.show("one request per format", force=True)
        fmt_rows = []
        one_client = httpx.Client(base_url=base, timeout=120)  # one kept-alive connection
        for label, repeat in (("cached", 15), ("cold", 3)):
            group = []
            for media in (JSON, MSGPACK, OBJ):
                times, size = [], 0
                for k in range(repeat):
                    eps = SPHERE_EPS if label == "cached" else SPHERE_EPS * (1 + 1e-9 * (k + 1))
                    if label == "cold":
                        eps *= 1 + 1e-6 * (1 + (JSON, MSGPACK, OBJ).index(media))
                    body = sphere_body(eps, args.method)
                    seconds, size = _one_request(one_client, body, media)
                    times.append(seconds)
                group.append(
                    {
                        "scenario": f"one request, sphere eps {SPHERE_EPS}, {label}",
                        "format": media,
                        "requests": repeat,
                        "p50_ms": statistics.median(times) * 1e3,
                        "bytes": size,
                    }
                )
            json_ms = group[0]["p50_ms"]
            for r in group:
                r["vs_baseline"] = json_ms / r["p50_ms"]
            fmt_rows += group
        one_client.close()
        rows += fmt_rows
        # /healthz during the largest requests: a large JSON reply, a large JSON body
        idle_main = _own_rss_bytes(server.proc.pid)
        large_eps = eps_for_triangles(args.large_triangles)
        progress.show(f"/healthz during a ~{args.large_triangles:,}-triangle JSON reply", True)
        reply = asyncio.run(
            _healthz_during(
                server.port,
                (
                    "POST",
                    "/v1/tessellate",
                    sphere_body(large_eps, "global"),
                    {"Content-Type": JSON, "Accept": JSON},
                ),
            )
        )
        reply.update(
            scenario=f"/healthz during a {args.large_triangles / 1e6:.2g}M-triangle JSON reply "
            f"({reply['reply_bytes'] / 2**20:.0f} MiB, status {reply['status']}, "
            f"{reply['request_s']:.1f} s)",
            format=JSON,
            clients=1,
        )
        big_body = large_net_body(args.large_net)
        progress.show(f"/healthz during a {len(big_body) / 2**20:.0f} MiB JSON body", True)
        body_row = asyncio.run(
            _healthz_during(
                server.port,
                ("POST", "/v1/tessellate", big_body, {"Content-Type": JSON, "Accept": MSGPACK}),
            )
        )
        body_row.update(
            scenario=f"/healthz during a {len(big_body) / 2**20:.0f} MiB JSON body "
            f"({args.large_net}x{args.large_net} net, status {body_row['status']}, "
            f"{body_row['request_s']:.1f} s)",
            format=JSON,
            clients=1,
        )
        rows += [reply, body_row]

        # RSS of the event-loop process after a burst of large requests
        progress.show("burst of large requests, then RSS", force=True)
        burst_bodies = [big_body] + [sphere_body(large_eps * (4 + k), "global") for k in range(6)]
        statuses = asyncio.run(_burst(server.port, burst_bodies))
        after_burst = _own_rss_bytes(server.proc.pid)
        settled, waited = _settled_rss(server.proc.pid, idle_main, args.settle)
        cache_mib = httpx.get(f"{base}/healthz", timeout=30).json()["cache_bytes"] / 2**20
        rows.append(
            {
                "scenario": f"event-loop process RSS after a burst of {len(burst_bodies)} large "
                f"requests (statuses {statuses}), settled {waited:.0f} s, of which the mesh "
                f"cache {cache_mib:.0f} MiB; x = settled / idle",
                "cache_mb": cache_mib,
                "settled_minus_cache_vs_idle": (settled / 2**20 - cache_mib) / (idle_main / 2**20)
                if idle_main
                else None,
                "format": "-",
                "requests": len(burst_bodies),
                "peak_rss_mb": after_burst / 2**20,
                "rss_settled_mb": settled / 2**20,
                "rss_idle_mb": idle_main / 2**20,
                "vs_baseline": settled / idle_main if idle_main else None,
            }
        )
        peak = server.sampler.peak
        metrics = httpx.get(f"{base}/metrics", timeout=10).text

    progress.show("codec: encode+decode of a ~100k-triangle mesh", force=True)
    rows += _codec_rows()
    progress.done()

    notes += [
        f"server: {health['workers']} worker process(es), queue capacity "
        f"{health['queue_capacity']}, method {args.method}; load clients are keep-alive "
        f"HTTP/1.1 connections (asyncio streams) in this process, on the same "
        f"{os.cpu_count()}-core machine as the server; one-request rows use httpx.Client.",
        f"cached sphere: {triangles:,} triangles, {len(first.content):,} bytes of msgpack; "
        f"load rows: x baseline = requests/s / the same scenario at 1 client.",
        "one request = send + (tessellate on a miss) + transfer + decode into arrays "
        "(protocol.decode_msgpack / decode_json into MeshModel, trimesh for OBJ); "
        "format and codec rows: x baseline = JSON time / this time (> 1: faster than JSON); "
        "cold rows nudge eps by ~1e-6 relative per request so each one misses the cache.",
        f"peak RSS of the server process tree: {peak / 2**20:.0f} MiB "
        f"(idle after warm-up: {idle_rss / 2**20:.0f} MiB), sampled every 50 ms from /proc.",
        "targets: cached mesh p50 <= 2 ms at 1 client; msgpack encode+decode >= 10x faster "
        "than JSON at ~100k triangles; /healthz p99 <= 50 ms during the large requests; "
        "event-loop RSS within 1.5x idle after the burst.",
    ]
    hits = [
        ln
        for ln in metrics.splitlines()
        if ln.startswith(("mmt_cache_hits_total", "mmt_jobs_total"))
    ]
    notes.append("server counters: " + "; ".join(hits))
    columns = [
        Column("scenario", "scenario"),
        Column("format", "format"),
        Column("clients", "clients"),
        Column("requests", "requests"),
        Column("errors", "errors"),
        Column("requests_per_s", "req/s", "{:.1f}"),
        Column("p50_ms", "p50 ms", "{:.2f}"),
        Column("p99_ms", "p99 ms", "{:.2f}"),
        Column("vs_baseline", "x baseline", "{:.2f}"),
        Column("max_ms", "max ms", "{:.1f}"),
        Column("bytes", "bytes", "{:,}"),
        Column("peak_rss_mb", "peak RSS MiB", "{:.0f}"),
        Column("rss_settled_mb", "settled RSS MiB", "{:.0f}"),
    ]
    return BenchResult("mmt bench service (loopback)", columns, rows, notes)
