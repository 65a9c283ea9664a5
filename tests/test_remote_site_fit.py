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
    but each lowers the cost, they end within 1 % of each other's data cost, and the
    compiled fit's pose is no farther from the truth than the reference's plus the noise
    (2e-3). (Not each other's pose: a sphere's rotation about its centre is held only by
    the measured normals and the prior, so after 3 steps the two can differ by 0.01 there
    while both are 0.03 from the truth; a rounding-level change of the ball's mesh made
    one of these 8 problems do so.)"""
    rng = np.random.default_rng(12)
    for _ in range(8):
        true, points, nrm, sig = _problem(rng)
        kw = dict(huber=0.04, scale=True, normals=nrm)
        ref_costs: list[float] = []
        costs: list[float] = []
        g_ref, _ = reference_fit(ball, points, Similarity(), sig, (0.8, 0.2, 0.2), 3,
                                 data_costs=ref_costs, **kw)  # fmt: skip
        g, _ = fit_similarity(ball, points, Similarity(), sig, (0.8, 0.2, 0.2), 3,
                              data_costs=costs, **kw)  # fmt: skip
        assert costs[1] < costs[0]
        assert costs[1] == pytest.approx(ref_costs[1], rel=0.01)
        assert _gap(g, true) <= _gap(g_ref, true) + 2e-3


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


# -- the compiled observation against the Python it replaced -----------------------------------


class ReferenceObserver:
    """ObjectEstimator.observe and StiffnessRLS.update as they were in Python (reference):
    the episode's penetration, the RLS step and the pose-fit samples."""

    def __init__(self, est) -> None:
        from services.remote_site.estimation import _rls_update

        self.update_kernel = _rls_update
        self.cfg = est.config
        self.theta, self.p = est.rls.theta.copy(), est.rls.P.copy()
        self.p_max, self.forgetting, self.noise = est.rls.P_max, est.rls.forgetting, 0.05**2
        self.rls_samples, self.d_min, self.d_max, self.excitation = 0, math.inf, -math.inf, 0.0
        self.last_d = None
        self.samples: list[tuple[float, ...]] = []
        self.episode_start = None
        self.last_reading_at = self.last_sample_at = -math.inf
        self.prev_tool = self.prev_normal = (0.0, 0.0, 0.0)
        self.depth = 0.0
        self.last_sample_tool = None

    def observe(self, per: Similarity, reading) -> None:
        cfg = self.cfg
        force = reading.force
        if force < cfg.min_force_n:
            return
        r, t = per.rotation.reshape(9).tolist(), per.translation.tolist()
        px, py, pz = reading.tool.tolist()
        n0, n1, n2 = reading.normal.tolist()
        q0, q1, q2 = px - t[0], py - t[1], pz - t[2]
        tool = (
            q0 * r[0] + q1 * r[3] + q2 * r[6],
            q0 * r[1] + q1 * r[4] + q2 * r[7],
            q0 * r[2] + q1 * r[5] + q2 * r[8],
        )
        normal = (
            n0 * r[0] + n1 * r[3] + n2 * r[6],
            n0 * r[1] + n1 * r[4] + n2 * r[7],
            n0 * r[2] + n1 * r[5] + n2 * r[8],
        )
        now, start = reading.time_s, self.episode_start
        new = start is None or now - self.last_reading_at > cfg.episode_gap_s
        if not new:
            d = [tool[i] - start[i] for i in range(3)]
            new = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) > cfg.episode_travel_m
        if new:
            self.p[2, :] = 0.0
            self.p[:, 2] = 0.0
            self.p[2, 2] = 100.0
            self.last_d, self.d_min, self.d_max = None, math.inf, -math.inf
            self.episode_start, self.depth = tool, 0.0
        else:
            pn, pt = self.prev_normal, self.prev_tool
            m0, m1, m2 = normal[0] + pn[0], normal[1] + pn[1], normal[2] + pn[2]
            length = max(math.sqrt(m0 * m0 + m1 * m1 + m2 * m2), 1e-12)
            m0, m1, m2 = m0 / length, m1 / length, m2 / length
            self.depth -= (tool[0] - pt[0]) * m0 + (tool[1] - pt[1]) * m1 + (tool[2] - pt[2]) * m2
        self.prev_tool, self.prev_normal, self.last_reading_at = tool, normal, now
        depth = self.depth
        if self.last_d is None or abs(depth - self.last_d) >= cfg.rls_min_step_m:
            self.noise = self.update_kernel(
                self.theta, self.p, depth / 1e-3, reading.speed / 1e-2, force,
                self.forgetting, self.p_max, self.noise,
            )  # fmt: skip
            self.rls_samples += 1
            self.d_min, self.d_max = min(self.d_min, depth), max(self.d_max, depth)
            self.excitation = max(self.excitation, self.d_max - self.d_min)
            self.last_d = depth
        lst = self.last_sample_tool
        if lst is None:
            moved = math.inf
        else:
            d0, d1, d2 = px - lst[0], py - lst[1], pz - lst[2]
            moved = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if moved >= cfg.sample_spacing_m or now - self.last_sample_at >= cfg.sample_interval_s:
            s = per.scale
            self.samples.append((tool[0] / s, tool[1] / s, tool[2] / s, *normal, force,
                                 reading.speed))  # fmt: skip
            self.samples = self.samples[-cfg.max_samples :]
            self.last_sample_at, self.last_sample_tool = now, (px, py, pz)


