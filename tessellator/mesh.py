"""Triangle meshes out of the tessellator: the :class:`Mesh` container, welding,
quality statistics and export through trimesh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np

from protocol.mesh import MeshModel

EXPORT_FORMATS = ("obj", "stl", "ply", "glb")


@dataclass
class Mesh:
    """A triangle mesh with exact surface normals.

    Attributes
    ----------
    vertices : (n, 3) float64, model units
    faces : (m, 3) int64, counter-clockwise seen from outside (normals point out)
    normals : (n, 3) float64, unit surface normals at the vertices (exact NURBS
        normals, used for force shading)
    stats : dict, what the tessellator knows about the mesh (``triangles``,
        ``vertices``, ``error_bound``, ``eps``, ``method``, ``seconds``, ...)
    parts : optional, what :mod:`tessellator.incremental` reuses (not exported)
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)
    #: what built the mesh, for incremental updates (adaptive: per-patch row meshes)
    parts: Any = field(default=None, repr=False, compare=False)

    @property
    def triangles(self) -> int:
        return int(self.faces.shape[0])

    # -- the wire form (protocol.mesh.MeshModel): the one place the two convert ----
    @classmethod
    def from_model(cls, model: MeshModel) -> Mesh:
        """The mesh of a wire :class:`protocol.mesh.MeshModel`: float64 vertices and
        normals, int64 faces, the stats as a dict (fields that are ``None`` left out)."""
        return cls(
            np.asarray(model.vertices, np.float64),
            np.asarray(model.faces, np.int64),
            np.asarray(model.normals, np.float64),
            model.stats.model_dump(exclude_none=True),
        )

    def to_model(self) -> MeshModel:
        """The wire form: float32 vertices and normals, uint32 faces, the stats."""
        return MeshModel.from_arrays(self.vertices, self.faces, self.normals, self.stats)

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` sharing these arrays (no re-processing)."""
        import trimesh

        return trimesh.Trimesh(
            self.vertices, self.faces, vertex_normals=self.normals, process=False, validate=False
        )

    def export(self, path: str | Path) -> Path:
        """Write OBJ (with normals), STL, PLY or GLB, chosen by the file suffix."""
        p = Path(path)
        fmt = p.suffix.lower().lstrip(".")
        if fmt not in EXPORT_FORMATS:
            raise ValueError(
                f"output format {p.suffix!r} is not one of "
                f"{', '.join('.' + f for f in EXPORT_FORMATS)}"
            )
        header = "mmt tessellator: " + ", ".join(
            f"{k}={self.stats[k]}"
            for k in ("method", "eps", "error_bound", "measured_error")
            if k in self.stats
        )
        p.write_bytes(mesh_file_bytes(self.vertices, self.faces, self.normals, fmt, header))
        return p


def mesh_file_bytes(
    vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, fmt: str, header: str = ""
) -> bytes:
    """A mesh file in memory: ``fmt`` in :data:`EXPORT_FORMATS`; normals kept where the
    format has them (OBJ, PLY, GLB); ``header`` becomes the OBJ comment line."""
    import trimesh  # the file writers (OBJ, STL, PLY, GLB), reloadable by trimesh itself

    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"format {fmt!r} is not one of {', '.join(EXPORT_FORMATS)}")
    tm = trimesh.Trimesh(vertices, faces, vertex_normals=normals, process=False, validate=False)
    if fmt == "obj":
        return tm.export(file_type="obj", include_normals=True, header=header).encode()
    if fmt == "glb":
        return trimesh.exchange.gltf.export_glb(tm, include_normals=True)
    return tm.export(file_type=fmt)


def weld(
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
    idx = np.arange(n) if candidates is None else candidates.nonzero()[0]
    pairs = close_pairs(vertices[idx], tol)
    if pairs.size:
        arrays = (np.ascontiguousarray(a) for a in (vertices, faces, normals))
        return _merged(idx.astype(np.int64), pairs, *arrays)
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return vertices, faces[ok], normals


#: The direction :func:`close_pairs` sorts the points along: generic (no axis and no
#: diagonal, where the points of a mesh line up), length below 1
_SWEEP = np.array([0.5773, 0.5921, 0.5610])


def close_pairs(points: np.ndarray, tol: float) -> np.ndarray:
    """(k, 2) int64 index pairs ``i < j`` of the points (n, 3) at distance at most ``tol``
    (the squared distance, summed over x, y, z in that order, ``<= tol * tol``: what
    ``scipy.spatial.cKDTree.query_pairs`` finds, in another order).

    The points are sorted by their projection on :data:`_SWEEP`; two points at
    distance <= tol have projections within tol (|_SWEEP| < 1), so each point is
    compared with the following ones until the projections differ by more than
    ``2 tol + 1e-15 |p|`` (a margin for the projections' rounding); every compared
    pair is decided by the distance itself. A weld's candidates are boundary
    vertices, mostly in pairs at one place: nearly linear in their number."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if len(pts) < 2:
        return np.empty((0, 2), np.int64)
    return _close_pairs(pts, float(tol), _SWEEP)


@nb.njit(cache=True, nogil=True)
def _close_pairs(points, tol, direction):  # pragma: no cover - compiled
    """:func:`close_pairs` (sorted sweep along ``direction``)."""
    n = points.shape[0]
    proj = points @ direction
    order = np.argsort(proj)
    size = 0.0
    for i in range(n):
        for d in range(3):
            size = max(size, abs(points[i, d]))
    reach = 2.0 * tol + 1e-15 * size
    limit = tol * tol
    out = np.empty((max(n, 16), 2), np.int64)
    m = 0
    for a in range(n):
        i = order[a]
        for b in range(a + 1, n):
            j = order[b]
            if proj[j] - proj[i] > reach:
                break
            dx = points[i, 0] - points[j, 0]
            dy = points[i, 1] - points[j, 1]
            dz = points[i, 2] - points[j, 2]
            if dx * dx + dy * dy + dz * dz <= limit:
                if m == out.shape[0]:
                    grown = np.empty((2 * m, 2), np.int64)
                    grown[:m] = out
                    out = grown
                out[m, 0], out[m, 1] = min(i, j), max(i, j)
                m += 1
    return out[:m]


@nb.njit(cache=True, nogil=True)
def _merged(idx, pairs, vertices, faces, normals):  # pragma: no cover - compiled
    """:func:`weld` once the close pairs ``pairs`` (k, 2) of the candidates ``idx``
    (ascending vertex indices) are known. Groups: the connected components among the
    candidates (union-find whose roots are always the smallest member: the labels of
    ``scipy.sparse.csgraph.connected_components`` mapped to each group's first node),
    the others their own group; each group is represented by its smallest index (the
    vertex order stays). Its normal is the members' normals summed in index order (as
    ``np.bincount`` / ``np.add.at``), over ``sqrt((x x + y y) + z z)`` (the sum of
    ``np.linalg.norm(axis=1)``) where that is > 1e-12, else 0. Faces are remapped and
    those with a repeated vertex dropped. Returns vertices (count, 3), faces (f, 3)
    int64, normals (count, 3): what the former numpy passes gave, in one pass each."""
    m = idx.shape[0]
    parent = np.arange(m)
    for e in range(pairs.shape[0]):
        a, b = pairs[e, 0], pairs[e, 1]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a < b:
            parent[b] = a
        elif b < a:
            parent[a] = b
    for x in range(m):  # parents are smaller than their children: one forward pass
        parent[x] = parent[parent[x]]
    n = vertices.shape[0]
    rep = np.arange(n)
    for x in range(m):
        rep[idx[x]] = idx[parent[x]]
    remap = np.empty(n, np.int64)  # a representative's rank, given to its members
    count = 0
    for i in range(n):
        if rep[i] == i:
            remap[i] = count
            count += 1
        else:
            remap[i] = remap[rep[i]]  # rep[i] < i: ranked already
    kept = np.empty((count, 3), vertices.dtype)
    merged = np.zeros((count, 3))
    for i in range(n):
        r = remap[i]
        for d in range(3):
            if rep[i] == i:
                kept[r, d] = vertices[i, d]
            merged[r, d] += normals[i, d]
    for r in range(count):
        x, y, z = merged[r, 0], merged[r, 1], merged[r, 2]
        length = math.sqrt(x * x + y * y + z * z)
        for d in range(3):  # (a length > 1e-12 is its own max with 1e-300)
            merged[r, d] = merged[r, d] / length if length > 1e-12 else 0.0
    out = np.empty((faces.shape[0], 3), np.int64)
    k = 0
    for t in range(faces.shape[0]):
        a, b, c = remap[faces[t, 0]], remap[faces[t, 1]], remap[faces[t, 2]]
        if a != b and b != c and a != c:
            out[k, 0], out[k, 1], out[k, 2] = a, b, c
            k += 1
    return kept, out[:k], merged


def drop_unreferenced(
    vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Remove vertices no face uses (e.g. the spare points of a collapsed pole row)."""
    used = np.zeros(vertices.shape[0], dtype=bool)
    used[faces.ravel()] = True
    if np.count_nonzero(used) == len(used):  # (used.all() through its wrapper: ~1 us more)
        return vertices, faces, normals
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces], normals[used]


def fill_missing_normals(
    vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray
) -> np.ndarray:
    """Replace zero normals (undefined on the surface) by area-weighted face normals."""
    # np.linalg.norm(normals, axis=1) < 0.5: the squares summed x, y, z in turn, a
    # contiguous row each (numpy's reduction across 3 columns costs ~30 ns a vertex)
    x, y, z = np.ascontiguousarray(normals.T)
    bad = np.sqrt(x * x + y * y + z * z) < 0.5
    if not np.count_nonzero(bad):  # (bad.any() through its wrapper: ~1 us more)
        return normals
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    acc = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(acc, faces[:, k], fn)
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    out = normals.copy()
    out[bad] = (acc / np.maximum(length, 1e-300))[bad]
    return out


def triangle_quality(vertices: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """Minimum angle, aspect ratios and degenerate count of a triangle set.

    Aspect ratio is longest edge over the smallest altitude times
    ``sqrt(3)/2`` (1 for an equilateral triangle). A triangle is degenerate if
    its area is below 1e-12 of its longest edge squared.
    """
    if faces.shape[0] == 0:
        return {
            "min_angle_deg": 0.0,
            "aspect_ratio_p50": 0.0,
            "aspect_ratio_p99": 0.0,
            "aspect_ratio_max": 0.0,
            "degenerate_triangles": 0,
        }
    largest_cos, aspect, degenerate = _quality_kernel(
        np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64)
    )
    if not len(aspect):
        return {
            "min_angle_deg": 0.0,
            "aspect_ratio_p50": 0.0,
            "aspect_ratio_p99": 0.0,
            "aspect_ratio_max": 0.0,
            "degenerate_triangles": degenerate,
        }
    p50, p99, top = _order_stats(aspect)
    return {
        # the smallest angle of a triangle is the arccos of its largest cosine
        # (np.clip's bounds on the kernel's float, NaN kept, without its wrapper's cost)
        "min_angle_deg": float(np.degrees(np.arccos(min(max(largest_cos, -1.0), 1.0)))),
        "aspect_ratio_p50": p50,
        "aspect_ratio_p99": p99,
        "aspect_ratio_max": top,
        "degenerate_triangles": degenerate,
    }


def _order_stats(x: np.ndarray) -> tuple[float, float, float]:
    """``np.median(x)``, ``np.percentile(x, 99)`` and ``x.max()`` of ``x`` (n,) float, n >= 1,
    bitwise, from one :func:`np.partition` at the few ranks they read (numpy's median and
    percentile each partition a copy and cost ~50 us per call on a small mesh, most of a
    small mesh's statistics). ``x`` is reordered. The formulas are numpy's: the median is
    the middle value or the mean of the middle two; the 99th percentile interpolates
    linearly at the virtual index ``(n - 1) 0.99`` (``b - (b - a)(1 - g)`` for fractions
    ``g >= 0.5``, else ``a + (b - a) g``)."""
    n = x.shape[0]
    virtual = (n - 1) * 0.99  # numpy: (n - 1) * (99 / 100)
    below = math.floor(virtual)
    if virtual >= n - 1:  # numpy then reads the last value twice
        below = n - 1
    above = min(below + 1, n - 1)
    half = n // 2
    ranks = sorted({half - 1 if n % 2 == 0 else half, half, below, above, n - 1})
    x.partition(ranks)
    if math.isnan(x[n - 1]):  # NaN sorts last: numpy's own functions say what that gives
        return float(np.median(x)), float(np.percentile(x, 99)), float(x.max())
    p50 = float(x[half]) if n % 2 else (float(x[half - 1]) + float(x[half])) / 2.0
    a, b = float(x[below]), float(x[above])
    fraction = virtual - below if virtual < n - 1 else 0.0
    diff = b - a
    p99 = b - diff * (1 - fraction) if fraction >= 0.5 else a + diff * fraction
    return p50, p99, float(x[n - 1])


@nb.njit(cache=True, nogil=True)
def _quality_kernel(vertices, faces):  # pragma: no cover - compiled
    """Over the triangles that are not degenerate (see :func:`triangle_quality`): the
    largest cosine of their angles (what ``max`` of numpy gives: NaN if one is NaN,
    -inf if there are none) and their aspect ratios (k,) in order; and how many are
    degenerate (what the statistics read, without a numpy pass per mask and value)."""
    m = faces.shape[0]
    largest_cos = -np.inf
    aspect = np.empty(m)
    kept = 0
    e = np.empty((3, 3))
    length = np.empty(3)
    root3_2 = math.sqrt(3.0) / 2.0
    for t in range(m):
        for k in range(3):
            a, b = faces[t, k], faces[t, (k + 1) % 3]
            for d in range(3):
                e[k, d] = vertices[b, d] - vertices[a, d]
            length[k] = math.sqrt(e[k, 0] ** 2 + e[k, 1] ** 2 + e[k, 2] ** 2)
        # twice the area: |e0 x (-e2)|
        cx = e[0, 1] * -e[2, 2] - e[0, 2] * -e[2, 1]
        cy = e[0, 2] * -e[2, 0] - e[0, 0] * -e[2, 2]
        cz = e[0, 0] * -e[2, 1] - e[0, 1] * -e[2, 0]
        area2 = math.sqrt(cx * cx + cy * cy + cz * cz)
        longest = max(length[0], length[1], length[2])
        if area2 <= 1e-12 * longest * longest:  # degenerate
            continue
        best = -1.0
        for k in range(3):  # the angle at vertex k, between -e[k - 1] and e[k]
            j = (k + 2) % 3
            dot = -(e[j, 0] * e[k, 0] + e[j, 1] * e[k, 1] + e[j, 2] * e[k, 2])
            best = max(best, dot / max(length[j] * length[k], 1e-300))
        if largest_cos == largest_cos and not best <= largest_cos:  # NaN sticks, as in numpy
            largest_cos = best
        aspect[kept] = longest * longest / max(area2, 1e-300) * root3_2
        kept += 1
    return largest_cos, aspect[:kept], m - kept


def grid_faces(n_rows: int, n_cols: int, points: np.ndarray, offset: int = 0) -> np.ndarray:
    """Two triangles per cell of an ``n_rows x n_cols`` vertex grid.

    ``points`` is (n_rows, n_cols, 3); each cell is split along its shorter 3-D
    diagonal (better-shaped triangles; the error theorems hold for either).
    Winding follows increasing (u, v), i.e. ``S_u x S_v``.
    """
    idx = np.arange(n_rows * n_cols).reshape(n_rows, n_cols) + offset
    i00, i10 = idx[:-1, :-1], idx[1:, :-1]
    i11, i01 = idx[1:, 1:], idx[:-1, 1:]
    d_main = np.linalg.norm(points[1:, 1:] - points[:-1, :-1], axis=-1)
    d_anti = np.linalg.norm(points[1:, :-1] - points[:-1, 1:], axis=-1)
    main = d_main <= d_anti
    t1 = np.where(main[..., None], np.stack([i00, i10, i11], -1), np.stack([i00, i10, i01], -1))
    t2 = np.where(main[..., None], np.stack([i00, i11, i01], -1), np.stack([i10, i11, i01], -1))
    return np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)]).astype(np.int64)


def boundary_mask(n_rows: int, n_cols: int) -> np.ndarray:
    """(n_rows * n_cols,) True on the outer rows and columns of a vertex grid."""
    m = np.zeros((n_rows, n_cols), dtype=bool)
    m[[0, -1], :] = True
    m[:, [0, -1]] = True
    return m.ravel()
