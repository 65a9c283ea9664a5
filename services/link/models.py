"""Link models: what happens to one message on one direction of an emulated link.

Pure and clock-free: a :class:`DelayLine` maps a send time (seconds on any
clock the caller uses) and a size to a release time, or ``None`` when the
message is lost. It never reads a clock and never sleeps, so the same object
drives the real-time ZeroMQ relay (:mod:`services.link.relay`, monotonic
seconds) and a virtual-time simulation (simulated seconds) identically.

One message, in this order (one direction, :class:`DirectionConfig`):

1. **bandwidth** (``bandwidth_kbps``, None = unlimited): the message waits for
   the bottleneck to be free, then takes ``size_bytes * 8 / (bandwidth_kbps *
   1000)`` s to serialise (a FIFO queue; ``queue_limit_bytes`` drops the tail
   when the backlog would exceed it);
2. **loss**: independent Bernoulli loss ``loss`` and a Gilbert–Elliott chain
   (states good/bad; per message: lost with ``ge_loss_good`` / ``ge_loss_bad``
   in the current state, then the state moves good→bad with
   ``ge_p_good_to_bad`` and bad→good with ``ge_p_bad_to_good``). Lost messages
   were serialised (they occupy the bottleneck: loss happens on the wire).
   With ``ge_loss_bad = 1`` and ``ge_loss_good = 0`` a burst lasts a
   geometric number of messages with mean ``1 / ge_p_bad_to_good``; the
   stationary loss rate is ``p / (p + r) * ge_loss_bad`` with p, r the two
   transition probabilities;
3. **propagation delay**: the base delay at the send time - ``delay_ms``, or
   the last of ``steps`` at or before it, or ``trace_csv`` (linear or stepwise
   interpolation, ``trace_interpolation``) - plus a jitter sample with zero mean
   and standard deviation ``jitter_ms`` from ``jitter_distribution``; the sum
   is clipped at 0 (a message never leaves before it was sent), which raises
   the mean slightly when ``jitter_ms`` is comparable to the delay;
4. **order**: with ``reorder = False`` (default) the release time is at least
   the previous message's, so nothing overtakes (TCP-like); with ``True`` each
   message keeps its own sample and jitter reorders, as netem does.

Times in ``steps`` and the trace are seconds since ``origin_s`` (the
DelayLine's argument; 0 by default, the relay passes its start time).

Randomness: :class:`numpy.random.Generator` streams spawned from the seed, one
per mechanism (random loss, Gilbert–Elliott, jitter), drawn in blocks. The
outcome is a pure function of (config, seed, sequence of calls); a change of the
jitter settings leaves the loss pattern as it was, and vice versa.
"""

from __future__ import annotations

import bisect
import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from protocol.codec import ProtocolError, validate

#: Largest delay (one way) any setting may ask for: one hour.
MAX_DELAY_MS = 3_600_000.0
#: Largest trace file read (rows).
MAX_TRACE_ROWS = 1_000_000
#: Random numbers drawn per refill of a stream.
_BLOCK = 4096
#: Pareto shape of the ``pareto`` jitter (finite variance needs > 2).
PARETO_SHAPE = 3.0

JitterDistribution = Literal["normal", "uniform", "pareto", "exponential"]


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


Ms = Annotated[float, Field(ge=0, le=MAX_DELAY_MS), AfterValidator(_finite)]
Probability = Annotated[float, Field(ge=0, le=1)]


