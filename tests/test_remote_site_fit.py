"""The compiled pose fit (services.remote_site.estimation.fit_similarity) against the
numpy implementation it replaced (kept here as the reference), and against the truth.

Agreement is to rounding where the problem is smooth in the inputs: without the normal
term (any number of iterations), and for one iteration with it. Over several iterations
with normals the two may part by more: the mesh's normal gradient (the normal term's
Jacobian) is per triangle, so a rounding-level move of a point across an edge changes
the step (not the cost) - both fits still lower the cost to within noise of each other.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.remote_site.contact import ContactMesh
from services.remote_site.estimation import fit_similarity, similarity_cost
from services.remote_site.frames import (
    Similarity,
    matrix_rotation_vector,
    rotation_vector_matrix,
)
from tessellator import sphere, tessellate

# -- the reference: the numpy fit as it was --------------------------------------------------


def _apply_update(g: Similarity, delta: np.ndarray) -> Similarity:
    """``w -> (1 + ds) R(dtheta) w + dt`` composed after ``g``; delta = (dtheta, dt, ds)."""
    r = rotation_vector_matrix(delta[0:3])
    s = math.exp(delta[6])
    return Similarity(r @ g.rotation, s * (r @ g.translation) + delta[3:6], g.scale * s)


def _log_params(g: Similarity, scale: bool) -> np.ndarray:
    tail = [math.log(g.scale)] if scale else []
    return np.concatenate([matrix_rotation_vector(g.rotation), g.translation, tail])


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3, 3) cross-product matrices: ``_skew(v) @ x == cross(v, x)``."""
    k = np.zeros(v.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2] = -v[..., 2], v[..., 1]
    k[..., 1, 0], k[..., 1, 2] = v[..., 2], -v[..., 0]
    k[..., 2, 0], k[..., 2, 1] = -v[..., 1], v[..., 0]
    return k


