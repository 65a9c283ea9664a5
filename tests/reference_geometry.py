"""Independent references for the geometry tests: plain numpy, no project code.

* :func:`closest_on_triangle` - the closest point of a triangle by its three cases
  (the foot of the perpendicular when it falls inside, else the best of the three
  clamped edge projections, which contain the vertices), written from the
  definition and vectorised over query points.
* :func:`sampled_distance` - brute force over a dense barycentric lattice, with the
  lattice's covering radius, so the case analysis itself is checked.
* :func:`polyhedron` - regular polyhedra (octahedron, icosahedron) with flat
  subdivided faces, rotated and scaled, and :func:`geodesic_sphere` (subdivided
  icosahedron, vertices pushed onto the unit sphere), for the meter's closed forms.
* :func:`revolution_distance` - distance to a surface of revolution from its
  profile curve (a plane problem), for the per-piece checks on the study shapes.
* :func:`on_side`, :func:`side_param` - which parameter pairs lie on a boundary side of
  a surface's domain and their parameter along it, by masking (the conformity tests'
  reference for the compiled boundary bookkeeping of ``tessellator.api``).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

#: Region codes of :func:`tessellator.aabb.closest_point_on_triangle_xyz`:
#: 0 inside, 1-3 the vertices a, b, c, 4 edge ab, 5 edge bc, 6 edge ca.
FACE, VERTEX_A, VERTEX_B, VERTEX_C, EDGE_AB, EDGE_BC, EDGE_CA = range(7)


def _segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of segment ab to points p (n, 3): (points (n, 3), parameter t (n,))."""
    ab = b - a
    length2 = float(ab @ ab)
    t = np.zeros(len(p)) if length2 == 0.0 else np.clip((p - a) @ ab / length2, 0.0, 1.0)
    return a + t[:, None] * ab, t


