"""Issue 9's "done when" force envelope, checked through the offline renderer.

For the tool sphere's penetration ``d`` into the *true* surface (closed forms for the
sphere and the torus; the bullet and hourglass from a dense profile of the exact NURBS
meridian, these shapes being surfaces of revolution) and the mesh tolerance ``eps``:

* ``|F| <= k (d+ + eps) + 0.1 N`` always;
* ``|F| >= k (d - eps) - 0.1 N`` once ``d > eps + 0.1 mm``;
* the force within 10 degrees of the true normal (frictionless).

Skims (0.5-1.5 mm deep, along parallels) and presses (along the normal to 2.5 mm)
over the sphere, the torus outside and inside (saddle), the bullet's nose and side,
the hourglass waist (saddle), at 0.1, 0.5 and 2 m/s. The forces are the renderer's
(``rfx..``); the sent force (``fx..``, after the passivity controller and safety) is
checked against the upper bound too.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from matplotlib.path import Path as PolyPath
from reference_geometry import revolution_distance

from operator_client.client import OperatorClient
from operator_client.model_source import LocalTessellation
from operator_client.render_offline import (
    OUTPUT_COLUMNS,
    read_output,
    render_trajectory,
    write_output,
)
from protocol.scene import load_scene
from tessellator import bullet, hourglass, sphere, torus
from tessellator.measure import grid_points

UNIT = 0.025  # m per model unit
#: mesh tolerance per shape, model units (k * eps = 0.1 N at 800 N/m for 0.005); the
#: bullet's nose and the hourglass waist are curved 2-3x tighter, so finer meshes there
EPS = {"sphere": 0.005, "torus": 0.005, "bullet": 0.002, "hourglass": 0.002}
K = 800.0
RADIUS = 0.001
SPEEDS = (0.1, 0.5, 2.0)
COL = {name: i for i, name in enumerate(OUTPUT_COLUMNS)}

#: name, shape, position (model units)
OBJECTS = [
    ("sphere", sphere, (-4.0, 0.0, 0.0)),
    ("torus", torus, (0.0, 0.0, 0.0)),
    ("bullet", bullet, (4.0, 0.0, 0.0)),
    ("hourglass", hourglass, (8.0, 0.0, 0.0)),
]

SCENE = """\
version: 1
name: envelope
workspace: {{device_diameter_m: 0.1, world_diameter: 1.0, object_scale: 0.25,
            center: [0.0, 0.0, 0.0]}}
tool: {{radius_m: {radius}}}
objects:
{objects}
"""
OBJECT = """\
  - name: {name}
    shape: {name}
    pose: {{position: [{x}, {y}, {z}]}}
    eps: {eps}
    material: {{stiffness: {k}, damping: 0.0, static_friction: 0.0, dynamic_friction: 0.0,
               force_shading: true}}
