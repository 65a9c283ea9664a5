"""Estimation: where the published model is wrong, from the robot's contacts.

Per discovered object, an :class:`ObjectEstimator` keeps

* a **stiffness** estimate by recursive least squares with forgetting
  (:class:`StiffnessRLS`) on ``f = k d + b d' + c``: measured normal force
  against the penetration change ``d`` since the contact episode began and its
  rate ``d'``. ``d`` is the tool's motion along the measured normal, relative to
  the object, summed tick by tick: exact for sliding on a curved surface and for
  a pushed object that moves away, and independent of any model surface (so the
  stiffness is right before the pose is, and the two estimates do not feed each
  other's errors). The intercept ``c`` - the force at the episode's start - is
  a new unknown in every episode (after a gap, or 20 mm of sliding). Only
  samples that bring new information (``d`` moved by at least
  ``rls_min_step_m``) are used, so holding still does not wind the covariance
  up, and the estimate is used only while its standard error is small.
* a **pose** (and scale) correction by Levenberg-Marquardt, point-to-plane
  plus normals: contact samples are turned into points on the undeformed
  surface (tool centre moved back along the measured normal by
  ``radius - f / k``) and the similarity ``G`` that brings them onto the
  published surface, with the measured normals matching its normals, is
  fitted (:func:`fit_similarity`), with a weak prior towards "no correction"
  so directions the contacts do not constrain (a sphere's rotation, a table's
  in-plane position) stay where perception put them. The samples are kept
  in the perceived object frame, so a free object may move between them.
* a **gate** on every fit: the published surface has its own shape error
  (perception's control-point noise, ``model_sigma``), the same for all
  contacts within its correlation length, so it enters each sample's sigma
  once per neighbourhood (:meth:`ObjectEstimator.sigmas`), not once per
  sample; a fit is *accepted* only if its RMS residual is below
  ``max_residual_m`` and it lowers the cost below that of the last accepted
  pose by more than the chi-square quantile of ``significance`` (a fit of 7
  parameters lowers it by chi2(7) by chance alone). Otherwise the accepted
  pose stands (``verdict`` ``"residual"`` / ``"chance"``). Before, a fit
  of 7 parameters to a few bumps of a noisy shape (2 mm noise on a 12.5 mm
  ball) "explained" the contacts to 0.3 mm with the surface 8-26 mm from the
  truth; with the gate no correction made the pose worse (tests: the fit no
  pose explains, the never-worse property over noise levels and offsets).

The estimate is ``T_est = T_perceived ∘ G^-1`` of the accepted ``G``; :class:`CorrectionPolicy`
decides when it differs enough from what was published to send a correction:
a deadband (default 1 mm of normal surface displacement anywhere on the
object, :func:`surface_shift`, or 10 % stiffness), plus a *settled*
refinement: once the estimate has stopped moving (less than 10 % of the
deadband over ``settle_s``) it is sent if it is off by more than
``settle_fraction`` of the deadband, so the published model ends within that
(0.25 mm, 2.5 % by default) of the estimate instead of anywhere inside the
deadband.

Units: site frame SI (m, N, s) at the interface; the pose fit works in the
object's local (surface) units internally.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass

import numba as nb
import numpy as np
from scipy.stats import chi2

from services.remote_site.contact import ROW, ContactMesh, _signed_query, packed_mesh
from services.remote_site.frames import Similarity, matvec_row, vecmat_col
from services.remote_site.robot import ContactReading

#: Stiffness estimates outside protocol.scene.MaterialModel's range are never used.
MIN_STIFFNESS = 1.0  # N/m
MAX_STIFFNESS = 1e5


@dataclass(frozen=True)
class EstimatorConfig:
    """Estimation and correction settings (SI unless named)."""

    forgetting: float = 0.999  # RLS forgetting factor per used sample
    episode_gap_s: float = 0.05  # contact lost this long: a new episode (new intercept)
    episode_travel_m: float = 0.02  # ... or the tool slid this far since it began
    rls_min_step_m: float = 2e-6  # penetration change that makes a sample informative
    min_force_n: float = 0.1  # contacts below this are not used (the spring's clamp)
    min_rls_samples: int = 30
    min_excitation_m: float = 3e-4  # penetration range the RLS must have seen
    max_stiffness_std: float = 0.03  # relative standard error below which k is used
    min_fit_samples: int = 20
    max_samples: int = 600  # pose-fit samples kept per object (FIFO)
    fit_points: int = 150  # at most this many of them enter one fit
    sample_spacing_m: float = 1e-4  # a new pose sample every 0.1 mm of travel ...
    sample_interval_s: float = 0.02  # ... or every 20 ms
    fit_interval_s: float = 0.05
    fit_iterations: int = 3
    measurement_sigma_m: float = 1e-4
    stiffness_sigma: float = 0.05  # relative uncertainty of k assumed for the pose samples
    use_normals: bool = True  # fit the measured contact normals too
    normal_sigma_rad: float = 0.02  # their uncertainty (sensor noise and model error)
    huber_m: float = 1e-3
    prior_translation_m: float = 0.02
    prior_rotation_rad: float = 0.2
    prior_scale: float = 0.2
    estimate_scale: bool = True
    association_m: float = 0.01  # a contact belongs to an object whose surface is this close
    association_cos: float = 0.7  # ... and whose normal there is within 45 deg of the measured
    max_residual_m: float = 5e-4  # a pose fit with a larger RMS residual is not published
    # a fit is published only if it explains the contacts better than the pose published
    # before by more than chance would (chi-square test on the cost drop, this false-alarm
    # probability with as many degrees of freedom as fitted parameters)
    significance: float = 1e-3
    deadband_m: float = 1e-3
    deadband_stiffness: float = 0.10
    settle_fraction: float = 0.25
    settle_s: float = 0.5

    def __post_init__(self) -> None:
        if not 0.9 <= self.forgetting <= 1.0:
            raise ValueError("estimation.forgetting: must be in [0.9, 1]")
        for name in ("deadband_m", "deadband_stiffness", "fit_interval_s", "measurement_sigma_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"estimation.{name}: must be > 0")
        if not 0 < self.settle_fraction <= 1:
            raise ValueError("estimation.settle_fraction: must be in (0, 1]")
        if not 0 < self.significance < 1:
            raise ValueError("estimation.significance: must be in (0, 1)")


class StiffnessRLS:
    """Recursive least squares with forgetting on ``f = k d + b d' + c``.

    Regressors are normalised (``d`` by 1 mm, ``d'`` by 10 mm/s) so the
    covariance is well conditioned; :attr:`stiffness` is in N/m.
    """

    D0 = 1e-3
    V0 = 1e-2
    C0 = 100.0  # prior variance of the intercept, N^2

    def __init__(self, stiffness: float, forgetting: float = 0.999) -> None:
        self.theta = np.array([stiffness * self.D0, 0.0, 0.0])
        self.P = np.diag([(stiffness * self.D0) ** 2 + 1.0, 1.0, self.C0]) * 4.0
        self.P_max = float(np.trace(self.P))
        self.forgetting = forgetting
        # the scalars the kernels update (_rls_step, ObjectEstimator.observe's kernel): see
        # the _R* indices; read through the properties below
        self.state = np.zeros(_RLS_STATE)
        s = self.state
        s[_RNOISE] = 0.05**2  # running variance of the prediction error, N^2
        s[_RDMIN], s[_RDMAX] = math.inf, -math.inf
        s[_RLASTD] = math.nan  # NaN: none (last_d None)
        s[_RPMAX], s[_RFORGET] = self.P_max, forgetting

    samples = property(lambda self: int(self.state[_RSAMPLES]))
    d_min = property(lambda self: float(self.state[_RDMIN]))
    d_max = property(lambda self: float(self.state[_RDMAX]))
    #: largest penetration range seen within one episode, m
    excitation = property(lambda self: float(self.state[_REXC]))
    noise = property(lambda self: float(self.state[_RNOISE]))

    @property
    def last_d(self) -> float | None:
        v = float(self.state[_RLASTD])
        return None if math.isnan(v) else v

    @property
    def stiffness(self) -> float:
        return float(self.theta[0] / self.D0)

    @property
    def stiffness_std(self) -> float:
        """Standard error of :attr:`stiffness` (N/m): ``sqrt(P_kk * noise)``. It grows
        again while the data carry no information (forgetting), e.g. when the tool
        pushes a free object at constant penetration."""
        return float(math.sqrt(max(self.P[0, 0], 0.0) * self.noise) / self.D0)

    @property
    def damping(self) -> float:
        return float(self.theta[1] / self.V0)

    def new_episode(self) -> None:
        """Forget the intercept (a new contact episode): its covariance is reset and
        decoupled, the stiffness and damping information is kept."""
        _rls_new_episode(self.P, self.state)

    def update(self, depth: float, rate: float, force: float) -> None:
        _rls_step(self.theta, self.P, self.state, float(depth), float(rate), float(force))


# StiffnessRLS.state: samples, running noise variance, d_min, d_max, excitation, last d (NaN:
# none), P_max, forgetting
_RSAMPLES, _RNOISE, _RDMIN, _RDMAX, _REXC, _RLASTD, _RPMAX, _RFORGET = range(8)
_RLS_STATE = 8
_D0, _V0, _C0 = StiffnessRLS.D0, StiffnessRLS.V0, StiffnessRLS.C0  # for the kernels


@nb.njit(cache=True, nogil=True)
def _rls_update(theta, p, phi0, phi1, force, forgetting, p_max, noise):  # pragma: no cover
    """One RLS step on ``theta (3,)`` and ``P (3, 3)`` in place, regressor ``(phi0, phi1, 1)``
    (numpy's order of operations, see frames); returns the new prediction-error variance."""
    pf = p.reshape(9)
    pp0 = matvec_row(pf, 0, phi0, phi1, 1.0)  # P phi
    pp1 = matvec_row(pf, 1, phi0, phi1, 1.0)
    pp2 = matvec_row(pf, 2, phi0, phi1, 1.0)
    denom = forgetting + (phi0 * pp0 + phi1 * pp1 + 1.0 * pp2)
    g0, g1, g2 = pp0 / denom, pp1 / denom, pp2 / denom
    error = force - (phi0 * theta[0] + phi1 * theta[1] + 1.0 * theta[2])
    noise = forgetting * noise + (1 - forgetting) * error * error
    theta[0] = theta[0] + g0 * error
    theta[1] = theta[1] + g1 * error
    theta[2] = theta[2] + g2 * error
    gain = (g0, g1, g2)
    p_phi = (pp0, pp1, pp2)
    for i in range(3):
        for j in range(3):
            p[i, j] = (p[i, j] - gain[i] * p_phi[j]) / forgetting
    tr = p[0, 0] + p[1, 1] + p[2, 2]
    if tr > p_max:  # forgetting without excitation must not blow the covariance up
        scale = p_max / tr
        for i in range(3):
            for j in range(3):
                p[i, j] *= scale
    return noise


@nb.njit(cache=True, nogil=True)
def _surface_near(
    p, rot, trans, scale, box_lo, box_hi, left, right, start, count, order, tri, cn, row
):  # pragma: no cover - compiled
    """Signed distance (outer units) of outer point ``p`` to a mesh placed by the similarity
    ``(rot (9,) row-major, trans, scale)`` and the outer normal at its closest point; the
    mesh's query row in ``row``."""
    q0, q1, q2 = p[0] - trans[0], p[1] - trans[1], p[2] - trans[2]
    local = np.empty(3)
    for j in range(3):  # ((p - t) @ R) / s
        local[j] = vecmat_col(rot, j, q0, q1, q2) / scale
    _signed_query(local, box_lo, box_hi, left, right, start, count, order, tri, cn, np.inf, row)
    return (
        row[0] * scale,
        matvec_row(rot, 0, row[4], row[5], row[6]),
        matvec_row(rot, 1, row[4], row[5], row[6]),
        matvec_row(rot, 2, row[4], row[5], row[6]),
    )


@nb.njit(cache=True, nogil=True)
def _rls_new_episode(p, st):  # pragma: no cover - compiled
    """:meth:`StiffnessRLS.new_episode` on ``P`` and the state vector."""
    for i in range(3):
        p[2, i] = 0.0
        p[i, 2] = 0.0
    p[2, 2] = _C0
    st[_RLASTD] = np.nan
    st[_RDMIN], st[_RDMAX] = np.inf, -np.inf


@nb.njit(cache=True, nogil=True)
def _rls_step(theta, p, st, depth, rate, force):  # pragma: no cover - compiled
    """:meth:`StiffnessRLS.update`: the RLS step and the bookkeeping."""
    st[_RNOISE] = _rls_update(
        theta, p, depth / _D0, rate / _V0, force, st[_RFORGET],
        st[_RPMAX], st[_RNOISE],
    )  # fmt: skip
    st[_RSAMPLES] += 1.0
    st[_RDMIN] = min(st[_RDMIN], depth)
    st[_RDMAX] = max(st[_RDMAX], depth)
    st[_REXC] = max(st[_REXC], st[_RDMAX] - st[_RDMIN])
    st[_RLASTD] = depth


# ObjectEstimator's observation state (_observe): episode start (3; NaN: none), last
# reading time, previous tool (3), previous normal (3), episode depth, last sample's tool
# (3; NaN: none), last sample time, ring start, kept, new and total samples
_OSTART, _OLAST_AT, _OPREV_TOOL, _OPREV_N, _ODEPTH, _OSAMPLE_TOOL, _OSAMPLE_AT = (
    0, 3, 4, 7, 10, 11, 14,
)  # fmt: skip
_ORING, _OKEPT, _ONEW, _OTOTAL = 15, 16, 17, 18
_OBS_STATE = 19
# EstimatorConfig's numbers _observe uses, in this order
_OBS_CONFIG = (
    "min_force_n", "episode_gap_s", "episode_travel_m", "rls_min_step_m", "sample_spacing_m",
    "sample_interval_s",
)  # fmt: skip


@nb.njit(cache=True, nogil=True)
def _observe(
    ob, cfg, rot, trans, scale, now, tool_in, normal_in, force, speed, theta, p, rls, ring
):  # pragma: no cover - compiled
    """:meth:`ObjectEstimator.observe` on its state vectors (see there; the same scalar
    arithmetic as the Python it replaced, in the same order). ``rot (3, 3)``, ``trans``,
    ``scale``: the perceived pose."""
    if force < cfg[0]:
        return
    # the tool and the normal in the object's (perceived) frame, metres: (p - t) @ R
    px, py, pz = tool_in[0], tool_in[1], tool_in[2]
    n0, n1, n2 = normal_in[0], normal_in[1], normal_in[2]
    q0, q1, q2 = px - trans[0], py - trans[1], pz - trans[2]
    t0 = q0 * rot[0, 0] + q1 * rot[1, 0] + q2 * rot[2, 0]
    t1 = q0 * rot[0, 1] + q1 * rot[1, 1] + q2 * rot[2, 1]
    t2 = q0 * rot[0, 2] + q1 * rot[1, 2] + q2 * rot[2, 2]
    m0 = n0 * rot[0, 0] + n1 * rot[1, 0] + n2 * rot[2, 0]
    m1 = n0 * rot[0, 1] + n1 * rot[1, 1] + n2 * rot[2, 1]
    m2 = n0 * rot[0, 2] + n1 * rot[1, 2] + n2 * rot[2, 2]
    new_episode = math.isnan(ob[_OSTART]) or now - ob[_OLAST_AT] > cfg[1]
    if not new_episode:
        d0, d1, d2 = t0 - ob[_OSTART], t1 - ob[_OSTART + 1], t2 - ob[_OSTART + 2]
        new_episode = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) > cfg[2]
    if new_episode:
        _rls_new_episode(p, rls)
        ob[_OSTART], ob[_OSTART + 1], ob[_OSTART + 2] = t0, t1, t2
        ob[_ODEPTH] = 0.0
    else:
        a0 = m0 + ob[_OPREV_N]
        a1 = m1 + ob[_OPREV_N + 1]
        a2 = m2 + ob[_OPREV_N + 2]
        length = max(math.sqrt(a0 * a0 + a1 * a1 + a2 * a2), 1e-12)
        a0, a1, a2 = a0 / length, a1 / length, a2 / length
        ob[_ODEPTH] -= (
            (t0 - ob[_OPREV_TOOL]) * a0
            + (t1 - ob[_OPREV_TOOL + 1]) * a1
            + (t2 - ob[_OPREV_TOOL + 2]) * a2
        )
    ob[_OPREV_TOOL], ob[_OPREV_TOOL + 1], ob[_OPREV_TOOL + 2] = t0, t1, t2
    ob[_OPREV_N], ob[_OPREV_N + 1], ob[_OPREV_N + 2] = m0, m1, m2
    ob[_OLAST_AT] = now
    depth = ob[_ODEPTH]
    last = rls[_RLASTD]
    if math.isnan(last) or abs(depth - last) >= cfg[3]:
        _rls_step(theta, p, rls, depth, speed, force)
    if math.isnan(ob[_OSAMPLE_TOOL]):
        moved = np.inf
    else:
        d0 = px - ob[_OSAMPLE_TOOL]
        d1 = py - ob[_OSAMPLE_TOOL + 1]
        d2 = pz - ob[_OSAMPLE_TOOL + 2]
        moved = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if moved >= cfg[4] or now - ob[_OSAMPLE_AT] >= cfg[5]:
        cap = ring.shape[0]
        start = int(ob[_ORING])
        kept = int(ob[_OKEPT])
        if kept == cap:  # full: the oldest goes
            slot = start
            ob[_ORING] = (slot + 1) % cap
        else:
            slot = (start + kept) % cap
            ob[_OKEPT] = kept + 1
        row = ring[slot]
        row[0], row[1], row[2] = t0 / scale, t1 / scale, t2 / scale  # inverse_apply
        row[3], row[4], row[5] = m0, m1, m2
        row[6], row[7] = force, speed
        ob[_OSAMPLE_AT] = now
        ob[_OSAMPLE_TOOL], ob[_OSAMPLE_TOOL + 1], ob[_OSAMPLE_TOOL + 2] = px, py, pz
        ob[_ONEW] += 1.0
        ob[_OTOTAL] += 1.0


#: columns of a row of :func:`nearest_estimate`'s ``placed``
PLACED_COLUMNS = 18  # active, rotation (9, row-major), translation (3), scale, centre (3), radius


def placement_row(estimator: ObjectEstimator | None) -> np.ndarray:
    """``estimator``'s row of :func:`nearest_estimate`'s ``placed`` (inactive for None)."""
    row = np.zeros(PLACED_COLUMNS)
    if estimator is not None:
        _, rot, trans, scale, centre, radius = estimator.placement()
        row[0] = 1.0
        row[1:10], row[10:13], row[13], row[14:17], row[17] = rot, trans, scale, centre, radius
    return row


@nb.njit(cache=True, nogil=True)
def nearest_estimate(
    tool,
    normal,
    radius,
    margin,
    min_cos,
    placed,
    box_lo,
    box_hi,
    left,
    right,
    start,
    count,
    order,
    tri,
    cn,
    offsets,
    row,
):  # pragma: no cover - compiled
    """The estimated surface a contact at tool centre ``tool`` with measured normal
    ``normal`` belongs to: among the active rows of ``placed (n, PLACED_COLUMNS)`` (each an
    estimate placing mesh ``k`` of the packed meshes, see :func:`placement_row`) whose
    bounding sphere is within ``margin`` of the tool and whose normal at the closest point
    is within ``acos(min_cos)`` of the measured one, the one whose signed distance is
    nearest the tool ``radius``. Returns ``(index or -1, its signed distance)``."""
    best, best_d = -1, np.inf
    for k in range(placed.shape[0]):
        pk = placed[k]
        if pk[0] == 0.0:
            continue
        reach = pk[17] + margin  # ObjectEstimator.near
        dx, dy, dz = tool[0] - pk[14], tool[1] - pk[15], tool[2] - pk[16]
        if not dx * dx + dy * dy + dz * dz <= reach * reach:
            continue
        lo, hi, le, ri, st, co, od, tr, cn_k = packed_mesh(
            k, box_lo, box_hi, left, right, start, count, order, tri, cn, offsets
        )
        d, nx, ny, nz = _surface_near(
            tool, pk[1:10], pk[10:13], pk[13], lo, hi, le, ri, st, co, od, tr, cn_k, row
        )
        if nx * normal[0] + ny * normal[1] + nz * normal[2] < min_cos:
            continue
        if abs(d - radius) < abs(best_d - radius):
            best, best_d = k, d
    return best, best_d


# -- the pose fit, compiled ---------------------------------------------------------------
#
# fit_similarity's Levenberg-Marquardt in one kernel call (it was numpy on (150, 3, 7)
# arrays: ~2.4 ms a fit, a fifth of a virtual-time trial, nearly all of it per-call
# overhead). The arithmetic is the same; its order is not numpy's (BLAS products, pairwise
# sums), so results agree with the numpy version to rounding (tests/test_remote_site_core).


@nb.njit(cache=True, nogil=True)
def _rotvec_to_matrix(v0, v1, v2, r):  # pragma: no cover - compiled
    """:func:`frames.rotation_vector_matrix` into ``r (3, 3)`` (Rodrigues)."""
    angle = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    for i in range(3):
        for j in range(3):
            r[i, j] = 1.0 if i == j else 0.0
    if angle < 1e-15:
        return
    k0, k1, k2 = v0 / angle, v1 / angle, v2 / angle
    kx = np.array([[0.0, -k2, k1], [k2, 0.0, -k0], [-k1, k0, 0.0]])
    sa, ca = math.sin(angle), 1.0 - math.cos(angle)
    for i in range(3):
        for j in range(3):
            kk = kx[i, 0] * kx[0, j] + kx[i, 1] * kx[1, j] + kx[i, 2] * kx[2, j]
            r[i, j] += sa * kx[i, j] + ca * kk


@nb.njit(cache=True, nogil=True)
def _log_pose(r, t, s, out):  # pragma: no cover - compiled
    """``out (7,)`` = (rotation vector of ``r``, ``t``, log ``s``): :func:`_log_params`
    (:func:`frames.matrix_rotation_vector` for the rotation)."""
    c = min(1.0, max(-1.0, (r[0, 0] + r[1, 1] + r[2, 2] - 1.0) / 2.0))
    angle = math.acos(c)
    a0, a1, a2 = r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]
    if angle < 1e-12:
        out[0], out[1], out[2] = 0.5 * a0, 0.5 * a1, 0.5 * a2
    elif angle > math.pi - 1e-6:  # near pi: the axis is the eigenvector of eigenvalue 1
        w, vecs = np.linalg.eigh(0.5 * (r + r.T))
        k = np.argmax(w)
        out[0], out[1], out[2] = vecs[0, k] * angle, vecs[1, k] * angle, vecs[2, k] * angle
    else:
        f = angle / (2.0 * math.sin(angle))
        out[0], out[1], out[2] = a0 * f, a1 * f, a2 * f
    out[3], out[4], out[5] = t[0], t[1], t[2]
    out[6] = math.log(s)