def closest_on_triangle(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points of triangle abc to query points.

    Parameters
    ----------
    p : (n, 3) float; a, b, c : (3,) float

    Returns
    -------
    distance : (n,) float
    point : (n, 3) float
    region : (n,) int, the case that holds the closest point (codes above); on a
        boundary between cases any of them may be named.
    """
    p = np.atleast_2d(np.asarray(p, float))
    e0, e1 = b - a, c - a
    # unconstrained minimiser of |a + s e0 + t e1 - p|^2 (normal equations)
    g = np.array([[e0 @ e0, e0 @ e1], [e0 @ e1, e1 @ e1]])
    det = float(np.linalg.det(g))
    area2 = float(np.linalg.norm(np.cross(e0, e1)) ** 2)
    best = np.full(len(p), np.inf)
    point = np.zeros((len(p), 3))
    region = np.full(len(p), -1)
    if area2 > 1e-24 * float(g[0, 0] * g[1, 1] + 1e-300) and det > 0:
        rhs = np.stack([(p - a) @ e0, (p - a) @ e1], axis=1)
        st = np.linalg.solve(g, rhs.T).T
        inside = (st[:, 0] >= 0) & (st[:, 1] >= 0) & (st.sum(axis=1) <= 1)
        foot = a + st[:, :1] * e0 + st[:, 1:] * e1
        d = np.linalg.norm(foot - p, axis=1)
        best[inside], point[inside], region[inside] = d[inside], foot[inside], FACE
    for (u, w), code, ends in (
        ((a, b), EDGE_AB, (VERTEX_A, VERTEX_B)),
        ((b, c), EDGE_BC, (VERTEX_B, VERTEX_C)),
        ((c, a), EDGE_CA, (VERTEX_C, VERTEX_A)),
    ):
        q, t = _segment(p, u, w)
        d = np.linalg.norm(q - p, axis=1)
        better = d < best
        best[better], point[better] = d[better], q[better]
        region[better] = np.where(
            t[better] == 0.0, ends[0], np.where(t[better] == 1.0, ends[1], code)
        )
    return best, point, region


def barycentric_lattice(n: int) -> np.ndarray:
    """(K, 3) barycentric coordinates ``(i, j, n - i - j) / n``, K = (n + 1)(n + 2) / 2."""
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = i + j <= n
    return np.stack([i[keep], j[keep], n - i[keep] - j[keep]], axis=1) / n


def sampled_distance(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray, n: int = 120
) -> tuple[np.ndarray, float]:
    """Brute-force distance of points to triangle abc over a barycentric lattice.

    Returns ``(d (len(p),), cover)``: every triangle point lies within ``cover`` of a
    lattice point (the lattice cells are copies of abc scaled by 1/n, and no point of a
    triangle is farther than its longest edge from the nearest corner), so the exact
    distance is in ``[d - cover, d]``.
    """
    samples = barycentric_lattice(n) @ np.stack([a, b, c])
    d, _ = cKDTree(samples).query(np.atleast_2d(p))
    longest = max(np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c))
    return d, longest / n


def distance_to_triangles(p: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each point to a triangle soup by :func:`closest_on_triangle` on every
    triangle (no tree, no pruning): ``(distance (n,), triangle index (n,))``."""
    best = np.full(len(p), np.inf)
    which = np.full(len(p), -1)
    for k, (a, b, c) in enumerate(triangles):
        d, _, _ = closest_on_triangle(p, a, b, c)
        better = d < best
        best[better], which[better] = d[better], k
    return best, which


def distance_to_own_triangles(p: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Distance of ``p[k] (k, s, 3)`` to its own triangle ``triangles[k] (k, 3, 3)``.

    The same three cases as :func:`closest_on_triangle`, vectorised over the
    triangles (non-degenerate triangles only). Returns (k, s).
    """
    a, b, c = (triangles[:, i, None, :] for i in range(3))
    e0, e1, q = b - a, c - a, p - a
    g00 = np.einsum("kij,kij->ki", e0, e0)
    g01 = np.einsum("kij,kij->ki", e0, e1)
    g11 = np.einsum("kij,kij->ki", e1, e1)
    r0 = np.einsum("ksj,kij->ks", q, e0)
    r1 = np.einsum("ksj,kij->ks", q, e1)
    det = g00 * g11 - g01 * g01
    s = (g11 * r0 - g01 * r1) / det
    t = (g00 * r1 - g01 * r0) / det
    inside = (s >= 0) & (t >= 0) & (s + t <= 1)
    foot = a + s[..., None] * e0 + t[..., None] * e1
    best = np.where(inside, np.linalg.norm(foot - p, axis=-1), np.inf)
    for u, w in ((a, b), (b, c), (c, a)):
        uw = w - u
        tt = np.clip(np.einsum("ksj,kij->ks", p - u, uw) / np.einsum("kij,kij->ki", uw, uw), 0, 1)
        best = np.minimum(best, np.linalg.norm(u + tt[..., None] * uw - p, axis=-1))
    return best


# -- polyhedra with closed-form distances to the unit sphere ---------------------------------
PHI = (1 + math.sqrt(5)) / 2

#: inradius / circumradius of the regular polyhedra used below
IN_OVER_CIRCUM = {
    "octahedron": 1 / math.sqrt(3),
    "icosahedron": math.sqrt((5 + 2 * math.sqrt(5)) / 15),
}


def _base(name: str) -> tuple[np.ndarray, np.ndarray]:
    if name == "octahedron":
        v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    elif name == "icosahedron":
        v = np.array(
            [[0, s1, s2 * PHI] for s1 in (-1, 1) for s2 in (-1, 1)]
            + [[s1, s2 * PHI, 0] for s1 in (-1, 1) for s2 in (-1, 1)]
            + [[s2 * PHI, 0, s1] for s1 in (-1, 1) for s2 in (-1, 1)],
            float,
        )
        v /= np.linalg.norm(v, axis=1, keepdims=True)
    else:
        raise ValueError(name)
    # faces: the triples of vertices that are pairwise nearest neighbours (edge length)
    d = np.linalg.norm(v[:, None] - v[None], axis=2)
    edge = d[d > 1e-9].min()
    near = np.abs(d - edge) < 1e-9
    faces = [
        (i, j, k)
        for i in range(len(v))
        for j in range(i + 1, len(v))
        for k in range(j + 1, len(v))
        if near[i, j] and near[j, k] and near[i, k]
    ]
    faces = np.array(faces)
    # orient outwards
    tri = v[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", n, tri.mean(axis=1)) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return v, faces


def subdivide(vertices: np.ndarray, faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle into n^2 flat ones (lattice points shared along edges)."""
    if n == 1:
        return vertices, faces
    lattice = barycentric_lattice(n)
    index = {tuple(x): k for k, x in enumerate(np.rint(lattice * n).astype(int))}
    pts, tris = [], []
    for f in faces:
        base = len(pts) * len(lattice)
        pts.append(lattice @ vertices[f])
        for (i, j, k), m in index.items():
            if i + j + k != n:
                continue
            up = [(i + 1, j, k - 1), (i, j + 1, k - 1)]
            if k >= 1 and all(x in index for x in up):
                tris.append([base + m, base + index[up[0]], base + index[up[1]]])
            dn = [(i + 1, j - 1, k), (i + 1, j, k - 1)]
            if j >= 1 and k >= 1 and all(x in index for x in dn):
                tris.append([base + m, base + index[dn[0]], base + index[dn[1]]])
    v = np.concatenate(pts)
    f = np.array(tris)
    # weld the copies of shared edge points
    key = np.round(v, 12)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    f = inverse.reshape(-1)[f]
    v = v[first]
    # keep the outward orientation of the parent faces
    tri = v[f]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", nrm, tri.mean(axis=1)) < 0
    f[flip] = f[flip][:, [0, 2, 1]]
    return v, f


def rotation(seed: int) -> np.ndarray:
    """A random proper rotation (3, 3) from a fixed seed."""
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def polyhedron(
    name: str, circumradius: float, split: int = 1, rotate: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A regular polyhedron centred at the origin, faces flat-split ``split^2`` times."""
    v, f = _base(name)
    v, f = subdivide(v, f, split)
    v = v * circumradius
    if rotate is not None:
        v = v @ rotate.T
    return v, f


def geodesic_sphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    """Icosahedron, faces split ``level^2`` times, vertices pushed onto the unit sphere."""
    v, f = subdivide(*_base("icosahedron"), level)
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


def plane_distances(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit outward normals (m, 3) and distances of the origin to the face planes (m,)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n, np.einsum("ij,ij->i", n, tri[:, 0])


# -- surfaces of revolution ----------------------------------------------------------------
def revolution_distance(points: np.ndarray, profile: np.ndarray) -> np.ndarray:
    """Distance of 3-D points to the surface made by revolving ``profile`` about z.

    profile : (k, 2) dense points (radius >= 0, height) along the profile curve, in order.
    The distance is that of ``(hypot(x, y), z)`` to the profile polyline (exact per
    segment), which is within ``max segment chord error`` of the distance to the curve.
    """
    q = np.column_stack([np.hypot(points[:, 0], points[:, 1]), points[:, 2]])
    tree = cKDTree(profile)
    _, near = tree.query(q)
    best = np.full(len(q), np.inf)
    for shift in (-1, 0):  # the two segments around the nearest profile point
        i = np.clip(near + shift, 0, len(profile) - 2)
        a, b = profile[i], profile[i + 1]
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", q - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
        best = np.minimum(best, np.linalg.norm(a + t[:, None] * ab - q, axis=1))
    return best


def on_side(surface, params: np.ndarray, side: str) -> np.ndarray:
    """(n,) bool: which parameter pairs ``params`` (n, 2) lie on boundary side ``side``
    ("u0", "u1", "v0", "v1") of ``surface``'s domain (``domain_u``, ``domain_v``)."""
    (u0, u1), (v0, v1) = surface.domain_u, surface.domain_v
    fixed = {"u0": u0, "u1": u1, "v0": v0, "v1": v1}[side]
    return params[:, 0 if side[0] == "u" else 1] == fixed


def side_param(params: np.ndarray, side: str) -> np.ndarray:
    """The parameter along side ``side`` of parameter pairs ``params`` (n, 2) on it."""
    return params[:, 1] if side[0] == "u" else params[:, 0]
