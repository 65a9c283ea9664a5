"""The remote site's numba kernels (robot, contacts, free objects) against independent
computations: the numpy implementation they replaced (kept here as the slow reference,
compared bit for bit on a scene with rotated and pushed objects), the exact solution of
the discrete PD recurrence, a spring equilibrium on a tilted plane, and the closed-form
motion of a free object under a constant push.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from protocol.scene import parse_scene
from services.remote_site import world as world_mod
from services.remote_site.contact import ROW
from services.remote_site.frames import Similarity
from services.remote_site.robot import Robot, RobotConfig
from services.remote_site.site import RemoteSite, SiteConfig
from services.remote_site.world import GRAVITY, Environment

MM = 1e-3
TABLE_JSON = Path(__file__).resolve().parents[1] / "scenes" / "table.json"


def make_site(tmp_path, extra: str = "", table_pose: str = "", material: str = "", **kw):
    material = (
        material or "{stiffness: 600, damping: 0.5, static_friction: 0.4, dynamic_friction: 0.3}"
    )
    text = f"""
name: k
workspace: {{center: [0, 0, 0]}}
objects:
  - name: table
    surface: {TABLE_JSON}
    scale: 2.5
    eps: 0.01
    {table_pose}
    material: {material}
{extra}
"""
    return RemoteSite.from_scene(parse_scene(text, base_dir=tmp_path), **kw)


def yaw_quaternion(deg: float) -> str:
    h = math.radians(deg) / 2
    return f"[{math.cos(h)}, 0, 0, {math.sin(h)}]"


def x_tilt_quaternion(deg: float) -> str:
    h = math.radians(deg) / 2
    return f"[{math.cos(h)}, {math.sin(h)}, 0, 0]"


PUSHED = f"""
  - name: bullet
    shape: bullet
    pose: {{position: [1.0, 0.0, 0.0], orientation: {yaw_quaternion(30)}}}
    scale: 0.5
    eps: 0.02
    material: {{stiffness: 800, damping: 0.5, static_friction: 0.2, dynamic_friction: 0.15}}
    dynamics: {{kind: free, mass_kg: 0.05, ground_friction: 0.2}}
  - name: torus
    shape: torus
    pose: {{position: [-1.0, 0.0, 0.6], orientation: {x_tilt_quaternion(20)}}}
    scale: 0.5
    eps: 0.02
    material: {{stiffness: 800, damping: 0.5, static_friction: 0.2, dynamic_friction: 0.15}}