def _huber(a: np.ndarray, limit: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Huber weights and losses (in units of the squared residual) for residuals ``a >= 0``."""
    weight = np.ones_like(a)
    rho = a * a
    if limit is not None:
        big = a > limit
        weight[big] = limit / a[big]
        rho[big] = 2 * limit * a[big] - limit * limit
    return weight, rho


def _data_cost(
    mesh: ContactMesh,
    points: np.ndarray,
    g: Similarity,
    sigmas: np.ndarray,
    normals: np.ndarray | None,
    normal_sigmas: np.ndarray,
    huber: float | None,
    normal_huber: float | None,
) -> tuple[float, tuple[np.ndarray | None, ...]]:
    """The data terms of :func:`fit_similarity`'s cost at ``g`` and what its step needs."""
    w = g.apply(points)
    d, _, n, grad = mesh.query_many(w)
    ok = np.isfinite(d)
    w, d, n, grad, sig = w[ok], d[ok], n[ok], grad[ok], sigmas[ok]
    wd, rho = _huber(np.abs(d), huber)
    cost = float(np.sum(rho / sig**2))
    e = m = wn = None
    if normals is not None:
        m = g.apply_direction(normals[ok])
        e = m - n
        nsig = normal_sigmas[ok]
        wn, rho_n = _huber(np.linalg.norm(e, axis=1), normal_huber)
        cost += float(np.sum(rho_n / nsig**2))
        wn = wn / nsig**2
    return cost, (w, d, n, grad, wd / sig**2, e, m, wn)


def reference_fit(
    mesh: ContactMesh,
    points: np.ndarray,
    start: Similarity,
    sigma: float | np.ndarray,
    prior: tuple[float, float, float],
    iterations: int = 4,
    huber: float | None = None,
    scale: bool = True,
    normals: np.ndarray | None = None,
    normal_sigma: float | np.ndarray = 0.02,
    normal_huber: float | None = 0.2,
    data_costs: list[float] | None = None,
) -> tuple[Similarity, float]:
    """The numpy implementation the kernel replaced (same arguments and result)."""
    n_pts = points.shape[0]
    sigmas = np.broadcast_to(np.asarray(sigma, float), (n_pts,))
    nsigmas = np.broadcast_to(np.asarray(normal_sigma, float), (n_pts,))
    n_par = 7 if scale else 6
    sig_t, sig_r, sig_s = prior
    lam = np.diag([1 / sig_r**2] * 3 + [1 / sig_t**2] * 3 + ([1 / sig_s**2] if scale else []))

    data_cost = {}

    def evaluate(g: Similarity) -> tuple[float, tuple[np.ndarray, ...]]:
        cost, state = _data_cost(mesh, points, g, sigmas, normals, nsigmas, huber, normal_huber)
        data_cost[id(g)] = cost
        params = _log_params(g, scale)
        return cost + float(params @ lam @ params), state

    g = start
    cost, state = evaluate(g)
    mu = 1e-4
    for _ in range(max(1, iterations)):
        w, d, n, grad, weight, e, m, wn = state
        if d.size == 0:
            break
        # the point's motion for a step delta = (dtheta, dt, ds): dw = J_w delta
        j_w = np.zeros((w.shape[0], 3, n_par))
        j_w[:, :, 0:3] = -_skew(w)
        j_w[:, :, 3:6] = np.eye(3)
        if scale:
            j_w[:, :, 6] = w
        jac = np.einsum("ij,ijk->ik", n, j_w)
        jw = jac * weight[:, None]
        h = jw.T @ jac + lam
        rhs = -(jw.T @ d + lam @ _log_params(g, scale))
        if e is not None:
            # e = R_G m - n(w): de = -[m]x dtheta - S J_w delta
            j_e = -np.einsum("iab,ibk->iak", grad, j_w)
            j_e[:, :, 0:3] -= _skew(m)
            we = wn  # Huber weight / normal_sigma_i^2
            j_e_flat = j_e.reshape(-1, n_par)
            we_flat = np.repeat(we, 3)
            h += (j_e_flat * we_flat[:, None]).T @ j_e_flat
            rhs -= (j_e_flat * we_flat[:, None]).T @ e.reshape(-1)
        improved = False
        delta = np.zeros(7)
        for _ in range(3):
            try:
                step = np.linalg.solve(h + mu * np.diag(np.diag(h)), rhs)
            except np.linalg.LinAlgError:
                break
            delta = step if scale else np.concatenate([step, [0.0]])
            candidate = _apply_update(g, delta)
            new_cost, new_state = evaluate(candidate)
            if new_cost < cost:
                g, cost, state = candidate, new_cost, new_state
                mu = max(mu / 3.0, 1e-7)
                improved = True
                break
            mu *= 10.0
        if not improved or float(np.max(np.abs(delta))) < 1e-12:
            break
    d = state[1]
    rms = float(np.sqrt(np.mean(d * d))) if d.size else math.inf
    if data_costs is not None:
        data_costs += [data_cost[id(start)], data_cost[id(g)]]
    return g, rms


# -- tests -------------------------------------------------------------------------------------


BOUND = 0.002  # the unit ball's mesh tolerance (its certified error bound is below)


@pytest.fixture(scope="module")
def ball() -> ContactMesh:
    mesh = tessellate([sphere()], BOUND)
    assert mesh.stats["error_bound"] <= BOUND
    return ContactMesh.from_mesh(mesh.vertices, mesh.faces, mesh.normals, BOUND)


def _problem(
    rng: np.random.Generator, n: int = 150, noise: float = 0.002, scale_error: float = 0.03
):
    """Noisy contacts on the upper half of the unit sphere seen through a small unknown
    similarity ``true``: points and measured normals in the perceived frame, sigmas."""
    dirs = rng.normal(size=(n, 3))
    dirs[:, 2] = np.abs(dirs[:, 2])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    true = Similarity(
        rotation_vector_matrix(rng.normal(size=3) * 0.05),
        rng.normal(size=3) * 0.05,
        1.0 + scale_error * rng.normal(),
    )
    points = true.inverse().apply(dirs + rng.normal(size=(n, 3)) * noise)
    normals = dirs @ true.rotation
    sigmas = 0.004 * (1 + rng.random(n))
    return true, points, normals, sigmas


def _gap(a: Similarity, b: Similarity) -> float:
    return max(
        float(np.max(np.abs(a.rotation - b.rotation))),
        float(np.max(np.abs(a.translation - b.translation))),
        abs(a.scale - b.scale),
    )


@pytest.mark.parametrize("scale", [True, False])
@pytest.mark.parametrize(("normals", "iterations"), [(False, 3), (False, 1), (True, 1)])
def test_the_compiled_fit_is_the_numpy_fit_to_rounding(ball, scale, normals, iterations):
    rng = np.random.default_rng(11)
    for _ in range(8):
        _, points, nrm, sig = _problem(rng)
        kw = dict(huber=0.004, scale=scale, normals=nrm if normals else None)
        ref_costs: list[float] = []
        costs: list[float] = []
        start = Similarity()
        g_ref, rms_ref = reference_fit(
            ball, points, start, sig, (0.8, 0.2, 0.2), iterations, data_costs=ref_costs, **kw
        )
        g, rms = fit_similarity(
            ball, points, start, sig, (0.8, 0.2, 0.2), iterations, data_costs=costs, **kw
        )
        assert _gap(g, g_ref) <= 1e-9
        assert rms == pytest.approx(rms_ref, rel=1e-9)
        assert costs == pytest.approx(ref_costs, rel=1e-9)
        # the data cost the fit reports is similarity_cost's, at both ends
        args = (kw["huber"], kw["normals"])
        assert costs[0] == pytest.approx(
            similarity_cost(ball, points, start, sig, *args), rel=1e-12
        )
        assert costs[1] == pytest.approx(similarity_cost(ball, points, g, sig, *args), rel=1e-12)


def test_with_normals_over_iterations_both_fits_reach_the_same_cost(ball):
    """Several iterations with the normal term: the fits may part (see module docstring),
    but each lowers the cost and they end within 1 % of each other's data cost and within
    the noise (2e-3) of each other's pose."""
    rng = np.random.default_rng(12)
    for _ in range(8):
        _, points, nrm, sig = _problem(rng)
        kw = dict(huber=0.04, scale=True, normals=nrm)
        ref_costs: list[float] = []
        costs: list[float] = []
        g_ref, _ = reference_fit(ball, points, Similarity(), sig, (0.8, 0.2, 0.2), 3,
                                 data_costs=ref_costs, **kw)  # fmt: skip
        g, _ = fit_similarity(ball, points, Similarity(), sig, (0.8, 0.2, 0.2), 3,
                              data_costs=costs, **kw)  # fmt: skip
        assert costs[1] < costs[0]
        assert costs[1] == pytest.approx(ref_costs[1], rel=0.01)
        assert _gap(g, g_ref) <= 2e-3


@pytest.mark.parametrize("scale", [True, False])
def test_the_fit_recovers_a_known_similarity_from_exact_contacts(ball, scale):
    """Noise-free contacts of a sphere seen through ``true``: the fit undoes it up to what
    a sphere cannot tell, a rotation about its centre (where only the prior holds it), so
    ``g ∘ true^-1`` is that rotation: no translation, scale 1, within the mesh's bound
    (also the distance sigma: the mesh is only that exact). Independent truth: ``true``."""
    rng = np.random.default_rng(13)
    true, points, nrm, _ = _problem(rng, noise=0.0, scale_error=0.03 if scale else 0.0)
    g, rms = fit_similarity(
        ball, points, Similarity(), BOUND, (10.0, 3.0, 3.0), 6, scale=scale, normals=nrm
    )
    residual = g.compose(true.inverse())
    assert np.max(np.abs(residual.translation)) <= BOUND
    assert abs(residual.scale - 1.0) <= BOUND
    assert rms <= BOUND


def test_a_fit_that_keeps_no_step_returns_the_start_itself(ball):
    """ObjectEstimator.fit tells an unchanged fit by identity (the gate reuses the start's
    cost): no contacts near any surface change nothing."""
    start = Similarity(np.eye(3), np.zeros(3), 1.0)
    points = np.zeros((0, 3))
    g, rms = fit_similarity(ball, points, start, 0.01, (0.8, 0.2, 0.2), 3)
    assert g is start and math.isinf(rms)
