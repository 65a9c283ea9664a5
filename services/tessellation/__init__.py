"""HTTP tessellation service: ``mmt serve tessellation`` (FastAPI + uvicorn).

NURBS surfaces in (JSON or msgpack), a certified mesh out (JSON, msgpack, OBJ,
STL or GLB), computed in a warm process pool behind a bounded queue and kept
in a byte-bounded LRU cache keyed by the canonical digest.

* :mod:`~services.tessellation.app` - routes and ``create_app(settings)``
* :mod:`~services.tessellation.service` - limits, cache, identical-job sharing
* :mod:`~services.tessellation.pool` - worker processes and admission
* :mod:`~services.tessellation.jobs` (job data), :mod:`~services.tessellation.cost`
  (CPU estimate), :mod:`~services.tessellation.codec` (decode/encode process),
  :mod:`~services.tessellation.requests` (request bytes to a job)
* :mod:`~services.tessellation.cache`, :mod:`~services.tessellation.digest`
* :mod:`~services.tessellation.formats` - Accept negotiation and encoders
* :mod:`~services.tessellation.metrics`, :mod:`~services.tessellation.auth`,
  :mod:`~services.tessellation.errors`, :mod:`~services.tessellation.settings`
"""

from __future__ import annotations

from typing import Any

__all__ = ["Settings", "create_app"]


def __getattr__(name: str) -> Any:
    # lazy: `mmt --help` imports services.cli, which must not pay for FastAPI
    if name == "create_app":
        from services.tessellation.app import create_app

        return create_app
    if name == "Settings":
        from services.tessellation.settings import Settings

        return Settings
    raise AttributeError(f"module 'services.tessellation' has no attribute {name!r}")
