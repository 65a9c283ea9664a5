"""The proof kernel's shortcuts keep every pass/fail decision and every bound it returns as one.

* ``estimate_above``: a failing triangle may get an estimate instead of its split bound;
  every entry <= ``split_above`` must still be the exact bound, and estimates must stay
  above ``split_above`` (a shortcut never turns a failing triangle into a passing one).
* serial (``threads=1`` or a small batch) and parallel kernels: the same numbers.
* the calibration sample: the mesh is still certified and its bound holds by the meter.
"""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import STUDY_SHAPES, adaptive, certify, measure, tessellate


def _first_placement(shape: str, eps: float, two_sided: bool):
    s = STUDY_SHAPES[shape]()
    b = adaptive._RowBuilder(adaptive.surface_context(s), eps, 1.1, two_sided=two_sided)
    u_lines, rows, collapsed = b.place()
    params, xyz, faces, pu, pv, _, fan = b.zip_rows(u_lines, rows, collapsed)
    tri = ~fan
    return b.patches, pu[tri], pv[tri], params[faces[tri]], xyz[faces[tri]]


@pytest.mark.parametrize(("shape", "two_sided"), [("torus", False), ("hourglass", True)])
def test_estimates_only_replace_failing_bounds(shape, two_sided):
    eps = 0.01
    patches, pu, pv, prm, cor = _first_placement(shape, eps, two_sided)
    kw = {"bubble": two_sided, "split_above": eps}
    exact = certify.triangle_bounds(patches, pu, pv, prm, cor, **kw)
    quick = certify.triangle_bounds(patches, pu, pv, prm, cor, estimate_above=1.15, **kw)
    estimated = quick != exact
    assert estimated.any() and (exact <= eps).any()  # both kinds occur in this placement
    # a passing entry is the exact bound; an estimate is above the limit (fails as it should)
    np.testing.assert_array_equal(quick[quick <= eps], exact[quick <= eps])
    assert np.all(quick[estimated] > 1.15 * eps)
    # and no triangle that the exact bound passes is failed by an estimate
    assert not np.any(estimated & (exact <= eps))


def test_estimate_above_below_one_is_refused():
    patches, pu, pv, prm, cor = _first_placement("torus", 0.01, False)
    with pytest.raises(ValueError, match="estimate_above"):
        certify.triangle_bounds(patches, pu, pv, prm, cor, split_above=0.01, estimate_above=0.5)


def test_serial_and_parallel_kernels_agree(monkeypatch):
    patches, pu, pv, prm, cor = _first_placement("hourglass", 0.002, False)
    monkeypatch.setattr(certify, "PARALLEL_MIN", 1024)
    assert len(prm) >= certify.PARALLEL_MIN  # big enough for the parallel kernel
    kw = {"split_above": 0.002, "estimate_above": 1.15}
    one = certify.triangle_bounds(patches, pu, pv, prm, cor, threads=1, **kw)
    many = certify.triangle_bounds(patches, pu, pv, prm, cor, threads=2, **kw)
    np.testing.assert_allclose(one, many, rtol=1e-12)


@pytest.mark.parametrize("two_sided", [False, True])
def test_single_threaded_mesh_is_certified_by_the_meter(two_sided):
    """threads=1 (the service's workers): the same certified mesh as the default."""
    s = STUDY_SHAPES["bullet"]()
    mesh = tessellate(s, 0.005, two_sided=two_sided, threads=1)
    assert mesh.stats["certified"] and mesh.stats["error_bound"] <= 0.005
    assert measure(s, mesh, samples=3000).hausdorff <= mesh.stats["error_bound"]
    again = tessellate(STUDY_SHAPES["bullet"](), 0.005, two_sided=two_sided)
    assert again.triangles == mesh.triangles


