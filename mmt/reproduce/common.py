"""What the study reproduction's modules share: its tolerances, methods and the run record."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from tessellator import Mesh

#: The study's tolerances (its §4.2 and Table 1), model units.
STUDY_EPS = (0.5, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002)
#: The methods compared; "occ" joins where OCP is installed.
METHODS = ("paper", "global", "adaptive")
#: Fig. 5's tolerances (the study's panels a-d).
FIG5_EPS = (0.5, 0.05, 0.01, 0.005)
#: Fig. 9's tolerance (the study's caption).
FIG9_EPS = 0.01
#: The meter's area samples per mesh (the study used 10,000).
SAMPLES = 10_000


@dataclass
class MeshResult:
    """One tessellated and measured mesh; ``mesh`` only where a figure needs it."""

    row: dict[str, Any]
    mesh: Mesh | None = None


@dataclass
class StudyRun:
    """Everything one run measured (input of the figures, claims and report)."""

    shapes: list[str]
    eps: list[float]
    methods: list[str]
    rows: list[dict[str, Any]]
    meshes: dict[tuple[str, str, float], Mesh]
    evidence: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    timing: dict[str, float] = field(default_factory=dict)

    def row(self, shape: str, method: str, eps: float) -> dict[str, Any] | None:
        for r in self.rows:
            if r["shape"] == shape and r["method"] == method and r["eps"] == eps:
                return r
        return None


def figure_eps(available: Iterable[float], wanted: Iterable[float]) -> list[float]:
    """The wanted tolerances that were run, else all that were (largest first)."""
    have = sorted(set(available), reverse=True)
    picked = [e for e in wanted if e in have]
    return picked or have


def nearest_eps(available: Iterable[float], target: float) -> float:
    """The run's tolerance closest to ``target`` in log scale."""
    return min(available, key=lambda e: abs(math.log(e / target)))
