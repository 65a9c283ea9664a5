"""What a perceived-smoothness survey presents, and in which order (no UI, no haptics).

The reference study (its §4.2) presented each of four shapes tessellated at eight
tolerances, **in decreasing order of eps**, through a Novint Falcon, and asked for
one of three ratings (:data:`RATINGS`, the study's definitions). This module adds
what the study lacked, as options of :class:`SurveyDesign`:

* force shading on and off as a **condition** (``conditions``);
* **randomised order** (``order``): ``"study"`` keeps the shapes in the given order
  and eps decreasing within each shape; ``"blocks"`` shuffles the (shape, condition)
  blocks but keeps eps decreasing inside each; ``"random"`` shuffles every trial.
  Shuffles are seeded: the same seed gives the same sequence;
* **repeated trials** (``repeats``): every (shape, eps, condition) again, in a new
  pass of the same order rule, so a participant's consistency can be measured.

Tolerances are in model units; the real-world tolerance is
``eps_R = mm_per_unit * eps`` (the study's mapping: 25 mm per unit, its Table 1).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from protocol.errors import UsageError
from tessellator import METHODS
from tessellator import STUDY_SHAPES as KNOWN

#: The study's eight tolerances (model units), in the order it presented them.
STUDY_EPS = (0.5, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002)
#: The study's shapes (:data:`tessellator.STUDY_SHAPES`).
STUDY_SHAPES = ("hourglass", "sphere", "torus", "bullet")
#: The study's mapping (Table 1): 1 model unit = 25 mm.
STUDY_MM_PER_UNIT = 25.0
#: The study's thresholds on eps_R: smooth (abstract, §5.2) and "shape only" (§5.2).
SMOOTH_THRESHOLD_MM = 0.05
SHAPE_ONLY_THRESHOLD_MM = 0.25

#: The ratings, worst to best; each with the study's definition (§4.2).
RATINGS = ("angular", "coarse", "smooth")
RATING_LABELS = {"angular": "Angular", "coarse": "Coarse", "smooth": "Smooth"}
RATING_DEFINITIONS = {
    "angular": "You can feel clear edges within the mesh. Smooth movement across the surface "
    "is not possible, and the cursor can get stuck behind edges of the geometry.",
    "coarse": "You cannot feel clear edges any more. The surface feels as if it had a coarse "
    "texture, with many small bumps. These bumps do not impede movement over the surface.",
    "smooth": "You can move the cursor smoothly over the surface, without perceiving small "
    "bumps on the surface of the mesh.",
}

ORDERS = ("study", "blocks", "random")
#: Conditions: force shading on / off (the study had it off: CHAI3D meshes, its §8).
CONDITIONS = ("shading-off", "shading-on")
PARTICIPANT_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,24}$")


def check_participant(pid: str) -> str:
    """An anonymous participant id: 1-24 letters, digits, '_' or '-' (never a name)."""
    if not isinstance(pid, str) or not PARTICIPANT_PATTERN.match(pid):
        raise UsageError(
            f"participant: must be 1-24 letters, digits, '_' or '-' (an anonymous code, "
            f"not a name), got {pid!r}"
        )
    return pid


def new_participant_id(rng: np.random.Generator | None = None) -> str:
    """A random anonymous id like ``P-7K3QXM`` (no personal data in it)."""
    rng = rng or np.random.default_rng()
    alphabet = "ABCDEFGHJKLMNPQRSTUVWXYZ23456789"  # no 0/O, 1/I: easy to read aloud
    return "P-" + "".join(alphabet[i] for i in rng.integers(0, len(alphabet), 6))


@dataclass(frozen=True)
class Trial:
    """One presentation: a shape tessellated at ``eps`` under one condition."""

    index: int  # position in the sequence, 0-based
    shape: str
    eps: float  # model units
    condition: str  # one of CONDITIONS
    repeat: int  # 0 for the first presentation of this (shape, eps, condition)

    @property
    def force_shading(self) -> bool:
        return self.condition == "shading-on"

    @property
    def key(self) -> tuple[str, float, str, int]:
        """What identifies a trial across runs (resume matches on it)."""
        return (self.shape, self.eps, self.condition, self.repeat)


@dataclass(frozen=True)
class SurveyDesign:
    """The survey's parameters (see the module docstring); validated when made.

    shapes, eps : what is presented (eps in model units, each in (0, 1])
    conditions : subset of :data:`CONDITIONS`
    order : one of :data:`ORDERS`; seed : the shuffles' seed
    repeats : presentations of every (shape, eps, condition), >= 1
    method : tessellation method of the felt meshes (``paper``: the study's)
    mm_per_unit : eps_R = mm_per_unit * eps
    """

    shapes: tuple[str, ...] = STUDY_SHAPES
    eps: tuple[float, ...] = STUDY_EPS
    conditions: tuple[str, ...] = ("shading-off",)
    order: str = "study"
    seed: int = 0
    repeats: int = 1
    method: str = "paper"
    mm_per_unit: float = STUDY_MM_PER_UNIT

    def __post_init__(self) -> None:
        if not self.shapes:
            raise UsageError("shapes: at least one shape")
        for s in self.shapes:
            if s not in KNOWN:
                raise UsageError(f"shapes: unknown {s!r}; choose from {', '.join(KNOWN)}")
        if len(set(self.shapes)) != len(self.shapes):
            raise UsageError("shapes: each shape once")
        if not self.eps:
            raise UsageError("eps: at least one tolerance")
        for e in self.eps:
            if not (isinstance(e, int | float) and math.isfinite(e) and 0 < e <= 1):
                raise UsageError(f"eps: each must be in (0, 1] model units, got {e!r}")
        if len(set(self.eps)) != len(self.eps):
            raise UsageError("eps: each tolerance once")
        if not self.conditions or any(c not in CONDITIONS for c in self.conditions):
            raise UsageError(f"conditions: choose from {', '.join(CONDITIONS)}")
        if len(set(self.conditions)) != len(self.conditions):
            raise UsageError("conditions: each condition once")
        if self.order not in ORDERS:
            raise UsageError(f"order: choose from {', '.join(ORDERS)}, got {self.order!r}")
        if not (isinstance(self.repeats, int) and 1 <= self.repeats <= 10):
            raise UsageError(f"repeats: must be an integer in [1, 10], got {self.repeats!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise UsageError(f"seed: must be an integer >= 0, got {self.seed!r}")
        if self.method not in METHODS:
            raise UsageError(f"method: choose from {', '.join(METHODS)}, got {self.method!r}")
        if not (math.isfinite(self.mm_per_unit) and 0 < self.mm_per_unit <= 1000):
            raise UsageError(f"mm_per_unit: must be in (0, 1000] mm, got {self.mm_per_unit!r}")

    def eps_r_mm(self, eps: float) -> float:
        """Real-world tolerance in mm (the study's Table 1 with its 25 mm per unit)."""
        return self.mm_per_unit * eps

    @property
    def n_trials(self) -> int:
        return len(self.shapes) * len(self.eps) * len(self.conditions) * self.repeats


def trial_sequence(design: SurveyDesign) -> list[Trial]:
    """The trials of ``design`` in presentation order (deterministic for its seed)."""
    rng = np.random.default_rng(design.seed)
    decreasing = sorted(design.eps, reverse=True)
    out: list[tuple[str, float, str, int]] = []
    for rep in range(design.repeats):
        blocks = [(s, c) for s in design.shapes for c in design.conditions]
        if design.order == "blocks":
            blocks = [blocks[i] for i in rng.permutation(len(blocks))]
        items = [(s, e, c, rep) for s, c in blocks for e in decreasing]
        if design.order == "random":
            items = [items[i] for i in rng.permutation(len(items))]
        out += items
    return [Trial(i, s, e, c, r) for i, (s, e, c, r) in enumerate(out)]