class DirectionConfig(BaseModel):
    """One direction of a link (see the module docstring for the order of effects)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    delay_ms: Ms = Field(0.0, description="One-way propagation delay, ms.")
    jitter_ms: Ms = Field(0.0, description="Standard deviation of the delay, ms.")
    jitter_distribution: JitterDistribution = Field(
        "normal",
        description="normal; uniform (half-width sqrt(3) x jitter); pareto (shape 3, "
        "heavy right tail) or exponential, both shifted to zero mean. Clipped at delay 0.",
    )
    jitter_correlation_ms: Ms = Field(
        0.0,
        description="0: independent jitter per message. > 0: the jitter is a stationary "
        "Gauss-Markov (Ornstein-Uhlenbeck) process in send time with this time constant, "
        "mapped to the named distribution (Gaussian copula): same mean and spread, but "
        "messages sent close together see similar delays, as on a real path.",
    )
    loss: Probability = Field(0.0, description="Bernoulli loss probability per message.")
    ge_p_good_to_bad: Probability = Field(0.0, description="Gilbert–Elliott p (good -> bad).")
    ge_p_bad_to_good: Probability = Field(
        1.0, description="Gilbert–Elliott r (bad -> good); mean burst 1/r messages."
    )
    ge_loss_bad: Probability = Field(1.0, description="Loss probability in the bad state.")
    ge_loss_good: Probability = Field(0.0, description="Loss probability in the good state.")
    reorder: bool = Field(False, description="False: release times are monotone (no overtaking).")
    bandwidth_kbps: Annotated[float, Field(gt=0, le=1e9)] | None = Field(
        None, description="Bottleneck rate, kbit/s (1000 bit/s); None = unlimited."
    )
    queue_limit_bytes: Annotated[int, Field(ge=1, le=2**40)] | None = Field(
        None,
        description="Drop-tail limit of the bottleneck: bytes not yet sent (the message on "
        "the wire included) after accepting one; None = unlimited.",
    )
    steps: list[tuple[Annotated[float, Field(ge=0, le=1e9)], Ms]] = Field(
        default_factory=list,
        max_length=10_000,
        description="(at_s, delay_ms): from at_s on the base delay is delay_ms.",
    )
    trace_csv: str | None = Field(
        None, description="CSV with columns t_s,delay_ms: the base delay over time."
    )
    trace_interpolation: Literal["linear", "step"] = Field(
        "linear", description="Between trace rows: linear, or hold the previous row (step)."
    )

    @model_validator(mode="after")
    def _check(self) -> DirectionConfig:
        ats = [a for a, _ in self.steps]
        if any(b < a for a, b in zip(ats, ats[1:], strict=False)):
            raise ValueError("steps: at_s must be non-decreasing")
        if self.steps and self.trace_csv is not None:
            raise ValueError("steps: not together with trace_csv (both set the base delay)")
        if self.ge_p_good_to_bad > 0 and self.ge_p_bad_to_good == 0:
            raise ValueError("ge_p_bad_to_good: must be > 0 when ge_p_good_to_bad > 0")
        if self.queue_limit_bytes is not None and self.bandwidth_kbps is None:
            raise ValueError("queue_limit_bytes: needs bandwidth_kbps (no queue without it)")
        return self

    @classmethod
    def parse(cls, obj: object, prefix: str = "") -> DirectionConfig:
        """Validate a mapping (YAML/JSON); :class:`ProtocolError` naming the field and limit."""
        if isinstance(obj, dict) and "steps" in obj and isinstance(obj["steps"], list):
            obj = {**obj, "steps": [tuple(s) if isinstance(s, list) else s for s in obj["steps"]]}
        return validate(cls, obj, prefix)

    @property
    def lossless(self) -> bool:
        return self.loss == 0 and (self.ge_p_good_to_bad == 0 or self.ge_loss_bad == 0)

    def mean_loss(self) -> float:
        """Stationary loss rate of the configured processes (independent, combined)."""
        p, r = self.ge_p_good_to_bad, self.ge_p_bad_to_good
        # the chain runs only when p > 0 (otherwise it never leaves the good state unused)
        ge = 0.0 if p == 0 else (p * self.ge_loss_bad + r * self.ge_loss_good) / (p + r)
        return 1 - (1 - self.loss) * (1 - ge)


def load_trace(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A delay trace: ``(t_s, delay_ms)``, each ``(n,) float``, t_s strictly increasing.

    CSV with a header naming ``t_s`` and ``delay_ms`` (other columns ignored).
    :class:`ProtocolError` naming the file, row and rule if it is not one.
    """
    p = Path(path)
    try:
        handle = p.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise ProtocolError(
            f"trace_csv: cannot read {str(p)!r}: {exc.strerror}", "trace_csv"
        ) from None
    with handle:
        reader = csv.DictReader(handle)
        names = [n.strip() for n in reader.fieldnames or []]
        if "t_s" not in names or "delay_ms" not in names:
            raise ProtocolError(
                f"trace_csv: {p.name} needs a header with columns t_s,delay_ms, got {names}",
                "trace_csv",
            )
        reader.fieldnames = names
        ts: list[float] = []
        ds: list[float] = []
        for row_no, row in enumerate(reader, start=2):
            if len(ts) >= MAX_TRACE_ROWS:
                raise ProtocolError(f"trace_csv: {p.name} has more than {MAX_TRACE_ROWS} rows")
            try:
                t, d = float(row["t_s"]), float(row["delay_ms"])
            except (TypeError, ValueError):
                raise ProtocolError(
                    f"trace_csv: {p.name} line {row_no}: t_s and delay_ms must be numbers",
                    "trace_csv",
                ) from None
            if not (math.isfinite(t) and math.isfinite(d) and 0 <= d <= MAX_DELAY_MS):
                raise ProtocolError(
                    f"trace_csv: {p.name} line {row_no}: delay_ms must be in [0, "
                    f"{MAX_DELAY_MS:g}] and t_s finite",
                    "trace_csv",
                )
            if ts and t <= ts[-1]:
                raise ProtocolError(
                    f"trace_csv: {p.name} line {row_no}: t_s must increase ({t:g} after "
                    f"{ts[-1]:g})",
                    "trace_csv",
                )
            ts.append(t)
            ds.append(d)
    if not ts:
        raise ProtocolError(f"trace_csv: {p.name} has no rows", "trace_csv")
    return np.asarray(ts, float), np.asarray(ds, float)


