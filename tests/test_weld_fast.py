"""mesh.weld (groups found among the candidates only, normals summed by bincount)
against the previous implementation kept here verbatim: bitwise the same output."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from tessellator import api
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.mesh import weld


def _old_weld(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    candidates: np.ndarray | None = None,
    tol: float = 1e-9,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` and drop faces that collapse.

    Parameters
    ----------
    candidates : (n,) bool, optional
        Only these vertices may merge (e.g. patch boundaries): interior grid
        vertices are distinct by construction and need no search.
    tol : float, absolute distance

    Returns
    -------
    vertices, faces, normals with merged vertices; a merged vertex's normal is
    the normalised mean of its members' normals (the axis at a pole, the common
    normal on a seam). Faces with a repeated vertex are removed.
    """
    n = vertices.shape[0]
    idx = np.arange(n) if candidates is None else np.nonzero(candidates)[0]
    pairs = cKDTree(vertices[idx]).query_pairs(tol, output_type="ndarray")
    if pairs.size:
        a, b = idx[pairs[:, 0]], idx[pairs[:, 1]]
        graph = sp.coo_matrix((np.ones(a.size), (a, b)), shape=(n, n))
        _, label = connected_components(graph, directed=False)
        # representative = smallest index in each group, keeps vertex order stable
        rep = np.full(label.max() + 1, n)
        np.minimum.at(rep, label, np.arange(n))
        keep = rep[label] == np.arange(n)
        new_index = np.cumsum(keep) - 1
        remap = new_index[rep[label]]
        summed = np.zeros((keep.sum(), 3))
        np.add.at(summed, remap, normals)
        length = np.linalg.norm(summed, axis=1, keepdims=True)
        merged_normals = np.where(length > 1e-12, summed / np.maximum(length, 1e-300), 0.0)
        vertices, normals, faces = vertices[keep], merged_normals, remap[faces]
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return vertices, faces[ok], normals


def _cloud(seed: int, candidates: bool):
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1, 1, (300, 3))
    # copies within the tolerance, some chained (a ~ b ~ c but a, c farther apart)
    pick = rng.integers(0, 300, 200)
    copies = base[pick] + rng.uniform(-4e-10, 4e-10, (200, 3))
    chain = copies[:20] + np.array([7e-10, 0, 0])
    v = np.concatenate([base, copies, chain])
    n = rng.normal(size=v.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n[320:340] = -n[pick[20:40]]  # copies facing away: merged sums that cancel (zero)
    n[rng.integers(0, len(v), 10)] = 0.0  # undefined normals stay summable
    f = rng.integers(0, len(v), (900, 3))
    mask = rng.random(len(v)) < 0.8 if candidates else None
    return v, f, n, mask


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("candidates", [False, True])
def test_weld_is_bitwise_the_previous_one(seed, candidates):
    v, f, n, mask = _cloud(seed, candidates)
    new, old = weld(v, f, n, mask, 1e-9), _old_weld(v, f, n, mask, 1e-9)
    assert len(new[0]) < len(v)  # something merged
    for a, b in zip(new, old, strict=True):
        np.testing.assert_array_equal(a, b)


def test_weld_of_a_multi_patch_object_is_bitwise_the_previous_one(monkeypatch):
    got = {}
    original = api.weld

    def keep(*args):
        got["args"] = args
        return original(*args)

    monkeypatch.setattr(api, "weld", keep)
    api.tessellate(FREEFORM_SHAPES["patches32"](), 0.02, threads=1)
    for a, b in zip(weld(*got["args"]), _old_weld(*got["args"]), strict=True):
        np.testing.assert_array_equal(a, b)
