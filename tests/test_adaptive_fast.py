"""The adaptive builder's shortcuts give the meshes of the slow routes they replace.

* calibration sample reuse: when the calibration keeps the size field, the first
  round zips the same placement again and the sampled pieces keep their proofs; the
  mesh (parameters, faces, bounds) is the one built without the reuse, with fewer
  proofs.
"""

from __future__ import annotations

import numpy as np
import pytest

from tessellator import adaptive, measure
from tessellator.freeform import FREEFORM_SHAPES


def _counting(monkeypatch) -> list[int]:
    """Triangles proven per call of the proof kernel (a spy on adaptive's import)."""
    counts: list[int] = []
    real = adaptive.triangle_bounds

    def spy(*args, **kw):
        counts.append(len(args[3]))
        return real(*args, **kw)

    monkeypatch.setattr(adaptive, "triangle_bounds", spy)
    return counts


@pytest.mark.parametrize(("shape", "eps"), [("rational53", 0.01), ("rational53", 0.002)])
def test_calibration_sample_keeps_its_proofs(shape, eps, monkeypatch):
    counts = _counting(monkeypatch)
    kept = []
    real_calibrate = adaptive._RowBuilder._calibrate

    def watched(self, *args):
        rescaled, sample = real_calibrate(self, *args)
        kept.append(sample is not None)
        return rescaled, sample

    monkeypatch.setattr(adaptive._RowBuilder, "_calibrate", watched)
    fast, flip = adaptive.adaptive_rows(FREEFORM_SHAPES[shape](), eps, 10**6)
    fast_proofs = sum(counts)
    assert kept == [True]  # this case keeps the size field: the reuse happens

    def without_reuse(self, *args):
        return real_calibrate(self, *args)[0], None

    monkeypatch.setattr(adaptive._RowBuilder, "_calibrate", without_reuse)
    counts.clear()
    slow, flip_slow = adaptive.adaptive_rows(FREEFORM_SHAPES[shape](), eps, 10**6)
    assert flip == flip_slow
    np.testing.assert_array_equal(fast.params, slow.params)
    np.testing.assert_array_equal(fast.faces, slow.faces)
    np.testing.assert_array_equal(fast.bounds, slow.bounds)
    assert fast_proofs < sum(counts)
    assert np.all(fast.bounds <= eps)


def test_reused_calibration_mesh_is_certified_by_the_meter():
    from tessellator import tessellate

    s = FREEFORM_SHAPES["rational53"]()
    mesh = tessellate(s, 0.01)
    assert mesh.stats["certified"]
    assert measure(s, mesh, samples=4000).hausdorff <= mesh.stats["error_bound"]
