"""numpy arrays inside pydantic models, with two wire encodings.

* JSON: nested lists of numbers (what people write by hand and what the fixed
  surface format specifies).
* msgpack: ``{"dtype": "<f8", "shape": [...], "data": <raw little-endian bytes>}``;
  decoding is a ``numpy.frombuffer``, no per-element work.

Inside the program the field is always a C-contiguous ``numpy.ndarray`` of the
declared dtype, so geometry code never sees lists.

Use :func:`ndarray_type` to declare a field::

    Knots = ndarray_type(ndim=1, dtype="<f8")

and pick the encoding when dumping: ``model.model_dump(context={"wire": "msgpack"})``
gives the packed form, anything else gives lists.
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import BeforeValidator, PlainSerializer, SerializationInfo, WithJsonSchema
from pydantic_core import PydanticCustomError

#: dtypes a packed array may carry on the wire (all little-endian).
WIRE_DTYPES = ("<f8", "<f4", "<u4", "<i4", "<u1")

#: Default limit on the elements of one array (8 bytes each: 512 MiB). Only a
#: default, not a ceiling: a field may set its own with
#: ``ndarray_type(max_elements=...)``, and every field of the surface and mesh
#: formats does (tighter for surfaces, looser for meshes, see
#: :data:`protocol.mesh.Vertices`). A packed array's declared shape is checked
#: against the field's limit before its data is copied.
MAX_ARRAY_ELEMENTS = 64 * 1024 * 1024


def pack_array(array: np.ndarray, dtype: str = "<f8") -> dict[str, Any]:
    """Encode ``array`` as ``{"dtype", "shape", "data"}`` with raw little-endian bytes."""
    arr = np.ascontiguousarray(array, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}


def unpack_array(obj: dict[str, Any], max_elements: int = MAX_ARRAY_ELEMENTS) -> np.ndarray:
    """Decode a packed array; raises ``ValueError`` naming what is wrong."""
    dtype = obj.get("dtype", "<f8")
    if dtype not in WIRE_DTYPES:
        raise ValueError(f"packed array dtype {dtype!r} is not one of {', '.join(WIRE_DTYPES)}")
    shape = obj.get("shape")
    data = obj.get("data")
    if not isinstance(shape, list | tuple) or not all(
        isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape
    ):
        raise ValueError("packed array 'shape' must be a list of non-negative integers")
    if len(shape) > 8:
        raise ValueError(f"packed array has {len(shape)} dimensions, at most 8 are allowed")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ValueError("packed array 'data' must be raw bytes")
    count = 1
    for s in shape:
        count *= s
    if count > max_elements:
        raise ValueError(f"packed array has {count} elements, the limit is {max_elements}")
    itemsize = np.dtype(dtype).itemsize
    if len(data) != count * itemsize:
        raise ValueError(
            f"packed array 'data' has {len(data)} bytes, shape {list(shape)} of {dtype} "
            f"needs {count * itemsize}"
        )
    return np.frombuffer(bytes(data), dtype=np.dtype(dtype)).reshape(shape).copy()


def _nested_schema(ndim: int, item: dict[str, Any]) -> dict[str, Any]:
    schema = item
    for _ in range(ndim):
        schema = {"type": "array", "items": schema}
    return schema


def ndarray_type(
    ndim: int,
    dtype: str = "<f8",
    *,
    integer: bool = False,
    max_elements: int = MAX_ARRAY_ELEMENTS,
    item_name: str = "elements",
    item_size: int = 1,
) -> Any:
    """An ``Annotated[np.ndarray, ...]`` field type of fixed rank and dtype.

    Accepts nested lists, a packed dict (see :func:`pack_array`) or an ndarray.
    Rejects ragged lists, wrong rank, non-numbers and too many elements with a
    message that says which; sizes are reported in ``item_name`` units of
    ``item_size`` numbers (e.g. "control points" of 3 coordinates).
    """

    def too_many(count: int) -> PydanticCustomError:
        return PydanticCustomError(
            "array_size",
            "has {n} {items}, the limit is {limit}",
            {"n": count // item_size, "items": item_name, "limit": max_elements // item_size},
        )

    np_dtype = np.dtype(dtype)

    def validate(value: Any) -> np.ndarray:
        if isinstance(value, dict):
            shape = value.get("shape")
            if isinstance(shape, list) and all(isinstance(x, int) and x >= 0 for x in shape):
                if int(np.prod(shape, dtype=np.float64)) > max_elements:
                    raise too_many(int(np.prod(shape, dtype=np.float64)))
            try:
                arr = unpack_array(value, max_elements)
            except ValueError as exc:
                raise PydanticCustomError("packed_array", str(exc)) from None
        elif isinstance(value, np.ndarray):
            arr = value
        elif isinstance(value, list | tuple):
            try:
                arr = np.asarray(value, dtype=np.float64)
            except (ValueError, TypeError):
                raise PydanticCustomError(
                    "nested_array",
                    "must be a regular (non-ragged) nested list of numbers of rank {ndim}",
                    {"ndim": ndim},
                ) from None
        else:
            raise PydanticCustomError(
                "nested_array", "must be a nested list of numbers of rank {ndim}", {"ndim": ndim}
            )
        if arr.size == 0 and arr.ndim < ndim:
            raise PydanticCustomError("array_empty", "is empty", {})
        if arr.ndim != ndim:
            raise PydanticCustomError(
                "array_rank",
                "must have rank {ndim} (nesting depth), got rank {got} with shape {shape}",
                {"ndim": ndim, "got": arr.ndim, "shape": list(arr.shape)},
            )
        if arr.size > max_elements:
            raise too_many(int(arr.size))
        if integer and arr.dtype.kind == "f":
            if arr.size and (not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr))):
                raise PydanticCustomError("array_integer", "must contain integers only", {})
        if arr.dtype.kind not in "fiub":
            raise PydanticCustomError("array_dtype", "must contain numbers only", {})
        if integer and arr.size:
            info = np.iinfo(np_dtype)
            lo, hi = arr.min(), arr.max()
            if lo < info.min or hi > info.max:
                raise PydanticCustomError(
                    "array_range",
                    "values must lie in [{lo}, {hi}]",
                    {"lo": int(info.min), "hi": int(info.max)},
                )
        return np.ascontiguousarray(arr, dtype=np_dtype)

    def serialize(arr: np.ndarray, info: SerializationInfo) -> Any:
        context = info.context or {}
        if context.get("wire") == "msgpack":
            return pack_array(arr, dtype)
        return arr.tolist()

    item = {"type": "integer"} if integer else {"type": "number"}
    return Annotated[
        np.ndarray,
        BeforeValidator(validate),
        PlainSerializer(serialize, when_used="always"),
        WithJsonSchema(_nested_schema(ndim, item)),
    ]