class _Stream:
    """Block-drawn standard variates from one generator (deterministic, fast per call)."""

    def __init__(self, rng: np.random.Generator, kind: str) -> None:
        self.rng = rng
        self.kind = kind
        self.buf: list[float] = []
        self.i = 0

    def next(self) -> float:
        if self.i >= len(self.buf):
            # a Python list: indexing it is several times faster than a numpy array
            if self.kind == "normal":
                self.buf = self.rng.standard_normal(_BLOCK).tolist()
            else:
                self.buf = self.rng.random(_BLOCK).tolist()
            self.i = 0
        v = self.buf[self.i]
        self.i += 1
        return v


def jitter_from_uniform(u: float, distribution: str) -> float:
    """Zero-mean, unit-variance jitter from a uniform ``u`` in [0, 1) (inverse CDF)."""
    if distribution == "uniform":
        return math.sqrt(3.0) * (2.0 * u - 1.0)
    if distribution == "exponential":
        return -math.log1p(-u) - 1.0
    # pareto type I, shape a, x_m = 1: mean a/(a-1), var a/((a-1)^2 (a-2))
    a = PARETO_SHAPE
    mean = a / (a - 1)
    std = math.sqrt(a / ((a - 1) ** 2 * (a - 2)))
    return ((1.0 - u) ** (-1.0 / a) - mean) / std


