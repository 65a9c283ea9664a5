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
import time
from pathlib import Path

import numpy as np

from mmt.bench import BenchResult, Column, _occ
from tessellator import METHODS, STUDY_SHAPES, Mesh, measure, tessellate
from tessellator.freeform import FREEFORM_SHAPES
from tessellator.incremental import after_control_points, after_pose, after_scale
from tessellator.mesh import triangle_quality
from tessellator.surface import NurbsSurface

#: every shape the benchmark knows: the study's four and the free-form ones
SHAPES = {**STUDY_SHAPES, **FREEFORM_SHAPES}
#: pseudo-method of the benchmark: the adaptive method with ``two_sided=True``
TWO_SIDED = "two_sided"
#: shape corrections timed by --updates: control point (index in the net) moved by 2 % of the size
UPDATE_POINT = {"sphere": (1, 1), "torus": (1, 1), "bullet": (1, 1), "hourglass": (2, 1)}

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
    p.add_argument(
        "--shapes",
        nargs="+",
        default=list(STUDY_SHAPES),
        choices=list(SHAPES),
        help="study shapes (default) and free-form ones: bicubic, rational53 (degree 5x3 "
        "rational), unclamped, patches32 (32-patch closed object)",
    )
    p.add_argument("--eps", nargs="+", type=float, default=list(DEFAULT_EPS))
    p.add_argument(
        "--methods",
        nargs="+",
        default=["global", "paper", "adaptive", TWO_SIDED, "occ"],
        help="tessellator methods, two_sided (adaptive with two_sided=True) and occ; occ rows "
        "need the optional cadquery-ocp wheel (pip install '.[occ]'); they are skipped with a "
        "note when it is missing",
    )
    p.add_argument(
        "--updates",
        type=float,
        default=0.005,
        metavar="EPS",
        help="also time corrections (pose, scale, one moved control point) on each study "
        "shape at this eps (the demo scene's); 0 to skip",
    )
    p.add_argument("--repeat", type=int, default=3, help="timing repeats; the median is quoted")
    p.add_argument("--samples", type=int, default=10_000, help="meter samples per mesh")
    p.add_argument(
        "--plot", default="out/bench-tessellate.png", help="PNG of triangles vs eps ('' to skip)"
    )


def _mesh(method: str, make, eps: float, repeat: int) -> tuple[float, Mesh]:
    """Median seconds over ``repeat`` runs, each on a *fresh* surface object from ``make``
    (nothing cached on a surface object survives into the next run), and the last mesh."""
    if method == "occ":
        verts, faces, seconds = _occ.occ_mesh(make(), eps, repeat)
        stats = {"error_bound": None, "certified": False, **triangle_quality(verts, faces)}
        return seconds, Mesh(verts, faces, np.zeros_like(verts), stats)
    times, mesh = [], None
    for _ in range(max(1, repeat)):
        surface = make()
        t0 = time.perf_counter()
        if method == TWO_SIDED:
            mesh = tessellate(surface, eps, "adaptive", two_sided=True)
        else:
            mesh = tessellate(surface, eps, method)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), mesh


