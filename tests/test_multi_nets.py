"""adaptive.surface_patches_many (the Bezier nets of a multi-patch object's single clamped
Bezier patches in one pass) against knots.bezier_patches and
NurbsSurface.homogeneous one surface at a time; whole meshes bitwise the same."""

from __future__ import annotations

import numpy as np

from tessellator import adaptive, api, tessellate
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.knots import bezier_patches, split_surface
from tessellator.shapes import torus
from tessellator.surface import NurbsSurface


def _bezier(p: int, q: int, seed: int, span_u=(0.0, 1.0), span_v=(0.0, 1.0)) -> NurbsSurface:
    rng = np.random.default_rng(seed)
    ku = np.array([span_u[0]] * (p + 1) + [span_u[1]] * (p + 1))
    kv = np.array([span_v[0]] * (q + 1) + [span_v[1]] * (q + 1))
    net = rng.normal(size=(p + 1, q + 1, 3))
    weights = rng.uniform(0.5, 2.0, (p + 1, q + 1))
    return NurbsSurface(p, q, ku, kv, net, weights)


def _same(a: np.ndarray, b: np.ndarray) -> None:
    assert a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()
    assert a.flags.c_contiguous == b.flags.c_contiguous


def test_nets_are_bezier_patches_bitwise_and_others_are_left_alone():
    unclamped = _bezier(3, 3, 9)
    unclamped.knots_u[:] = np.arange(8.0)  # one span [3, 4], not clamped: left alone
    several = torus()  # several spans: left alone
    surfaces = [
        *FREEFORM_SHAPES["patches32"]()[:6],
        _bezier(3, 3, 1),
        _bezier(2, 5, 2, (-1.5, 0.25), (2.0, 7.0)),
        _bezier(2, 5, 3),
        _bezier(1, 1, 4),
        unclamped,
        several,
    ]
    twins = [
        NurbsSurface(s.degree_u, s.degree_v, s.knots_u, s.knots_v, s.control_points, s.weights)
        for s in surfaces
    ]
    adaptive.surface_patches_many(surfaces)
    for s, t in zip(surfaces[:-2], twins[:-2], strict=True):
        got, want = s._cache["bezier_patches"], bezier_patches(t)
        for name in ("nets", "u_intervals", "v_intervals"):
            _same(getattr(got, name), getattr(want, name))
        _same(s._cache["pw"], t.homogeneous)
    for s in surfaces[-2:]:
        assert "bezier_patches" not in s._cache and "pw" not in s._cache
    kept = surfaces[0]._cache["bezier_patches"]
    adaptive.surface_patches_many(surfaces)  # a surface that has its nets keeps them
    assert surfaces[0]._cache["bezier_patches"] is kept


def test_meshes_are_the_same_as_one_surface_at_a_time(monkeypatch):
    def split():
        return list(split_surface(_bezier(3, 3, 5), 0.5, "u"))  # two clamped patches

    for make, eps in ((FREEFORM_SHAPES["patches32"], 0.02), (split, 0.01)):
        meshes = []
        for batch in (False, True):
            monkeypatch.setattr(api, "BATCH_NETS", batch)
            meshes.append(tessellate(make(), eps, threads=1))
        for name in ("vertices", "faces", "normals"):
            np.testing.assert_array_equal(getattr(meshes[0], name), getattr(meshes[1], name))
        assert meshes[1].stats["certified"]
