"""NURBS evaluation speed: tensor-grid basis matrices against scattered evaluation.

Baseline: scattered evaluation (per-point spans and an einsum over the local
control block) of the same number of points, measured in the same run.
"""

from __future__ import annotations

import argparse

import numpy as np

from mmt.bench import BenchResult, Column, median_seconds
from tessellator import STUDY_SHAPES, derivatives, grid_derivatives, grid_points

HELP = "NURBS evaluation speed: grid (basis matrices) vs scattered points, with derivatives"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--side", type=int, default=1000, help="grid side: side x side points")
    p.add_argument("--repeat", type=int, default=5)


def run(args: argparse.Namespace) -> BenchResult:
    rows = []
    n = args.side
    for shape, make in STUDY_SHAPES.items():
        s = make()
        u = np.linspace(*s.domain_u, n)
        v = np.linspace(*s.domain_v, n)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        flat_u, flat_v = uu.ravel(), vv.ravel()
        cases = {
            ("grid", "points"): lambda s=s, u=u, v=v: grid_points(s, u, v),
            ("grid", "up to 2nd"): lambda s=s, u=u, v=v: grid_derivatives(s, u, v, 2),
            ("scattered", "points"): lambda s=s, a=flat_u, b=flat_v: derivatives(s, a, b, 0),
            ("scattered", "up to 2nd"): lambda s=s, a=flat_u, b=flat_v: derivatives(s, a, b, 2),
        }
        times = {k: median_seconds(f, args.repeat)[0] for k, f in cases.items()}
        for (layout, what), t in times.items():
            rows.append(
                {
                    "shape": shape,
                    "layout": layout,
                    "derivatives": what,
                    "points": n * n,
                    "seconds": t,
                    "points_per_s": n * n / t,
                    "vs_scattered": times[("scattered", what)] / t,
                }
            )
    columns = [
        Column("shape", "shape"),
        Column("layout", "layout"),
        Column("derivatives", "derivatives"),
        Column("points", "points", "{:,}"),
        Column("seconds", "time s", "{:.4f}"),
        Column("points_per_s", "points/s", "{:.3g}"),
        Column("vs_scattered", "speed-up vs scattered", "{:.1f}"),
    ]
    notes = [f"median of {args.repeat} runs; target: >= 1e7 points/s on a grid (points only)."]
    return BenchResult("mmt bench evaluate", columns, rows, notes)