@pytest.mark.parametrize("n", [1, 2, 6, 9, 14])
def test_subdivision_matrices_match_collocation_on_the_sub_triangles(n):
    """subdivision(n)[j] @ C == the coefficients fitted to the polynomial's values at the
    sub-triangle's own lattice (an independent route: evaluate, then invert)."""
    from math import factorial

    bary, inverse, _ = certify.lattice(n)
    idx = np.rint(bary * n).astype(int)
    multinomial = np.array([factorial(n) / np.prod([factorial(x) for x in m]) for m in idx])
    subs = certify.subdivision(n)
    rng = np.random.default_rng(7)
    coef = rng.normal(size=(len(idx), 3))
    for j, corners in enumerate(certify._SUBS):
        points = bary @ corners  # the sub-triangle's lattice, in T's barycentrics
        basis = multinomial * np.prod(points[:, None, :] ** idx[None, :, :], axis=2)
        # the reference route's own rounding: the values' (powers of degree n, sums of
        # len(idx) terms) amplified by |inverse|, ~3.7e5 at n = 14 (1e-9 flat failed there
        # by 1.1e-9 on one machine); a wrong sub-triangle matrix is off by O(0.1)
        values_error = (2 * n + len(idx)) * np.finfo(float).eps * (np.abs(basis) @ np.abs(coef))
        atol = max(1e-12, float(np.abs(inverse).sum(axis=1).max() * values_error.max()))
        np.testing.assert_allclose(subs[j] @ coef, inverse @ (basis @ coef), rtol=0, atol=atol)
        assert np.all(subs[j] >= 0) and np.allclose(subs[j].sum(axis=1), 1.0, atol=0)


def test_degrees_without_exact_matrices_keep_the_whole_triangle_bound(monkeypatch):
    """Too high a degree for exact float64 matrices: refused by subdivision(), and the
    kernel does not split (T's own bound stands: valid, only looser; wire surfaces have
    degree <= 10 per direction, so p + q <= 20 always has exact matrices)."""
    with pytest.raises(ArithmeticError, match="degree 25"):
        certify.subdivision(25)
    patches, pu, pv, prm, cor = _first_placement("hourglass", 0.01, True)
    kw = {"bubble": True, "threads": 1}
    split = certify.triangle_bounds(patches, pu, pv, prm, cor, split_above=0.0, **kw)
    whole = certify.triangle_bounds(patches, pu, pv, prm, cor, **kw)
    # the tables are cached per degree: replace the cached lookup itself, and form the
    # degree's tables uncached (the cache never sees the placeholder)
    monkeypatch.setattr(certify, "_sparse_subdivision", lambda n: certify._NO_SUBDIVISION)
    monkeypatch.setattr(certify, "_degree_tables", certify._degree_tables.__wrapped__)
    unsplit = certify.triangle_bounds(patches, pu, pv, prm, cor, split_above=0.0, **kw)
    np.testing.assert_array_equal(unsplit, whole)
    # splitting tightens (up to its own rounding allowance), so the fallback is looser
    assert np.all(split <= whole * (1 + 1e-9)) and np.any(split < 0.9 * whole)


def test_read_only_and_strided_inputs_reuse_the_one_compiled_kernel():
    """Every array reaches the kernel C-contiguous and writable, so read-only or strided
    inputs (each a new numba signature: a full compile) give the same bounds from the
    same compiled function."""
    patches, pu, pv, prm, cor = _first_placement("torus", 0.01, False)
    kw = {"split_above": 0.01, "estimate_above": 1.15, "threads": 1}
    plain = certify.triangle_bounds(patches, pu, pv, prm, cor, **kw)
    compiled = len(certify._bounds_range.signatures)
    frozen = [np.array(x) for x in (pu, pv, prm, cor)]
    for x in frozen:
        x.flags.writeable = False
    strided = np.asfortranarray(frozen[2])
    again = certify.triangle_bounds(patches, frozen[0], frozen[1], strided, frozen[3], **kw)
    np.testing.assert_array_equal(again, plain)
    assert len(certify._bounds_range.signatures) == compiled == 1