@nb.njit(cache=True, nogil=True, inline="always")
def _huber_one(a, limit):  # pragma: no cover - compiled
    """Huber weight and loss (in units of the squared residual) of a residual ``a >= 0``."""
    if a > limit:
        return limit / a, 2.0 * limit * a - limit * limit
    return 1.0, a * a


@nb.njit(cache=True, nogil=True)
def _fit_evaluate(
    points,
    sigmas,
    normals,
    nsigmas,
    use_normals,
    r,
    t,
    s,
    huber,
    normal_huber,
    box_lo,
    box_hi,
    left,
    right,
    start,
    count,
    order,
    tri,
    cn,
    row,
    w,
    d,
    nrm,
    grad,
    weight,
    e,
    m,
    wn,
    ok,
):  # pragma: no cover - compiled
    """The data part of the fit's cost at ``x -> s r x + t`` (:func:`similarity_cost`), and,
    per point, what a step needs: placed point ``w``, signed distance ``d``, mesh normal
    ``nrm`` and its gradient ``grad (n, 9)``, distance weight, normal residual ``e``, the
    rotated measured normal ``m`` and its weight ``wn``; ``ok`` marks finite distances."""
    cost = 0.0
    for i in range(points.shape[0]):
        p0, p1, p2 = points[i, 0], points[i, 1], points[i, 2]
        for a in range(3):
            w[i, a] = s * (p0 * r[a, 0] + p1 * r[a, 1] + p2 * r[a, 2]) + t[a]
        _signed_query(w[i], box_lo, box_hi, left, right, start, count, order, tri, cn, np.inf, row)
        di = row[0]
        ok[i] = math.isfinite(di)
        if not ok[i]:
            continue
        d[i] = di
        nrm[i, 0], nrm[i, 1], nrm[i, 2] = row[4], row[5], row[6]
        for k in range(9):
            grad[i, k] = row[8 + k]
        sig2 = sigmas[i] * sigmas[i]
        wd, rho = _huber_one(abs(di), huber)
        cost += rho / sig2
        weight[i] = wd / sig2
        if use_normals:
            q0, q1, q2 = normals[i, 0], normals[i, 1], normals[i, 2]
            for a in range(3):
                m[i, a] = q0 * r[a, 0] + q1 * r[a, 1] + q2 * r[a, 2]
                e[i, a] = m[i, a] - nrm[i, a]
            en = math.sqrt(e[i, 0] * e[i, 0] + e[i, 1] * e[i, 1] + e[i, 2] * e[i, 2])
            ns2 = nsigmas[i] * nsigmas[i]
            wni, rho_n = _huber_one(en, normal_huber)
            cost += rho_n / ns2
            wn[i] = wni / ns2
    return cost


