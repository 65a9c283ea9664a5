"""Benchmarks run end to end and write the documented JSON rows (no timing is asserted)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mmt.bench.tessellate import sphere_lower_bound


def test_sphere_lower_bound_matches_the_published_values():
    assert [round(sphere_lower_bound(e)) for e in (0.05, 0.01, 0.002)] == [93, 480, 2415]


@pytest.mark.parametrize(
    ("args", "keys"),
    [
        (
            [
                "tessellate",
                "--shapes",
                "sphere",
                "bullet",
                "--eps",
                "0.1",
                "--repeat",
                "1",
                "--samples",
                "500",
                "--plot",
                "{tmp}/t.png",
            ],
            {"shape", "eps", "method", "triangles", "error_bound", "measured_error", "seconds"},
        ),
        (["evaluate", "--side", "50", "--repeat", "1"], {"shape", "layout", "points_per_s"}),
    ],
)
def test_bench_writes_json_rows(tmp_path, args, keys):
    out = tmp_path / "rows.json"
    argv = [a.format(tmp=tmp_path) for a in args]
    r = subprocess.run(
        [sys.executable, "-m", "mmt.cli", "bench", *argv, "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())
    assert rows and all(keys <= set(row) for row in rows)
    if args[0] == "tessellate":
        assert (tmp_path / "t.png").stat().st_size > 1000
        for row in rows:
            if row["certified"]:
                assert row["measured_error"] <= row["error_bound"] <= row["eps"]


def test_two_sided_summary_counts_rows_against_the_35_percent_goal():
    from mmt.bench.tessellate import two_sided_summary

    def row(shape, eps, method, triangles):
        return {"shape": shape, "eps": eps, "method": method, "triangles": triangles}

    rows = [
        row("torus", 0.01, "adaptive", 1000),
        row("torus", 0.01, "two_sided", 650),  # exactly -35 %: met
        row("bullet", 0.05, "adaptive", 100),
        row("bullet", 0.05, "two_sided", 66),  # -34 %: unmet
        row("sphere", 0.05, "adaptive", 224),
        row("sphere", 0.05, "two_sided", 200),  # the sphere is judged by its LB ratio
        row("hourglass", 0.01, "two_sided", 10),  # no adaptive row: not counted
    ]
    (line,) = two_sided_summary(rows)
    assert "max = 0.660" in line and "met on 1 of 2 rows" in line
    assert "unmet: bullet 0.05: 0.660" in line and "torus" not in line.split("unmet")[1]
    assert two_sided_summary(rows[:1]) == []
