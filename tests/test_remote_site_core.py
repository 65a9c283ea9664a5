"""The remote site's simulation core, in virtual time (no clock, no sockets).

Contact distances are checked against closed forms and Newton projection, the
robot against the equilibrium of its PD and the contact spring, estimation
against the scene's truth (never against the estimator itself).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.remote import LIMITS, decode_message, encode_message
from protocol.scene import parse_scene
from protocol.site_scene import PerceptionModel
from services.remote_site.contact import ContactMesh
from services.remote_site.estimation import StiffnessRLS
from services.remote_site.frames import (
    Similarity,
    matrix_rotation_vector,
    quat_to_matrix,
    rotation_vector_matrix,
)
from services.remote_site.perception import perceive
from services.remote_site.site import RemoteSite, SiteConfig
from tessellator import sphere, tessellate, torus
from tessellator.measure import distance_to_surfaces

MM = 1e-3
R_BALL = 0.5 * 0.025  # the sphere at scale 0.5 with 25 mm per model unit


def ball_scene(perception: str = "", extra: str = "", material: str = "") -> str:
    material = (
        material or "{stiffness: 800, damping: 0.5, static_friction: 0.2, dynamic_friction: 0.15}"
    )
    return f"""
name: t
workspace: {{center: [0, 0, 0]}}
objects:
  - name: ball
    shape: sphere
    pose: {{position: [0, 0, 0]}}
    scale: 0.5
    eps: 0.02
    material: {material}
    {perception}
{extra}
"""


def press_script(site: RemoteSite, directions, radius: float, depth: float = 4 * MM) -> list:
    """Approach each direction from outside, press ``depth`` past the surface, hold, retract."""
    updates = []
    for d in directions:
        d = np.asarray(d, float) / np.linalg.norm(d)
        for target, seconds in (
            (d * (radius + 6 * MM), 0.25),
            (d * (radius - depth), 0.45),
            (d * (radius + 6 * MM), 0.2),
        ):
            site.command(target)
            updates += site.step(seconds)
    return updates


FIVE = [(0, 0, 1), (1, 0, 1), (-1, 0, 1), (0, 1, 1), (0, -1, 1)]


# -- frames -------------------------------------------------------------------------------


def test_similarity_compose_inverse_and_scene_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = Similarity(rotation_vector_matrix(rng.normal(size=3)), rng.normal(size=3), 0.5)
        b = Similarity(rotation_vector_matrix(rng.normal(size=3)), rng.normal(size=3), 2.0)
        x = rng.normal(size=(5, 3))
        np.testing.assert_allclose(a.compose(b).apply(x), a.apply(b.apply(x)), atol=1e-12)
        np.testing.assert_allclose(a.inverse().apply(a.apply(x)), x, atol=1e-12)
        v = rng.normal(size=3) * 3
        np.testing.assert_allclose(matrix_rotation_vector(rotation_vector_matrix(v)).size, 3)
        r = quat_to_matrix(a.quaternion)
        np.testing.assert_allclose(r, a.rotation, atol=1e-12)
    from protocol.scene import PoseModel
    from protocol.units import WorkspaceMapping

    mapping = WorkspaceMapping(center=(1.0, 0.0, 0.5))
    pose = PoseModel(position=(2.0, 1.0, 0.5), orientation=(0.9, 0.1, 0.2, 0.3))
    sim = Similarity.from_scene(pose, 0.5, mapping)
    # local (1, 0, 0): scene = position + 0.5 R x; site = (scene - centre) * 0.025
    scene_pt = np.array(pose.position) + 0.5 * pose.rotation_matrix() @ [1.0, 0, 0]
    np.testing.assert_allclose(sim.apply([1.0, 0, 0]), (scene_pt - [1.0, 0, 0.5]) * 0.025)
    back, scale = sim.to_scene(mapping)
    assert scale == pytest.approx(0.5)
    np.testing.assert_allclose(back.position, pose.position, atol=1e-12)
    np.testing.assert_allclose(
        quat_to_matrix(np.array(back.orientation)), pose.rotation_matrix(), atol=1e-12
    )


# -- contact distances -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("shape", "exact"),
    [
        (sphere, lambda p: np.linalg.norm(p, axis=1) - 1.0),
        (torus, lambda p: np.hypot(np.hypot(p[:, 0], p[:, 1]) - 1.0, p[:, 2]) - 0.5),
    ],
)
def test_contact_mesh_signed_distance_is_within_the_certified_bound(shape, exact):
    surface = shape()
    mesh = tessellate(surface, 0.002)
    bound = mesh.stats["error_bound"]
    cm = ContactMesh.from_mesh(mesh.vertices, mesh.faces, mesh.normals, bound)
    rng = np.random.default_rng(7)
    pts = rng.uniform(-1.6, 1.6, size=(400, 3))
    d, c, n, _ = cm.query_many(pts)
    truth = exact(pts)
    # the guarantee: |dist(p, mesh) - dist(p, surface)| <= Hausdorff bound, sign included
    # wherever the point is farther than the bound from the surface
    assert np.max(np.abs(np.abs(d) - np.abs(truth))) <= bound * (1 + 1e-9)
    clear = np.abs(truth) > 2 * bound
    assert np.all(np.sign(d[clear]) == np.sign(truth[clear]))
    # and an independent estimate of the NURBS distance (Newton projection) agrees
    newton = distance_to_surfaces([surface], pts[:50])
    assert np.max(np.abs(np.abs(d[:50]) - newton)) <= bound * (1 + 1e-9) + 1e-9


def test_contact_normal_and_shape_operator_on_the_sphere():
    mesh = tessellate(sphere(), 0.001)
    cm = ContactMesh.from_mesh(mesh.vertices, mesh.faces, mesh.normals, mesh.stats["error_bound"])
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for r in (0.97, 1.0, 1.03):  # 3 % inside, on, 3 % outside (contact depths)
        _, _, n, grad = cm.query_many(dirs * r)
        # the exact outward normal is the direction itself: interpolated vertex normals
        # get it to 0.1 degrees (a facet's own normal is off by ~1.5 degrees here)
        assert np.max(np.degrees(np.arccos(np.clip(np.sum(n * dirs, 1), -1, 1)))) < 0.1
        # the shape operator of the unit sphere is the tangential projector I - n n^T
        proj = np.eye(3) - dirs[:, :, None] * dirs[:, None, :]
        assert np.max(np.abs(grad - proj)) < 0.05


# -- the robot -----------------------------------------------------------------------------


TABLE = """
name: table
workspace: {center: [0, 0, 0]}
objects:
  - name: table
    surface: TABLE
    scale: 2.5
    eps: 0.01
    material: {stiffness: 600, damping: 0.5, static_friction: 0.4, dynamic_friction: 0.3}