@nb.njit(cache=True, nogil=True)
def _solve_in_place(a, b, n):  # pragma: no cover - compiled
    """Solve ``a[:n, :n] x = b[:n]`` by Gaussian elimination with partial pivoting (LAPACK
    gesv's method); ``x`` in ``b``. False if a pivot is exactly zero (singular)."""
    for c in range(n):
        p = c
        for i in range(c + 1, n):
            if abs(a[i, c]) > abs(a[p, c]):
                p = i
        if a[p, c] == 0.0:
            return False
        if p != c:
            for j in range(n):
                a[c, j], a[p, j] = a[p, j], a[c, j]
            b[c], b[p] = b[p], b[c]
        for i in range(c + 1, n):
            f = a[i, c] / a[c, c]
            for j in range(c, n):
                a[i, j] -= f * a[c, j]
            b[i] -= f * b[c]
    for c in range(n - 1, -1, -1):
        acc = b[c]
        for j in range(c + 1, n):
            acc -= a[c, j] * b[j]
        b[c] = acc / a[c, c]
    return True


@nb.njit(cache=True, nogil=True)
def _with_prior(data_cost, r, t, s, lam, n_par, params):  # pragma: no cover - compiled
    """``data_cost`` plus the prior ``|log G / prior|^2`` (``params (7,)``: scratch)."""
    _log_pose(r, t, s, params)
    acc = 0.0
    for j in range(n_par):
        acc += params[j] * lam[j] * params[j]
    return data_cost + acc