"""


def scene_text() -> str:
    objs = "".join(
        OBJECT.format(name=n, x=p[0], y=p[1], z=p[2], eps=EPS[n], k=K) for n, _, p in OBJECTS
    )
    return SCENE.format(radius=RADIUS, objects=objs)


class Revolved:
    """Signed distance (m, negative inside) to an exact surface of revolution about z,
    placed at ``origin`` (m): from its meridian, ``profile (n, 2)`` = (rho, z) in metres."""

    def __init__(self, shape, origin_m: np.ndarray) -> None:
        u = np.linspace(0.0, 1.0, 4001)
        pts = grid_points(shape(), u, np.array([0.0]))[:, 0, :] * UNIT
        self.profile = np.column_stack([pts[:, 0], pts[:, 2]])
        closed = np.vstack([self.profile, [[0.0, self.profile[-1, 1]], [0.0, self.profile[0, 1]]]])
        self.region = PolyPath(closed)
        self.origin = origin_m
        self.name = shape.__name__

    def __call__(self, p: np.ndarray) -> np.ndarray:
        q = np.atleast_2d(p) - self.origin
        rz = np.column_stack([np.hypot(q[:, 0], q[:, 1]), q[:, 2]])
        out = revolution_distance(q, self.profile)  # exact per segment, chord error < 1e-8 m
        inside = self.region.contains_points(rz)
        return np.where(inside, -out, out)


def closed_form(name: str, origin: np.ndarray):
    if name == "sphere":
        return lambda p: np.linalg.norm(np.atleast_2d(p) - origin, axis=1) - UNIT
    if name == "torus":

        def torus_distance(p):
            q = np.atleast_2d(p) - origin
            return np.hypot(np.hypot(q[:, 0], q[:, 1]) - UNIT, q[:, 2]) - 0.5 * UNIT

        return torus_distance
    return None


def normal(dist, p: np.ndarray, h: float = 1e-6) -> np.ndarray:
    g = np.array([(dist(p + e)[0] - dist(p - e)[0]) / (2 * h) for e in np.eye(3) * h])
    return g / np.linalg.norm(g)


def strokes(name: str, origin: np.ndarray, dist, rng) -> list[tuple[str, float, np.ndarray]]:
    """(kind, speed, (n, 3) positions at 1 kHz) for one shape."""
    # profile points (model units) where the skims run: (u on the meridian)
    where = {
        "sphere": [0.3, 0.5],
        "torus": [0.0, 0.5],  # outer and inner equator (the saddle)
        "bullet": [0.15, 0.5],  # nose and side
        "hourglass": [0.5],  # the waist (a saddle)
    }[name]
    shape = dict((n, s) for n, s, _ in OBJECTS)[name]()
    out = []
    for u in where:
        uu = np.array([u - 1e-4, u, u + 1e-4])
        m = grid_points(shape, uu, np.array([0.0]))[:, 0, :] * UNIT  # meridian points, m
        rho, z = m[1, 0], m[1, 2]
        g = normal(dist, m[1] + origin)  # outward normal of the exact surface there
        nvec = np.array([g[0], g[2]])
        for speed in SPEEDS:
            depth = rng.uniform(0.5e-3, 1.5e-3)
            c = RADIUS - depth  # tool centre distance outside the surface
            r_c, z_c = rho + c * nvec[0], z + c * nvec[1]
            if r_c <= 2e-3:
                continue
            phi0 = rng.uniform(0, 2 * np.pi)
            ticks = int(0.015 / speed * 1000) + 1
            phis = phi0 + np.arange(ticks) * speed * 1e-3 / r_c
            skim = np.column_stack([r_c * np.cos(phis), r_c * np.sin(phis), np.full(ticks, z_c)])
            out.append(("skim", speed, _approach(skim, nvec, phi0) + origin))
            # press along the normal from 3 mm outside to 2.5 mm penetration, and back
            s = np.arange(0.0, 0.0055, speed * 1e-3)
            off = np.concatenate([RADIUS + 0.003 - s, (RADIUS - 0.0025 + s)[1:]])
            press = np.column_stack(
                [
                    (rho + off * nvec[0]) * np.cos(phi0),
                    (rho + off * nvec[0]) * np.sin(phi0),
                    z + off * nvec[1],
                ]
            )
            out.append(("press", speed, press + origin))
    return out


def _approach(skim: np.ndarray, nvec: np.ndarray, phi0: float) -> np.ndarray:
    """30 ticks from 4 mm outside down to the skim's start, then the skim, then back up."""
    out_dir = np.array([nvec[0] * np.cos(phi0), nvec[0] * np.sin(phi0), nvec[1]])
    first = skim[0]
    down = first + np.linspace(0.004, 0.0, 30)[:, None] * out_dir
    last_dir = out_dir.copy()
    ang = np.arctan2(skim[-1, 1], skim[-1, 0])
    last_dir[:2] = nvec[0] * np.array([np.cos(ang), np.sin(ang)])
    up = skim[-1] + np.linspace(0.0, 0.004, 30)[1:, None] * last_dir
    return np.vstack([down, skim, up])


@pytest.fixture(scope="module")
def world_and_scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "envelope.yaml"
    path.write_text(scene_text())
    scene = load_scene(path)
    world = OperatorClient(scene, LocalTessellation(), log=lambda m: None).load_meshes()
    return world, scene, path


