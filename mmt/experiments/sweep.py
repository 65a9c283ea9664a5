"""Sweeps of latency trials: RTT x mode x trial, on local cores or a Dask cluster.

Every trial is a pure function of its :class:`~mmt.experiments.trial.TrialConfig`
(virtual time, seeded), so the engine only changes the wall time: a local
``ProcessPoolExecutor``, a Dask cluster (``dask.distributed``) or this process
give identical rows. Rows come back in the order of the configs.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from mmt.experiments.trial import TrialConfig, TrialResult, run_trial
from protocol.errors import UsageError

Progress = Callable[[TrialResult], None]


def trial_row(config: TrialConfig) -> TrialResult:
    """Run one trial and drop its series (what crosses process boundaries)."""
    result = run_trial(config)
    if not config.record:
        result.series = {}
    return result


def sweep_configs(
    rtts_ms: Sequence[float],
    modes: Sequence[str],
    trials: int,
    **common: Any,
) -> list[TrialConfig]:
    """All runs, mode-major then RTT then trial (the results.csv order)."""
    if trials < 1:
        raise UsageError(f"trials: must be >= 1, got {trials}")
    return [
        TrialConfig(mode=m, rtt_ms=float(r), trial=i, **common)
        for m in modes
        for r in rtts_ms
        for i in range(trials)
    ]


def run_sweep(
    configs: Sequence[TrialConfig],
    jobs: int = 1,
    dask: Any = None,
    progress: Progress | None = None,
) -> list[TrialResult]:
    """Run ``configs``; results in the same order.

    Parameters
    ----------
    jobs : local worker processes (1: in this process)
    dask : a scheduler address (``tcp://host:8786``), a ``distributed.Client``, or None
    progress : called with each result as it completes (any order)
    """
    configs = list(configs)
    if not configs:
        return []
    out: list[TrialResult | None] = [None] * len(configs)

    def done(i: int, r: TrialResult) -> None:
        out[i] = r
        if progress is not None:
            progress(r)

    if dask is not None:
        _run_dask(configs, dask, done)
    elif jobs <= 1 or len(configs) == 1:
        for i, c in enumerate(configs):
            done(i, trial_row(c))
    else:
        with ProcessPoolExecutor(max_workers=min(jobs, len(configs))) as pool:
            futures = {pool.submit(trial_row, c): i for i, c in enumerate(configs)}
            for f in as_completed(futures):
                done(futures[f], f.result())
    return [r for r in out if r is not None]


def _run_dask(configs: list[TrialConfig], dask: Any, done: Callable[[int, TrialResult], None]):
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:  # pragma: no cover - a dependency
        raise UsageError(
            "dask: dask.distributed is not installed (pip install 'dask[distributed]')"
        ) from None
    own = not isinstance(dask, Client)
    try:
        client = Client(dask, timeout=30) if own else dask
    except OSError as exc:
        raise UsageError(f"dask: cannot reach the scheduler at {dask!r}: {exc}") from None
    try:
        futures = client.map(trial_row, configs, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for f in dask_completed(futures):
            done(index[f.key], f.result())
    finally:
        if own:
            client.close()


def default_jobs() -> int:
    """Local cores available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)
