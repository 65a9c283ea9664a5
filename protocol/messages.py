"""Versioned message base and the surface-document loader.

Every message that crosses a process boundary derives from :class:`Message`
and carries ``version``; a peer speaking another major version is refused with
a clear error instead of being misread. (The bare surface document is the
fixed file format and has no version field; it is wrapped by messages.)
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_core import PydanticCustomError

from protocol.codec import ProtocolError, validate
from protocol.surface import SurfaceModel, SurfaceSetModel

PROTOCOL_VERSION = 1


class Message(BaseModel):
    """Base of every versioned message."""

    model_config = ConfigDict(arbitrary_types_allowed=True, extra="forbid")

    version: int = Field(PROTOCOL_VERSION, description="Protocol version of the sender.")

    @field_validator("version")
    @classmethod
    def _check_version(cls, v: int) -> int:
        if v != PROTOCOL_VERSION:
            raise PydanticCustomError(
                "version",
                "unsupported protocol version {v}; this build speaks version {ours}",
                {"v": v, "ours": PROTOCOL_VERSION},
            )
        return v


def surfaces_from_document(doc: Any) -> list[SurfaceModel]:
    """Validate a surface document: one surface object, a JSON array of them,
    or ``{"surfaces": [...]}``. Raises :class:`ProtocolError`."""
    if isinstance(doc, list):
        if not doc:
            raise ProtocolError("the surface array is empty", field="[]")
        return [validate(SurfaceModel, item, prefix=f"[{i}]") for i, item in enumerate(doc)]
    if isinstance(doc, dict) and "surfaces" in doc:
        return list(validate(SurfaceSetModel, doc).surfaces)
    if isinstance(doc, dict):
        return [validate(SurfaceModel, doc)]
    raise ProtocolError("a surface document must be a JSON object or an array of objects")
