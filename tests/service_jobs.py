"""Job functions for service tests that run in spawned workers: a light module (no test
framework, no HTTP client) so a worker that unpickles one imports only what it runs."""

from __future__ import annotations

import os
import signal
import time

from services.tessellation.pool import run_job

WAIT_S = 60.0
CRASH_EPS = 0.0777
GATE = "MMT_TEST_HOSTILE_GATE"
CRASH_GATE = "MMT_TEST_HOSTILE_CRASH_GATE"


def wait_for(path: str | None) -> None:
    deadline = time.monotonic() + WAIT_S
    while path and not os.path.exists(path) and time.monotonic() < deadline:
        time.sleep(0.005)


def crash_or_gated_job(spec):
    """Kills its worker (eps CRASH_EPS, once the crash gate opens); others wait for the gate."""
    if spec.eps == CRASH_EPS:
        wait_for(os.environ.get(CRASH_GATE))
        os.kill(os.getpid(), signal.SIGKILL)
    wait_for(os.environ.get(GATE))
    return run_job(spec)
