"""``mmt reproduce NAME``: reproductions of published results, one command each.

* ``mmt reproduce study --out DIR`` - the reference study's figures 5-9 and its
  claims next to what this run measures (:mod:`mmt.reproduce.study`).
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import sys
from pathlib import Path

from protocol.errors import UsageError


def cmd_study(args: argparse.Namespace) -> int:
    from mmt.reproduce.study import STUDY_EPS, run_study
    from tessellator import STUDY_SHAPES

    eps = args.eps or list(STUDY_EPS)
    for e in eps:
        if not (math.isfinite(e) and 0 < e <= 1):
            raise UsageError(f"--eps: each value must be in (0, 1] model units, got {e:g}")
    if args.jobs < 1:
        raise UsageError(f"--jobs: must be >= 1, got {args.jobs}")
    if not 100 <= args.samples <= 1_000_000:
        raise UsageError(f"--samples: must be in [100, 1000000], got {args.samples}")
    if args.survey is not None and not Path(args.survey).is_file():
        raise UsageError(f"--survey: file not found: {args.survey}")
    shapes = args.shapes or list(STUDY_SHAPES)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a directory")
    command = "mmt " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv else ""
    run = run_study(
        out,
        shapes=shapes,
        eps=eps,
        methods=args.methods,
        samples=args.samples,
        jobs=args.jobs,
        occ=not args.no_occ,
        survey_csv=Path(args.survey) if args.survey else None,
        command=command or "mmt reproduce study",
    )
    t = run.timing
    print(
        f"reproduce study: {len(run.rows)} meshes in {t['wall_s']:.1f} s wall, "
        f"{t['cpu_s']:.1f} s CPU; load average {t['load_after'][0]:.2f}"
    )
    from mmt.reproduce.claims import evaluate

    for c in evaluate(run):
        print(f"  {c.verdict:>26}: {c.claim}")
    print(f"report: {out / 'report.md'}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "reproduce", help="reproduce a published result (figures, numbers, claims)"
    )
    rsub = parser.add_subparsers(dest="reproduce", metavar="NAME", required=True)
    p = rsub.add_parser(
        "study",
        help="the reference study: figures 5-9, numbers.csv and report.md with its claims",
        description="Tessellate the study's four shapes at its eight tolerances with the "
        "study's step (paper), the certified global and adaptive methods and OpenCASCADE "
        "(if installed); measure every mesh; draw figures 5-9; write numbers.csv, "
        "meshes.csv and report.md (each claim of the study next to what was measured).",
    )
    from mmt.reproduce.common import METHODS
    from tessellator import STUDY_SHAPES

    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--shapes", nargs="+", choices=list(STUDY_SHAPES), help="default: all four")
    p.add_argument("--eps", nargs="+", type=float, help="default: the study's eight")
    p.add_argument(
        "--methods",
        nargs="+",
        choices=[*METHODS, "occ"],
        help="default: paper global adaptive (+ occ when installed)",
    )
    p.add_argument("--no-occ", action="store_true", help="skip OpenCASCADE even if installed")
    p.add_argument(
        "--samples", type=int, default=10_000, help="meter area samples per mesh (study: 10,000)"
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="worker processes (default: 2, or 1 on a 1-CPU machine)",
    )
    p.add_argument(
        "--survey",
        metavar="RESULTS.csv",
        help="also plot Fig. 10 from an `mmt survey` results file and check the 0.05 mm claim",
    )
    p.set_defaults(func=cmd_study)
