"""Named link profiles (both directions of a link) and profile files.

A :class:`LinkProfile` is two :class:`DirectionConfig`: ``up`` is operator ->
site (commands, snapshot requests), ``down`` is site -> operator (model
updates, robot states, heartbeats, snapshot replies). The shipped profiles
(:data:`PROFILES`) are symmetric; their RTT is ``up.delay_ms + down.delay_ms``
and its standard deviation ``sqrt(up.jitter_ms**2 + down.jitter_ms**2)``
(independent directions), so "10 +- 3 ms RTT" is 5 ms +- 3/sqrt(2) ms each way.
Sources for the figures: ``/work/shared/research/mmt.md`` section 3 (measured
delays per technology) and 4 (link emulation).

A profile file is YAML::

    name: my-link
    description: what it stands for
    up:   {delay_ms: 40, jitter_ms: 5, loss: 0.001}
    down: {delay_ms: 40, jitter_ms: 5, trace_csv: down.csv}   # relative to the file
    # or `both: {...}` for a symmetric link

:func:`load_profile` takes a shipped name or a path to such a file.
"""

from __future__ import annotations

import math
from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field

from protocol.codec import ProtocolError
from services.link.models import MAX_DELAY_MS, DirectionConfig, load_trace

#: Largest profile file read, bytes.
MAX_PROFILE_BYTES = 1024 * 1024