"""


def table_site(tmp_path, extra: str = "", **kw) -> RemoteSite:
    from pathlib import Path

    table = Path(__file__).resolve().parents[1] / "scenes" / "table.json"
    scene = parse_scene(TABLE.replace("TABLE", str(table)) + extra, base_dir=tmp_path)
    return RemoteSite.from_scene(scene, **kw)


def test_robot_reaches_free_targets_within_its_limits(tmp_path):
    site = table_site(tmp_path)
    start = site.robot.position.copy()
    assert start[2] > 0  # started clear of the table, above the workspace centre
    target = start + [0.02, -0.01, 0.03]
    site.command(target)
    peak_speed = 0.0
    for _ in range(1500):
        site.step(0.001)
        peak_speed = max(peak_speed, float(np.linalg.norm(site.robot.velocity)))
    assert np.linalg.norm(site.robot.position - target) < 1e-5
    assert peak_speed <= site.config.robot.max_speed + 1e-12
    # far targets saturate the PD force: the acceleration never exceeds max_force / mass
    site.command(target + [0.3, 0, 0])
    v0 = site.robot.velocity.copy()
    site.step(0.001)
    accel = np.linalg.norm(site.robot.velocity - v0) / 0.001
    cfg = site.config.robot
    assert accel <= cfg.max_force / cfg.mass_kg * (1 + 1e-9)


def test_pressing_the_table_settles_at_the_series_spring_equilibrium(tmp_path):
    site = table_site(tmp_path)
    cfg = site.config.robot
    r, kp, k = cfg.radius_m, cfg.kp, 600.0
    site.command([0.0, 0.0, r - 3 * MM])  # 3 mm below touching
    site.step(1.5)
    # PD and contact spring in series: kp (x_c - x) = k (r - x), x the tool-centre height
    x_expected = (kp * (r - 3 * MM) + k * r) / (kp + k)
    assert site.robot.position[2] == pytest.approx(x_expected, abs=1e-7)
    assert site.robot.force[2] == pytest.approx(k * (r - x_expected), rel=1e-4)
    assert site.robot_state()["contact_object"] == "table"


def test_sliding_on_the_table_has_coulomb_friction(tmp_path):
    site = table_site(tmp_path)
    r = site.config.robot.radius_m
    site.command([0.0, 0.0, r - 3 * MM])
    site.step(1.0)
    # slide along +x at a steady commanded velocity
    ratios = []
    for i in range(600):
        x = 0.01 * i / 600
        site.command([x, 0.0, r - 3 * MM], [0.01 / 0.6, 0.0, 0.0])
        site.step(0.001)
        f = site.robot.force
        if i > 200:
            ratios.append(-f[0] / f[2])
    assert np.median(ratios) == pytest.approx(0.3, abs=0.01)  # dynamic friction
    # at rest, below the static cone, it sticks: no creep
    site.command([0.012, 0.0, r - 3 * MM])
    site.step(0.5)
    p0 = site.robot.position.copy()
    site.step(0.5)
    assert np.linalg.norm(site.robot.position - p0) < 1e-9


def test_free_objects_move_when_pushed_and_fixed_ones_do_not(tmp_path):
    extra = """
  - name: puck
    shape: sphere
    pose: {position: [1.0, 0, 0.5]}
    scale: 0.5
    eps: 0.02
    material: {stiffness: 800}
    dynamics: {kind: free, mass_kg: 0.05, ground_friction: 0.2}
  - name: post
    shape: sphere
    pose: {position: [-1.0, 0, 0.5]}
    scale: 0.5
    eps: 0.02
    material: {stiffness: 800}