def test_the_compiled_observation_is_the_python_one_bit_for_bit(ball):
    """Random contact readings (episodes broken by gaps and by travel, forces below the
    threshold, a perceived pose with rotation and scale): the kernel's RLS state and
    kept samples equal the Python reference's exactly, the ring wrapped more than once."""
    from services.remote_site.estimation import _ORING, EstimatorConfig, ObjectEstimator
    from services.remote_site.robot import ContactReading

    rng = np.random.default_rng(21)
    per = Similarity(rotation_vector_matrix(np.array([0.1, -0.2, 0.3])), np.array([0.01, 0, 0]),
                     0.0125)  # fmt: skip
    cfg = EstimatorConfig(max_samples=40)
    est = ObjectEstimator(ball, per, 800.0, 0.001, cfg)
    ref = ReferenceObserver(est)
    t, x = 0.0, np.array([0.0, 0.0, 0.0125])
    for n in range(3000):
        t += 0.001 if n % 400 else 0.2  # a gap now and then: a new episode
        x = x + rng.normal(scale=2e-4 if n % 900 else 3e-2, size=3)  # ... or a long slide
        normal = x / np.linalg.norm(x) + rng.normal(scale=0.01, size=3)
        force = float(rng.uniform(0.0, 3.0))  # below min_force_n now and then
        reading = ContactReading(t, x.copy(), normal, force, float(rng.normal(0, 0.01)), 0)
        est.observe(reading)
        ref.observe(per, reading)
    assert np.array_equal(est.rls.theta, ref.theta) and np.array_equal(est.rls.P, ref.p)
    assert est.rls.noise == ref.noise and est.rls.samples == ref.rls_samples > 100
    assert est.rls.excitation == ref.excitation and est.rls.last_d == ref.last_d
    assert est.total_samples > 2 * cfg.max_samples  # the ring wrapped
    kept = est._ring[(int(est._obs[_ORING]) + np.arange(est.kept_samples)) % cfg.max_samples]
    assert np.array_equal(kept, np.array(ref.samples))


_WARM_CHECK = """
import json
from protocol.scene import load_scene
from services.remote_site import estimation as e
from services.remote_site.site import RemoteSite
from mmt.experiments.trial import TrialConfig, run_trial

RemoteSite.from_scene(load_scene("scenes/demo.yaml"))
kernels = (e._fit_kernel, e._fit_evaluate, e._observe)
warmed = [len(k.signatures) for k in kernels]
fits = [0]
fit = e.fit_similarity
def counted(*args, **kwargs):
    fits[0] += 1
    return fit(*args, **kwargs)
e.fit_similarity = counted
run_trial(TrialConfig("mmt", 0, duration_s=6.0))
print(json.dumps({"warmed": warmed, "after": [len(k.signatures) for k in kernels],
                  "fits": fits[0]}))
"""


def test_a_new_site_loads_the_estimators_kernels_before_its_first_contact():
    """On a cold cache the pose fit compiles for ~10 s: inside a live site's first contact
    that silenced the site. After RemoteSite is built, a trial with contacts and fits must
    not add a compiled signature (fresh interpreter: this process's other tests may have
    compiled others)."""
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _WARM_CHECK], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["fits"] > 0, got  # the trial did fit poses
    assert got["warmed"] == [1, 1, 1], got
    assert got["after"] == got["warmed"], got