class LinkProfile(BaseModel):
    """Both directions of a link: ``up`` operator -> site, ``down`` site -> operator."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(..., min_length=1, max_length=64)
    description: str = Field("", max_length=400)
    up: DirectionConfig
    down: DirectionConfig

    @property
    def rtt_ms(self) -> float:
        """Nominal round trip: the two base delays (no jitter, no serialisation)."""
        return self.up.delay_ms + self.down.delay_ms

    @property
    def rtt_jitter_ms(self) -> float:
        """Standard deviation of the round trip (directions independent)."""
        return math.hypot(self.up.jitter_ms, self.down.jitter_ms)

    def summary(self) -> str:
        """One line: RTT, jitter, loss, bandwidth, distribution."""
        parts = [f"RTT {self.rtt_ms:g} ms"]
        if self.rtt_jitter_ms:
            drift = self.down.jitter_correlation_ms
            parts.append(
                f"+- {self.rtt_jitter_ms:.3g} ms ({self.down.jitter_distribution}"
                + (f", drifting over {drift:g} ms)" if drift else ")")
            )
        loss = max(self.up.mean_loss(), self.down.mean_loss())
        if loss:
            burst = self.down.ge_p_good_to_bad > 0 or self.up.ge_p_good_to_bad > 0
            parts.append(f"loss {loss:.3g}{' (bursts)' if burst else ''}")
        if self.down.bandwidth_kbps or self.up.bandwidth_kbps:
            parts.append(
                f"{_rate(self.down.bandwidth_kbps)} down / {_rate(self.up.bandwidth_kbps)} up"
            )
        if self.up.steps or self.down.steps:
            parts.append("delay steps")
        if self.up.trace_csv or self.down.trace_csv:
            parts.append("trace")
        return ", ".join(parts)


def _rate(kbps: float | None) -> str:
    if kbps is None:
        return "unlimited"
    return f"{kbps / 1000:g} Mbit/s" if kbps >= 1000 else f"{kbps:g} kbit/s"


def symmetric(name: str, description: str, **direction: object) -> LinkProfile:
    """A profile whose two directions are the same :class:`DirectionConfig`."""
    d = DirectionConfig.parse(direction)
    return LinkProfile(name=name, description=description, up=d, down=d)


_S2 = math.sqrt(2.0)
#: Time constant of the shipped profiles' jitter (our choice, not a measurement): the delay
#: drifts over ~100 ms instead of jumping per message, so that "no overtaking" at 1 kHz
#: does not inflate the mean delay (independent jitter of 15 ms at 1 kHz: +21 ms; this: +2 ms).
DRIFT_MS = 100.0

#: The shipped profiles (``mmt serve link --list-profiles`` prints them).
PROFILES: dict[str, LinkProfile] = {
    p.name: p
    for p in (
        symmetric("lan", "same switch: 0.5 ms RTT", delay_ms=0.25, jitter_ms=0.05),
        symmetric(
            "metro-150km",
            "150 km of fibre (5 us/km) plus switching: 2 ms RTT, the 1 ms Tactile "
            "Internet budget is already gone",
            delay_ms=1.0,
            jitter_ms=0.1,
        ),
        symmetric(
            "5g",
            "public 5G: 10 +- 3 ms RTT, normal jitter, 0.01 % loss",
            delay_ms=5.0,
            jitter_ms=3.0 / _S2,
            jitter_correlation_ms=DRIFT_MS,
            loss=1e-4,
        ),
        symmetric(
            "lte",
            "4G/LTE: 50 +- 20 ms RTT, heavy-tailed (pareto) jitter, Gilbert-Elliott loss "
            "bursts (0.5 % of messages, mean burst 4)",
            delay_ms=25.0,
            jitter_ms=20.0 / _S2,
            jitter_distribution="pareto",
            jitter_correlation_ms=DRIFT_MS,
            ge_p_good_to_bad=0.00125,
            ge_p_bad_to_good=0.25,
        ),
        symmetric(
            "intercontinental",
            "intercontinental WAN (NL-India 179 ms): 180 +- 21 ms RTT, normal jitter",
            delay_ms=90.0,
            jitter_ms=15.0,
            jitter_correlation_ms=DRIFT_MS,
        ),
        symmetric(
            "geo-satellite",
            "geostationary satellite: 600 +- 14 ms RTT, 0.1 % loss, 10 Mbit/s",
            delay_ms=300.0,
            jitter_ms=10.0,
            jitter_correlation_ms=DRIFT_MS,
            loss=1e-3,
            bandwidth_kbps=10_000.0,
        ),
        symmetric(
            "mars-relay",
            "multi-second space relay (5 s RTT, the longest delay in the MMT literature; "
            "real Earth-Mars light time is minutes), 1 Mbit/s",
            delay_ms=2500.0,
            jitter_ms=50.0,
            jitter_correlation_ms=DRIFT_MS,
            bandwidth_kbps=1000.0,
        ),
    )
}


def profile_for_rtt(
    rtt_ms: float,
    jitter_ms: float = 0.0,
    loss: float = 0.0,
    jitter_correlation_ms: float = DRIFT_MS,
) -> LinkProfile:
    """A symmetric profile with round trip ``rtt_ms`` +- ``jitter_ms`` (standard deviations).

    Each direction gets ``rtt_ms / 2`` and ``jitter_ms / sqrt(2)`` (normal,
    drifting with time constant ``jitter_correlation_ms`` like the shipped
    profiles; 0 = independent per message) and the Bernoulli ``loss`` per
    message. :class:`ProtocolError` naming the argument if a value is out of range.
    """
    for name, value, high in (
        ("rtt_ms", rtt_ms, 2 * MAX_DELAY_MS),
        ("jitter_ms", jitter_ms, 2 * MAX_DELAY_MS),
        ("loss", loss, 1.0),
        ("jitter_correlation_ms", jitter_correlation_ms, MAX_DELAY_MS),
    ):
        if not (isinstance(value, int | float) and math.isfinite(value) and 0 <= value <= high):
            raise ProtocolError(f"{name}: must be in [0, {high:g}], got {value!r}", name)
    return symmetric(
        f"rtt-{rtt_ms:g}ms",
        f"{rtt_ms:g} +- {jitter_ms:g} ms RTT, loss {loss:g}",
        delay_ms=float(rtt_ms) / 2,
        jitter_ms=float(jitter_ms) / _S2,
        jitter_correlation_ms=float(jitter_correlation_ms),
        loss=float(loss),
    )


def _resolve_trace(direction: object, base: Path) -> object:
    if isinstance(direction, dict) and isinstance(direction.get("trace_csv"), str):
        path = Path(direction["trace_csv"]).expanduser()
        if not path.is_absolute():
            path = base / path
        return {**direction, "trace_csv": str(path)}
    return direction


def parse_profile(obj: object, base: Path = Path("."), source: str = "profile") -> LinkProfile:
    """A :class:`LinkProfile` from a parsed YAML mapping (``up``/``down`` or ``both``)."""
    if not isinstance(obj, dict):
        raise ProtocolError(f"{source}: must be a mapping with name, up and down")
    known = {"name", "description", "up", "down", "both"}
    extra = sorted(set(obj) - known)
    if extra:
        raise ProtocolError(f"{source}: unknown key {extra[0]!r} (allowed: {sorted(known)})")
    if "both" in obj and ("up" in obj or "down" in obj):
        raise ProtocolError(f"{source}: give 'both' or 'up' and 'down', not both")
    if "both" in obj:
        up = down = obj["both"]
    elif "up" in obj and "down" in obj:
        up, down = obj["up"], obj["down"]
    else:
        raise ProtocolError(f"{source}: needs 'up' and 'down' (or 'both')")
    name = obj.get("name", source)
    if not isinstance(name, str) or not 1 <= len(name) <= 64:
        raise ProtocolError(f"{source}: name must be a string of 1-64 characters", "name")
    description = obj.get("description", "")
    if not isinstance(description, str) or len(description) > 400:
        raise ProtocolError(f"{source}: description must be a string of at most 400 characters")
    return LinkProfile(
        name=name,
        description=description,
        up=DirectionConfig.parse(_resolve_trace(up, base), "up"),
        down=DirectionConfig.parse(_resolve_trace(down, base), "down"),
    )


def load_profile(name_or_path: str | Path) -> LinkProfile:
    """A shipped profile by name, or a YAML profile file; one-line :class:`ProtocolError` if not."""
    key = str(name_or_path)
    if key in PROFILES:
        return PROFILES[key]
    path = Path(key).expanduser()
    if path.suffix.lower() not in (".yaml", ".yml") or not path.is_file():
        raise ProtocolError(
            f"profile: unknown profile {key!r}; known: {', '.join(PROFILES)} "
            "(or a path to a .yaml profile file)",
            "profile",
        )
    try:
        if path.stat().st_size > MAX_PROFILE_BYTES:
            raise ProtocolError(f"profile: {path.name} is larger than {MAX_PROFILE_BYTES} bytes")
        obj = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ProtocolError(
            f"profile: cannot read {path.name}: {str(exc).splitlines()[0]}"
        ) from None
    profile = parse_profile(obj, path.parent, path.name)
    for direction in (profile.up, profile.down):
        if direction.trace_csv is not None:
            load_trace(direction.trace_csv)  # a bad trace is an error now, not at the first message
    return profile


__all__ = [
    "PROFILES",
    "LinkProfile",
    "load_profile",
    "parse_profile",
    "profile_for_rtt",
    "symmetric",
]