"""
    site = table_site(tmp_path, extra)
    puck0 = site.truth_pose("puck").translation.copy()
    post0 = site.truth_pose("post").translation.copy()
    h = 0.5 * 0.025  # sphere centres 12.5 mm above the table
    for x0 in (puck0[0], post0[0]):
        side = np.sign(x0)
        site.command([x0 - side * 0.03, 0, h])
        site.step(0.4)
        site.command([x0 + side * 0.005, 0, h])  # push through the centre, outwards
        site.step(0.6)
        site.command([x0 - side * 0.03, 0, h])
        site.step(0.6)
    moved = site.truth_pose("puck").translation - puck0
    assert moved[0] > 5 * MM and abs(moved[2]) < 1e-12  # slid outwards, in the plane
    assert np.all(site.truth_pose("post").translation == post0)
    # once released, ground friction stops it
    p = site.truth_pose("puck").translation.copy()
    site.step(0.3)
    assert np.linalg.norm(site.truth_pose("puck").translation - p) < 1e-9


# -- perception ----------------------------------------------------------------------------


def test_perception_errors_are_as_configured_and_seeded():
    scene = parse_scene(ball_scene())
    site = RemoteSite.from_scene(scene, seed=5)
    truth = site.objects[0].truth
    cfg = PerceptionModel(
        position_error_mm=3.0,
        rotation_error_deg=2.0,
        scale_error_pct=-4.0,
        stiffness_error_pct=25,
        control_point_noise_mm=0.3,
    )
    a, b, c = perceive(truth, cfg, 1), perceive(truth, cfg, 1), perceive(truth, cfg, 2)
    perceived = truth.pose.compose(a.error)
    offset = perceived.translation - truth.pose.translation
    assert np.linalg.norm(offset) == pytest.approx(3 * MM)
    angle = np.linalg.norm(matrix_rotation_vector(perceived.rotation @ truth.pose.rotation.T))
    assert math.degrees(angle) == pytest.approx(2.0)
    assert perceived.scale / truth.pose.scale == pytest.approx(0.96)
    assert a.material.stiffness == pytest.approx(1000.0)
    np.testing.assert_array_equal(a.surfaces[0].control_points, b.surfaces[0].control_points)
    assert not np.array_equal(a.surfaces[0].control_points, c.surfaces[0].control_points)
    # the noise is ~0.3 mm per coordinate, and the sphere stays closed (its pole rows
    # and seam columns still coincide)
    noise = (a.surfaces[0].control_points - truth.surfaces[0].control_points) * truth.pose.scale
    assert 0.15 * MM < np.std(noise) < 0.45 * MM
    cp = a.surfaces[0].control_points
    assert np.ptp(cp[0], axis=0).max() == 0 and np.ptp(cp[-1], axis=0).max() == 0
    np.testing.assert_array_equal(cp[:, 0], cp[:, -1])
    exact = PerceptionModel(position_error_mm=(1.0, -2.0, 0.5))
    e = perceive(truth, exact, 9)
    np.testing.assert_allclose(
        truth.pose.compose(e.error).translation - truth.pose.translation, [1e-3, -2e-3, 0.5e-3]
    )


def test_objects_are_discovered_one_by_one():
    extra = """
  - name: late
    shape: sphere
    pose: {position: [2, 0, 0]}
    scale: 0.5
    eps: 0.02
    material: {stiffness: 500}
    perception: {discovery_s: 0.5}
