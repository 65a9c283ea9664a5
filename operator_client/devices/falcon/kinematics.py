"""Kinematics of the Novint Falcon: Stamper's delta mechanism, plain numba kernels.

Sources (``shared/research/haptics.md`` §2): R. E. Stamper, *A Three Degree of
Freedom Parallel Manipulator with Only Translational Degrees of Freedom*, PhD
thesis, Univ. of Maryland, 1997 (ch. 3-4), with the Falcon's measurements from
libnifalcon's ``FalconGeometry.h``.

Frames
------
*Mechanism frame* (libnifalcon's): x to the user's right, y up, z out of the
device towards the user, metres. *Device frame* (the haptic loop's,
:mod:`operator_client.devices.base`): workspace centre at the origin, x right,
y away from the user, z up. :func:`mechanism_to_device` /
:func:`device_to_mechanism` convert points, :data:`DEVICE_FROM_MECHANISM`
rotates vectors (forces, velocities).

Each leg ``i`` (angle ``phi_i`` about z) sees the end effector at
``(u, v, w) = Rz(-phi_i) p - (r, s, 0)``. With ``A = d + e + b sin(t3)`` the
leg's closed chain is (Stamper eq. 3.1-3.9)::

    u = a cos(t1) - c + A cos(t2)
    v = b cos(t3) - f
    w = a sin(t1) + A sin(t2)

``t1`` is the actuated (motor) angle, ``t2`` the knee, ``t3`` the parallelogram.

Guarantees
----------
* :func:`inverse_kinematics` is closed form: ``t3 = acos((v + f) / b)`` (the
  "+" branch), ``t1 = 2 atan(t)`` with ``t`` the smaller root of
  ``l2 t^2 + l1 t + l0 = 0`` (the Falcon's elbow-out branch), ``t2`` from the
  u equation. NaN outside the reachable set.
* :func:`angle_jacobian` is Stamper's eq. 4.12: ``dt1_i/dp = jF_i / jI_i`` with
  ``jF_i = [cos t2 sin t3 cos phi - cos t3 sin phi,
  cos t3 cos phi + cos t2 sin t3 sin phi, sin t2 sin t3]`` and
  ``jI_i = a sin(t2 - t1) sin t3`` (exact, derived from the chain above; the
  z entry is ``sin t2 sin t3``, not libnifalcon's ``sin^2 t2``, which is
  13-19 % off). :func:`jacobian` is its inverse ``dp/dt1`` (m/rad).
* :func:`forward_kinematics` is a full Newton iteration on ``IK(p) = theta``
  with the exact Jacobian (quadratic convergence; the step is halved only if
  the residual grows), warm-started from the previous solution, stopping when
  the step is below ``tol`` (default 1e-12 m); 2 iterations suffice when
  tracking at 1 kHz. libnifalcon's 0.5 gain and 0.01 rad stop (which lag
  ~0.2 mm at 0.2 m/s) are not used.
* Forces: ``tau = J^T F`` (virtual work, N*m at the arm), and the motor word
  is ``-10000 * tau`` (libnifalcon's scale, matched to Novint's driver),
  scaled down as a whole (direction kept) so no word exceeds
  :data:`MAX_MOTOR_WORD` = 4095 (libnifalcon does not clamp and would wrap
  the 16-bit word).
* Encoders: ``t1 = 35 deg + count * 360 / (1280 * 0.110 / 0.01425) deg``
  (1280 counts per motor revolution, 7.72:1 capstan: 0.036435 deg/count).

All kernels are ``numba.njit(cache=True, nogil=True)``; the public wrappers
take and return numpy arrays.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# -- geometry (FalconGeometry.h, metres) ---------------------------------------------
A = 0.060  # leg base to knee (thigh, actuated)
B = 0.1025  # parallelogram (shin) side
C = 0.01443  # shin joint to end-effector centre, u
D = 0.01125  # shin to end-effector joint
E = D  # knee to shin joint
F = -0.025  # shin joint to end-effector centre, v
R = 0.0400  # frame origin to leg base, u
S = -0.02309  # frame origin to leg base, v
#: leg angles about z: 105, -15, -135 deg (a 15 deg offset from the desk plane)
PHI = np.radians([105.0, -15.0, -135.0])
COS_PHI = np.cos(PHI)
SIN_PHI = np.sin(PHI)

# -- encoders --------------------------------------------------------------------------
COUNTS_PER_MOTOR_REV = 1280  # 320 slots, quadrature x4
CAPSTAN_RATIO = 0.110 / 0.01425  # arm drum / motor shaft diameter, 7.719
RAD_PER_COUNT = 2 * math.pi / (COUNTS_PER_MOTOR_REV * CAPSTAN_RATIO)
THETA_OFFSET = math.radians(35.0)  # arm angle at encoder count 0 (after homing)

# -- forces -----------------------------------------------------------------------------
WORDS_PER_NM = 10000.0  # motor word = -WORDS_PER_NM * tau
MAX_MOTOR_WORD = 4095

# -- frames -----------------------------------------------------------------------------
#: Workspace centre in the mechanism frame (m): the middle of the reach along
#: the device's axis (z 0.075 ... 0.175 m at x = y = 0).
WORKSPACE_CENTRE = np.array([0.0, 0.0, 0.125])
#: Rows: device x, y, z in mechanism coordinates (x right, -z away, y up).
DEVICE_FROM_MECHANISM = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
#: Falcon's workspace radius (CHAI3D's figure), m.
WORKSPACE_RADIUS = 0.04


def mechanism_to_device(p: np.ndarray) -> np.ndarray:
    """Points ``p (..., 3)`` m from the mechanism frame to the device frame."""
    return (np.asarray(p, dtype=np.float64) - WORKSPACE_CENTRE) @ DEVICE_FROM_MECHANISM.T


def device_to_mechanism(p: np.ndarray) -> np.ndarray:
    """Points ``p (..., 3)`` m from the device frame to the mechanism frame."""
    return np.asarray(p, dtype=np.float64) @ DEVICE_FROM_MECHANISM + WORKSPACE_CENTRE


# -- kernels -----------------------------------------------------------------------------


@nb.njit(cache=True, nogil=True)
def _ik(p, angles):  # pragma: no cover - compiled
    """Closed-form IK of the three legs into ``angles (3, 3)`` rows (t1, t2, t3); ok flag."""
    ok = True
    k = (D + E) * (D + E)
    for i in range(3):
        cp, sp = COS_PHI[i], SIN_PHI[i]
        u = cp * p[0] + sp * p[1] - R
        v = -sp * p[0] + cp * p[1] - S
        w = p[2]
        q = (v + F) / B
        if not (-1.0 <= q <= 1.0):
            ok = False
            angles[i, 0] = angles[i, 1] = angles[i, 2] = np.nan
            continue
        t3 = math.acos(q)
        s3 = math.sin(t3)
        rest = k + B * B * s3 * s3 + 2.0 * B * (D + E) * s3  # (d + e + b sin t3)^2
        common = w * w + u * u + 2.0 * C * u + A * A + C * C - rest
        l0 = common - 2.0 * A * u - 2.0 * A * C
        l1 = -4.0 * A * w
        l2 = common + 2.0 * A * u + 2.0 * A * C
        disc = l1 * l1 - 4.0 * l0 * l2
        if disc < 0.0 or l2 == 0.0:
            ok = False
            angles[i, 0] = angles[i, 1] = angles[i, 2] = np.nan
            continue
        t = (-l1 - math.sqrt(disc)) / (2.0 * l2)
        t1 = 2.0 * math.atan(t)
        big = D + E + B * s3
        q2 = (u - A * math.cos(t1) + C) / big
        if q2 > 1.0:
            q2 = 1.0
        elif q2 < -1.0:
            q2 = -1.0
        t2 = math.acos(q2)
        # acos gives t2 in [0, pi]: take the sign that satisfies the w equation
        if abs(A * math.sin(t1) + big * math.sin(t2) - w) > abs(
            A * math.sin(t1) - big * math.sin(t2) - w
        ):
            t2 = -t2
        angles[i, 0] = t1
        angles[i, 1] = t2
        angles[i, 2] = t3
    return ok


@nb.njit(cache=True, nogil=True)
def _angle_jacobian(angles, m):  # pragma: no cover - compiled
    """``m (3, 3)`` = d t1 / d p (rad/m), Stamper eq. 4.12, from the leg angles."""
    for i in range(3):
        t1, t2, t3 = angles[i, 0], angles[i, 1], angles[i, 2]
        c2, s2 = math.cos(t2), math.sin(t2)
        c3, s3 = math.cos(t3), math.sin(t3)
        cp, sp = COS_PHI[i], SIN_PHI[i]
        ji = A * math.sin(t2 - t1) * s3
        m[i, 0] = (c2 * s3 * cp - c3 * sp) / ji
        m[i, 1] = (c3 * cp + c2 * s3 * sp) / ji
        m[i, 2] = s2 * s3 / ji


@nb.njit(cache=True, nogil=True)
def _inv3(m, out):  # pragma: no cover - compiled
    """3x3 inverse by cofactors into ``out``; returns the determinant (0: singular)."""
    a, b, c = m[0, 0], m[0, 1], m[0, 2]
    d, e, f = m[1, 0], m[1, 1], m[1, 2]
    g, h, k = m[2, 0], m[2, 1], m[2, 2]
    co0 = e * k - f * h
    co1 = f * g - d * k
    co2 = d * h - e * g
    det = a * co0 + b * co1 + c * co2
    if det == 0.0 or not math.isfinite(det):
        return 0.0
    inv = 1.0 / det
    out[0, 0] = co0 * inv
    out[0, 1] = (c * h - b * k) * inv
    out[0, 2] = (b * f - c * e) * inv
    out[1, 0] = co1 * inv
    out[1, 1] = (a * k - c * g) * inv
    out[1, 2] = (c * d - a * f) * inv
    out[2, 0] = co2 * inv
    out[2, 1] = (b * g - a * h) * inv
    out[2, 2] = (a * e - b * d) * inv
    return det


@nb.njit(cache=True, nogil=True)
def _fk(theta, p, jac, tol, max_iter):  # pragma: no cover - compiled
    """Newton on IK(p) = theta from the guess in ``p`` (updated in place).

    ``jac (3, 3)`` receives dp/dtheta at the solution. Returns the iteration
    count, negative if it did not converge (``p`` then holds the best estimate).
    """
    angles = np.empty((3, 3))
    m = np.empty((3, 3))
    step = np.empty(3)
    trial = np.empty(3)
    if not _ik(p, angles):
        return -1
    _angle_jacobian(angles, m)
    if _inv3(m, jac) == 0.0:
        return -1
    err = 0.0
    for j in range(3):
        err += (theta[j] - angles[j, 0]) ** 2
    for it in range(1, max_iter + 1):
        for j in range(3):
            step[j] = 0.0
            for k in range(3):
                step[j] += jac[j, k] * (theta[k] - angles[k, 0])
        gain = 1.0
        accepted = False
        for _ in range(30):  # halve the step while the residual grows (far guesses only)
            for j in range(3):
                trial[j] = p[j] + gain * step[j]
            if _ik(trial, angles):
                new_err = 0.0
                for j in range(3):
                    new_err += (theta[j] - angles[j, 0]) ** 2
                if new_err <= err or new_err < 1e-30:
                    accepted = True
                    break
            gain *= 0.5
        if not accepted:
            return -it
        size = 0.0
        for j in range(3):
            size += (gain * step[j]) ** 2
            p[j] = trial[j]
        err = new_err
        _angle_jacobian(angles, m)
        if _inv3(m, jac) == 0.0:
            return -it
        if math.sqrt(size) < tol:
            return it
    return -max_iter


@nb.njit(cache=True, nogil=True)
def _torques(jac, force, tau):  # pragma: no cover - compiled
    """``tau = J^T F`` into ``tau (3,)``."""
    for j in range(3):
        tau[j] = jac[0, j] * force[0] + jac[1, j] * force[1] + jac[2, j] * force[2]


@nb.njit(cache=True, nogil=True)
def _motor_words(tau, words):  # pragma: no cover - compiled
    """Words ``-WORDS_PER_NM * tau``, all scaled so none exceeds MAX_MOTOR_WORD; scale used."""
    biggest = 0.0
    for j in range(3):
        v = abs(tau[j]) * WORDS_PER_NM
        if v > biggest:
            biggest = v
    scale = 1.0
    if biggest > MAX_MOTOR_WORD:
        scale = MAX_MOTOR_WORD / biggest
    for j in range(3):
        w = round(-WORDS_PER_NM * tau[j] * scale)
        if w > MAX_MOTOR_WORD:
            w = MAX_MOTOR_WORD
        elif w < -MAX_MOTOR_WORD:
            w = -MAX_MOTOR_WORD
        words[j] = w
    return scale


# -- public wrappers -------------------------------------------------------------------


def inverse_kinematics(p: np.ndarray) -> np.ndarray:
    """Actuated angles ``theta (3,)`` rad of the mechanism-frame point ``p (3,)`` m.

    NaN where ``p`` is out of reach (see module docstring for the branch).
    """
    angles = np.empty((3, 3))
    _ik(np.ascontiguousarray(p, dtype=np.float64), angles)
    return angles[:, 0].copy()


def leg_angles(p: np.ndarray) -> np.ndarray:
    """All joint angles ``(3, 3)`` rad, rows = legs, columns = (t1, t2, t3)."""
    angles = np.empty((3, 3))
    _ik(np.ascontiguousarray(p, dtype=np.float64), angles)
    return angles


def angle_jacobian(p: np.ndarray) -> np.ndarray:
    """``d theta / d p (3, 3)`` rad/m at ``p (3,)`` (Stamper eq. 4.12)."""
    angles = leg_angles(p)
    m = np.empty((3, 3))
    _angle_jacobian(angles, m)
    return m


def jacobian(p: np.ndarray) -> np.ndarray:
    """``J = d p / d theta (3, 3)`` m/rad at ``p (3,)``; raises ValueError if singular."""
    m = angle_jacobian(p)
    out = np.empty((3, 3))
    if _inv3(m, out) == 0.0:
        raise ValueError(f"jacobian: singular or unreachable at {p!r}")
    return out


def forward_kinematics(
    theta: np.ndarray,
    guess: np.ndarray | None = None,
    tol: float = 1e-12,
    max_iter: int = 50,
) -> tuple[np.ndarray, int]:
    """Position ``p (3,)`` m (mechanism frame) with ``IK(p) = theta (3,)`` rad.

    Newton from ``guess`` (default the workspace centre). Returns ``(p,
    iterations)``; raises ValueError if it does not converge.
    """
    p = np.array(WORKSPACE_CENTRE if guess is None else guess, dtype=np.float64)
    jac = np.empty((3, 3))
    it = _fk(np.ascontiguousarray(theta, dtype=np.float64), p, jac, tol, max_iter)
    if it < 0:
        raise ValueError(f"forward kinematics did not converge for theta={theta!r}")
    return p, it


def torques(p: np.ndarray, force: np.ndarray) -> np.ndarray:
    """Arm torques ``tau = J^T F (3,)`` N*m for ``force (3,)`` N at ``p (3,)`` (mechanism frame)."""
    tau = np.empty(3)
    _torques(jacobian(p), np.ascontiguousarray(force, dtype=np.float64), tau)
    return tau


def motor_words(tau: np.ndarray) -> np.ndarray:
    """Motor words ``(3,) int`` for torques ``tau (3,)`` N*m (``-10000 tau``, |word| <= 4095)."""
    words = np.empty(3, dtype=np.int64)
    _motor_words(np.ascontiguousarray(tau, dtype=np.float64), words)
    return words


def encoder_to_angle(counts: np.ndarray) -> np.ndarray:
    """Arm angles (rad) of homed encoder counts."""
    return THETA_OFFSET + np.asarray(counts, dtype=np.float64) * RAD_PER_COUNT


def angle_to_encoder(theta: np.ndarray) -> np.ndarray:
    """Nearest homed encoder counts (int) of arm angles (rad)."""
    return np.rint((np.asarray(theta, dtype=np.float64) - THETA_OFFSET) / RAD_PER_COUNT).astype(
        np.int64
    )


# -- the per-tick path of the device (one call each way) -----------------------------------


@nb.njit(cache=True, nogil=True)
def _encoders_to_device(counts, p, jac, out, tol, max_iter):  # pragma: no cover - compiled
    """Homed encoder ``counts (3,)`` -> device-frame position ``out (3,)`` m.

    ``p`` is the warm start and receives the mechanism-frame solution, ``jac``
    dp/dtheta there; returns the Newton iterations (< 0: did not converge,
    ``out`` untouched). Retries once from the workspace centre.
    """
    theta = np.empty(3)
    for j in range(3):
        theta[j] = THETA_OFFSET + counts[j] * RAD_PER_COUNT
    guess = p.copy()
    it = _fk(theta, p, jac, tol, max_iter)
    if it < 0:
        for j in range(3):
            p[j] = WORKSPACE_CENTRE[j]
        it = _fk(theta, p, jac, tol, max_iter)
        if it < 0:
            p[:] = guess
            return it
    for r in range(3):
        out[r] = 0.0
        for c in range(3):
            out[r] += DEVICE_FROM_MECHANISM[r, c] * (p[c] - WORKSPACE_CENTRE[c])
    return it


@nb.njit(cache=True, nogil=True)
def _device_force_to_words(jac, force, max_force, words):  # pragma: no cover - compiled
    """Device-frame ``force (3,)`` N (saturated to ``max_force``) -> motor ``words (3,)``.

    Returns the factor the words were scaled by to stay within +-4095 (1: none).
    """
    f = np.empty(3)
    for c in range(3):  # mechanism-frame force: DEVICE_FROM_MECHANISM^T @ force
        f[c] = (
            DEVICE_FROM_MECHANISM[0, c] * force[0]
            + DEVICE_FROM_MECHANISM[1, c] * force[1]
            + DEVICE_FROM_MECHANISM[2, c] * force[2]
        )
    mag = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    if mag > max_force:
        for c in range(3):
            f[c] *= max_force / mag
    tau = np.empty(3)
    _torques(jac, f, tau)
    return _motor_words(tau, words)
