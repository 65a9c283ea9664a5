"""The link emulator: an application-level delay line between operator and remote site.

* :mod:`.models` - one direction of a link: :class:`DirectionConfig`, :class:`DelayLine`
  (pure, clock-free, seeded).
* :mod:`.profiles` - both directions: :class:`LinkProfile`, :data:`PROFILES`,
  :func:`load_profile`, :func:`profile_for_rtt`.
* :mod:`.relay` - the ZeroMQ relay (``mmt serve link``); :mod:`.tcp_proxy` - the HTTP one.

The names above are importable from ``services.link`` directly; they load on first
use so that ``mmt --help`` does not import numpy and pydantic.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "DelayLine": "services.link.models",
    "DirectionConfig": "services.link.models",
    "LinkProfile": "services.link.profiles",
    "PROFILES": "services.link.profiles",
    "load_profile": "services.link.profiles",
    "profile_for_rtt": "services.link.profiles",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'services.link' has no attribute {name!r}")


__all__ = sorted(_LAZY)
