"""``mmt bench NAME``: benchmarks, each a module ``mmt.bench.NAME`` (``_`` -> ``-``).

A benchmark module provides ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> BenchResult``. The shared runner here prints the table and, with
``--json FILE``, writes the rows as a JSON list of objects. Benchmarks measure
real time and quote medians and ratios against a baseline measured in the same
run (machines are shared and noisy); tests never do.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import pkgutil
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class Column:
    key: str
    header: str
    fmt: str = "{}"

    def render(self, row: dict[str, Any]) -> str:
        value = row.get(self.key)
        if value is None:
            return "-"
        if isinstance(value, float) and not math.isfinite(value):
            return str(value)
        try:
            return self.fmt.format(value)
        except (ValueError, TypeError):
            return str(value)


@dataclass
class BenchResult:
    title: str
    columns: list[Column]
    rows: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)


def median_seconds(fn: Callable[[], Any], repeat: int = 3) -> tuple[float, Any]:
    """Median wall time of ``repeat`` calls of ``fn`` and the last result."""
    times, result = [], None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def format_table(result: BenchResult) -> str:
    cells = [[c.header for c in result.columns]]
    cells += [[c.render(r) for c in result.columns] for r in result.rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(result.columns))]
    lines = [result.title, ""]
    for n, row in enumerate(cells):
        lines.append("  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)))
        if n == 0:
            lines.append("  ".join("-" * w for w in widths))
    lines += [""] + result.notes
    return "\n".join(lines)


def _json_default(obj: Any) -> Any:
    if hasattr(obj, "item"):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(rows: list[dict[str, Any]], path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(rows, indent=1, default=_json_default))


def available() -> list[str]:
    import mmt.bench as pkg

    return sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if not m.name.startswith("_"))


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="run a benchmark (prints a table; --json writes rows)")
    bench_sub = parser.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name in available():
        module = importlib.import_module(f"mmt.bench.{name}")
        # module remote_site is `mmt bench remote-site` (command names use hyphens)
        p = bench_sub.add_parser(name.replace("_", "-"), help=module.HELP, description=module.HELP)
        p.add_argument("--json", metavar="FILE", help="also write the rows as a JSON list")
        module.add_arguments(p)
        p.set_defaults(func=_runner(module))


def _runner(module: Any) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        result: BenchResult = module.run(args)
        print(format_table(result))
        if args.json:
            write_json(result.rows, args.json)
            print(f"rows written to {args.json}", file=sys.stderr)
        return 0

    return run
