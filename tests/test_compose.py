"""docker-compose.yml: its structure always; a real run with ``MMT_DOCKER_TESTS=1``.

The real run (a Docker engine: ``bash ../shared/tools/docker-engine.sh``) builds
the image, checks that an unwritable runs folder is one line, brings the demo up
with three tessellation replicas, waits for the operator's session to end, and
reads its recording: an object felt, a correction arrived, and the replicas
shared the mesh requests. Several minutes; never in the default suite.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]


def test_services_build_one_image_with_the_hosts_network_and_publish_on_loopback_only():
    assert {"remote-site", "tessellation", "link", "operator", "viewer"} <= set(SERVICES)
    images = {s["image"] for s in SERVICES.values()}
    assert images == {"mmt-testbed:local"}
    for name, service in SERVICES.items():
        assert service["build"] == {"context": ".", "network": "host"}, name
        for port in service.get("ports", []):
            assert port.startswith("127.0.0.1:"), (name, port)
    assert "ports" not in SERVICES["tessellation"]  # scalable: no fixed host port
    for name in ("remote-site", "tessellation", "link", "viewer", "tessellation-lb"):
        assert SERVICES[name]["healthcheck"]["test"][0] == "CMD", name


def test_every_service_is_configured_by_mmt_container_and_known_settings():
    from mmt.demo import settings as cfg

    prefixes = {
        "remote-site": cfg.SiteSettings, "tessellation": cfg.TessellationSettings,
        "link": cfg.LinkSettings, "operator": cfg.OperatorSettings, "viewer": cfg.ViewerSettings,
    }  # fmt: skip
    for name, settings in prefixes.items():
        assert SERVICES[name]["command"] == ["mmt", "container", name]
        prefix = settings.model_config["env_prefix"]
        for var in SERVICES[name].get("environment", {}):
            if var != "MMT_API_TOKEN":
                field = var.removeprefix(prefix).lower()
                assert var.startswith(prefix) and field in settings.model_fields, (name, var)
    op = SERVICES["operator"]["environment"]
    assert op["MMT_OPERATOR_TESSELLATOR"] == "http://tessellation-lb:8000"
    assert op["MMT_OPERATOR_REMOTE"].startswith("tcp://link:")


# -- the real thing -----------------------------------------------------------------------------

docker = pytest.mark.skipif(
    os.environ.get("MMT_DOCKER_TESTS") != "1", reason="set MMT_DOCKER_TESTS=1 (needs Docker)"
)


def compose_command() -> list[str]:
    if (
        shutil.which("docker")
        and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0
    ):
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    pytest.skip("no docker compose / docker-compose")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@docker
def test_compose_demo_with_three_tessellation_replicas(tmp_path):
    from operator_client.session_log import session_log

    dc = [*compose_command(), "-p", f"mmttest{uuid.uuid4().hex[:6]}"]
    runs = tmp_path / "runs"
    runs.mkdir()
    env = {
        **os.environ,
        "MMT_RUNS_DIR": str(runs),
        "MMT_OPERATOR_DURATION": "15",
        "MMT_TESSELLATION_HOST_PORT": str(free_port()),
        "MMT_VIEWER_HOST_PORT": str(free_port()),
    }

    def run(
        *args: str, timeout: float = 900, check: bool = True, **extra
    ) -> subprocess.CompletedProcess:
        p = subprocess.run([*dc, *args], cwd=ROOT, env={**env, **extra}, capture_output=True,
                           text=True, timeout=timeout)  # fmt: skip
        if check and p.returncode != 0:
            pytest.fail(f"{' '.join(args)}: {p.returncode}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
        return p

    timings = {}
    t0 = time.monotonic()
    run("build", timeout=3600)
    timings["build"] = time.monotonic() - t0
    try:
        # the bug: the image's user (1000) and a runs folder it cannot write
        if os.geteuid() == 0:
            os.chmod(runs, 0o755)
            p = run(
                "run", "--rm", "--no-deps", "operator", check=False, MMT_UID="1000", MMT_GID="1000"
            )
            assert p.returncode == 2, p.stdout + p.stderr
            errors = [x for x in (p.stdout + p.stderr).splitlines() if "error" in x]
            assert len(errors) == 1 and "MMT_OPERATOR_OUT: cannot write" in errors[0], errors
            assert "Traceback" not in p.stdout + p.stderr
        env.update(MMT_UID=str(os.getuid()), MMT_GID=str(os.getgid()))
        t0 = time.monotonic()
        run("up", "-d", "--scale", "tessellation=3")
        cid = run("ps", "-q", "operator").stdout.strip()
        deadline = time.monotonic() + 900
        while True:
            state = subprocess.run(
                ["docker", "inspect", "-f", "{{.State.Status}} {{.State.ExitCode}}", cid],
                capture_output=True, text=True,
            ).stdout.split()  # fmt: skip
            if state and state[0] == "exited":
                break
            assert time.monotonic() < deadline, run("logs", "--tail", "50", check=False).stdout
            time.sleep(2)
        timings["up_to_operator_exit"] = time.monotonic() - t0
        logs = run("logs", "--no-color", "operator").stdout
        assert state[1] == "0", logs[-3000:]
        tess_logs = run("logs", "--no-color", "tessellation").stdout
    finally:
        down = run("down", "-v", "--remove-orphans", check=False, timeout=300)
    out = runs / "compose"
    summary = json.loads((out / "summary.json").read_text())
    # requests per replica (access log lines, prefixed by the container's name)
    served: dict[str, int] = {}
    for line in tess_logs.splitlines():
        m = re.match(r"(\S+)\s*\|.*\"POST /v1/tessellate", line)
        if m:
            served[m[1]] = served.get(m[1], 0) + 1
    print(json.dumps({"timings_s": timings, "served": served, "summary": summary}, indent=1))
    print(logs[-2500:])
    log = session_log(out / "session.mmtrec")
    s = log.states
    force = np.linalg.norm(np.stack([s["fx"], s["fy"], s["fz"]], axis=1), axis=1)
    assert force.max() > 0.1, "the operator felt nothing"
    assert log.corrections, "no correction arrived"
    assert len(served) >= 2, f"one replica did all the work: {served}"
    assert down.returncode == 0