def run(args: argparse.Namespace) -> BenchResult:
    methods = list(dict.fromkeys(["global", *args.methods]))  # the baseline always runs
    notes: list[str] = []
    if "occ" in methods and not _occ.available():
        methods.remove("occ")
        notes.append("occ: skipped, OCP is not installed (pip install '.[occ]').")
    unknown = [m for m in methods if m not in (*METHODS, TWO_SIDED, "occ")]
    if unknown:
        from mmt.errors import UsageError

        raise UsageError(
            f"--methods: unknown {', '.join(unknown)}; choose from {', '.join(METHODS)}, "
            f"{TWO_SIDED}, occ"
        )
    rows = []
    jobs = [(s, e, m) for s in args.shapes for e in args.eps for m in methods]
    from tqdm import tqdm

    baseline: dict[tuple[str, float], int] = {}
    # compile the numba kernels before anything is timed (first calls compile or load them)
    tessellate(STUDY_SHAPES["sphere"](), 0.1)
    tessellate(STUDY_SHAPES["sphere"](), 0.1, two_sided=True)
    for shape, eps, method in tqdm(jobs, desc="bench tessellate", file=sys.stderr, leave=False):
        surface = SHAPES[shape]()
        seconds, mesh = _mesh(method, SHAPES[shape], eps, args.repeat)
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
    occ_rows = {(r["shape"], r["eps"]): r for r in rows if r["method"] == "occ"}
    for r in rows:
        o = occ_rows.get((r["shape"], r["eps"]))
        if o is not None:
            r["vs_occ_time"] = r["seconds"] / o["seconds"]
            r["vs_occ_triangles"] = r["triangles"] / o["triangles"]
    if args.updates > 0:
        rows += update_rows([s for s in args.shapes if s in UPDATE_POINT], args.updates, args)
    notes += summary(rows)
    notes += [
        "x global: triangles / certified global-spacing triangles (same shape, eps, run).",
        "x LB: triangles / inscribed lower bound 4*pi/Omega_eq (unit sphere only).",
        f"time: median of {args.repeat} runs, one process; measured: two-sided Hausdorff "
        f"estimate ({args.samples} area samples + 200x200 grid + vertices/midpoints/centroids).",
        "occ: BRepMesh_IncrementalMesh(face, linear deflection = eps, angular 0.5 rad); its "
        "error is measured, it claims no bound.",
        "t/OCC, tri/OCC: time and triangles / OCC's (same shape, eps, run); every timed run "
        "starts from a fresh surface object (no cached samples).",
        "upd:*: time from a correction to the new certified mesh (median of --repeat): pose "
        "(same mesh), scale x1.5 (scaled mesh and bound), 1 patch (one control point moved by "
        "2 % of the size: only the Bezier patches it touches are proven again).",
    ]
    if args.plot:
        meshes = [r for r in rows if not r["method"].startswith("upd:")]
        notes.append(f"plot: {plot(meshes, args.plot)}")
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
        Column("vs_occ_time", "t/OCC", "{:.3f}"),
        Column("vs_occ_triangles", "tri/OCC", "{:.2f}"),
        Column("vs_lower_bound", "x LB", "{:.2f}"),
        Column("min_angle_deg", "min angle", "{:.1f}"),
    ]
    return BenchResult("mmt bench tessellate", columns, rows, notes)


def _moved(s: NurbsSurface, index: tuple[int, int], delta: np.ndarray) -> NurbsSurface:
    cp = s.control_points.copy()
    cp[index] += delta
    return NurbsSurface(s.degree_u, s.degree_v, s.knots_u, s.knots_v, cp, s.weights, s.name)


def update_rows(shapes: list[str], eps: float, args: argparse.Namespace) -> list[dict]:
    """Time from a correction to a new certified mesh, per kind (see the notes)."""
    out = []
    for shape in shapes:
        base = SHAPES[shape]()
        size = base.scale()
        moved = _moved(base, UPDATE_POINT[shape], np.array([0.02, 0.01, -0.015]) * size)
        kinds = {
            "upd:pose": lambda m: after_pose(m),
            "upd:scale": lambda m: after_scale(m, 1.5),
            "upd:1 patch": lambda m, b=base, t=moved: after_control_points(b, m, t),
        }
        for kind, fn in kinds.items():
            times, mesh = [], None
            for _ in range(max(1, args.repeat)):
                previous = tessellate(SHAPES[shape](), eps)  # fresh: nothing shared between runs
                previous_surface = base
                t0 = time.perf_counter()
                mesh = fn(previous)
                times.append(time.perf_counter() - t0)
            target = moved if kind == "upd:1 patch" else previous_surface
            if kind == "upd:scale":
                from tessellator.incremental import scale_surfaces

                target = scale_surfaces([base], 1.5)[0]
            report = measure(target, mesh, samples=args.samples)
            e = mesh.stats["eps"]
            out.append(
                {
                    "shape": shape,
                    "eps": e,
                    "method": kind,
                    "triangles": mesh.triangles,
                    "error_bound": mesh.stats["error_bound"],
                    "certified": bool(mesh.stats["error_bound"] <= e),
                    "measured_error": report.hausdorff,
                    "measured_over_eps": report.hausdorff / e,
                    "seconds": float(np.median(times)),
                    "update": mesh.stats.get("update", "same mesh"),
                }
            )
    return out


