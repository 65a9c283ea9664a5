"""The NURBS surface wire format (fixed: other tools depend on it).

JSON form::

    {"name": "sphere", "degree_u": 2, "degree_v": 2,
     "knots_u": [...], "knots_v": [...],
     "control_points": [[[x, y, z], ... n_v], ... n_u],
     "weights": [[w, ... n_v], ... n_u]}          # optional: all 1

``len(knots_u) == n_u + degree_u + 1`` (same for v). Knot vectors need not be
normalised, clamped or uniform; the surface lives on the valid span
``[knots[degree], knots[n]]``. In msgpack the four arrays travel packed
(raw little-endian float64 bytes plus shape, see :mod:`protocol.arrays`).

Every rule below is checked at the boundary, and every violation names the
field and the limit, so the geometry code inside can assume a valid surface.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator
from pydantic_core import PydanticCustomError

from protocol.arrays import ndarray_type

MAX_DEGREE = 10
MAX_CONTROL_POINTS = 1_000_000
MAX_NAME_LENGTH = 200
#: Numeric ranges the float64 geometry code is built for; beyond them certified
#: bounds lose their meaning (overflow, or knot spans below rounding), so they are refused.
MAX_COORDINATE = 1e12
WEIGHT_RANGE = (1e-8, 1e8)
MAX_WEIGHT_RATIO = 1e8
MAX_KNOT = 1e12
MIN_RELATIVE_SPAN = 1e-12


def too_close_knots(knots: np.ndarray) -> float | None:
    """The smallest gap between distinct knots of ``knots (n,)`` if it is below
    ``MIN_RELATIVE_SPAN`` of their range (the ``knots_gap`` rule), else None. Such a span
    is below rounding: derivatives sampled in it are cancellation noise."""
    values = np.unique(knots)
    gaps = np.diff(values)
    if gaps.size and gaps.min() < MIN_RELATIVE_SPAN * float(values[-1] - values[0]):
        return float(gaps.min())
    return None


Knots = ndarray_type(1, max_elements=MAX_CONTROL_POINTS + MAX_DEGREE + 1, item_name="knots")
ControlNet = ndarray_type(
    3, max_elements=3 * MAX_CONTROL_POINTS, item_name="control points", item_size=3
)
WeightNet = ndarray_type(2, max_elements=MAX_CONTROL_POINTS, item_name="weights")


def _fail(code: str, message: str, **ctx: object) -> PydanticCustomError:
    return PydanticCustomError(code, message, ctx)


class SurfaceModel(BaseModel):
    """One NURBS surface patch, validated."""

    model_config = ConfigDict(arbitrary_types_allowed=True, extra="forbid", frozen=True)

    name: str = Field("surface", max_length=MAX_NAME_LENGTH, description="Free-form label.")
    degree_u: int = Field(..., ge=1, le=MAX_DEGREE, description="Polynomial degree in u.")
    degree_v: int = Field(..., ge=1, le=MAX_DEGREE, description="Polynomial degree in v.")
    control_points: ControlNet = Field(
        ..., description="n_u rows of n_v points [x, y, z], in model units."
    )
    weights: WeightNet | None = Field(
        None, description="n_u rows of n_v positive weights; omitted means all 1."
    )
    knots_u: Knots = Field(..., description="Non-decreasing, n_u + degree_u + 1 values.")
    knots_v: Knots = Field(..., description="Non-decreasing, n_v + degree_v + 1 values.")

    # Field order above is the validation order: later checks read earlier fields.

    @field_validator("control_points")
    @classmethod
    def _check_net(cls, net: np.ndarray, info: ValidationInfo) -> np.ndarray:
        if net.shape[2] != 3:
            raise _fail(
                "net_shape", "each control point must be [x, y, z], got {k} numbers", k=net.shape[2]
            )
        n_u, n_v = net.shape[:2]
        if n_u == 0 or n_v == 0:
            raise _fail("net_empty", "the control net is empty (shape {s})", s=list(net.shape))
        if n_u * n_v > MAX_CONTROL_POINTS:
            raise _fail(
                "net_size",
                "has {n} control points, the limit is {limit}",
                n=n_u * n_v,
                limit=MAX_CONTROL_POINTS,
            )
        if not np.all(np.isfinite(net)):
            raise _fail("net_finite", "contains NaN or infinite coordinates")
        if np.abs(net).max() > MAX_COORDINATE:
            raise _fail(
                "net_range",
                "coordinates must lie within +-{lim}, found {v}",
                lim=f"{MAX_COORDINATE:g}",
                v=f"{np.abs(net).max():g}",
            )
        for axis, key in ((0, "degree_u"), (1, "degree_v")):
            degree = info.data.get(key)
            if degree is not None and net.shape[axis] < degree + 1:
                raise _fail(
                    "net_degree",
                    "needs at least {key} + 1 = {need} points along {d}, got {got}",
                    key=key,
                    need=degree + 1,
                    d="uv"[axis],
                    got=net.shape[axis],
                )
        return net

    @field_validator("weights")
    @classmethod
    def _check_weights(cls, weights: np.ndarray | None, info: ValidationInfo) -> np.ndarray | None:
        if weights is None:
            return None
        net = info.data.get("control_points")
        if net is not None and weights.shape != net.shape[:2]:
            raise _fail(
                "weights_shape",
                "shape {got} does not match the control net {want}",
                got=list(weights.shape),
                want=list(net.shape[:2]),
            )
        if not np.all(np.isfinite(weights)):
            raise _fail("weights_finite", "contains NaN or infinite weights")
        if weights.size and weights.min() <= 0.0:
            raise _fail(
                "weights_positive", "every weight must be > 0, found {w}", w=float(weights.min())
            )
        lo, hi = WEIGHT_RANGE
        if weights.size and (weights.min() < lo or weights.max() > hi):
            raise _fail(
                "weights_range",
                "weights must lie in [{lo}, {hi}], found [{a}, {b}]",
                lo=f"{lo:g}",
                hi=f"{hi:g}",
                a=f"{weights.min():g}",
                b=float(weights.max()),
            )
        if weights.size and weights.max() / weights.min() > MAX_WEIGHT_RATIO:
            raise _fail(
                "weights_ratio",
                "largest / smallest weight must be <= {lim}, found {r}",
                lim=f"{MAX_WEIGHT_RATIO:g}",
                r=f"{weights.max() / weights.min():g}",
            )
        return weights

    @field_validator("knots_u", "knots_v")
    @classmethod
    def _check_knots(cls, knots: np.ndarray, info: ValidationInfo) -> np.ndarray:
        d = info.field_name[-1]
        degree = info.data.get(f"degree_{d}")
        net = info.data.get("control_points")
        if not np.all(np.isfinite(knots)):
            raise _fail("knots_finite", "contains NaN or infinite knots")
        if knots.size and np.abs(knots).max() > MAX_KNOT:
            raise _fail(
                "knots_range",
                "knots must lie within +-{lim}, found {v}",
                lim=f"{MAX_KNOT:g}",
                v=f"{np.abs(knots).max():g}",
            )
        if knots.size > 1 and np.any(np.diff(knots) < 0):
            i = int(np.argmax(np.diff(knots) < 0))
            raise _fail(
                "knots_order",
                "must be non-decreasing: knot {i} ({a}) > knot {j} ({b})",
                i=i,
                a=float(knots[i]),
                j=i + 1,
                b=float(knots[i + 1]),
            )
        if degree is None or net is None:
            return knots  # the degree or net already failed; no cross-check possible
        n = net.shape[0 if d == "u" else 1]
        if knots.size != n + degree + 1:
            raise _fail(
                "knots_count",
                "expected n_{d} + degree_{d} + 1 = {n} + {p} + 1 = {want} knots, got {got}",
                d=d,
                n=n,
                p=degree,
                want=n + degree + 1,
                got=int(knots.size),
            )
        values, counts = np.unique(knots, return_counts=True)
        if counts.max() > degree + 1:
            k = int(np.argmax(counts))
            raise _fail(
                "knots_multiplicity",
                "knot {v} has multiplicity {m}, at most degree_{d} + 1 = {lim} is allowed",
                v=float(values[k]),
                m=int(counts[k]),
                d=d,
                lim=degree + 1,
            )
        if not knots[degree] < knots[n]:
            raise _fail(
                "knots_span",
                "the valid span [knots[{p}], knots[{n}]] = [{a}, {b}] is empty",
                p=degree,
                n=n,
                a=float(knots[degree]),
                b=float(knots[n]),
            )
        width = float(knots[n] - knots[degree])
        if width < MIN_RELATIVE_SPAN * max(1.0, float(np.abs(knots).max())):
            raise _fail(
                "knots_width",
                "the valid span [knots[{p}], knots[{n}]] has width {w}, below {rel} of "
                "max(1, |knot|): rescale the knot vector",
                p=degree,
                n=n,
                w=f"{width:g}",
                rel=f"{MIN_RELATIVE_SPAN:g}",
            )
        gap = too_close_knots(knots)
        if gap is not None:
            raise _fail(
                "knots_gap",
                "distinct knots closer than {rel} of the knot range ({g}): merge "
                "them into one knot of higher multiplicity",
                rel=f"{MIN_RELATIVE_SPAN:g}",
                g=f"{gap:g}",
            )
        return knots

    @property
    def weights_or_ones(self) -> np.ndarray:
        """The weights, with the omitted case expanded to ones."""
        if self.weights is not None:
            return self.weights
        return np.ones(self.control_points.shape[:2])


class SurfaceSetModel(BaseModel):
    """A multi-patch object: several surfaces written into one mesh."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    surfaces: list[SurfaceModel] = Field(..., min_length=1, max_length=10_000)