"""
    site = RemoteSite.from_scene(parse_scene(ball_scene(extra=extra)))
    first = site.step(0.01)
    assert [(u.kind, u.fields["object"].id) for u in first] == [("object_upsert", "ball")]
    assert [o.id for o in site.snapshot()[1]] == ["ball"]
    assert site.step(0.48) == []
    later = site.step(0.02)
    assert [(u.kind, u.fields["object"].id) for u in later] == [("object_upsert", "late")]
    assert [u.seq for u in first + later] == [1, 2]


# -- estimation ------------------------------------------------------------------------------


def test_stiffness_rls_recovers_a_line_under_noise_and_intercept_changes():
    rng = np.random.default_rng(0)
    rls = StiffnessRLS(1200.0)
    for _ in range(6):
        rls.new_episode()
        c = rng.uniform(-3, 3)  # each episode has its own offset
        for i in range(150):
            d = 4e-3 * math.sin(math.pi * i / 150)
            rate = 4e-3 * math.pi / 0.15 * math.cos(math.pi * i / 150)
            f = 750.0 * d + 0.8 * rate + c + rng.normal(0, 0.005)
            rls.update(d, rate, f)
    assert rls.stiffness == pytest.approx(750.0, rel=0.01)
    assert rls.damping == pytest.approx(0.8, abs=0.2)
    std = rls.stiffness_std
    assert std < 0.01 * 750.0
    # then a contact without information (constant penetration, noisy force): the
    # estimate stays put within its standard error, which grows (forgetting)
    rls.new_episode()
    for _ in range(3000):
        rls.update(1e-3 + rng.normal(0, 3e-6), 0.0, 0.75 + rng.normal(0, 0.05))
    assert rls.stiffness_std > 2 * std
    assert abs(rls.stiffness - 750.0) <= 3 * rls.stiffness_std


@pytest.mark.parametrize("seed", [0, 1])
def test_estimation_converges_to_the_truth_after_a_few_contacts(seed):
    """A 4.1 mm offset and +25 % stiffness are corrected to within 0.5 mm and 5 %."""
    perception = "perception: {position_error_mm: [3, -2, 2], stiffness_error_pct: 25}"
    site = RemoteSite.from_scene(parse_scene(ball_scene(perception)), seed=seed)
    site.step(0.001)
    before = site.model_error("ball")
    assert before["surface_mm"] == pytest.approx(math.sqrt(17), rel=0.02)
    assert before["stiffness"] == pytest.approx(0.25)
    updates = press_script(site, FIVE, R_BALL)
    after = site.model_error("ball")
    assert after["surface_mm"] <= 0.5 and after["stiffness"] <= 0.05, after
    corrections = [u for u in updates if u.kind == "model_correction"]
    assert corrections and all(u.fields["id"] == "ball" for u in corrections)
    # the snapshot carries the corrected model (what a late joiner sees)
    seq, objects = site.snapshot()
    assert seq == corrections[-1].seq
    state = objects[0]
    assert state.revision == 1 + len(corrections)
    assert state.material.stiffness == pytest.approx(800.0, rel=0.05)
    truth_position = site.truth_pose("ball").translation
    published = site.workspace.point_to_metres(np.array(state.pose.position))
    # the published sphere centre (its local origin) is where the true one is
    assert np.linalg.norm(published - truth_position) <= 0.5 * MM


def test_small_errors_stay_inside_the_deadband():
    perception = "perception: {position_error_mm: [0.1, 0, 0.1], stiffness_error_pct: 2}"
    site = RemoteSite.from_scene(parse_scene(ball_scene(perception)), seed=0)
    updates = press_script(site, FIVE[:3], R_BALL)
    assert [u.kind for u in updates] == ["object_upsert"]  # nothing worth feeling


def test_a_table_offset_tilt_and_stiffness_error_are_corrected(tmp_path):
    site = table_site(
        tmp_path,
        "    perception: {position_error_mm: [0, 0, 3], rotation_error_deg: 1.5, "
        "stiffness_error_pct: -20}\n",
        seed=4,
    )
    r = site.config.robot.radius_m
    site.step(0.001)
    assert site.model_error("table")["surface_mm"] > 3.0
    for x, y in ((0, 0), (0.02, 0.01), (-0.015, 0.02), (0.01, -0.02)):
        for z, seconds in ((r + 0.006, 0.3), (r - 0.004, 0.45), (r + 0.006, 0.2)):
            site.command([x, y, z])
            site.step(seconds)
    err = site.model_error("table")
    assert err["surface_mm"] <= 0.5 and err["stiffness"] <= 0.05, err


def test_the_core_is_deterministic_for_a_seed():
    perception = (
        "perception: {position_error_mm: 3, stiffness_error_pct: 20, control_point_noise_mm: 0.05}"
    )

    def run(seed):
        site = RemoteSite.from_scene(parse_scene(ball_scene(perception)), seed=seed)
        ups = press_script(site, FIVE[:2], R_BALL)
        return [(u.seq, u.kind, repr(sorted(u.fields.items()))) for u in ups], site.robot.position

    a, pa = run(3)
    b, pb = run(3)
    c, _ = run(4)
    assert a == b and np.array_equal(pa, pb)
    assert a != c


def test_clone_invariant_snapshot_plus_later_updates_is_the_current_model():
    perception = "perception: {position_error_mm: [2, 2, 0], stiffness_error_pct: 25}"
    site = RemoteSite.from_scene(parse_scene(ball_scene(perception)), seed=0)
    site.step(0.001)
    seq0, objects0 = site.snapshot()
    model = {o.id: o for o in objects0}
    for u in press_script(site, FIVE[:3], R_BALL):
        assert u.seq > seq0
        if u.kind == "model_correction":
            o = model[u.fields["id"]]
            upd = {k: u.fields[k] for k in ("pose", "scale", "material") if k in u.fields}
            model[o.id] = o.model_copy(update={**upd, "revision": u.fields["revision"]})
    seq, objects = site.snapshot()
    assert seq > seq0
    for o in objects:
        assert model[o.id].model_dump() == o.model_dump()


def test_site_config_refuses_bad_values():
    with pytest.raises(ValueError, match="tick_s"):
        SiteConfig(tick_s=0.0)
    with pytest.raises(ValueError, match="truth_eps_factor"):
        SiteConfig(truth_eps_factor=2.0)


PUCK = """
  - name: puck
    shape: sphere
    pose: {position: [-1.0, 0, 0.25]}
    scale: 0.25
    eps: 0.02
    material: {stiffness: 800, static_friction: 0.1, dynamic_friction: 0.1}
    dynamics: {kind: free, mass_kg: 0.05, ground_friction: 0.2}
    perception: {position_error_mm: [0, 1.5, 0]}
