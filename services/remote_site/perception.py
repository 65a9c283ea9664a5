"""Perception: what the site *believes* about each object, drawn from the truth and a seed.

For each true object and its :class:`protocol.site_scene.PerceptionModel`,
:func:`perceive` returns a :class:`Belief`:

* **pose error** ``E`` (a :class:`Similarity` in the object's local frame):
  the perceived pose is always ``T_true ∘ E``. At the start that places the
  object ``position_error_mm`` away (exact vector, or that length in a seeded
  random direction), rotated by ``rotation_error_deg`` about a seeded random
  axis through its origin and scaled by ``1 + scale_error_pct / 100``. Because
  ``E`` lives in the object frame, a free object that the robot pushes is
  perceived moving with it (tracking keeps the error, it does not add to it).
* **surfaces**: the true control points plus Gaussian noise of
  ``control_point_noise_mm`` (std dev per coordinate, in the scene frame);
  coincident control points (seams, poles, shared patch edges) get the same
  noise, so a closed surface stays closed.
* **material**: stiffness times ``1 + stiffness_error_pct / 100``; damping and
  friction as they are.
* **discovery_s**: when the site first publishes the object.

Random draws use ``numpy.random.default_rng([seed, crc32(name)])``: an
object's errors depend only on the seed and its name, not on the other objects.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from protocol.scene import MaterialModel
from protocol.site_scene import PerceptionModel
from services.remote_site.frames import Similarity, rotation_vector_matrix
from services.remote_site.world import TrueObject
from tessellator.surface import NurbsSurface

MAX_STIFFNESS = 1e5  # protocol.scene.MaterialModel's limit: a belief must stay publishable
#: Control-point noise sigma moves a degree-2 surface along its normal by about
#: SHAPE_SIGMA_FACTOR * sigma (std dev; the basis functions average the noise), and the
#: error at two points correlates like exp(-d^2 / 2L^2), L = SHAPE_CORRELATION_FACTOR times
#: the control-point spacing. Measured on the rational sphere (0.54, 0.5; test_remote_site_core).
SHAPE_SIGMA_FACTOR = 0.55
SHAPE_CORRELATION_FACTOR = 0.5


@dataclass(frozen=True)
class Belief:
    """The site's initial belief about one object (see module docstring)."""

    name: str
    surfaces: list[NurbsSurface]
    error: Similarity  # perceived local -> true local: T_perceived = T_true ∘ error
    material: MaterialModel
    discovery_s: float
    noisy: bool  # surfaces differ from the truth
    #: std dev of the published surface's normal error, local units: what perception
    #: states as the uncertainty of its shape (the estimator's residual floor)
    shape_sigma: float = 0.0


def object_rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())])


def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def noisy_surfaces(
    surfaces: list[NurbsSurface], sigma_local: float, rng: np.random.Generator
) -> list[NurbsSurface]:
    """Surfaces with Gaussian noise ``sigma_local`` (local units) on every distinct
    control point; coincident points (within 1e-9 of the object size) move together."""
    if sigma_local <= 0:
        return list(surfaces)
    nets = [s.control_points.reshape(-1, 3) for s in surfaces]
    allpts = np.concatenate(nets)
    size = float(np.max(np.ptp(allpts, axis=0))) or 1.0
    keys = np.round(allpts / (size * 1e-9)).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = np.asarray(inverse).ravel()
    noise = rng.normal(0.0, sigma_local, size=(int(inverse.max()) + 1, 3))[inverse]
    out, start = [], 0
    for s, net in zip(surfaces, nets, strict=True):
        n = net.shape[0]
        cp = (net + noise[start : start + n]).reshape(s.control_points.shape)
        start += n
        out.append(
            NurbsSurface(s.degree_u, s.degree_v, s.knots_u, s.knots_v, cp, s.weights.copy(), s.name)
        )
    return out


def perceive(obj: TrueObject, config: PerceptionModel, seed: int) -> Belief:
    """The belief about ``obj`` under ``config`` (see module docstring)."""
    rng = object_rng(seed, obj.name)
    # draw in a fixed order so each field's value does not depend on the others' settings
    direction = _unit_vector(rng)
    axis = _unit_vector(rng)
    pos = config.position_error_mm
    if isinstance(pos, int | float):
        offset = direction * float(pos) * 1e-3
    else:
        offset = np.asarray(pos, float) * 1e-3
    r_err = rotation_vector_matrix(axis * math.radians(config.rotation_error_deg))
    true = obj.pose
    perceived = Similarity(
        r_err @ true.rotation,
        true.translation + offset,
        true.scale * (1.0 + config.scale_error_pct / 100.0),
    )
    error = true.inverse().compose(perceived)
    sigma_local = config.control_point_noise_mm * 1e-3 / true.scale
    surfaces = noisy_surfaces(obj.surfaces, sigma_local, rng)
    m = obj.material
    believed_k = min(m.stiffness * (1 + config.stiffness_error_pct / 100), MAX_STIFFNESS)
    material = m.model_copy(update={"stiffness": believed_k})
    return Belief(
        obj.name,
        surfaces,
        error,
        material,
        float(config.discovery_s),
        sigma_local > 0,
        SHAPE_SIGMA_FACTOR * sigma_local,
    )


def shape_correlation(surfaces: list[NurbsSurface]) -> float:
    """Distance (local units) over which control-point noise moves the surface together:
    ``SHAPE_CORRELATION_FACTOR`` times the median distance between neighbouring distinct
    control points."""
    gaps = []
    for s in surfaces:
        cp = s.control_points
        for axis in (0, 1):
            d = np.linalg.norm(np.diff(cp, axis=axis), axis=-1).ravel()
            gaps.append(d[d > 1e-12 * max(float(np.max(d, initial=0.0)), 1e-300)])
    gaps = np.concatenate(gaps) if gaps else np.zeros(0)
    return SHAPE_CORRELATION_FACTOR * (float(np.median(gaps)) if gaps.size else 1.0)


__all__ = [
    "Belief",
    "SHAPE_CORRELATION_FACTOR",
    "SHAPE_SIGMA_FACTOR",
    "shape_correlation",
    "noisy_surfaces",
    "object_rng",
    "perceive",
]
