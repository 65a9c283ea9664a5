"""Falcon kinematics against independent checks: the legs' chain equations, finite
differences of IK and FK, virtual work, and the research notes' figures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from operator_client.devices.falcon import kinematics as kin

RNG_SEED = 14


def workspace_points(n: int, radius: float = kin.WORKSPACE_RADIUS, seed: int = RNG_SEED):
    """``n`` points uniformly in the workspace ball (mechanism frame)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    r = radius * rng.random(n) ** (1 / 3)
    return kin.WORKSPACE_CENTRE + d * r[:, None]


def chain_position(angles: np.ndarray, leg: int) -> np.ndarray:
    """Where leg ``leg``'s closed chain puts the end effector (world frame), Stamper ch. 3."""
    t1, t2, t3 = angles[leg]
    big = kin.D + kin.E + kin.B * math.sin(t3)
    u = kin.A * math.cos(t1) - kin.C + big * math.cos(t2)
    v = kin.B * math.cos(t3) - kin.F
    w = kin.A * math.sin(t1) + big * math.sin(t2)
    # leg frame -> world: undo (u, v) = Rz(-phi) p - (r, s)
    phi = kin.PHI[leg]
    uu, vv = u + kin.R, v + kin.S
    return np.array(
        [math.cos(phi) * uu - math.sin(phi) * vv, math.sin(phi) * uu + math.cos(phi) * vv, w]
    )


def test_ik_satisfies_every_legs_chain_equations():
    # (0.05 m: beyond the 40 mm workspace, to the emulator's end stop)
    for p in workspace_points(300, radius=0.05):
        angles = kin.leg_angles(p)
        assert np.all(np.isfinite(angles))
        for leg in range(3):
            assert np.linalg.norm(chain_position(angles, leg) - p) < 1e-12


def test_ik_matches_the_research_notes_along_the_axis():
    # haptics.md 2.1: z = 0.075 -> 0.175 m as theta goes -18.3 -> 73.5 deg (x = y = 0)
    assert np.degrees(kin.inverse_kinematics([0, 0, 0.075])) == pytest.approx([-18.3] * 3, abs=0.05)
    assert np.degrees(kin.inverse_kinematics([0, 0, 0.175])) == pytest.approx([73.5] * 3, abs=0.05)


def test_ik_is_nan_out_of_reach():
    assert np.all(np.isnan(kin.inverse_kinematics([0.0, 0.0, 0.40])))


def test_fk_inverts_ik_to_a_nanometre_cold_and_warm():
    pts = workspace_points(300)
    for p in pts:
        theta = kin.inverse_kinematics(p)
        cold, it_cold = kin.forward_kinematics(theta)
        assert np.linalg.norm(cold - p) < 1e-9
        assert it_cold <= 8
        # warm start from 0.2 mm away (0.2 m/s at 1 kHz): two Newton steps
        warm, it_warm = kin.forward_kinematics(theta, p + [2e-4, -1e-4, 1e-4], tol=1e-10)
        assert np.linalg.norm(warm - p) < 1e-9
        assert it_warm <= 3


def test_ik_of_fk_recovers_encoder_angles():
    rng = np.random.default_rng(RNG_SEED)
    centre = kin.inverse_kinematics(kin.WORKSPACE_CENTRE)
    for _ in range(100):
        theta = centre + np.radians(rng.uniform(-15, 15, 3))
        p, _ = kin.forward_kinematics(theta)
        assert np.abs(kin.inverse_kinematics(p) - theta).max() < 1e-12


def central_difference(fn, x: np.ndarray, h: float) -> np.ndarray:
    cols = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        cols.append((fn(x + e) - fn(x - e)) / (2 * h))
    return np.array(cols).T


def rel_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_angle_jacobian_matches_finite_differences_of_ik():
    for p in workspace_points(200):
        fd = central_difference(kin.inverse_kinematics, p, 1e-6)
        assert rel_error(kin.angle_jacobian(p), fd) < 1e-6


def test_jacobian_matches_finite_differences_of_fk():
    for p in workspace_points(100):
        theta = kin.inverse_kinematics(p)
        fd = central_difference(lambda t, p=p: kin.forward_kinematics(t, p)[0], theta, 1e-6)
        assert rel_error(kin.jacobian(p), fd) < 1e-6


def test_the_check_rejects_libnifalcons_jacobian():
    """libnifalcon's z entry is sin^2(t2)/den instead of sin(t2) sin(t3)/den: 13-19 % off."""
    worst = 0.0
    for p in workspace_points(50):
        m = kin.angle_jacobian(p).copy()
        a = kin.leg_angles(p)
        for i in range(3):
            t1, t2, t3 = a[i]
            m[i, 2] = math.sin(t2) ** 2 / (kin.A * math.sin(t2 - t1) * math.sin(t3))
        fd = central_difference(kin.inverse_kinematics, p, 1e-6)
        worst = max(worst, rel_error(m, fd))
    assert worst > 0.05