@pytest.mark.parametrize("name", [n for n, _, _ in OBJECTS])
def test_force_envelope_through_the_offline_renderer(world_and_scene, name):
    world, scene, _ = world_and_scene
    k = scene.index(name)
    origin = world.objects[k].pose.translation
    shape = dict((n, s) for n, s, _ in OBJECTS)[name]
    dist = closed_form(name, origin) or Revolved(shape, origin)
    eps_m = EPS[name] * UNIT
    rng = np.random.default_rng(11)
    checked_low = checked_angle = 0
    for kind, speed, path in strokes(name, origin, dist, rng):
        t = np.arange(len(path)) * 1e-3
        rows = render_trajectory(world, t, path, RADIUS)
        d = RADIUS - dist(path)  # true penetration of the tool sphere
        raw = np.linalg.norm(rows[:, COL["rfx"] : COL["rfz"] + 1], axis=1)
        sent = np.linalg.norm(rows[:, COL["fx"] : COL["fz"] + 1], axis=1)
        upper = K * (np.maximum(d, 0.0) + eps_m) + 0.1
        where = f"{name} {kind} {speed} m/s"
        assert np.all(raw <= upper), (where, np.max(raw - upper))
        assert np.all(sent <= upper), (where, np.max(sent - upper))
        deep = d > eps_m + 1e-4
        lower = K * (d - eps_m) - 0.1
        assert np.all(raw[deep] >= lower[deep]), (where, np.min(raw[deep] - lower[deep]))
        checked_low += int(deep.sum())
        for i in np.nonzero(deep & (raw > 0.3))[0][::5]:
            f = rows[i, COL["rfx"] : COL["rfz"] + 1]
            ang = np.degrees(np.arccos(np.clip(f @ normal(dist, path[i]) / raw[i], -1, 1)))
            assert ang <= 10.0, (where, i, ang)
            checked_angle += 1
    assert checked_low > 50 and checked_angle > 20


def test_mmt_render_cli_writes_the_columns_and_is_deterministic(world_and_scene, tmp_path):
    world, scene, scene_path = world_and_scene
    origin = world.objects[scene.index("sphere")].pose.translation
    z = np.concatenate([np.linspace(0.03, 0.0235, 40), np.full(30, 0.0235)])
    path = np.column_stack([np.zeros_like(z), np.zeros_like(z), z]) + origin
    traj = tmp_path / "in.csv"
    np.savetxt(
        traj,
        np.column_stack([np.arange(len(z)) * 1e-3, path]),
        delimiter=",",
        header="t,x,y,z",
        comments="",
    )
    outs = []
    for i in range(1):
        out = tmp_path / f"out{i}.csv"
        res = subprocess.run(
            [
                sys.executable,
                "-m",
                "mmt.cli",
                "render",
                "--scene",
                str(scene_path),
                "--trajectory",
                str(traj),
                "-o",
                str(out),
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert res.returncode == 0, res.stderr
        outs.append(out.read_bytes())
    cols = read_output(tmp_path / "out0.csv")
    assert list(cols)[:11] == ["t", "x", "y", "z", "fx", "fy", "fz", "px", "py", "pz", "contact"]
    # the hand 2.5 mm into the sphere's top (the 1 mm tool 1.5 mm in): about k * 2.5 mm
    assert cols["contact"][-1] == 1
    assert cols["fz"][-1] == pytest.approx(K * 0.0025, abs=K * EPS["sphere"] * UNIT + 0.1)
    # the same bytes through the Python function, in another process: deterministic
    rows = render_trajectory(world, np.arange(len(z)) * 1e-3, path, RADIUS)
    write_output(tmp_path / "py.csv", rows)
    assert (tmp_path / "py.csv").read_bytes() == outs[0]


def test_mmt_render_bad_trajectory_is_a_one_line_error(world_and_scene, tmp_path):
    _, _, scene_path = world_and_scene
    bad = tmp_path / "bad.csv"
    bad.write_text("time,x,y,z\n0,0,0,0\n0.001,0,0,0\n")
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "mmt.cli",
            "render",
            "--scene",
            str(scene_path),
            "--trajectory",
            str(bad),
            "-o",
            str(tmp_path / "o.csv"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode != 0 and "header must start with t,x,y,z" in res.stderr
    assert "Traceback" not in res.stderr