class DelayLine:
    """One direction of an emulated link: send time and size -> release time (or None).

    ``release_time`` must be called in send order for the bandwidth queue and
    the no-reorder rule to mean what they say (the relay does; a simulation
    should too). Equal ``(config, seed)`` and equal call sequences give equal
    results. ``counters`` counts ``sent``, ``lost_random``, ``lost_burst``,
    ``dropped_queue`` and ``delivered``.
    """

    def __init__(self, config: DirectionConfig, seed: int = 0, origin_s: float = 0.0) -> None:
        self.config = config
        self.seed = int(seed)
        self.origin_s = float(origin_s)
        loss_rng, ge_rng, jitter_rng = (
            np.random.default_rng(s) for s in np.random.SeedSequence(self.seed).spawn(3)
        )
        self._loss = _Stream(loss_rng, "uniform")
        self._ge = _Stream(ge_rng, "uniform")
        correlated = config.jitter_correlation_ms > 0
        dist = "normal" if config.jitter_distribution == "normal" or correlated else "uniform"
        self._jitter = _Stream(jitter_rng, dist)
        self._z: float | None = None  # the correlated jitter's standard-normal state
        self._z_time = 0.0
        self._bad = False
        self._busy_until = -math.inf
        self._last_release = -math.inf
        # plain lists and bisect: per-message lookups without numpy's per-call overhead
        self._step_at = [float(a) for a, _ in config.steps]
        self._step_ms = [float(d) for _, d in config.steps]
        self._trace: tuple[list[float], list[float]] | None = None
        if config.trace_csv is not None:
            ts, ds = load_trace(config.trace_csv)
            self._trace = (ts.tolist(), ds.tolist())
        self.counters = dict.fromkeys(
            ("sent", "lost_random", "lost_burst", "dropped_queue", "delivered"), 0
        )
        # a pure delay (no bandwidth, loss, jitter, steps or trace): release_time's short
        # path, the same arithmetic (each draw it skips would not have been made either)
        pure = (
            config.bandwidth_kbps is None
            and config.loss == 0
            and config.ge_p_good_to_bad == 0
            and config.jitter_ms == 0
            and not config.steps
            and config.trace_csv is None
        )
        self._pure_delay_s = max(0.0, config.delay_ms + 0.0) / 1000.0 if pure else None

    # -- pieces --------------------------------------------------------------------------
    def base_delay_ms(self, t_s: float) -> float:
        """The base (jitter-free) one-way delay for a message sent at ``t_s``."""
        cfg = self.config
        rel = t_s - self.origin_s
        if self._trace is not None:
            ts, ds = self._trace
            i = bisect.bisect_right(ts, rel) - 1  # the last row at or before rel
            if i < 0:
                return ds[0]
            if i >= len(ts) - 1 or cfg.trace_interpolation == "step":
                return ds[i]
            w = (rel - ts[i]) / (ts[i + 1] - ts[i])
            return ds[i] + w * (ds[i + 1] - ds[i])
        if self._step_at:
            i = bisect.bisect_right(self._step_at, rel) - 1
            if i >= 0:
                return self._step_ms[i]
        return cfg.delay_ms

    def _jitter_ms(self, t_s: float) -> float:
        cfg = self.config
        if cfg.jitter_ms == 0:
            return 0.0
        v = self._jitter.next()
        if cfg.jitter_correlation_ms > 0:
            # exact OU step: z(t) = rho z(t0) + sqrt(1 - rho^2) N(0, 1), rho = exp(-dt / tau);
            # stationary N(0, 1) at every step, so the marginal below is the named one
            if self._z is None:
                self._z = v
            else:
                dt = max(0.0, t_s - self._z_time)
                rho = math.exp(-dt * 1000.0 / cfg.jitter_correlation_ms)
                self._z = rho * self._z + math.sqrt(1.0 - rho * rho) * v
            self._z_time = t_s
            v = self._z
            if cfg.jitter_distribution != "normal":
                u = 0.5 * math.erfc(-v / math.sqrt(2.0))  # standard normal CDF
                v = jitter_from_uniform(min(u, 1.0 - 1e-16), cfg.jitter_distribution)
        elif cfg.jitter_distribution != "normal":
            v = jitter_from_uniform(v, cfg.jitter_distribution)
        return cfg.jitter_ms * v

    def _lost(self) -> str | None:
        cfg = self.config
        why = None
        if cfg.loss > 0 and self._loss.next() < cfg.loss:
            why = "lost_random"
        if cfg.ge_p_good_to_bad > 0:
            u_loss, u_move = self._ge.next(), self._ge.next()
            if u_loss < (cfg.ge_loss_bad if self._bad else cfg.ge_loss_good) and why is None:
                why = "lost_burst"
            if self._bad:
                self._bad = not (u_move < cfg.ge_p_bad_to_good)
            else:
                self._bad = u_move < cfg.ge_p_good_to_bad
        return why

    @property
    def busy_until_s(self) -> float:
        """When the bottleneck finishes the last message accepted (-inf: never used)."""
        return self._busy_until

    # -- the model -------------------------------------------------------------------------
    def release_time(self, send_time_s: float, size_bytes: int = 0) -> float | None:
        """When the message sent at ``send_time_s`` arrives, or None if it is lost."""
        counters = self.counters
        if self._pure_delay_s is not None:
            counters["sent"] += 1
            release = float(send_time_s) + self._pure_delay_s
            if not self.config.reorder and release < self._last_release:
                release = self._last_release
            self._last_release = release
            counters["delivered"] += 1
            return release
        cfg = self.config
        t = float(send_time_s)
        counters["sent"] += 1
        ready = t
        if cfg.bandwidth_kbps is not None:
            start = max(t, self._busy_until)
            rate = cfg.bandwidth_kbps * 125.0  # bytes per second
            if cfg.queue_limit_bytes is not None:
                backlog = (start - t) * rate
                if backlog + size_bytes > cfg.queue_limit_bytes and start > t:
                    self.counters["dropped_queue"] += 1
                    return None
            ready = start + size_bytes / rate
            self._busy_until = ready
        why = self._lost()
        # drawn for lost messages too, so the jitter sequence does not depend on the losses
        delay = max(0.0, self.base_delay_ms(t) + self._jitter_ms(t))
        if why is not None:
            self.counters[why] += 1
            return None
        release = ready + delay / 1000.0
        if not cfg.reorder and release < self._last_release:
            release = self._last_release
        self._last_release = release
        self.counters["delivered"] += 1
        return release

    def release_times(
        self, send_times_s: Sequence[float] | np.ndarray, sizes_bytes: Sequence[int] | None = None
    ) -> np.ndarray:
        """Batch :meth:`release_time`: ``(n,) float`` release times, NaN where lost.

        Exactly the same as calling :meth:`release_time` on each in turn.
        """
        times = np.asarray(send_times_s, float)
        sizes = np.zeros(len(times), int) if sizes_bytes is None else np.asarray(sizes_bytes)
        if len(sizes) != len(times):
            raise ValueError(f"sizes_bytes: {len(sizes)} sizes for {len(times)} send times")
        release = self.release_time
        pairs = zip(times.tolist(), sizes.astype(int).tolist(), strict=True)
        out = [release(t, n) for t, n in pairs]
        return np.array([math.nan if r is None else r for r in out], float)


__all__ = [
    "MAX_DELAY_MS",
    "PARETO_SHAPE",
    "DelayLine",
    "DirectionConfig",
    "JitterDistribution",
    "jitter_from_uniform",
    "load_trace",
]