@nb.njit(cache=True, nogil=True)
def _fit_kernel(
    points,
    sigmas,
    normals,
    nsigmas,
    use_normals,
    r0,
    t0,
    s0,
    lam,
    n_par,
    iterations,
    huber,
    normal_huber,
    box_lo,
    box_hi,
    left,
    right,
    start,
    count,
    order,
    tri,
    cn,
    out_r,
    out_t,
    costs,
):  # pragma: no cover - compiled
    """:func:`fit_similarity`'s iterations (see there) from ``x -> s0 r0 x + t0``: the fit
    into ``out_r (3, 3)``, ``out_t (3,)``; returns ``(scale, rms, whether a step was
    kept)``; ``costs`` gets the data
    cost at the start and at the fit. ``lam (7,)``: the prior's diagonal (``n_par`` used)."""
    n = points.shape[0]
    row = np.empty(ROW)
    bufs = []
    for _ in range(2):  # the current state and a candidate's, swapped on acceptance
        bufs.append(
            (
                np.empty((n, 3)),
                np.empty(n),
                np.empty((n, 3)),
                np.empty((n, 9)),
                np.empty(n),
                np.empty((n, 3)),
                np.empty((n, 3)),
                np.empty(n),
                np.zeros(n, np.bool_),
            )
        )
    cur, cand = 0, 1
    params = np.zeros(7)

    r = r0.copy()
    t = t0.copy()
    s = s0
    w, d, nrm, grad, weight, e, m, wn, ok = bufs[cur]
    data = _fit_evaluate(
        points,
        sigmas,
        normals,
        nsigmas,
        use_normals,
        r,
        t,
        s,
        huber,
        normal_huber,
        box_lo,
        box_hi,
        left,
        right,
        start,
        count,
        order,
        tri,
        cn,
        row,
        w,
        d,
        nrm,
        grad,
        weight,
        e,
        m,
        wn,
        ok,
    )
    costs[0] = data
    cost = _with_prior(data, r, t, s, lam, n_par, params)
    mu = 1e-4
    h = np.empty((7, 7))
    rhs = np.empty(7)
    a = np.empty((7, 7))
    step = np.empty(7)
    jac = np.empty(7)
    je = np.empty((3, 7))
    dr = np.empty((3, 3))
    rc = np.empty((3, 3))
    tc = np.empty(3)
    moved = False
    for _ in range(max(1, iterations)):
        w, d, nrm, grad, weight, e, m, wn, ok = bufs[cur]
        used = 0
        h[:, :] = 0.0
        rhs[:] = 0.0
        for i in range(n):
            if not ok[i]:
                continue
            used += 1
            w0, w1, w2 = w[i, 0], w[i, 1], w[i, 2]
            n0, n1, n2 = nrm[i, 0], nrm[i, 1], nrm[i, 2]
            # dw = J_w delta for delta = (dtheta, dt, ds): -[w]x dtheta + dt + w ds;
            # the distance's row n . J_w
            jac[0], jac[1], jac[2] = w1 * n2 - w2 * n1, w2 * n0 - w0 * n2, w0 * n1 - w1 * n0
            jac[3], jac[4], jac[5] = n0, n1, n2
            jac[6] = n0 * w0 + n1 * w1 + n2 * w2
            wi, di = weight[i], d[i]
            for p in range(n_par):
                rhs[p] += wi * jac[p] * di
                for q in range(n_par):
                    h[p, q] += wi * jac[p] * jac[q]
            if use_normals:
                # e = R_G m - n(w): de = -[m]x dtheta - S J_w delta, S = dn/dx (row-major)
                g = grad[i]
                m0, m1, m2 = m[i, 0], m[i, 1], m[i, 2]
                for b in range(3):
                    sb0, sb1, sb2 = g[3 * b], g[3 * b + 1], g[3 * b + 2]
                    # (S [w]x) row b, minus [m]x row b
                    je[b, 0] = sb1 * w2 - sb2 * w1
                    je[b, 1] = sb2 * w0 - sb0 * w2
                    je[b, 2] = sb0 * w1 - sb1 * w0
                    je[b, 3], je[b, 4], je[b, 5] = -sb0, -sb1, -sb2
                    je[b, 6] = -(sb0 * w0 + sb1 * w1 + sb2 * w2)
                je[0, 1] += m2
                je[0, 2] -= m1
                je[1, 0] -= m2
                je[1, 2] += m0
                je[2, 0] += m1
                je[2, 1] -= m0
                wni = wn[i]
                for b in range(3):
                    eb = e[i, b]
                    for p in range(n_par):
                        rhs[p] += wni * je[b, p] * eb
                        for q in range(n_par):
                            h[p, q] += wni * je[b, p] * je[b, q]
        if used == 0:
            break
        _log_pose(r, t, s, params)
        for p in range(n_par):
            h[p, p] += lam[p]
            rhs[p] = -(rhs[p] + lam[p] * params[p])
        improved = False
        biggest = 0.0
        for _ in range(3):
            for p in range(n_par):
                for q in range(n_par):
                    a[p, q] = h[p, q]
                a[p, p] += mu * h[p, p]
                step[p] = rhs[p]
            if not _solve_in_place(a, step, n_par):
                break
            for p in range(n_par, 7):
                step[p] = 0.0
            biggest = 0.0
            for p in range(7):
                biggest = max(biggest, abs(step[p]))
            # _apply_update: w -> (1 + ds) R(dtheta) w + dt after the current pose
            _rotvec_to_matrix(step[0], step[1], step[2], dr)
            grow = math.exp(step[6])
            for i in range(3):
                for j in range(3):
                    rc[i, j] = dr[i, 0] * r[0, j] + dr[i, 1] * r[1, j] + dr[i, 2] * r[2, j]
                tc[i] = grow * (dr[i, 0] * t[0] + dr[i, 1] * t[1] + dr[i, 2] * t[2]) + step[3 + i]
            sc = s * grow
            cw, cd, cnrm, cgrad, cweight, ce, cm, cwn, cok = bufs[cand]
            cdata = _fit_evaluate(
                points,
                sigmas,
                normals,
                nsigmas,
                use_normals,
                rc,
                tc,
                sc,
                huber,
                normal_huber,
                box_lo,
                box_hi,
                left,
                right,
                start,
                count,
                order,
                tri,
                cn,
                row,
                cw,
                cd,
                cnrm,
                cgrad,
                cweight,
                ce,
                cm,
                cwn,
                cok,
            )
            new_cost = _with_prior(cdata, rc, tc, sc, lam, n_par, params)
            if new_cost < cost:
                r[:, :] = rc
                t[:] = tc
                s = sc
                cost, data = new_cost, cdata
                cur, cand = cand, cur
                moved = True
                mu = max(mu / 3.0, 1e-7)
                improved = True
                break
            mu *= 10.0
        if not improved or biggest < 1e-12:
            break
    costs[1] = data
    _, d, _, _, _, _, _, _, ok = bufs[cur]
    acc, used = 0.0, 0
    for i in range(n):
        if ok[i]:
            acc += d[i] * d[i]
            used += 1
    out_r[:, :] = r
    out_t[:] = t
    return s, (math.sqrt(acc / used) if used else np.inf), moved


