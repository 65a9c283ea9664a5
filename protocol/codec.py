"""JSON and msgpack encodings of the protocol models, with size limits.

Every decoder here is meant to sit on a network or file boundary, so each one
checks the byte size *before* parsing, bounds msgpack container sizes, and
turns every failure into :class:`ProtocolError` whose message is one line that
names the field and the rule (``knots_u: expected ... knots, got 11``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, TypeVar

import msgpack
from pydantic import BaseModel, ValidationError

from protocol.errors import UserError

T = TypeVar("T", bound=BaseModel)

#: Default ceiling for one encoded message (a 1,000,000-point control net in
#: JSON is about 70 MB; packed msgpack about 32 MB).
DEFAULT_MAX_BYTES = 128 * 1024 * 1024


class ProtocolError(UserError):
    """A message could not be decoded or failed validation.

    ``field`` is the dotted path of the first offending field ('' if the whole
    message is malformed); ``str(error)`` is a one-line human message.
    """

    def __init__(self, message: str, field: str = "", kind: str = "invalid") -> None:
        super().__init__(message)
        self.field = field
        self.kind = kind  # "too_large", "malformed" or "invalid"


def _loc_to_path(loc: tuple[Any, ...]) -> str:
    path = ""
    for part in loc:
        if isinstance(part, int):
            path += f"[{part}]"
        else:
            path += f".{part}" if path else str(part)
    return path


def format_validation_error(exc: ValidationError, prefix: str = "") -> ProtocolError:
    """Turn a pydantic ``ValidationError`` into a one-line :class:`ProtocolError`."""
    errors = exc.errors(include_url=False)
    first = errors[0]
    path = _loc_to_path(tuple(first["loc"]))
    if prefix:
        path = f"{prefix}.{path}" if path and not path.startswith("[") else prefix + path
    msg = first["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    kind = "malformed" if first["type"] == "json_invalid" else "invalid"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    text = f"{path}: {msg}{more}" if path else f"{msg}{more}"
    return ProtocolError(text, field=path, kind=kind)


def _check_size(data: bytes, max_bytes: int) -> None:
    if len(data) > max_bytes:
        raise ProtocolError(
            f"message is {len(data)} bytes, the limit is {max_bytes}", kind="too_large"
        )


def read_limited(path: str | Path, max_bytes: int = DEFAULT_MAX_BYTES, what: str = "file") -> bytes:
    """A file's bytes, refusing it before reading when it is over ``max_bytes``.

    Errors are :class:`ProtocolError` lines that start with the path.
    """
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > max_bytes:
            raise ProtocolError(
                f"{p}: file is {size} bytes, the limit is {max_bytes}", kind="too_large"
            )
        return p.read_bytes()
    except OSError as exc:
        raise ProtocolError(f"{p}: cannot read {what}: {exc.strerror or exc}") from None


def validate(model: type[T], obj: Any, prefix: str = "") -> T:
    """``model.model_validate(obj)`` with errors as :class:`ProtocolError`."""
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        raise format_validation_error(exc, prefix) from None


def decode_json(data: bytes | str, model: type[T], max_bytes: int = DEFAULT_MAX_BYTES) -> T:
    """Parse and validate a JSON document of ``model``."""
    raw = data.encode() if isinstance(data, str) else data
    _check_size(raw, max_bytes)
    return validate(model, load_json(raw, max_bytes))


def load_json(data: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """Parse JSON bytes into Python objects (size-checked), ``ProtocolError`` if malformed."""
    _check_size(data, max_bytes)
    try:
        return json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ProtocolError(f"malformed JSON: {exc}", kind="malformed") from None


def load_msgpack(data: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """Unpack msgpack bytes with every container bounded by the message size."""
    _check_size(data, max_bytes)
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_str_len=min(max_bytes, 1 << 20),
            max_bin_len=max_bytes,
            max_array_len=min(max_bytes, 1 << 24),
            max_map_len=1 << 16,
            max_ext_len=0,
        )
    except (ValueError, msgpack.UnpackException, TypeError, RecursionError) as exc:
        raise ProtocolError(f"malformed msgpack: {exc}", kind="malformed") from None


def decode_msgpack(data: bytes, model: type[T], max_bytes: int = DEFAULT_MAX_BYTES) -> T:
    """Unpack and validate a msgpack message of ``model``."""
    return validate(model, load_msgpack(data, max_bytes))


def encode_json(model: BaseModel, indent: int | None = None) -> bytes:
    """JSON bytes (arrays as nested lists), omitting fields that are ``None``."""
    return json.dumps(model.model_dump(mode="json", exclude_none=True), indent=indent).encode()


def encode_msgpack(model: BaseModel) -> bytes:
    """msgpack bytes (arrays packed as raw little-endian bytes plus shape)."""
    obj = model.model_dump(mode="python", exclude_none=True, context={"wire": "msgpack"})
    return msgpack.packb(obj, use_bin_type=True)