"""


# -- the slow reference: the numpy implementation the kernels replaced ------------------------


def numpy_sums_like_the_kernels() -> bool:
    """Whether this numpy's 3 x 3 products round like the kernels' (services.remote_site.frames:
    OpenBLAS's order on x86-64, measured): then the kernels must match the reference bit for
    bit; on a BLAS that sums in another order, to rounding (1e-12 relative)."""
    import numba as nb

    from services.remote_site.frames import matvec_row

    @nb.njit
    def matvec(m, x, out):  # pragma: no cover - compiled
        for i in range(3):
            out[i] = matvec_row(m, i, x[0], x[1], x[2])

    rng = np.random.default_rng(0)
    out = np.empty(3)
    for _ in range(200):
        m, x = rng.normal(size=(3, 3)), rng.normal(size=3)
        matvec(m.reshape(9), x, out)
        if not np.array_equal(out, m @ x):
            return False
    return True


def assert_same(got, want, exact: bool, msg: str = "") -> None:
    if exact:
        np.testing.assert_array_equal(got, want, msg)
    else:
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15, err_msg=msg)


@dataclass
class RefObject:
    pose: Similarity
    velocity: np.ndarray
    yaw_rate: float
    material: object
    dynamics: object
    mesh: object
    force: np.ndarray
    torque: float = 0.0

    @property
    def free(self) -> bool:
        return self.dynamics.kind == "free"

    def centre(self) -> np.ndarray:
        return self.pose.rotation @ self.mesh.centre + self.pose.translation

    def point_velocity(self, p: np.ndarray) -> np.ndarray:
        if not self.free:
            return np.zeros(3)
        r = np.asarray(p, float) - self.centre()
        return self.velocity + self.yaw_rate * np.array([-r[1], r[0], 0.0])

    def push(self, force: np.ndarray, point: np.ndarray) -> None:
        if not self.free:
            return
        self.force = self.force + force
        r = np.asarray(point, float) - self.centre()
        self.torque += float(r[0] * force[1] - r[1] * force[0])

    def integrate(self, dt: float) -> None:
        if not self.free:
            return
        m = float(self.dynamics.mass_kg or 1.0)
        mu = self.dynamics.ground_friction
        lo, hi = self.mesh.tree.box_lo[0], self.mesh.tree.box_hi[0]
        a, b = float(hi[0] - lo[0]), float(hi[1] - lo[1])
        inertia = m * (a * a + b * b) / 12.0 + 1e-12
        friction_radius = (a + b) / 6.0
        v = self.velocity.copy()
        v[:2] += dt * self.force[:2] / m
        v[2] = 0.0
        stop = mu * GRAVITY * dt
        speed = float(np.hypot(v[0], v[1]))
        v = np.zeros(3) if speed <= stop else v * (1.0 - stop / speed)
        w = self.yaw_rate + dt * self.torque / inertia
        stop_w = mu * m * GRAVITY * friction_radius * dt / inertia
        w = 0.0 if abs(w) <= stop_w else w - math.copysign(stop_w, w)
        self.velocity, self.yaw_rate = v, w
        self.force = np.zeros(3)
        self.torque = 0.0
        if w == 0.0 and not np.any(v):
            return
        c = self.centre()
        ca, sa = math.cos(w * dt), math.sin(w * dt)
        rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
        rot = rz @ self.pose.rotation
        trans = rz @ (self.pose.translation - c) + c + v * dt
        self.pose = Similarity(rot, trans, self.pose.scale)


def ref_contacts(objects: list[RefObject], p: np.ndarray, radius: float) -> list[tuple]:
    found = []
    row = np.empty(ROW)
    for k, obj in enumerate(objects):
        c = obj.centre()
        reach = obj.mesh.radius + radius
        if float(np.sum((p - c) ** 2)) > reach * reach:
            continue
        obj.mesh.query((p - obj.pose.translation) @ obj.pose.rotation, row)
        if row[7] < 0 or radius - row[0] <= 0.0:
            continue
        rot = obj.pose.rotation
        found.append(
            (k, float(radius - row[0]), rot @ row[1:4] + obj.pose.translation, rot @ row[4:7])
        )
    return found


class RefRobot:
    """The robot step as it was before the kernels (numpy, one sensor draw at a time)."""

    def __init__(self, robot: Robot, rng: np.random.Generator) -> None:
        self.cfg = robot.config
        self.rng = rng
        self.position = robot.position.copy()
        self.velocity = robot.velocity.copy()
        self.target = robot.target.copy()
        self.target_velocity = robot.target_velocity.copy()
        self.time_s = robot.time_s
        self.force = np.zeros(3)
        self.measured_force = np.zeros(3)
        self.contact_index = -1

    def step(self, dt: float, objects: list[RefObject]) -> list[tuple]:
        cfg = self.cfg
        m = cfg.mass_kg
        x, v = self.position, self.velocity
        f_pd = cfg.kp * (self.target - x) + cfg.damping * (self.target_velocity - v)
        mag = float(np.linalg.norm(f_pd))
        if mag > cfg.max_force:
            f_pd *= cfg.max_force / mag
        contacts = ref_contacts(objects, x, cfg.radius_m)
        total = np.zeros(3)
        v_pred = v + dt * f_pd / m
        fns = []
        for k, depth, point, normal in contacts:
            obj = objects[k]
            rate = -float((v - obj.point_velocity(point)) @ normal)
            fn = max(0.0, obj.material.stiffness * depth + obj.material.damping * rate)
            fns.append((fn, rate))
            total += fn * normal
            v_pred += dt * (fn * normal) / m
        best, best_fn, readings = -1, 0.0, []
        for (k, _, point, normal), (fn, rate) in zip(contacts, fns, strict=True):
            obj = objects[k]
            f_contact = fn * normal
            if fn > 0.0:
                mat = obj.material
                vr = v_pred - obj.point_velocity(point)
                vt = vr - float(vr @ normal) * normal
                st = float(np.linalg.norm(vt))
                if st > 0.0:
                    if m * st <= mat.static_friction * fn * dt:
                        impulse = -m * vt
                    else:
                        impulse = -(mat.dynamic_friction * fn * dt / st) * vt
                    v_pred += impulse / m
                    f_contact = f_contact + impulse / dt
                    total += impulse / dt
            obj.push(-f_contact, point)
            if fn > best_fn:
                best, best_fn = k, fn
            if fn > 0.0:
                n = normal + self.rng.normal(0.0, math.radians(cfg.normal_noise_deg), 3)
                n = n - float(n @ normal) * normal + normal
                n = n / np.linalg.norm(n)
                f = fn + self.rng.normal(0.0, cfg.force_noise_n)
                readings.append((self.time_s, x.copy(), n, float(f), rate, k))
        speed = float(np.linalg.norm(v_pred))
        if speed > cfg.max_speed:
            v_pred *= cfg.max_speed / speed
        self.velocity = v_pred
        self.position = x + dt * v_pred
        self.force = total
        self.contact_index = best
        self.time_s += dt
        self.measured_force = total + self.rng.normal(0.0, cfg.force_noise_n, 3)
        return readings


def ref_objects(env: Environment) -> list[RefObject]:
    return [
        RefObject(
            Similarity(o.pose.rotation.copy(), o.pose.translation.copy(), o.pose.scale),
            o.velocity.copy(),
            o.yaw_rate,
            o.material,
            o.dynamics,
            o.mesh,
            np.zeros(3),
        )
        for o in env.objects
    ]


def test_kernels_match_the_numpy_reference_bit_for_bit(tmp_path):
    """A scripted run that pushes a yawed free bullet off its centre (it slides and turns),
    presses a tilted torus and slides on the table, in 1 ms ticks and in 2 sub-steps:
    every position, velocity, force, reading and object pose is the reference's, exactly
    (where numpy's BLAS rounds as the kernels do, see numpy_sums_like_the_kernels)."""
    exact = numpy_sums_like_the_kernels()
    site = make_site(tmp_path, PUSHED)
    robot, env = site.robot, site.env
    robot.rng = np.random.default_rng(7)
    ref = RefRobot(robot, np.random.default_rng(7))
    objs = ref_objects(env)
    bullet, torus = env.objects[env.index("bullet")], env.objects[env.index("torus")]
    cb = bullet.centre()
    half = 0.5 * bullet.footprint()[0]
    ct = torus.centre()
    r = robot.config.radius_m
    script = [  # (target, seconds, sub-steps)
        ([cb[0] - half - 10 * MM, cb[1] + 3 * MM, 4 * MM], 0.3, 1),
        ([cb[0] + 5 * MM, cb[1] + 3 * MM, 4 * MM], 0.5, 1),
        ([cb[0] + 5 * MM, cb[1] + 3 * MM, 30 * MM], 0.2, 2),
        ([ct[0] + 6.25 * MM, ct[1], ct[2] + 12 * MM], 0.4, 2),
        ([ct[0] + 6.25 * MM, ct[1], ct[2]], 0.4, 2),
        ([ct[0] + 6.25 * MM, ct[1], ct[2] + 12 * MM], 0.2, 2),
        ([0.0, 0.0, r - 3 * MM], 0.5, 2),
        ([0.008, 0.002, r - 3 * MM], 0.4, 1),
    ]
    n_readings = {"bullet": 0, "torus": 0, "table": 0}
    for target, seconds, sub in script:
        robot.command(np.array(target))
        ref.target = np.array(target, float)
        for _ in range(int(round(seconds / 0.001))):
            got = robot.advance(0.001 / sub, env, sub)
            want = []
            for _ in range(sub):
                want += ref.step(0.001 / sub, objs)
                for o in objs:
                    o.integrate(0.001 / sub)
            assert len(got) == len(want)
            for g, w in zip(got, want, strict=True):
                assert (g.time_s, g.true_index) == (w[0], w[5])
                assert_same([g.force, g.speed], [w[3], w[4]], exact)
                assert_same(g.tool, w[1], exact)
                assert_same(g.normal, w[2], exact)
                n_readings[env.objects[g.true_index].name] += 1
            for name in ("position", "velocity", "force", "measured_force"):
                assert_same(getattr(robot, name), getattr(ref, name), exact, name)
            assert robot.contact_index == ref.contact_index and robot.time_s == ref.time_s
            for o, want_o in zip(env.objects, objs, strict=True):
                assert_same(o.pose.rotation, want_o.pose.rotation, exact)
                assert_same(o.pose.translation, want_o.pose.translation, exact)
                assert_same(o.velocity, want_o.velocity, exact)
                assert_same(o.yaw_rate, want_o.yaw_rate, exact)
    # the script did what it is for: it touched all three, and the bullet slid and turned
    assert n_readings["bullet"] >= 10 and min(n_readings.values()) >= 10, n_readings
    moved = bullet.pose.translation - np.asarray(cb)
    assert np.hypot(moved[0], moved[1]) > 2 * MM
    turned = math.atan2(bullet.pose.rotation[1, 0], bullet.pose.rotation[0, 0])
    assert abs(turned - math.radians(30)) > math.radians(1)


def test_pd_step_response_is_the_exact_discrete_solution():
    """In free space the robot follows the semi-implicit Euler recurrence of the PD loop,
    ``v' = v + dt (kp (x_c - x) - kd v) / m``, ``x' = x + dt v'``, solved here by matrix
    powers (the step is small enough for neither clamp to act)."""
    cfg = RobotConfig(force_noise_n=0.0, normal_noise_deg=0.0)
    robot = Robot(cfg)
    env = Environment([])
    target = np.array([2 * MM, -1 * MM, 0.5 * MM])
    robot.command(target)
    dt, n = 0.001, 400
    m, kp, kd = cfg.mass_kg, cfg.kp, cfg.damping
    # error state e = x - x_c, v: [e; v]' = A [e; v]
    a = np.array([[1 - dt * dt * kp / m, dt * (1 - dt * kd / m)], [-dt * kp / m, 1 - dt * kd / m]])
    peak_force = 0.0
    for i in range(1, n + 1):
        robot.advance(dt, env)
        e, v = np.linalg.matrix_power(a, i) @ np.array([-1.0, 0.0])  # per unit initial error
        np.testing.assert_allclose(robot.position, target + e * target, rtol=0, atol=1e-15)
        np.testing.assert_allclose(robot.velocity, v * target, rtol=0, atol=1e-13)
        peak_force = max(peak_force, float(np.linalg.norm(kp * (target - robot.position))))
    assert peak_force < cfg.max_force
    # and the discrete solution is the continuous critically damped one to O(dt)
    w = math.sqrt(kp / m)
    t = n * dt
    assert robot.position[0] == pytest.approx(
        target[0] * (1 - (1 + w * t) * math.exp(-w * t)), abs=2e-3 * target[0]
    )


@pytest.mark.parametrize("tilt_deg", [0.0, 30.0])
def test_resting_contact_force_is_k_times_depth_along_the_tilted_normal(tmp_path, tilt_deg):
    """A frictionless table tilted about x; the robot is commanded 3 mm into it along its
    normal: PD and contact spring in series settle at ``s = (kp s_c + k r) / (kp + k)``
    along the normal, with the contact force ``k (r - s)`` along it."""
    pose = f"pose: {{orientation: {x_tilt_quaternion(tilt_deg)}}}"
    frictionless = "{stiffness: 600, damping: 0.5, static_friction: 0.0, dynamic_friction: 0.0}"
    site = make_site(tmp_path, table_pose=pose, material=frictionless)
    cfg = site.config.robot
    r, kp, k = cfg.radius_m, cfg.kp, 600.0
    h = math.radians(tilt_deg)
    normal = np.array([0.0, -math.sin(h), math.cos(h)])
    site.robot.place(normal * (r + 5 * MM))
    s_c = r - 3 * MM
    site.command(normal * s_c)
    site.step(1.5)
    s = (kp * s_c + k * r) / (kp + k)
    np.testing.assert_allclose(site.robot.position, normal * s, atol=1e-9)
    np.testing.assert_allclose(site.robot.force, k * (r - s) * normal, rtol=1e-6, atol=1e-9)
    assert site.robot.contact_index == 0


def test_a_free_object_under_a_constant_push_moves_as_the_closed_form(tmp_path):
    """A constant force F through the centre: after n ticks the speed is
    ``n dt (F / m - mu g)`` (velocity-level Coulomb friction) and the distance the sum of
    the speeds times dt; a pure couple T turns it at ``n (dt T / I - dw)`` with the
    friction decrement ``dw = mu m g r_f dt / I``, about its centre (which stays put)."""
    extra = """
  - name: puck
    shape: sphere
    pose: {position: [1.0, 0, 0.5]}
    scale: 0.5
    eps: 0.02
    material: {stiffness: 800}
    dynamics: {kind: free, mass_kg: 0.05, ground_friction: 0.2}
"""
    site = make_site(tmp_path, extra)
    env = site.env
    k = env.index("puck")
    puck = env.objects[k]
    m, mu = 0.05, 0.2
    a, b = puck.footprint()
    inertia = m * (a * a + b * b) / 12.0 + 1e-12
    dt, n, force = 0.001, 200, 0.5
    c0 = puck.centre()
    speed = 0.0
    distance = 0.0
    for _ in range(n):
        world_mod.push(env.pose, env.params, env.motion, k, force, 0.0, 0.0, *c0)
        env.step(dt)
        speed += dt * (force / m - mu * GRAVITY)
        distance += speed * dt
    assert puck.velocity[0] == pytest.approx(speed, rel=1e-9)
    assert puck.pose.translation[0] - c0[0] == pytest.approx(distance, rel=1e-9)
    np.testing.assert_array_equal(puck.pose.rotation, np.eye(3))  # no torque, no turn
    # a couple: +F at +y, -F at -y (no net force): torque -2 h F about z
    puck.velocity = np.zeros(3)
    c1 = puck.centre()
    h, f_couple = 0.01, 0.05
    dw = mu * m * GRAVITY * (a + b) / 6.0 * dt / inertia
    w, angle = 0.0, 0.0
    for _ in range(n):
        world_mod.push(env.pose, env.params, env.motion, k, f_couple, 0, 0, c1[0], c1[1] + h, c1[2])
        world_mod.push(
            env.pose, env.params, env.motion, k, -f_couple, 0, 0, c1[0], c1[1] - h, c1[2]
        )
        env.step(dt)
        w += dt * (-2 * h * f_couple) / inertia + dw  # (negative rate: friction adds)
        angle += w * dt
    assert puck.yaw_rate == pytest.approx(w, rel=1e-9)
    got = math.atan2(puck.pose.rotation[1, 0], puck.pose.rotation[0, 0])
    assert got == pytest.approx(angle, rel=1e-9)
    np.testing.assert_allclose(puck.centre(), c1, atol=1e-15)
    np.testing.assert_array_equal(puck.velocity, 0.0)


def test_setting_an_objects_pose_is_seen_by_the_kernels(tmp_path):
    """The packed arrays follow the objects' attributes: a table moved up by 5 mm is where
    the next contact query finds it; a robot that started touching it no longer does
    once it is moved away."""
    site = make_site(tmp_path)
    env = site.env
    r = site.config.robot.radius_m
    p = np.array([0.0, 0.0, r + 2 * MM])
    assert env.contacts(p, r) == []
    table = env.objects[0]
    table.pose = Similarity(table.pose.rotation, table.pose.translation + [0, 0, 5 * MM], 1.0)
    (c,) = env.contacts(p, r)
    assert c.index == 0 and c.depth == pytest.approx(3 * MM, abs=1e-12)
    np.testing.assert_allclose(c.normal, [0, 0, 1], atol=1e-12)
    table.pose = Similarity(table.pose.rotation, table.pose.translation - [0, 0, 5 * MM], 1.0)
    assert env.contacts(p, r) == []


def test_sensor_noise_blocks_draw_the_same_values_as_single_draws(tmp_path):
    """The robot draws its noise in blocks; the measured force is still ``F + N(0, s)``
    of the same generator draw by draw (here with no contact: three draws per tick),
    and assigning a new ``rng`` starts from that generator's first draw."""
    site = make_site(tmp_path, config=SiteConfig())
    robot = site.robot
    s = robot.config.force_noise_n
    for seed in (3, 4):
        robot.rng = np.random.default_rng(seed)
        single = np.random.default_rng(seed)
        for _ in range(5000):  # more than one block
            site.step(0.001)
            np.testing.assert_array_equal(robot.measured_force, single.normal(0.0, s, 3))


def test_rls_kernel_is_the_numpy_update_bit_for_bit():
    """The RLS step (a numba kernel) against the numpy update it replaced, over a seeded
    stream of contacts with episodes (exactly, as above); and it recovers the stiffness."""
    from services.remote_site.estimation import StiffnessRLS

    exact = numpy_sums_like_the_kernels()
    rng = np.random.default_rng(11)
    rls = StiffnessRLS(500.0, 0.999)
    theta, p = rls.theta.copy(), rls.P.copy()
    noise, f = rls.noise, rls.forgetting
    for i in range(3000):
        if i % 400 == 0:
            rls.new_episode()
            p[2, :] = 0.0
            p[:, 2] = 0.0
            p[2, 2] = rls.C0
        depth, rate = rng.uniform(0, 3e-3), rng.normal(0, 0.01)
        force = 800.0 * depth + 0.5 * rate + 0.2 * (i // 400) + rng.normal(0, 0.01)
        rls.update(depth, rate, force)
        phi = np.array([depth / rls.D0, rate / rls.V0, 1.0])
        p_phi = p @ phi
        gain = p_phi / (f + float(phi @ p_phi))
        error = force - float(phi @ theta)
        noise = f * noise + (1 - f) * error * error
        theta = theta + gain * error
        p = (p - np.outer(gain, p_phi)) / f
        tr = float(np.trace(p))
        if tr > rls.P_max:
            p *= rls.P_max / tr
        assert_same(rls.theta, theta, exact)
        assert_same(rls.P, p, exact)
        assert_same(rls.noise, noise, exact)
    assert rls.stiffness == pytest.approx(800.0, rel=0.01)
