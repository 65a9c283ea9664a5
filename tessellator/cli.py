"""Subcommands ``mmt tessellate``, ``mmt shapes`` and ``mmt measure``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from protocol.errors import UsageError
from protocol.tessellation import DEFAULT_METHOD
from tessellator.api import DEFAULT_MAX_TRIANGLES, METHODS, tessellate
from tessellator.mesh import EXPORT_FORMATS
from tessellator.shapes import STUDY_SHAPES
from tessellator.surface import load_surfaces, save_surfaces


def _report_line(label: str, value: str) -> str:
    return f"{label:>22}: {value}"


def _print_error_report(report) -> None:
    for name, d in (
        ("surface -> mesh", report.surface_to_mesh),
        ("mesh -> surface", report.mesh_to_surface),
    ):
        print(
            _report_line(
                name, f"max {d.max:.6g}  mean {d.mean:.3g}  p99 {d.p99:.4g}  ({d.points:,} points)"
            )
        )
    print(_report_line("Hausdorff (two-sided)", f"{report.hausdorff:.6g}"))


def cmd_tessellate(args: argparse.Namespace) -> int:
    if args.output and Path(args.output).suffix.lower().lstrip(".") not in EXPORT_FORMATS:
        raise UsageError(
            f"-o/--output: format {Path(args.output).suffix!r} is not one of "
            + ", ".join("." + f for f in EXPORT_FORMATS)
        )
    surfaces = load_surfaces(args.surface)
    if args.two_sided and args.method != "adaptive":
        raise UsageError("--two-sided: only the adaptive method moves vertices off the surface")
    mesh = tessellate(
        surfaces,
        args.eps,
        method=args.method,
        max_triangles=args.max_triangles,
        two_sided=args.two_sided,
    )
    st = mesh.stats
    if args.measure:
        from tessellator.measure import measure

        report = measure(surfaces, mesh, samples=args.samples)
        st["measured_error"] = report.hausdorff
        st["measure"] = report.to_dict()
    if args.output:
        mesh.export(args.output)
    if args.json:
        print(json.dumps(st, indent=1, default=float))
        return 0
    names = ", ".join(s.name for s in surfaces)
    print(_report_line("surface", f"{names} ({len(surfaces)} patch{'es' * (len(surfaces) > 1)})"))
    print(_report_line("method", st["method"] + (" (two-sided)" if st.get("two_sided") else "")))
    print(_report_line("eps", f"{st['eps']:g}"))
    print(_report_line("triangles", f"{st['triangles']:,}"))
    print(_report_line("vertices", f"{st['vertices']:,}"))
    verdict = "certified <= eps" if st.get("certified") else "NOT certified to eps"
    print(_report_line("error bound", f"{st['error_bound']:.6g} ({verdict})"))
    if "note" in st:
        print(_report_line("note", st["note"]))
    print(_report_line("min angle", f"{st['min_angle_deg']:.2f} deg"))
    print(_report_line("time", f"{st['seconds'] * 1e3:.1f} ms"))
    if args.measure:
        _print_error_report(report)
        print(_report_line("measured / eps", f"{report.hausdorff / st['eps']:.3f}"))
    if args.output:
        print(_report_line("written", args.output))
    return 0


def cmd_shapes(args: argparse.Namespace) -> int:
    out = Path(args.out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"OUT_DIR: cannot create {out}: {exc.strerror or exc}") from None
    for name, make in STUDY_SHAPES.items():
        path = out / f"{name}.json"
        save_surfaces(path, make())
        print(path)
    return 0


def cmd_measure(args: argparse.Namespace) -> int:
    from tessellator.measure import load_mesh, measure

    surfaces = load_surfaces(args.surface)
    try:
        mesh = load_mesh(args.mesh)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise UsageError(f"MESH: cannot read {args.mesh}: {exc}") from None
    report = measure(surfaces, mesh, samples=args.samples, grid=args.grid, seed=args.seed)
    if args.json:
        print(json.dumps(report.to_dict(), indent=1))
        return 0
    print(_report_line("mesh", f"{args.mesh} ({mesh.triangles:,} triangles)"))
    _print_error_report(report)
    return 0


def _positive_float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tessellate",
        help="tessellate a NURBS surface file to tolerance eps",
        description="Tessellate one NURBS surface, or a JSON array of surfaces "
        "(one mesh), and report triangles, the certified bound and time.",
    )
    p.add_argument("surface", metavar="SURFACE.json")
    p.add_argument(
        "--eps",
        type=_positive_float,
        required=True,
        help="tolerance in model units (e.g. 0.002 = 0.05 mm at 25 mm/unit)",
    )
    p.add_argument(
        "--method",
        choices=METHODS,
        default=DEFAULT_METHOD,
        help="adaptive (default: certified, fewest triangles), global (certified global "
        "spacing) or paper (the study's step, not certified)",
    )
    p.add_argument(
        "--two-sided",
        action="store_true",
        help="adaptive: move vertices off the surface so triangles straddle it (certified)",
    )
    p.add_argument("-o", "--output", metavar="OUT", help="write .obj, .stl, .ply or .glb")
    p.add_argument("--measure", action="store_true", help="measure the two-sided Hausdorff error")
    p.add_argument("--samples", type=_count, default=10_000, help="area-uniform samples (10000)")
    p.add_argument(
        "--max-triangles",
        type=_count,
        default=DEFAULT_MAX_TRIANGLES,
        help=f"triangle budget checked before allocating ({DEFAULT_MAX_TRIANGLES:,})",
    )
    p.add_argument("--json", action="store_true", help="print the statistics as JSON")
    p.set_defaults(func=cmd_tessellate)

    p = sub.add_parser("shapes", help="write the study's four test surfaces as JSON")
    p.add_argument("out_dir", metavar="OUT_DIR")
    p.set_defaults(func=cmd_shapes)

    p = sub.add_parser("measure", help="two-sided Hausdorff error between a surface and a mesh")
    p.add_argument("surface", metavar="SURFACE.json")
    p.add_argument("mesh", metavar="MESH.obj")
    p.add_argument("--samples", type=_count, default=10_000)
    p.add_argument("--grid", type=_count, default=200, help="dense parameter grid cells per side")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_measure)
