"""Configuration of the demo's processes from ``MMT_*`` environment variables (pydantic-settings).

Two readers: ``mmt demo`` takes its defaults from :class:`DemoSettings`
(flags win), and ``mmt container SERVICE`` - the entry point of every service
in ``docker-compose.yml`` - builds its ``mmt`` command line from the service's
settings class. Every field is one variable, ``MMT_<PREFIX>_<FIELD>`` in upper
case (e.g. ``MMT_OPERATOR_DURATION=60``); a bad value is a one-line
:class:`~protocol.errors.UsageError` naming the variable and the rule.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from protocol.errors import UsageError

Device = Literal["sim", "falcon", "falcon-emulated", "hid"]
Script = Literal["stroke", "strokes", "press", "tap"]


class _Env(BaseSettings):
    model_config = SettingsConfigDict(extra="ignore", frozen=True)


class DemoSettings(_Env):
    """``mmt demo`` defaults (``MMT_DEMO_*``)."""

    model_config = SettingsConfigDict(env_prefix="MMT_DEMO_", extra="ignore", frozen=True)
    duration: float = Field(30.0, gt=0, le=86400)
    profile: str = Field("intercontinental", min_length=1)
    device: Device = "sim"
    target: str = "sphere"
    script: Script = "strokes"
    seed: int = 0
    scene: str = "scenes/demo.yaml"


class SiteSettings(_Env):
    """``mmt container remote-site`` (``MMT_SITE_*``)."""

    model_config = SettingsConfigDict(env_prefix="MMT_SITE_", extra="ignore", frozen=True)
    scene: str = "scenes/demo.yaml"
    host: str = "0.0.0.0"
    port: int = Field(5560, ge=1, le=65533)  # P, P+1, P+2
    seed: int = 0
    publish_truth_hz: float = Field(10.0, ge=0, le=100)


class TessellationSettings(_Env):
    """``mmt container tessellation`` (``MMT_TESSELLATION_*``; the token: ``MMT_API_TOKEN``)."""

    model_config = SettingsConfigDict(env_prefix="MMT_TESSELLATION_", extra="ignore", frozen=True)
    host: str = "0.0.0.0"
    port: int = Field(8000, ge=1, le=65535)
    workers: int = Field(1, ge=1, le=256)
    cache_mb: float = Field(256, ge=0)
    access_log: bool = True  # the compose test counts requests per replica in the logs


class LinkSettings(_Env):
    """``mmt container link`` (``MMT_LINK_*``)."""

    model_config = SettingsConfigDict(env_prefix="MMT_LINK_", extra="ignore", frozen=True)
    profile: str = Field("intercontinental", min_length=1)
    site: str = "tcp://remote-site:5560"
    host: str = "0.0.0.0"
    port: int = Field(5570, ge=1, le=65533)
    seed: int = 0


class OperatorSettings(_Env):
    """``mmt container operator`` (``MMT_OPERATOR_*``): headless, sim device, no real-time."""

    model_config = SettingsConfigDict(env_prefix="MMT_OPERATOR_", extra="ignore", frozen=True)
    remote: str = "tcp://link:5570"
    site_truth: str = "tcp://remote-site:5561"
    tessellator: str = "http://tessellation-lb:8000"
    duration: float = Field(30.0, gt=0, le=86400)
    target: str = "sphere"
    script: Script = "strokes"
    seed: int = 0
    out: str = "/app/runs/compose"
    telemetry_port: int = Field(5590, ge=1, le=65535)
    join_timeout: float = Field(120.0, gt=0)
    # containers get no SCHED_FIFO; a lower nice value (needs cap_add SYS_NICE) keeps a busy
    # host from starving the haptic loop into its watchdog
    nice: int = Field(-10, ge=-20, le=19)


class ViewerSettings(_Env):
    """``mmt container viewer`` (``MMT_VIEWER_*``)."""

    model_config = SettingsConfigDict(env_prefix="MMT_VIEWER_", extra="ignore", frozen=True)
    telemetry: str = "tcp://operator:5590"
    host: str = "0.0.0.0"
    port: int = Field(8080, ge=1, le=65535)


def load(cls: type[_Env]) -> _Env:
    """``cls()`` from the environment; :class:`UsageError` naming the variable if invalid."""
    try:
        return cls()
    except ValidationError as exc:
        err = exc.errors()[0]
        prefix = cls.model_config.get("env_prefix", "")
        name = f"{prefix}{err['loc'][0]}".upper() if err["loc"] else prefix.rstrip("_")
        raise UsageError(f"{name}: {err['msg']} (got {err.get('input')!r})") from None


__all__ = [
    "DemoSettings",
    "LinkSettings",
    "OperatorSettings",
    "SiteSettings",
    "TessellationSettings",
    "ViewerSettings",
    "load",
]