def summary(rows: list[dict]) -> list[str]:
    """The ratios the adaptive-tessellation targets are stated in (same run)."""
    out = []
    timed = [r for r in rows if "vs_occ_time" in r and r["method"] != "occ"]
    for method in sorted({r["method"] for r in timed}):
        mine = [r for r in timed if r["method"] == method]
        study = [r["vs_occ_time"] for r in mine if r["shape"] in STUDY_SHAPES]
        key = [
            r["vs_occ_time"]
            for r in mine
            if r["shape"] in STUDY_SHAPES and r["eps"] in (0.01, 0.002)
        ]
        if key:
            out.append(
                f"{method}: time / OCC, median over study shapes x eps {{0.01, 0.002}} = "
                f"{np.median(key):.3f} (goal <= 0.2), max over all study rows = "
                f"{max(study):.3f} (goal <= 1) ({len(key)} rows)"
            )
        free = [r for r in mine if r["shape"] in FREEFORM_SHAPES]
        if free:
            worst = max(free, key=lambda r: r["vs_occ_time"])
            out.append(
                f"{method}: time / OCC on free-form shapes: max = {worst['vs_occ_time']:.3f} "
                f"({worst['shape']} at eps {worst['eps']:g}; goal <= 1)"
            )
    out += two_sided_summary(rows)
    upd = [r for r in rows if r["method"].startswith("upd:")]
    for kind in sorted({r["method"] for r in upd}):
        secs = [r["seconds"] for r in upd if r["method"] == kind]
        goal = "50 ms" if kind == "upd:1 patch" else "5 ms"
        out.append(
            f"{kind}: time from correction to certified mesh, max over shapes = "
            f"{max(secs) * 1e3:.2f} ms (goal <= {goal})"
        )
    for method in sorted({r["method"] for r in rows} - {"global"}):
        if method.startswith("upd:"):
            continue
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


#: issue goal: two-sided meshes of the study shapes other than the sphere have at least
#: 35 % fewer triangles than the one-sided adaptive mesh (same shape, eps, run)
TWO_SIDED_GOAL = 0.65


def two_sided_summary(rows: list[dict]) -> list[str]:
    """Two-sided triangles / adaptive triangles per (shape, eps) of the same run, where
    both were measured; the sphere is judged by its lower-bound ratio instead."""
    count = {(r["shape"], r["eps"], r["method"]): r["triangles"] for r in rows}
    ratios = [
        (count[(shape, eps, TWO_SIDED)] / count[(shape, eps, "adaptive")], shape, eps)
        for shape, eps, method in count
        if method == TWO_SIDED and (shape, eps, "adaptive") in count and shape != "sphere"
    ]
    if not ratios:
        return []
    unmet = [f"{shape} {eps:g}: {q:.3f}" for q, shape, eps in ratios if q > TWO_SIDED_GOAL]
    return [
        f"two_sided: triangles / adaptive (non-sphere shapes): max = {max(ratios)[0]:.3f}, "
        f"goal <= {TWO_SIDED_GOAL} met on {len(ratios) - len(unmet)} of {len(ratios)} rows"
        + (f"; unmet: {', '.join(unmet)}" if unmet else "")
    ]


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
