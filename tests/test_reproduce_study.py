"""``mmt reproduce study``: a reduced run (the sphere at two eps) and the claims logic.

The reduced run's files must exist and its numbers must agree with what an
independent computation gives: triangle counts and errors by calling the
tessellator and the meter again, and the sphere's mesh-to-surface distance in
closed form (vertices on the unit sphere: the mesh point nearest the centre sets
it, 1 - min |q|, found here by brute-force point-triangle distances).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from mmt.cli import main
from mmt.reproduce import claims, evidence
from mmt.reproduce.figures import section
from mmt.reproduce.study import StudyRun, run_study
from tessellator import derivative_bounds, measure, sphere, tessellate
from tessellator.evaluate import points

EPS = [0.1, 0.02]
SAMPLES = 2000


@pytest.fixture(scope="module")
def reduced(tmp_path_factory) -> tuple[Path, StudyRun]:
    out = tmp_path_factory.mktemp("study")
    run = run_study(
        out,
        shapes=["sphere"],
        eps=EPS,
        methods=["paper", "global", "adaptive"],
        samples=SAMPLES,
        jobs=1,
        occ=False,
        show_progress=False,
    )
    return out, run


def read_numbers(out: Path) -> list[dict[str, str]]:
    with open(out / "numbers.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def number(rows, section_, shape, method, eps, quantity) -> float:
    hits = [
        r
        for r in rows
        if r["section"] == section_
        and r["shape"] == shape
        and r["method"] == method
        and (eps is None or (r["eps"] and math.isclose(float(r["eps"]), eps)))
        and r["quantity"] == quantity
    ]
    assert len(hits) == 1, (section_, shape, method, eps, quantity, len(hits))
    return float(hits[0]["value"])


def point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Distance from point p (3,) to each triangle (m, 3, 3), brute force: the plane foot if
    it lies inside, else the nearest of the three edges."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    foot = p - np.einsum("ij,ij->i", p - a, n)[:, None] * n
    inside = np.ones(len(tri), bool)
    for x, y in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(y - x, foot - x), n) >= 0
    best = np.where(inside, np.linalg.norm(p - foot, axis=1), np.inf)
    for x, y in ((a, b), (b, c), (c, a)):
        d = y - x
        t = np.clip(np.einsum("ij,ij->i", p - x, d) / np.einsum("ij,ij->i", d, d), 0, 1)
        best = np.minimum(best, np.linalg.norm(p - (x + t[:, None] * d), axis=1))
    return best


# -- the reduced run ------------------------------------------------------------------


def test_files_exist(reduced):
    out, _ = reduced
    names = sorted(p.name for p in out.iterdir())
    for n in range(5, 10):
        pngs = [x for x in names if x.startswith(f"fig{n}") and x.endswith(".png")]
        assert len(pngs) == 1, names
        data = (out / pngs[0]).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    for name in ("numbers.csv", "meshes.csv", "report.md"):
        assert (out / name).stat().st_size > 0


def test_numbers_match_an_independent_recomputation(reduced):
    out, _ = reduced
    rows = read_numbers(out)
    s = sphere()
    for method in ("paper", "global", "adaptive"):
        for eps in EPS:
            mesh = tessellate(sphere(), eps, method)
            assert number(rows, "mesh", "sphere", method, eps, "triangles") == mesh.triangles
            report = measure(s, mesh, samples=SAMPLES)
            got = number(rows, "mesh", "sphere", method, eps, "measured_error")
            assert got == pytest.approx(report.hausdorff, rel=1e-12)
            # closed form: vertices on the unit sphere, so the mesh point nearest the centre
            # is the mesh's farthest point from the surface
            exact = 1.0 - point_triangle_distance(np.zeros(3), mesh.vertices[mesh.faces]).min()
            m2s = number(rows, "mesh", "sphere", method, eps, "mesh_to_surface")
            assert 0.9 * exact <= m2s <= exact * (1 + 1e-9) + 1e-12
            assert got >= m2s
            bound = number(rows, "mesh", "sphere", method, eps, "error_bound")
            assert exact <= bound * (1 + 1e-9)


def test_report_states_each_claim_with_the_runs_numbers(reduced):
    out, run = reduced
    text = (out / "report.md").read_text()
    table = claims.evaluate(run)
    assert {c.key for c in table} >= {
        "error_below_eps",
        "error_near_tenth",
        "inverse_proportional",
        "shape_ratios",
        "pole_concentration",
        "smooth_at_50um",
    }
    for c in table:
        assert c.claim.replace("|", "\\|") in text
        assert f"**{c.verdict}**" in text
    rows = read_numbers(out)
    # the numbers the report quotes are the ones in numbers.csv
    worst = number(rows, "worst_case", "quadratic_bowl", "paper", 0.01, "measured_error")
    assert f"{worst / 0.01:.4f}" in text
    paper_max = max(number(rows, "mesh", "sphere", "paper", e, "measured_over_eps") for e in EPS)
    assert f"max measured error {paper_max:.3f} eps" in text
    # the run's cost is reported
    assert "wall" in text and "load average" in text and "CPU" in text


def test_nine_eighths_evidence_for_the_papers_step(reduced):
    _, run = reduced
    w = run.evidence["worst_case"]
    assert w["closed_form_error"] == pytest.approx(9 / 8 * w["eps"], rel=1e-8)
    # the meter finds the closed-form deviation, above eps; the theorem bound covers it
    assert w["paper"]["measured_error"] == pytest.approx(w["closed_form_error"], rel=1e-6)
    assert w["paper"]["measured_error"] > w["eps"]
    assert w["paper"]["error_bound"] >= w["paper"]["measured_error"]
    assert not w["paper"]["certified"]
    assert w["global"]["certified"] and w["global"]["measured_error"] <= w["eps"]
    c = claims.claim_error_below_eps(run)
    assert c.verdict == claims.HOLDS_NOT_GUARANTEED
    assert c.numbers["worst_case_measured_over_eps"] > 1.12


def test_quadratic_bowl_is_the_closed_form():
    s = evidence.quadratic_bowl(1.7, 0.8)
    rng = np.random.default_rng(3)
    u, v = rng.uniform(-0.8, 0.8, 50), rng.uniform(-0.8, 0.8, 50)
    np.testing.assert_allclose(
        points(s, u, v), np.column_stack([u, v, 1.7 * (u * u + v * v)]), atol=1e-12
    )


def test_homogeneous_control_nets_underestimate_the_spheres_derivatives():
    s = sphere()
    nets = evidence.control_net_bounds(s, "homogeneous")
    # research/tessellation.md §2.2 (other u/v order): homogeneous nets (18.75, 17.53, 4.69)
    np.testing.assert_allclose(nets, [4.69, 17.53, 18.75], atol=0.01)
    sampled = evidence.sampled_second_derivatives(s, 401)
    np.testing.assert_allclose(sampled, [10.98, 19.79, 43.92], atol=0.02)
    assert np.all(nets < sampled)
    b = derivative_bounds(s)
    assert np.all(np.array([b.d_uu, b.d_uv, b.d_vv]) >= sampled)


def test_section_of_an_inscribed_sphere_mesh_lies_between_the_bounds():
    mesh = tessellate(sphere(), 0.02, "global")
    segs = section(mesh.vertices, mesh.faces)
    # a chain of chords over the half circle: its length is just below pi
    length = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1).sum()
    assert 0.99 * math.pi < length < math.pi
    assert segs[..., 1].max() > 0.99 and segs[..., 1].min() < -0.99
    r = np.hypot(segs[..., 0], segs[..., 1])
    assert r.max() <= 1 + 1e-12
    assert r.min() >= 1 - mesh.stats["error_bound"]
    assert (segs[..., 0] >= -1e-12).all()


def test_pole_ratio():
    rng = np.random.default_rng(0)
    z = rng.uniform(-1, 1, 200_000)  # the sphere's area is uniform in height (Archimedes)
    assert claims.pole_ratio(rng.uniform(-1, 1, 50_000), z) == pytest.approx(1.0, abs=0.03)
    poles = np.concatenate([rng.uniform(0.8, 1, 5000), rng.uniform(-1, 1, 5000)])
    # 5000 + 1000 of 10,000 in the top/bottom 20 % band (share 0.2 of the area): 3x
    assert claims.pole_ratio(poles, z) == pytest.approx(3.0, rel=0.05)


def test_sphere_area_heights_are_uniform(reduced):
    _, run = reduced
    z = run.evidence["heights"]["sphere"]["area_z"]
    counts = np.histogram(z, np.linspace(-1, 1, 11))[0]
    assert np.all(np.abs(counts / counts.mean() - 1) < 0.03)


# -- claims logic on synthetic rows ------------------------------------------------------


def fake_run(rows, worst=None) -> StudyRun:
    shapes = list(dict.fromkeys(r["shape"] for r in rows))
    eps = sorted({r["eps"] for r in rows}, reverse=True)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    ev = {"numbers": []}
    if worst is not None:
        ev["worst_case"] = worst
    return StudyRun(shapes, eps, methods, rows, {}, ev)


def row(shape, method, eps, triangles, ratio):
    return {
        "shape": shape,
        "method": method,
        "eps": eps,
        "triangles": triangles,
        "measured_error": ratio * eps,
        "measured_over_eps": ratio,
        "error_bound": eps,
    }


def test_error_claim_verdicts():
    ok = [row("sphere", "paper", e, 100 / e, 0.5) for e in (0.05, 0.01)]
    assert claims.claim_error_below_eps(fake_run(ok)).verdict == claims.HOLDS
    over = ok + [row("sphere", "paper", 0.002, 5e4, 1.01)]
    assert claims.claim_error_below_eps(fake_run(over)).verdict == claims.CONTRADICTED
    assert claims.claim_error_near_tenth(fake_run(ok)).verdict == claims.NOT_REPRODUCED
    tenth = [row("sphere", "paper", e, 100 / e, 0.1) for e in (0.05, 0.01)]
    assert claims.claim_error_near_tenth(fake_run(tenth)).verdict == claims.HOLDS


def test_inverse_proportional_verdicts():
    eps = (0.05, 0.02, 0.01, 0.005)
    inv = [row(s, "paper", e, 30 / e, 0.5) for s in ("sphere", "torus") for e in eps]
    c = claims.claim_inverse_proportional(fake_run(inv))
    assert c.verdict == claims.HOLDS
    assert c.numbers["slope_paper_sphere"] == pytest.approx(-1.0, abs=1e-9)
    sq = [row("sphere", "paper", e, 30 / e**2, 0.5) for e in eps]
    c = claims.claim_inverse_proportional(fake_run(sq))
    assert c.verdict == claims.NOT_REPRODUCED
    assert c.numbers["slope_paper_sphere"] == pytest.approx(-2.0, abs=1e-9)


def test_shape_ratio_verdicts():
    def rows(factors):
        return [
            row(s, "paper", e, f * 100 / e, 0.5) for s, f in factors.items() for e in (0.1, 0.01)
        ]

    good = {"sphere": 1, "torus": 1.4, "bullet": 2.0, "hourglass": 2.2}
    c = claims.claim_shape_ratios(fake_run(rows(good)))
    assert c.verdict == claims.HOLDS
    assert c.numbers["ratio_paper_hourglass"] == pytest.approx(2.2)
    bad = {**good, "bullet": 0.6}
    assert claims.claim_shape_ratios(fake_run(rows(bad))).verdict == claims.NOT_REPRODUCED


def test_cli_rejects_bad_input(tmp_path, capsys):
    for args in (["--eps", "0"], ["--eps", "nan"], ["--jobs", "0"], ["--survey", "missing.csv"]):
        assert main(["reproduce", "study", "--out", str(tmp_path), *args]) == 2, args
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and err.startswith("mmt reproduce: error:")
