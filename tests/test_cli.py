"""The ``mmt`` command line as a new user runs it: outputs, files, and one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh


def mmt(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mmt.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


@pytest.fixture(scope="module")
def shapes(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("shapes")
    r = mmt("shapes", str(out))
    assert r.returncode == 0, r.stderr
    return out


def test_shapes_writes_the_four_study_surfaces(shapes):
    names = sorted(p.stem for p in shapes.glob("*.json"))
    assert names == ["bullet", "hourglass", "sphere", "torus"]
    doc = json.loads((shapes / "sphere.json").read_text())
    assert doc["degree_u"] == 2 and len(doc["knots_v"]) == len(doc["control_points"][0]) + 3


def test_tessellate_reports_and_writes_a_mesh(shapes, tmp_path):
    out = tmp_path / "sphere.obj"
    r = mmt("tessellate", str(shapes / "sphere.json"), "--eps", "0.01", "-o", str(out), "--measure")
    assert r.returncode == 0, r.stderr
    for word in ("triangles", "error bound", "certified", "time", "Hausdorff"):
        assert word in r.stdout
    assert len(trimesh.load(out, force="mesh").faces) > 0
    r = mmt("tessellate", str(shapes / "torus.json"), "--eps", "0.01", "--json")
    stats = json.loads(r.stdout)
    assert stats["triangles"] > 0 and stats["error_bound"] <= 0.01


def test_tessellate_multi_patch_array(shapes, tmp_path):
    both = [json.loads((shapes / f"{n}.json").read_text()) for n in ("sphere", "torus")]
    path = tmp_path / "two.json"
    path.write_text(json.dumps(both))
    for method, key in (("global", "steps"), ("adaptive", "surfaces")):
        r = mmt("tessellate", str(path), "--eps", "0.05", "--json", "--method", method)
        assert r.returncode == 0, r.stderr
        assert len(json.loads(r.stdout)[key]) == 2


def test_measure_command(shapes, tmp_path):
    out = tmp_path / "bullet.stl"
    assert (
        mmt("tessellate", str(shapes / "bullet.json"), "--eps", "0.05", "-o", str(out)).returncode
        == 0
    )
    r = mmt("measure", str(shapes / "bullet.json"), str(out), "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert 0 < report["hausdorff"] <= 0.05
    assert {"max", "mean", "p99"} <= set(report["surface_to_mesh"])


BAD_SURFACE = {
    "degree_u": 1,
    "degree_v": 1,
    "knots_u": [0, 0, 1],
    "knots_v": [0, 0, 1, 1],
    "control_points": [[[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, 1]]],
}


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["tessellate", "{shapes}/sphere.json", "--eps", "0"], "eps"),
        (["tessellate", "{shapes}/sphere.json", "--eps", "nan"], "eps"),
        (["tessellate", "{shapes}/sphere.json", "--eps", "-1"], "eps"),
        (["tessellate", "{shapes}/missing.json", "--eps", "0.1"], "cannot read"),
        (["tessellate", "{bad}", "--eps", "0.1"], "knots_u"),
        (["tessellate", "{garbage}", "--eps", "0.1"], "malformed JSON"),
        (
            ["tessellate", "{shapes}/sphere.json", "--eps", "1e-5", "--max-triangles", "1000"],
            "eps that fits",
        ),
        (["tessellate", "{shapes}/sphere.json", "--eps", "1e-9"], "below 1e-06"),
        (["tessellate", "{shapes}/sphere.json", "--eps", "0.1", "-o", "x.xyz"], "format"),
        (["measure", "{shapes}/sphere.json", "{garbage}"], "MESH"),
    ],
)
def test_bad_input_exits_2_with_one_line(shapes, tmp_path, args, words):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(BAD_SURFACE))
    garbage = tmp_path / "garbage.json"
    garbage.write_text("{not json")
    argv = [a.format(shapes=shapes, bad=bad, garbage=garbage) for a in args]
    r = mmt(*argv, cwd=tmp_path)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and words in lines[0], r.stderr


def test_argument_errors_exit_2(shapes):
    r = mmt("tessellate", str(shapes / "sphere.json"))
    assert r.returncode == 2 and "--eps" in r.stderr and "Traceback" not in r.stderr