"""


def test_a_pushed_free_object_is_tracked_and_its_pose_published(tmp_path):
    site = table_site(tmp_path, PUCK)
    site.step(0.01)
    puck0 = site.truth_pose("puck").translation.copy()
    r = 0.25 * 0.025
    start = puck0 + [-(r + 0.003), 0, 0]
    site.command(start + [0, 0, 0.03])  # over the puck, then behind it
    site.step(0.8)
    site.command(start)
    site.step(0.8)
    updates = []
    for i in range(2000):  # push along +x at 20 mm/s for 2 s
        site.command(start + [0.02 * i / 1000, 0, 0])
        updates += site.step(0.001)
    moved = site.truth_pose("puck").translation - puck0
    assert moved[0] > 0.03  # it slid about 40 mm
    # every message the site would send decodes at a peer (no invalid estimate leaks out)
    for u in updates:
        decode_message(encode_message(u.to_message("t/1", 1.0)), LIMITS[u.kind])
    tracking = [u for u in updates if u.kind == "model_correction" and u.fields["id"] == "puck"]
    # a correction every 1-2.5 mm of motion (deadband 1 mm, fits at 20 Hz, each fit lagging)
    assert len(tracking) >= 0.4 * moved[0] * 1e3, (len(tracking), moved[0])
    # the published pose followed the truth, keeping (or correcting) the 1.5 mm perception
    # error, and is never more than the deadband plus one fit interval of motion behind
    err = site.model_error("puck")["surface_mm"]
    assert err <= 1.5 + 1.0 + 1.0, err
    published = site.published_pose("puck").translation
    assert published[0] - puck0[0] == pytest.approx(moved[0], abs=2e-3)
    # pushing at a steady ~0.1 N, the puck moving away, is no penetration: the stiffness
    # regression saw next to no excitation (it would see 40 mm if it ignored the motion)
    puck = site.objects[site.env.index("puck")].estimator
    assert puck.rls.excitation < 0.3e-3 and not puck.stiffness_ready


def test_forgotten_objects_are_removed_and_rediscovered_with_a_new_revision():
    site = RemoteSite.from_scene(parse_scene(ball_scene()))
    site.step(0.01)
    site.forget("ball")
    (u,) = site.step(0.001)
    assert (u.kind, u.fields) == ("object_remove", {"id": "ball", "revision": 2})
    assert site.snapshot() == (2, [])
    assert math.isnan(site.model_error("ball")["surface_mm"])
    site.rediscover("ball")
    (u,) = site.step(0.001)
    assert u.kind == "object_upsert" and u.fields["object"].revision == 3
    assert [o.id for o in site.snapshot()[1]] == ["ball"]


def test_strokes_across_a_sphere_on_a_table_estimate_both_without_mixing_them(tmp_path):
    """Sliding on a curved surface, with excursions onto the table under it: each contact
    goes to the object it touches and the stiffness is right for both."""
    sphere_on_table = """    perception: {position_error_mm: [0, 0, 2], stiffness_error_pct: -20}
  - name: ball
    shape: sphere
    pose: {position: [0, 0, 0.5]}
    scale: 0.5
    eps: 0.02
    material: {stiffness: 800, damping: 0.5, static_friction: 0.2, dynamic_friction: 0.15}
    perception: {position_error_mm: [2, -2, 2], stiffness_error_pct: 25}