def _fit_arrays(
    points: np.ndarray,
    sigma: float | np.ndarray,
    normals: np.ndarray | None,
    normal_sigma: float | np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The kernels' contiguous float arrays: points, sigmas, normals (zeros if None),
    normal sigmas."""
    pts = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    n = pts.shape[0]
    sig = np.ascontiguousarray(np.broadcast_to(np.asarray(sigma, np.float64), (n,)))
    nsig = np.ascontiguousarray(np.broadcast_to(np.asarray(normal_sigma, np.float64), (n,)))
    nrm = np.zeros((n, 3)) if normals is None else np.ascontiguousarray(normals, np.float64)
    return pts, sig, nrm, nsig


def _mesh_arrays(mesh: ContactMesh) -> tuple:
    t = mesh.tree
    return (
        t.box_lo, t.box_hi, t.left, t.right, t.start, t.count, t.order, t.triangles,
        mesh.corner_normals,
    )  # fmt: skip


def _limit(huber: float | None) -> float:
    return math.inf if huber is None else float(huber)


def similarity_cost(
    mesh: ContactMesh,
    points: np.ndarray,
    g: Similarity,
    sigma: float | np.ndarray,
    huber: float | None = None,
    normals: np.ndarray | None = None,
    normal_sigma: float | np.ndarray = 0.02,
    normal_huber: float | None = 0.2,
) -> float:
    """The data part of :func:`fit_similarity`'s cost (no prior) at ``g``: a chi-square
    statistic when the sigmas are the residuals' real standard deviations."""
    pts, sig, nrm, nsig = _fit_arrays(points, sigma, normals, normal_sigma)
    n = pts.shape[0]
    bufs = (
        np.empty((n, 3)), np.empty(n), np.empty((n, 3)), np.empty((n, 9)), np.empty(n),
        np.empty((n, 3)), np.empty((n, 3)), np.empty(n), np.zeros(n, np.bool_),
    )  # fmt: skip
    return float(
        _fit_evaluate(
            pts,
            sig,
            nrm,
            nsig,
            normals is not None,
            np.ascontiguousarray(g.rotation, np.float64),
            np.ascontiguousarray(g.translation, np.float64),
            float(g.scale),
            _limit(huber),
            _limit(normal_huber),
            *_mesh_arrays(mesh),
            np.empty(ROW),
            *bufs,
        )  # fmt: skip
    )


def fit_similarity(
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
    """Similarity ``G`` that puts ``points (n, 3)`` onto the surface of ``mesh`` (local units).

    Minimises, by Levenberg-Marquardt (a step is kept only if it lowers the cost),

        sum_i rho(dist(G p_i, M) / sigma_i)                 point-to-plane
      + sum_i rho(|R_G m_i - n_M(G p_i)| / normal_sigma_i)   measured normals m_i
      + |log G / prior|^2

    with ``rho`` quadratic, linear beyond the Huber limits, ``dist`` the signed
    distance to the mesh (re-projected at every step) and ``n_M`` its normal
    there. The normal term is what makes one contact informative on a curved
    surface (where a sphere is, not only how far along one normal); its
    Jacobian uses the mesh's normal gradient (a discrete shape operator).
    ``prior`` is (translation, rotation in radians, relative scale): the prior
    standard deviations of ``G`` around the identity; ``sigma`` and
    ``normal_sigma`` a number or one per point. Returns ``G`` and the RMS
    distance residual; ``data_costs``, if given, gets the data part of the cost
    (:func:`similarity_cost`, the same value) at ``start`` and at ``G`` appended.

    One compiled call (:func:`_fit_kernel`): the step is the damped Gauss-Newton one,
    ``(H + mu diag H) delta = -g``, up to 3 damping increases per iteration, stopping
    when no step lowers the cost or the step is below 1e-12.
    """
    pts, sig, nrm, nsig = _fit_arrays(points, sigma, normals, normal_sigma)
    sig_t, sig_r, sig_s = prior
    lam = np.array([1 / sig_r**2] * 3 + [1 / sig_t**2] * 3 + [1 / sig_s**2 if scale else 0.0])
    out_r, out_t, costs = np.empty((3, 3)), np.empty(3), np.empty(2)
    s, rms, moved = _fit_kernel(
        pts, sig, nrm, nsig, normals is not None,
        np.ascontiguousarray(start.rotation, np.float64),
        np.ascontiguousarray(start.translation, np.float64), float(start.scale),
        lam, 7 if scale else 6, int(iterations), _limit(huber), _limit(normal_huber),
        *_mesh_arrays(mesh), out_r, out_t, costs,
    )  # fmt: skip
    if data_costs is not None:
        data_costs += [float(costs[0]), float(costs[1])]
    if not moved:
        return start, float(rms)  # no step was kept: the start itself (ObjectEstimator.fit)
    return Similarity(out_r, out_t, float(s)), float(rms)


def warm_kernels(mesh: ContactMesh, config: EstimatorConfig, radius: float) -> None:
    """Load the estimator's compiled kernels (the contact observation, the pose fit with and
    without normals, the cost) with the argument types :class:`ObjectEstimator` gives them,
    on a throwaway estimator over ``mesh``: on a cold numba cache the fit alone compiles for
    about 10 s, which inside a live site's first contact silenced it for seconds (the
    operator re-joined). Changes nothing but numba's caches; cheap once they are warm."""
    points, normals = surface_probes(mesh, 8)
    n = points.shape[0]
    sigma, normal_sigma = np.full(n, 1e-3), np.full(n, 0.02)
    prior = (config.prior_translation_m, config.prior_rotation_rad, config.prior_scale)
    for fit_normals in (normals, None):
        fit_similarity(mesh, points, Similarity(), sigma, prior, 1, 1e-3, True, fit_normals,
                       normal_sigma)  # fmt: skip
        similarity_cost(mesh, points, Similarity(), sigma, 1e-3, fit_normals, normal_sigma)
    throwaway = ObjectEstimator(mesh, Similarity(), 1000.0, radius, config)
    reading = ContactReading(0.0, np.asarray(points[0], float), np.asarray(normals[0], float),
                             1.0, 0.0, 0)  # fmt: skip
    throwaway.observe(reading)


def surface_probes(mesh: ContactMesh, count: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``count`` local points spread over the mesh (triangle corners, in face order)
    and their unit normals: ``(k, 3)``, ``(k, 3)``."""
    corners = mesh.tree.triangles.reshape(-1, 3)
    normals = mesh.corner_normals.reshape(-1, 3)
    idx = np.unique(np.linspace(0, corners.shape[0] - 1, min(count, corners.shape[0])).astype(int))
    return corners[idx].copy(), normals[idx].copy()


def surface_shift(a: Similarity, b: Similarity, probes: tuple[np.ndarray, np.ndarray]) -> float:
    """Largest *normal* displacement (outer units) of the probed surface points from pose
    ``a`` to pose ``b``: how far the surface moves where it can be felt (sliding a
    surface along itself, e.g. turning a sphere about its centre, moves it by 0)."""
    pts, nrm = probes
    return placed_shift(a.apply(pts), a.apply_direction(nrm), b.apply(pts))


def placed_shift(points_a: np.ndarray, normals_a: np.ndarray, points_b: np.ndarray) -> float:
    """:func:`surface_shift` of probes already placed: ``points_a``, ``normals_a (k, 3)``
    by pose ``a``, ``points_b`` by pose ``b``."""
    return float(np.max(np.abs(np.einsum("ij,ij->i", points_b - points_a, normals_a))))


#: columns of a kept pose-fit sample (ObjectEstimator): tool centre (3, perceived local
#: units), measured outward unit normal (3, perceived local frame), force (N), rate (m/s)
_SAMPLE_COLUMNS = 8


class ObjectEstimator:
    """Estimates of one object's pose, scale and stiffness (see module docstring).

    Parameters
    ----------
    mesh : ContactMesh of the *published* (believed) surfaces in local units
    perceived : Similarity, T_perceived (local -> site metres) at the start
    stiffness : published stiffness, N/m (the RLS starts there)
    radius : tool radius, m
    model_sigma : standard deviation of the published surface's own shape error
        (perception's control-point noise), local units; 0 for an exact shape
    correlation : the distance over which that shape error is correlated (the
        control-point spacing), local units
    """

    def __init__(
        self,
        mesh: ContactMesh,
        perceived: Similarity,
        stiffness: float,
        radius: float,
        config: EstimatorConfig,
        model_sigma: float = 0.0,
        correlation: float = 1.0,
    ) -> None:
        if not (math.isfinite(model_sigma) and model_sigma >= 0):
            raise ValueError(f"model_sigma: must be a finite number >= 0, got {model_sigma!r}")
        if not (math.isfinite(correlation) and correlation > 0):
            raise ValueError(f"correlation: must be a finite number > 0, got {correlation!r}")
        self.mesh = mesh
        self.model_sigma = float(model_sigma)
        self.correlation = float(correlation)
        self.perceived = perceived
        self.radius = radius
        self.config = config
        self.rls = StiffnessRLS(stiffness, config.forgetting)
        self.g = Similarity()  # the latest fit: perceived local -> published-surface local
        self.accepted = Similarity()  # the latest fit that passed the gate (what is published)
        self.verdict: str | None = None  # the latest fit's: "accepted", "residual", "chance"
        self.fit_residual_m: float | None = None  # the latest fit's RMS residual
        # the kept samples, a FIFO of max_samples rows in a ring (see _observe)
        self._ring = np.empty((max(1, config.max_samples), _SAMPLE_COLUMNS))
        self._obs = np.zeros(_OBS_STATE)  # the observation state (_observe)
        ob = self._obs
        ob[_OSTART] = ob[_OSAMPLE_TOOL] = math.nan
        ob[_OLAST_AT] = ob[_OSAMPLE_AT] = -math.inf
        self._obs_config = np.array([getattr(config, name) for name in _OBS_CONFIG], float)
        self._last_tool: np.ndarray | None = None
        self.residual_m: float | None = None  # RMS residual of the accepted fit, m
        self._estimate: Similarity | None = None
        self.trusted_stiffness: float | None = None  # the last stiffness that was ready
        self._row = np.empty(ROW)
        self._placement: tuple | None = None  # see placement
        self._frame_of: Similarity | None = None  # see _perceived_frame
        self._frame: tuple[np.ndarray, np.ndarray] = (np.eye(3), np.zeros(3))
        self.probes = surface_probes(mesh)

    # -- the estimate ------------------------------------------------------------
    def estimate(self) -> Similarity:
        """T_est (local -> site metres) = T_perceived ∘ G^-1, G the accepted fit."""
        if self._estimate is None:
            self._estimate = self.perceived.compose(self.accepted.inverse())
        return self._estimate

    def set_perceived(self, perceived: Similarity) -> None:
        """The perceived pose moved (a free object tracked by perception)."""
        self.perceived = perceived
        self._estimate = None

    def placement(self) -> tuple:
        """The estimate as kernel arguments, and its bounding sphere (cached per estimate):
        ``(estimate, rotation (9,), translation (3,), scale, (cx, cy, cz), radius)``."""
        est = self.estimate()
        placed = self._placement
        if placed is None or placed[0] is not est:
            rot = np.ascontiguousarray(est.rotation, float).reshape(9)
            trans = np.ascontiguousarray(est.translation, float)
            centre = tuple(est.apply(self.mesh.centre).tolist())
            radius = self.mesh.radius * est.scale
            placed = self._placement = (est, rot, trans, float(est.scale), centre, radius)
        return placed

    def near(self, p: np.ndarray, margin: float) -> bool:
        """Whether site point ``p`` is within ``margin`` (m) of the estimated bounding sphere."""
        _, _, _, _, (cx, cy, cz), radius = self.placement()
        x, y, z = p.tolist() if isinstance(p, np.ndarray) else p
        reach = radius + margin
        dx, dy, dz = x - cx, y - cy, z - cz
        return dx * dx + dy * dy + dz * dz <= reach * reach

    @property
    def stiffness(self) -> float:
        return self.rls.stiffness

    @property
    def stiffness_ready(self) -> bool:
        """Enough informative samples, a positive slope, and a small standard error."""
        c, rls = self.config, self.rls
        k = rls.stiffness
        return (
            rls.samples >= c.min_rls_samples
            and rls.excitation >= c.min_excitation_m
            and MIN_STIFFNESS <= k <= MAX_STIFFNESS
            and rls.stiffness_std <= c.max_stiffness_std * k
        )

    @property
    def pose_ready(self) -> bool:
        return self.total_samples >= self.config.min_fit_samples and self.residual_m is not None

    # -- measurements ----------------------------------------------------------------
    def _surface(self, p: np.ndarray) -> tuple[float, float, float, float]:
        _, rot, trans, scale, _, _ = self.placement()
        t = self.mesh.tree
        return _surface_near(
            p, rot, trans, scale, t.box_lo, t.box_hi, t.left, t.right, t.start, t.count,
            t.order, t.triangles, self.mesh.corner_normals, self._row,
        )  # fmt: skip

    def signed_distance(self, p: np.ndarray) -> float:
        """Signed distance (m) of site point ``p`` to the currently estimated surface."""
        return self._surface(np.asarray(p, float))[0]

    def surface_near(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """Signed distance (m) of site point ``p`` to the estimated surface and the outward
        unit normal (site frame) at its closest point."""
        d, nx, ny, nz = self._surface(np.asarray(p, float))
        return d, np.array((nx, ny, nz))

    def _perceived_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """T_perceived's rotation and translation as contiguous float64 arrays (cached)."""
        per = self.perceived
        if self._frame_of is not per:
            self._frame_of = per
            self._frame = (
                np.ascontiguousarray(per.rotation, np.float64),
                np.ascontiguousarray(per.translation, np.float64),
            )
        return self._frame

    # the sample counts (the observation state's)
    kept_samples = property(lambda self: int(self._obs[_OKEPT]))
    total_samples = property(lambda self: int(self._obs[_OTOTAL]))

    @property
    def new_samples(self) -> int:
        return int(self._obs[_ONEW])

    @new_samples.setter
    def new_samples(self, n: int) -> None:
        self._obs[_ONEW] = n

    def observe(self, reading: ContactReading) -> None:
        """Use one contact reading of this object: the stiffness RLS on the penetration
        since its contact episode began, and a pose-fit sample every ``sample_spacing_m``
        of travel or ``sample_interval_s`` (one compiled call, :func:`_observe`).

        An episode ends after ``episode_gap_s`` without contact or ``episode_travel_m`` of
        sliding (a new intercept). The penetration change is the tool's motion along the
        measured normal, relative to the object, summed step by step (midpoint normal:
        exact to third order): sliding along a curved surface adds nothing (a single
        projection of the whole travel would), a pushed object moving away is no
        penetration, and no model surface enters (a wrong, tilted one would scale the
        slope by a cosine and couple stiffness to the pose estimate). The tool and the
        normal are taken into the object's perceived frame first: a free object may move.
        """
        rot, trans = self._perceived_frame()
        rls = self.rls
        _observe(
            self._obs, self._obs_config, rot, trans, float(self.perceived.scale),
            float(reading.time_s), reading.tool, reading.normal, float(reading.force),
            float(reading.speed), rls.theta, rls.P, rls.state, self._ring,
        )  # fmt: skip
        if reading.force >= self.config.min_force_n:
            self._last_tool = reading.tool

    def fit(self) -> bool:
        """Refit the pose from the kept samples if there are new ones; True if it ran."""
        cfg = self.config
        # the surface points need the penetration f / k: no pose fit before k is known
        # (afterwards the last trusted value stands in while the RLS is uncertain)
        if self.stiffness_ready:
            self.trusted_stiffness = self.rls.stiffness
        if self.trusted_stiffness is None:
            return False
        if self.new_samples == 0 or self.kept_samples < cfg.min_fit_samples:
            return False
        self.new_samples = 0
        k = self.trusted_stiffness
        scale = self.perceived.scale  # metres per perceived-local unit
        # at most fit_points samples, spread evenly over the kept ones (the newest included),
        # newest first
        n_kept = self.kept_samples
        stride = max(1, math.ceil(n_kept / cfg.fit_points))
        ring = self._ring
        order = np.arange(n_kept - 1, -1, -stride)  # 0 = the oldest
        rows = ring[(int(self._obs[_ORING]) + order) % ring.shape[0]]
        tools = rows[:, 0:3]
        normals = rows[:, 3:6]
        forces = rows[:, 6]
        rates = rows[:, 7]
        b = max(self.rls.damping, 0.0)
        depth = np.clip((forces - b * rates) / max(k, 1e-9), 0.0, None)
        points = tools - ((self.radius - depth) / scale)[:, None] * normals
        sigma, normal_sigma = self.sigmas(points, depth)
        prior = (
            cfg.prior_translation_m / scale,
            cfg.prior_rotation_rad,
            cfg.prior_scale,
        )
        huber = cfg.huber_m / scale
        fit_normals = normals if cfg.use_normals else None
        start = self.g
        costs: list[float] = []
        self.g, rms = fit_similarity(
            self.mesh,
            points,
            start,
            sigma,
            prior,
            cfg.fit_iterations,
            huber,
            cfg.estimate_scale,
            fit_normals,
            normal_sigma,
            data_costs=costs,
        )
        self.fit_residual_m = rms * scale / self.g.scale
        # the gate: a fit is published only if it explains the contacts, and explains
        # them better than the accepted pose by more than chance (noise, shape error) would
        # (the fit computed the costs at its start, often the accepted pose, and its end)
        if self.accepted is start:
            accepted_cost = costs[0]
        else:
            args = (huber, fit_normals, normal_sigma)
            accepted_cost = similarity_cost(self.mesh, points, self.accepted, sigma, *args)
        drop = accepted_cost - costs[1]
        if self.fit_residual_m > cfg.max_residual_m:
            self.verdict = "residual"
        elif drop <= chance_drop(cfg.significance, 7 if cfg.estimate_scale else 6):
            self.verdict = "chance"
        else:
            self.verdict = "accepted"
            self.accepted = self.g
            self.residual_m = self.fit_residual_m
            self._estimate = None
        return True

    def sigmas(self, points: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Standard deviations of the distance (local units) and normal (rad) residuals of
        the surface points ``points (n, 3)`` (local) at penetrations ``depth (n,)`` (m).

        Distance: measurement noise, and a relative stiffness error ``e`` moving a point
        by ``e * depth`` (deep samples count less). Shape error of the published surface
        (``model_sigma``) is the same for every contact within ``correlation`` of each
        other: ``m`` samples of one place carry one observation of it, not ``m``, so each
        gets ``m * model_sigma^2`` (``m`` a Gaussian-kernel count of its neighbours), and
        the normals ``m * (model_sigma / correlation)^2``. Without that, many contacts on
        a few bumps of a noisy surface look like overwhelming evidence for a pose that
        fits the bumps.
        """
        cfg = self.config
        scale = self.perceived.scale
        var = (cfg.measurement_sigma_m**2 + (cfg.stiffness_sigma * depth) ** 2) / scale**2
        nvar = np.full(points.shape[0], cfg.normal_sigma_rad**2)
        if self.model_sigma > 0:
            d2 = np.sum((points[:, None, :] - points[None, :, :]) ** 2, axis=2)
            m = np.sum(np.exp(-0.5 * d2 / self.correlation**2), axis=1)
            var = var + m * self.model_sigma**2
            nvar = nvar + m * (self.model_sigma / self.correlation) ** 2
        return np.sqrt(var), np.sqrt(nvar)


@functools.lru_cache(maxsize=64)  # a handful of (probability, parameters) pairs per run
def chance_drop(probability: float, parameters: int) -> float:
    """The cost drop a fit of ``parameters`` parameters exceeds by chance with ``probability``
    when the old pose is right: the chi-square quantile (cost = sum of squared normalised
    residuals, so the drop of a least-squares fit is chi-square with that many degrees of
    freedom, Wilks)."""
    return float(chi2.isf(probability, parameters))


@dataclass
class Published:
    """What was last published for an object (site frame)."""

    pose: Similarity
    stiffness: float


class CorrectionPolicy:
    """Deadband + settled refinement (see module docstring)."""

    def __init__(self, config: EstimatorConfig, probes: tuple[np.ndarray, np.ndarray]) -> None:
        self.config = config
        self.probes = probes  # surface points and normals (local), see surface_shift
        self.history: deque[tuple[float, Similarity, float]] = deque()
        # the probes placed by recent poses (id -> pose, points, normals): decide compares
        # the same few poses many times; surface_shift's arithmetic on cached operands
        self._placed: dict[int, tuple[Similarity, np.ndarray, np.ndarray]] = {}

    def _probes_at(self, pose: Similarity) -> tuple[np.ndarray, np.ndarray]:
        hit = self._placed.get(id(pose))
        if hit is None or hit[0] is not pose:
            if len(self._placed) > 32:
                self._placed.clear()
            pts, nrm = self.probes
            hit = (pose, pose.apply(pts), pose.apply_direction(nrm))
            self._placed[id(pose)] = hit
        return hit[1], hit[2]

    def _shift(self, a: Similarity, b: Similarity) -> float:
        """:func:`surface_shift` ``(a, b, probes)``, from cached placements (0 for one pose
        with itself, what the arithmetic gives: the usual case between fits)."""
        if a is b:
            return 0.0
        pa, na = self._probes_at(a)
        return placed_shift(pa, na, self._probes_at(b)[0])

    def _differs(self, a: Similarity, ka: float, b: Similarity, kb: float, fraction: float) -> bool:
        cfg = self.config
        moved = self._shift(a, b)
        dk = abs(ka - kb) / max(kb, 1e-9)
        return moved >= fraction * cfg.deadband_m or dk >= fraction * cfg.deadband_stiffness

    def decide(
        self, now: float, published: Published, pose: Similarity, stiffness: float
    ) -> str | None:
        """``"deadband"``, ``"settled"`` or None (nothing to send)."""
        cfg = self.config
        self.history.append((now, pose, stiffness))
        while len(self.history) > 2 and self.history[1][0] <= now - cfg.settle_s:
            self.history.popleft()
        if self._differs(pose, stiffness, published.pose, published.stiffness, 1.0):
            return "deadband"
        t0, p0, k0 = self.history[0]
        if now - t0 >= cfg.settle_s and not self._differs(pose, stiffness, p0, k0, 0.1):
            if self._differs(
                pose, stiffness, published.pose, published.stiffness, cfg.settle_fraction
            ):
                return "settled"
        return None


__all__ = [
    "CorrectionPolicy",
    "EstimatorConfig",
    "ObjectEstimator",
    "Published",
    "StiffnessRLS",
    "PLACED_COLUMNS",
    "chance_drop",
    "nearest_estimate",
    "placed_shift",
    "placement_row",
    "fit_similarity",
    "similarity_cost",
    "surface_probes",
    "surface_shift",
]
