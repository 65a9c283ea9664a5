"""The reference study's four test surfaces, as exact NURBS surfaces of revolution.

Each is a profile curve in the (x, z) half-plane revolved about the z axis
with the exact rational 9-point circle (degree 2, knots at quarter turns,
weights 1 and sqrt(2)/2). The profile runs from the top of the shape to the
bottom, which makes ``S_u x S_v`` point outwards. Parameter u follows the
profile, v goes around the axis.

* ``sphere``: unit sphere, the rational 5-point semicircle revolved (5 x 9 net).
* ``torus``: tube radius 0.5 around a centre circle of radius 1 (9 x 9 net).
* ``bullet``: cylinder of radius 0.5 and height 1 with a hemispherical nose
  and a flat base disk (degree-2 profile: arc, side line, base line).
* ``hourglass``: cubic B-spline profile, height 2, flat-ish end caps of radius
  about 0.8 and a narrow waist.
"""

from __future__ import annotations

import numpy as np

from protocol.scene import SHAPE_NAMES
from tessellator.surface import NurbsSurface

R2 = np.sqrt(0.5)

#: The exact full circle: degree 2, 9 control points (x, y), weights, knots.
CIRCLE_POINTS = np.array(
    [[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1], [1, 0]], dtype=float
)
CIRCLE_WEIGHTS = np.array([1, R2, 1, R2, 1, R2, 1, R2, 1])
CIRCLE_KNOTS = np.array([0, 0, 0, 0.25, 0.25, 0.5, 0.5, 0.75, 0.75, 1, 1, 1], dtype=float)


def revolve(
    profile: np.ndarray, weights: np.ndarray, knots: np.ndarray, degree: int, name: str
) -> NurbsSurface:
    """Revolve a rational profile ``(x_i, z_i)`` (x >= 0) once about the z axis.

    Parameters
    ----------
    profile : (n, 2) float, control points (radius, height)
    weights : (n,) float
    knots : (n + degree + 1,) float
    """
    x, z = profile[:, 0], profile[:, 1]
    n = profile.shape[0]
    ctrl = np.empty((n, 9, 3))
    ctrl[:, :, 0] = x[:, None] * CIRCLE_POINTS[None, :, 0]
    ctrl[:, :, 1] = x[:, None] * CIRCLE_POINTS[None, :, 1]
    ctrl[:, :, 2] = z[:, None]
    w = weights[:, None] * CIRCLE_WEIGHTS[None, :]
    return NurbsSurface(degree, 2, np.asarray(knots, float), CIRCLE_KNOTS.copy(), ctrl, w, name)


def sphere(radius: float = 1.0) -> NurbsSurface:
    """Exact sphere: rational semicircle (north to south) revolved."""
    r = radius
    profile = np.array([[0, r], [r, r], [r, 0], [r, -r], [0, -r]], dtype=float)
    weights = np.array([1, R2, 1, R2, 1])
    knots = np.array([0, 0, 0, 0.5, 0.5, 1, 1, 1], dtype=float)
    return revolve(profile, weights, knots, 2, "sphere")


def torus(major: float = 1.0, minor: float = 0.5) -> NurbsSurface:
    """Exact torus: the tube circle, traversed clockwise in (x, z), revolved."""
    profile = np.column_stack([major + minor * CIRCLE_POINTS[:, 0], -minor * CIRCLE_POINTS[:, 1]])
    return revolve(profile, CIRCLE_WEIGHTS.copy(), CIRCLE_KNOTS.copy(), 2, "torus")


def bullet(radius: float = 0.5, height: float = 1.0) -> NurbsSurface:
    """Cylinder with a hemispherical nose and a flat base: arc, side, base (degree 2).

    Interior knots are doubled (C0 profile joints) and spaced by arc length so
    the parametrisation speed is even along the profile.
    """
    r, h = radius, height
    profile = np.array(
        [[0, h + r], [r, h + r], [r, h], [r, h / 2], [r, 0], [r / 2, 0], [0, 0]], dtype=float
    )
    weights = np.array([1, R2, 1, 1, 1, 1, 1])
    lengths = np.array([np.pi * r / 2, h, r])
    a, b = np.cumsum(lengths)[:2] / lengths.sum()
    knots = np.array([0, 0, 0, a, a, b, b, 1, 1, 1], dtype=float)
    return revolve(profile, weights, knots, 2, "bullet")


def hourglass() -> NurbsSurface:
    """Cubic B-spline profile: flat-ish caps (three collinear control points), narrow waist."""
    profile = np.array(
        [
            [0, 1],
            [0.5, 1],
            [0.9, 1],
            [0.9, 0.55],
            [0.1, 0],
            [0.9, -0.55],
            [0.9, -1],
            [0.5, -1],
            [0, -1],
        ],
        dtype=float,
    )
    knots = np.concatenate([[0, 0, 0], np.linspace(0, 1, 7), [1, 1, 1]])
    return revolve(profile, np.ones(len(profile)), knots, 3, "hourglass")


#: The study's shapes by name: exactly the names scene files may use
#: (:data:`protocol.scene.SHAPE_NAMES`), in the same order.
STUDY_SHAPES = {"sphere": sphere, "torus": torus, "bullet": bullet, "hourglass": hourglass}
if tuple(STUDY_SHAPES) != SHAPE_NAMES:
    raise ImportError(
        f"tessellator.shapes: STUDY_SHAPES {tuple(STUDY_SHAPES)} must equal "
        f"protocol.scene.SHAPE_NAMES {SHAPE_NAMES}: add a shape to both or to neither"
    )


def study_shape(name: str) -> NurbsSurface:
    """One of the study's shapes by name (``sphere``, ``torus``, ``bullet``, ``hourglass``)."""
    try:
        return STUDY_SHAPES[name]()
    except KeyError:
        raise ValueError(f"unknown shape {name!r}; choose from {', '.join(STUDY_SHAPES)}") from None
