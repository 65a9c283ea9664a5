"""Triangles, certified bound, measured error and time per method on the study's shapes.

Baseline: the certified global-spacing mesh of the same shape and eps, measured
in the same run (column ``x global`` = triangles / global triangles). For the
unit sphere the inscribed-mesh lower bound ``4 pi / Omega_eq(theta)`` (about
4.84 R / eps) is given as ``x LB``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from mmt.bench import BenchResult, Column, _occ, median_seconds
from tessellator import METHODS, STUDY_SHAPES, Mesh, measure, tessellate
from tessellator.mesh import triangle_quality

HELP = "tessellation: triangles, certified bound, measured error and time per method and eps"
DEFAULT_EPS = (0.5, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002)


def sphere_lower_bound(eps: float, radius: float = 1.0) -> float:
    """Fewest triangles of any mesh with vertices on a sphere and Hausdorff error <= eps.

    A triangle inscribed in the sphere deviates by ``R - sqrt(R^2 - rho^2)`` where
    rho is its circumradius, so ``rho <= sqrt(2 R eps - eps^2)``; the equilateral
    triangle of that circumradius covers the largest solid angle Omega_eq, and the
    triangles' radial projections must cover the sphere: N >= 4 pi / Omega_eq.
    """
    r = radius
    sin_t = math.sqrt(max(0.0, 2 * r * eps - eps * eps)) / r
    if sin_t >= 1.0:
        return 4.0  # a tetrahedron-scale tolerance: the bound degenerates
    cos_t = math.sqrt(1 - sin_t * sin_t)
    angles = np.radians([90.0, 210.0, 330.0])
    verts = np.stack([sin_t * np.cos(angles), sin_t * np.sin(angles), np.full(3, cos_t)], 1)
    a, b, c = verts
    omega = 2 * math.atan2(abs(np.dot(a, np.cross(b, c))), 1 + a @ b + b @ c + c @ a)
    return 4 * math.pi / omega


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shapes", nargs="+", default=list(STUDY_SHAPES), choices=list(STUDY_SHAPES))
    p.add_argument("--eps", nargs="+", type=float, default=list(DEFAULT_EPS))
    p.add_argument(
        "--methods",
        nargs="+",
        default=["global", "paper", "adaptive", "occ"],
        help="occ rows need the optional cadquery-ocp wheel (pip install '.[occ]'); they are "
        "skipped with a note when it is missing",
    )
    p.add_argument("--repeat", type=int, default=3, help="timing repeats; the median is quoted")
    p.add_argument("--samples", type=int, default=10_000, help="meter samples per mesh")
    p.add_argument(
        "--plot", default="out/bench-tessellate.png", help="PNG of triangles vs eps ('' to skip)"
    )


def _mesh(method: str, surface, eps: float, repeat: int) -> tuple[float, Mesh]:
    if method == "occ":
        verts, faces, seconds = _occ.occ_mesh(surface, eps, repeat)
        stats = {"error_bound": None, "certified": False, **triangle_quality(verts, faces)}
        return seconds, Mesh(verts, faces, np.zeros_like(verts), stats)
    return median_seconds(lambda: tessellate(surface, eps, method), repeat)


def run(args: argparse.Namespace) -> BenchResult:
    methods = list(dict.fromkeys(["global", *args.methods]))  # the baseline always runs
    notes: list[str] = []
    if "occ" in methods and not _occ.available():
        methods.remove("occ")
        notes.append("occ: skipped, OCP is not installed (pip install '.[occ]').")
    unknown = [m for m in methods if m not in (*METHODS, "occ")]
    if unknown:
        from mmt.errors import UsageError

        raise UsageError(
            f"--methods: unknown {', '.join(unknown)}; choose from {', '.join(METHODS)}, occ"
        )
    rows = []
    jobs = [(s, e, m) for s in args.shapes for e in args.eps for m in methods]
    from tqdm import tqdm

    baseline: dict[tuple[str, float], int] = {}
    for shape, eps, method in tqdm(jobs, desc="bench tessellate", file=sys.stderr, leave=False):
        surface = STUDY_SHAPES[shape]()
        seconds, mesh = _mesh(method, surface, eps, args.repeat)
        report = measure(surface, mesh, samples=args.samples)
        st = mesh.stats
        if method == "global":
            baseline[(shape, eps)] = mesh.triangles
        row = {
            "shape": shape,
            "eps": eps,
            "method": method,
            "triangles": mesh.triangles,
            "error_bound": st["error_bound"],
            "certified": bool(st.get("certified")),
            "measured_error": report.hausdorff,
            "measured_over_eps": report.hausdorff / eps,
            "seconds": seconds,
            "triangles_per_s": mesh.triangles / seconds,
            "vs_global": mesh.triangles / baseline[(shape, eps)],
            "min_angle_deg": st["min_angle_deg"],
        }
        if shape == "sphere":
            row["vs_lower_bound"] = mesh.triangles / sphere_lower_bound(eps)
        rows.append(row)
    notes += summary(rows)
    notes += [
        "x global: triangles / certified global-spacing triangles (same shape, eps, run).",
        "x LB: triangles / inscribed lower bound 4*pi/Omega_eq (unit sphere only).",
        f"time: median of {args.repeat} runs, one process; measured: two-sided Hausdorff "
        f"estimate ({args.samples} area samples + 200x200 grid + vertices/midpoints/centroids).",
        "occ: BRepMesh_IncrementalMesh(face, linear deflection = eps, angular 0.5 rad); its "
        "error is measured, it claims no bound.",
    ]
    if args.plot:
        notes.append(f"plot: {plot(rows, args.plot)}")
    columns = [
        Column("shape", "shape"),
        Column("eps", "eps", "{:g}"),
        Column("method", "method"),
        Column("triangles", "triangles", "{:,}"),
        Column("error_bound", "bound", "{:.3g}"),
        Column("certified", "cert"),
        Column("measured_error", "measured", "{:.3g}"),
        Column("measured_over_eps", "meas/eps", "{:.3f}"),
        Column("seconds", "time s", "{:.4f}"),
        Column("triangles_per_s", "tri/s", "{:,.0f}"),
        Column("vs_global", "x global", "{:.3f}"),
        Column("vs_lower_bound", "x LB", "{:.2f}"),
        Column("min_angle_deg", "min angle", "{:.1f}"),
    ]
    return BenchResult("mmt bench tessellate", columns, rows, notes)


def summary(rows: list[dict]) -> list[str]:
    """The ratios the adaptive-tessellation targets are stated in (same run)."""
    out = []
    for method in sorted({r["method"] for r in rows} - {"global"}):
        mine = [r for r in rows if r["method"] == method]
        key = [r["vs_global"] for r in mine if r["eps"] in (0.05, 0.01, 0.002)]
        if key:
            out.append(
                f"{method}: median triangles / global over eps in {{0.05, 0.01, 0.002}} "
                f"= {np.median(key):.3f} ({len(key)} rows)"
            )
        lb = [f"{r['eps']:g}: {r['vs_lower_bound']:.2f}" for r in mine if "vs_lower_bound" in r]
        if lb:
            out.append(f"{method}: unit sphere triangles / inscribed lower bound: " + ", ".join(lb))
        over = [r for r in mine if r["measured_error"] > r["eps"]]
        out.append(f"{method}: meshes with measured error > eps: {len(over)} of {len(mine)}")
        speed = [r["triangles_per_s"] for r in mine if r["triangles"] >= 5000]
        if speed:
            out.append(
                f"{method}: median output triangles/s (meshes >= 5000 triangles) "
                f"= {np.median(speed):,.0f}"
            )
    return out


def plot(rows: list[dict], path: str) -> str:
    """Triangles vs eps per shape and method (log-log), like the study's Fig. 7."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    shapes = list(dict.fromkeys(r["shape"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(1, len(shapes), figsize=(4 * len(shapes), 3.6), squeeze=False)
    for ax, shape in zip(axes[0], shapes, strict=True):
        for method in methods:
            pts = sorted(
                (r["eps"], r["triangles"])
                for r in rows
                if r["shape"] == shape and r["method"] == method
            )
            if pts:
                ax.loglog(*zip(*pts, strict=True), marker="o", label=method)
        if shape == "sphere":
            eps = sorted({r["eps"] for r in rows if r["shape"] == shape})
            ax.loglog(eps, [sphere_lower_bound(e) for e in eps], "k--", label="lower bound")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(shape)
        ax.set_xlabel("eps (model units)")
        ax.invert_xaxis()
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("triangles")
    axes[0][0].legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