def test_torques_do_the_same_work_as_the_force():
    """Virtual work, by finite differences of FK: tau . dtheta = F . dp."""
    rng = np.random.default_rng(RNG_SEED)
    for p in workspace_points(100):
        force = rng.normal(size=3)
        tau = kin.torques(p, force)
        theta = kin.inverse_kinematics(p)
        for k in range(3):
            e = np.zeros(3)
            e[k] = 1e-6
            dp = kin.forward_kinematics(theta + e, p)[0] - kin.forward_kinematics(theta - e, p)[0]
            assert tau[k] * 2e-6 == pytest.approx(force @ dp, rel=1e-6, abs=1e-12)


def test_motor_words_match_the_research_figures():
    # haptics.md 2.3 (independent arithmetic): 1 N along x at (0, 0, 0.11) -> (-155, +527, -372)
    p = np.array([0.0, 0.0, 0.11])
    assert list(kin.motor_words(kin.torques(p, [1.0, 0.0, 0.0]))) == [-155, 527, -372]
    # along z the notes' 324 counts come from libnifalcon's flawed z column; Stamper's
    # exact Jacobian gives tau = dz/dtheta per arm, checked above by virtual work
    words_z = kin.motor_words(kin.torques(p, [0.0, 0.0, 1.0]))
    assert words_z[0] == words_z[1] == words_z[2] < 0


def test_motor_words_scale_as_a_whole_to_4095():
    tau = np.array([0.3, -0.9, 0.6])  # 9000 counts on motor 2
    words = kin.motor_words(tau)
    assert np.abs(words).max() == kin.MAX_MOTOR_WORD == 4095
    assert words[1] == 4095  # -10000 * tau
    np.testing.assert_allclose(words / words[1], tau / tau[1], atol=1 / 4095)  # direction kept
    small = kin.motor_words(np.array([0.01, -0.02, 0.0]))
    assert list(small) == [-100, 200, 0]


def test_encoder_scale():
    assert math.degrees(kin.RAD_PER_COUNT) == pytest.approx(0.036435, abs=1e-6)
    counts = np.array([-2000, 0, 1234])
    assert list(kin.angle_to_encoder(kin.encoder_to_angle(counts))) == list(counts)
    assert kin.encoder_to_angle([0])[0] == pytest.approx(math.radians(35.0))


def test_device_frame_is_a_right_handed_z_up_frame_centred_on_the_workspace():
    rot = kin.DEVICE_FROM_MECHANISM
    np.testing.assert_allclose(rot @ rot.T, np.eye(3))
    assert np.linalg.det(rot) == pytest.approx(1.0)
    # leg 1 (105 deg) is the top one: mechanism +y is up = device +z
    up = kin.mechanism_to_device(kin.WORKSPACE_CENTRE + [0, 0.01, 0])
    assert up == pytest.approx([0, 0, 0.01])
    # mechanism +z points out of the device at the user: device -y (y is away from the user)
    out = kin.mechanism_to_device(kin.WORKSPACE_CENTRE + [0, 0, 0.01])
    assert out == pytest.approx([0, -0.01, 0])
    p = np.array([0.01, -0.02, 0.03])
    assert kin.mechanism_to_device(kin.device_to_mechanism(p)) == pytest.approx(p)
    assert np.all(kin.mechanism_to_device(kin.WORKSPACE_CENTRE) == 0)


def test_tick_kernels_agree_with_the_public_functions():
    p = kin.WORKSPACE_CENTRE + np.array([0.01, -0.015, 0.02])
    counts = kin.angle_to_encoder(kin.inverse_kinematics(p))
    guess = kin.WORKSPACE_CENTRE.copy()
    jac = np.empty((3, 3))
    out = np.empty(3)
    assert kin._encoders_to_device(counts, guess, jac, out, 1e-12, 50) > 0
    exact, _ = kin.forward_kinematics(kin.encoder_to_angle(counts))
    np.testing.assert_allclose(out, kin.mechanism_to_device(exact), atol=1e-12)
    assert np.linalg.norm(kin.mechanism_to_device(p) - out) < 1e-4  # within a few counts
    words = np.empty(3, dtype=np.int64)
    f_dev = np.array([0.5, -1.0, 2.0])
    kin._device_force_to_words(jac, f_dev, 8.0, words)
    f_mech = kin.DEVICE_FROM_MECHANISM.T @ f_dev
    assert list(words) == list(kin.motor_words(kin.torques(exact, f_mech)))
    # saturation to max_force keeps the direction
    kin._device_force_to_words(jac, f_dev * 100, 8.0, words)
    expected = kin.motor_words(kin.torques(exact, f_mech * 8.0 / np.linalg.norm(f_mech)))
    assert np.abs(words - expected).max() <= 1
