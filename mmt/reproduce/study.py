"""``mmt reproduce study``: the reference study's figures 5-9 and claims, from scratch.

For the study's four shapes and eps in {0.5, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002}
(model units; 1 unit = 25 mm in the study's survey), every method (the study's
``paper`` step, the certified ``global`` and ``adaptive`` methods, and OpenCASCADE's
``BRepMesh_IncrementalMesh`` when the ``occ`` extra is installed) tessellates each
shape; the independent two-sided meter (:func:`tessellator.measure`) measures every
mesh. Then :mod:`mmt.reproduce.figures` draws the figures, :mod:`mmt.reproduce.claims`
sets each of the study's claims next to what was measured, and the run writes

* ``fig5_hourglass_renders.png`` ... ``fig9_vertex_height.png``,
* ``numbers.csv`` - every number of the run, one per line
  (``section, shape, method, eps, quantity, value``),
* ``meshes.csv`` - one line per mesh (the same mesh numbers, wide),
* ``report.md`` - the claims table, the evidence where the study's bound is not
  rigorous, the run's wall time, CPU time and load average.

Meshes are built and measured in ``jobs`` worker processes; figures need only
a few meshes, which the workers send back.
"""

from __future__ import annotations

import csv
import os
import platform
import resource
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from mmt.bench import _occ
from mmt.bench.tessellate import sphere_lower_bound
from mmt.reproduce import claims, figures, report
from mmt.reproduce.common import (
    FIG9_EPS,
    METHODS,
    SAMPLES,
    STUDY_EPS,
    MeshResult,
    StudyRun,
    nearest_eps,
)
from tessellator import STUDY_SHAPES, Mesh, measure, tessellate
from tessellator.mesh import triangle_quality


def kept_meshes(shapes: list[str], eps: list[float], methods: list[str]) -> set[tuple]:
    """(shape, method, eps) of the meshes the figures draw."""
    keep = set()
    hourglass = "hourglass" if "hourglass" in shapes else shapes[0]
    for m in ("paper", "adaptive"):
        if m in methods:
            keep |= {(hourglass, m, e) for e in eps}  # fig. 5 and fig. 6
    e9 = nearest_eps(eps, FIG9_EPS)
    keep |= {(s, m, e9) for s in shapes for m in methods if m != "occ"}  # fig. 9
    return keep


def mesh_job(shape: str, method: str, eps: float, samples: int, keep: bool) -> MeshResult:
    """Tessellate one shape with one method, measure it (runs in a worker process)."""
    surface = STUDY_SHAPES[shape]()
    t0 = time.perf_counter()
    if method == "occ":
        verts, faces, seconds = _occ.occ_mesh(surface, eps, repeat=1)
        mesh = Mesh(verts, faces, np.zeros_like(verts), {})
        stats = {"error_bound": None, "certified": False, **triangle_quality(verts, faces)}
    else:
        mesh = tessellate(surface, eps, method, threads=1)
        seconds = time.perf_counter() - t0
        stats = mesh.stats
    report = measure(surface, mesh, samples=samples)
    row = {
        "shape": shape,
        "method": method,
        "eps": eps,
        "eps_mm": 25.0 * eps,
        "triangles": mesh.triangles,
        "vertices": int(mesh.vertices.shape[0]),
        "error_bound": stats.get("error_bound"),
        "certified": bool(stats.get("certified")),
        "measured_error": report.hausdorff,
        "surface_to_mesh": report.surface_to_mesh.max,
        "mesh_to_surface": report.mesh_to_surface.max,
        "measured_over_eps": report.hausdorff / eps,
        "seconds": seconds,
        "min_angle_deg": stats.get("min_angle_deg"),
    }
    if method in ("paper", "global"):
        row["step_u"], row["step_v"] = (float(x) for x in stats["steps"][0])
    if shape == "sphere":
        row["sphere_lower_bound"] = sphere_lower_bound(eps)
    return MeshResult(row, mesh if keep else None)


def _warm_up() -> None:
    # load (or compile) the numba kernels once per worker before any job is timed
    tessellate(STUDY_SHAPES["sphere"](), 0.2, threads=1)


def run_meshes(
    shapes: list[str],
    eps: list[float],
    methods: list[str],
    samples: int = SAMPLES,
    jobs: int = 2,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[dict[str, Any]], dict[tuple, Mesh]]:
    """Every (shape, method, eps) mesh and its measurement; rows in a fixed order."""
    keep = kept_meshes(shapes, eps, methods)
    tasks = [(s, m, e) for s in shapes for e in eps for m in methods]
    # big meshes first: the pool's last job is then a small one
    order = sorted(tasks, key=lambda t: t[2])
    results: dict[tuple, MeshResult] = {}
    if jobs <= 1:
        _warm_up()
        for t in order:
            results[t] = mesh_job(*t, samples, t in keep)
            if progress:
                progress(f"{t[0]} {t[1]} eps={t[2]:g}")
    else:
        with ProcessPoolExecutor(max_workers=jobs, initializer=_warm_up) as pool:
            futures = {pool.submit(mesh_job, *t, samples, t in keep): t for t in order}
            for fut in as_completed(futures):
                t = futures[fut]
                results[t] = fut.result()
                if progress:
                    progress(f"{t[0]} {t[1]} eps={t[2]:g}")
    rows = [results[t].row for t in tasks]
    meshes = {t: results[t].mesh for t in tasks if results[t].mesh is not None}
    return rows, meshes


def cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children, s."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def run_study(
    out: Path,
    shapes: list[str] | None = None,
    eps: list[float] | None = None,
    methods: list[str] | None = None,
    samples: int = SAMPLES,
    jobs: int = 2,
    occ: bool = True,
    survey_csv: Path | None = None,
    command: str = "mmt reproduce study",
    show_progress: bool = True,
) -> StudyRun:
    """Run the whole reproduction into ``out`` (see the module docstring)."""
    from tqdm import tqdm

    shapes = list(shapes or STUDY_SHAPES)
    eps = sorted(set(eps or STUDY_EPS), reverse=True)
    methods = list(methods or METHODS)
    notes = []
    if occ and "occ" not in methods:
        if _occ.available():
            methods.append("occ")
        else:
            notes.append("OpenCASCADE: skipped, OCP is not installed (pip install '.[occ]').")
    if "occ" in methods and not _occ.available():
        methods.remove("occ")
        notes.append("OpenCASCADE: skipped, OCP is not installed (pip install '.[occ]').")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    wall0 = time.perf_counter()

    n_meshes = len(shapes) * len(eps) * len(methods)
    steps = n_meshes + 4 + len(figures.FIGURES) + 1
    bar = tqdm(total=steps, desc="reproduce study", file=sys.stderr, disable=not show_progress)

    def tick(what: str) -> None:
        bar.set_postfix_str(what, refresh=False)
        bar.update(1)

    rows, meshes = run_meshes(shapes, eps, methods, samples, jobs, tick)
    run = StudyRun(shapes, eps, methods, rows, meshes, notes=notes)
    run.evidence = claims.gather_evidence(run, samples, tick)
    if survey_csv is not None:
        from operator_client.survey.analysis import load_results

        run.evidence["survey"] = claims.survey_evidence(load_results(survey_csv), survey_csv)
    tick("survey" if survey_csv else "no survey CSV")
    paths = {}
    for name, draw in figures.FIGURES.items():
        paths[name] = draw(run, out)
        tick(name)
    if survey_csv is not None:
        from operator_client.survey.analysis import load_results, plot_fig10

        paths["fig10"] = plot_fig10(load_results(survey_csv), out / "fig10_survey.png")
    run.timing = {
        "wall_s": time.perf_counter() - wall0,
        "cpu_s": cpu_seconds(),  # the whole command: imports, workers, figures
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "jobs": jobs,
        "cpus": os.cpu_count() or 1,
    }
    table = claims.evaluate(run)
    write_numbers(run, table, out)
    report.write_report(run, table, paths, out, command, platform_info())
    tick("report")
    bar.close()
    return run


def platform_info() -> dict[str, str]:
    import matplotlib
    import numba
    import scipy

    info = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
        "matplotlib": matplotlib.__version__,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
    }
    if _occ.available():
        try:
            from importlib.metadata import version

            info["cadquery-ocp"] = version("cadquery-ocp")
        except Exception:  # noqa: BLE001 - the version is informative only
            info["cadquery-ocp"] = "installed"
    return info


MESH_COLUMNS = (
    "shape",
    "method",
    "eps",
    "eps_mm",
    "triangles",
    "vertices",
    "error_bound",
    "certified",
    "measured_error",
    "surface_to_mesh",
    "mesh_to_surface",
    "measured_over_eps",
    "seconds",
    "min_angle_deg",
    "step_u",
    "step_v",
    "sphere_lower_bound",
)


def _number_lines(run: StudyRun, table: list) -> list[tuple]:
    """(section, shape, method, eps, quantity, value) for every number of the run."""
    lines: list[tuple] = []
    for r in run.rows:
        for key in MESH_COLUMNS[3:]:
            v = r.get(key)
            if v is not None:
                lines.append(("mesh", r["shape"], r["method"], r["eps"], key, v))
    for section, shape, method, eps, quantity, value in run.evidence.get("numbers", []):
        lines.append((section, shape, method, eps, quantity, value))
    for c in table:
        for quantity, value in c.numbers.items():
            lines.append((f"claim:{c.key}", "", "", "", quantity, value))
    for key, value in run.timing.items():
        if isinstance(value, tuple):  # a load average
            for label, v in zip(("1min", "5min", "15min"), value, strict=True):
                lines.append(("run", "", "", "", f"{key}_{label}", v))
        else:
            lines.append(("run", "", "", "", key, value))
    return lines


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def write_numbers(run: StudyRun, table: list, out: Path) -> None:
    """``numbers.csv`` (long: every number) and ``meshes.csv`` (wide: one row per mesh)."""
    with open(out / "numbers.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["section", "shape", "method", "eps", "quantity", "value"])
        for line in _number_lines(run, table):
            w.writerow([_fmt(x) for x in line])
    with open(out / "meshes.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(MESH_COLUMNS)
        for r in run.rows:
            w.writerow(["" if r.get(k) is None else _fmt(r.get(k)) for k in MESH_COLUMNS])
