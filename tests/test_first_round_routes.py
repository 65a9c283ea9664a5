"""The index-free routes of a build's first proof round (adaptive._RowBuilder._round
with nothing known, _RowBuilder.prove without fan pieces) and of the joined patch
meshes (api._joined) against the routes they skip, which are kept here: bitwise the
same bounds, keys and arrays."""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import adaptive, api
from tessellator.certify import triangle_bounds
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.shapes import sphere


def _builder(surface, eps):
    return adaptive._RowBuilder(adaptive.surface_context(surface), eps, 1.1)


def _masked_prove(b, params, xyz, faces, pu, pv, fan):
    """prove's masked route for the triangles (the route it takes with fan pieces)."""
    bounds = np.empty(len(faces))
    tri = ~fan
    bounds[tri] = triangle_bounds(
        b.patches,
        pu[tri],
        pv[tri],
        params[faces[tri]],
        xyz[faces[tri]],
        bubble=b.two_sided,
        split_above=b.eps,
        estimate_above=adaptive.ESTIMATE_ABOVE,
        threads=b.threads,
    )
    return bounds


@pytest.mark.parametrize("name,eps", [("bicubic", 0.01), ("rational53", 0.002)])
def test_prove_without_fans_is_the_masked_route(name, eps):
    s = FREEFORM_SHAPES[name]()
    b = _builder(s, eps)
    u_lines, rows, collapsed = b.place()
    params, xyz, faces, pu, pv, strip, fan = b.zip_rows(u_lines, rows, collapsed)
    assert not fan.any() and len(faces) > 50
    got = b.prove(params, xyz, faces, pu, pv, strip, fan, u_lines, collapsed)
    want = _masked_prove(b, params, xyz, faces, pu, pv, fan)
    assert got.tobytes() == want.tobytes()


def test_prove_with_fans_still_proves_both_kinds():
    s = sphere()  # pole rows: fan pieces
    b = _builder(s, 0.01)
    u_lines, rows, collapsed = b.place()
    params, xyz, faces, pu, pv, strip, fan = b.zip_rows(u_lines, rows, collapsed)
    assert fan.any() and (~fan).any()
    got = b.prove(params, xyz, faces, pu, pv, strip, fan, u_lines, collapsed)
    want = _masked_prove(b, params, xyz, faces, pu, pv, fan)
    assert got[~fan].tobytes() == want[~fan].tobytes()
    assert np.all(np.isfinite(got[fan])) and np.all(got[fan] > 0)


@pytest.mark.parametrize("name,eps", [("bicubic", 0.01), ("unclamped", 0.01)])
def test_first_round_without_a_cache_is_the_indexed_route(name, eps):
    s = FREEFORM_SHAPES[name]()
    b = _builder(s, eps)
    assert not b.turn
    u_lines, rows, collapsed = b.place()
    fast = b._round(u_lines, rows, collapsed, 10**7, None)
    # a cache whose one entry matches no piece: the route that looks pieces up and
    # proves those it does not know (all of them) by index
    nothing = (np.full((1, 16), np.nan), np.zeros(1), np.zeros(1, int), np.zeros(1, int))
    nothing += (np.zeros(1, np.uint64),)
    slow = b._round(u_lines, rows, collapsed, 10**7, nothing)
    for x, y in zip(fast[:5], slow[:5], strict=True):
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
    for x, y in zip(fast[5], slow[5], strict=True):
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes()


def _joined_loop(surfaces, meshes):
    """The former per-patch loop of api._adaptive_mesh."""
    verts, faces, border = [], [], []
    offset, bound = 0, 0.0
    for s, rm in zip(surfaces, meshes, strict=True):
        u, v = rm.params[:, 0], rm.params[:, 1]
        (u0, u1), (v0, v1) = s.domain_u, s.domain_v
        verts.append(rm.vertices)
        faces.append(rm.faces + offset)
        border.append((u == u0) | (u == u1) | (v == v0) | (v == v1))
        offset += len(u)
        bound = max(bound, float(rm.bounds.max()))
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(border), bound


@pytest.mark.parametrize("count", [1, 5, 32])
def test_joined_patch_meshes_are_the_per_patch_loop(count):
    surfaces = FREEFORM_SHAPES["patches32"]()[:count]
    adaptive.surface_patches_many(surfaces)
    if count > 1:
        api._side_tables_many(surfaces)  # the kept domains (and those computed alone)
        surfaces[1]._cache.pop("side_table")
    meshes = [adaptive.adaptive_rows(s, 0.02, 10**6)[0] for s in surfaces]
    got = api._joined(surfaces, meshes)
    want = _joined_loop(surfaces, meshes)
    for x, y in zip(got[:3], want[:3], strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
    assert got[3] == want[3] and got[2].sum() > 0
    assert not np.shares_memory(got[0], meshes[0].vertices)