"""
    site = table_site(tmp_path, sphere_on_table, seed=2)
    site.step(0.01)
    top = site.truth_pose("ball").translation + [0, 0, R_BALL]
    updates = []
    for stroke in range(3):
        for s in np.linspace(0, 1, 60):  # press 5 mm in, slide across the top at ~40 mm/s
            x = (-0.008 + 0.016 * s) * (1 if stroke % 2 == 0 else -1)
            site.command(top + [x, 0, -0.005])
            updates += site.step(0.007)
        # onto the table beside the ball, then slide in under its bottom: the tool is
        # nearer the ball's surface there, but the contact faces up - it is the table's
        sign = 1 if stroke % 2 == 0 else -1
        for target, seconds in (
            ([0.03 * sign, 0, 0.02], 0.4),
            ([0.03 * sign, 0, -0.003], 0.4),
            ([0.005 * sign, 0, -0.003], 0.8),
            ([0.03 * sign, 0, -0.003], 0.6),
            ([0.03 * sign, 0, 0.02], 0.3),
        ):
            site.command(target)
            updates += site.step(seconds)
    assert site.counters["misassociated"] == 0
    assert site.counters["contacts"] - site.counters["unassociated"] > 1500
    ball, table = site.model_error("ball"), site.model_error("table")
    assert ball["stiffness"] <= 0.05 and table["stiffness"] <= 0.05, (ball, table)
    assert table["surface_mm"] <= 0.5, table  # its 2 mm offset corrected, not corrupted
    for u in updates:
        if u.kind == "model_correction" and "residual_mm" in u.fields:
            assert u.fields["residual_mm"] <= 0.5


def test_a_fit_no_pose_explains_is_not_published():
    """A badly perceived shape (2 mm control-point noise on a 12.5 mm ball): the pose fit
    cannot explain the contacts, so no pose correction goes out - only the stiffness."""
    perception = "perception: {control_point_noise_mm: 2.0, stiffness_error_pct: 25}"
    site = RemoteSite.from_scene(parse_scene(ball_scene(perception)), seed=3)
    updates = press_script(site, FIVE, R_BALL)
    corrections = [u.fields for u in updates if u.kind == "model_correction"]
    assert any("material" in f for f in corrections)  # the stiffness was corrected
    assert site.model_error("ball")["stiffness"] <= 0.05
    for f in corrections:
        assert "pose" not in f or f["residual_mm"] <= 0.5, f
    # the gate really acted: fits were made that explained the contacts no better than
    # chance (the shape's own error), and the published pose stayed where it was right
    assert site.counters["withheld_fits"] > 0 and site.counters["chance_fits"] > 0
    assert site.model_error("ball")["surface_mm"] <= 0.1


#: A published correction never makes the pose worse than this (mm) beyond the start error.
NEVER_WORSE_MM = 0.25


@pytest.mark.parametrize(
    ("noise_mm", "offset", "seed"),
    [(0.3, "[3, -2, 2]", 5), (1.0, "0", 6), (1.0, "[-2, 3, 2]", 7), (2.0, "[2, 2, -3]", 8)],
)
def test_published_corrections_never_make_the_pose_worse_under_shape_noise(noise_mm, offset, seed):
    """Property (fixed seeds, noise levels and offsets): the true surface error of the
    published model, checked every 50 ms, never exceeds its start value by more than
    NEVER_WORSE_MM; and where the noise is small against the offset it is corrected
    (to within the 1 mm deadband: a shape 0.3 mm off biases the fit by up to ~0.5 mm)."""
    perception = (
        f"perception: {{control_point_noise_mm: {noise_mm}, position_error_mm: {offset}, "
        "stiffness_error_pct: 25}"
    )
    site = RemoteSite.from_scene(parse_scene(ball_scene(perception)), seed=seed)
    site.step(0.001)
    start = site.model_error("ball")["surface_mm"]
    worst = start
    for d in FIVE:
        d = np.asarray(d, float) / np.linalg.norm(d)
        for target, seconds in (
            (d * (R_BALL + 6 * MM), 0.25),
            (d * (R_BALL - 4 * MM), 0.45),
            (d * (R_BALL + 6 * MM), 0.2),
        ):
            site.command(target)
            for _ in range(round(seconds / 0.05)):
                site.step(0.05)
                worst = max(worst, site.model_error("ball")["surface_mm"])
    assert worst <= start + NEVER_WORSE_MM, (start, worst)
    if noise_mm <= 0.3 and start > 1.0:  # corrected to within the deadband (1 mm)
        assert site.model_error("ball")["surface_mm"] <= 1.0


def test_the_stated_shape_error_of_control_point_noise_is_what_it_does():
    """perception.SHAPE_SIGMA_FACTOR / SHAPE_CORRELATION_FACTOR against the real normal
    error of noisy spheres (independent: distances to their fine meshes)."""
    from services.remote_site.perception import (
        SHAPE_SIGMA_FACTOR,
        noisy_surfaces,
        shape_correlation,
    )

    ball = sphere()
    corr = shape_correlation([ball])
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(150, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    sigma = 0.02
    errors = []
    for k in range(10):
        mesh = tessellate(noisy_surfaces([ball], sigma, np.random.default_rng(k)), 0.002)
        cm = ContactMesh.from_mesh(mesh.vertices, mesh.faces, mesh.normals, 0.002)
        errors.append(cm.query_many(dirs)[0])  # the true surface point's distance
    errors = np.array(errors)
    assert errors.std() / sigma == pytest.approx(SHAPE_SIGMA_FACTOR, rel=0.25)
    # correlation of the error at pairs about one correlation length apart: exp(-1/2)
    dist = np.linalg.norm(dirs[:, None] - dirs[None], axis=2)
    near = (dist > 0.8 * corr) & (dist < 1.2 * corr)
    assert np.corrcoef(errors.T)[near].mean() == pytest.approx(math.exp(-0.5), abs=0.15)


def test_one_press_corrects_a_lateral_offset_on_a_curved_surface():
    """Measured normals make a single contact informative: pressing the top of a sphere
    that is believed 3 mm to the side tells where it is (a point alone would not)."""
    perception = "perception: {position_error_mm: [3, 0, 0]}"
    site = RemoteSite.from_scene(parse_scene(ball_scene(perception)), seed=0)
    press_script(site, [(0, 0, 1)], R_BALL)
    assert site.model_error("ball")["surface_mm"] < 1.0
