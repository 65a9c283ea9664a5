"""The survey's results file: one CSV row per answer, appended and synced at once.

Privacy: a row holds an anonymous participant id, what was presented and the
answer, and how long the answer took (seconds since the trial began). No names,
no wall-clock times (a time of day can be matched to an appointment list), no
machine or user names.

Durability: :meth:`ResultsFile.append` writes one complete line, flushes and
``fsync`` s before it returns, so a participant who stops (or a crash) never loses
an answer already given; rows are never rewritten. A half-written last line (power
loss mid-write) is skipped when the file is read and cut off when it is opened for
appending (that answer was never confirmed to the participant).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from operator_client.survey.design import (
    CONDITIONS,
    RATINGS,
    SurveyDesign,
    Trial,
    check_participant,
)
from protocol.errors import UsageError

#: Largest results file :func:`read_rows` accepts (a survey of 1000 participants is ~10 MB).
MAX_RESULTS_BYTES = 200 * 1024 * 1024


@dataclass(frozen=True)
class ResultRow:
    """One answer (the CSV's columns, in order)."""

    participant: str
    design: str  # digest of the design: resume only continues the same one
    trial: int  # position in the participant's sequence, 0-based
    shape: str
    eps: float  # model units
    eps_r_mm: float  # real-world tolerance: mm_per_unit * eps
    mm_per_unit: float
    condition: str  # shading-off / shading-on
    repeat: int
    rating: str  # angular / coarse / smooth
    response_s: float  # seconds from the trial's start to the answer
    method: str  # tessellation method of the felt mesh
    triangles: int  # of the felt mesh
    device: str  # device kind (falcon, falcon-emulated, sim)
    missed_deadlines: int  # haptic ticks late during this trial (exclude trials with many)
    order: str
    seed: int

    @property
    def key(self) -> tuple[str, float, str, int]:
        return (self.shape, self.eps, self.condition, self.repeat)


COLUMNS = tuple(f.name for f in fields(ResultRow))
_TYPES = {f.name: f.type for f in fields(ResultRow)}


def design_digest(design: SurveyDesign) -> str:
    """12 hex digits that change with anything that changes the trial sequence or its units."""
    text = json.dumps(
        {
            "shapes": list(design.shapes),
            "eps": list(design.eps),
            "conditions": list(design.conditions),
            "order": design.order,
            "seed": design.seed,
            "repeats": design.repeats,
            "method": design.method,
            "mm_per_unit": design.mm_per_unit,
        },
        sort_keys=True,
    )
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _parse(values: dict[str, str], where: str) -> ResultRow:
    out = {}
    for name in COLUMNS:
        raw = values.get(name)
        if raw is None or raw == "":
            raise UsageError(f"{where}: column {name!r} is empty")
        kind = _TYPES[name]
        try:
            if kind in ("int", int):
                out[name] = int(raw)
            elif kind in ("float", float):
                out[name] = float(raw)
                if not math.isfinite(out[name]):
                    raise ValueError
            else:
                out[name] = raw
        except ValueError:
            raise UsageError(f"{where}: column {name!r} is not a valid {kind}: {raw!r}") from None
    if out["rating"] not in RATINGS:
        raise UsageError(
            f"{where}: rating must be one of {', '.join(RATINGS)}, got {out['rating']!r}"
        )
    if out["condition"] not in CONDITIONS:
        raise UsageError(
            f"{where}: condition must be one of {', '.join(CONDITIONS)}, got {out['condition']!r}"
        )
    if not out["eps_r_mm"] > 0:
        raise UsageError(f"{where}: eps_r_mm must be > 0 mm, got {out['eps_r_mm']!r}")
    return ResultRow(**out)


def read_rows(path: str | Path) -> list[ResultRow]:
    """Every answer in a results file; errors name the file, the line and the column.

    Raises :class:`protocol.errors.UsageError` for a missing file, a file over
    :data:`MAX_RESULTS_BYTES`, a header without the survey's columns or a bad value.
    A last line without its newline (a write cut short) is skipped.
    """
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"results: file not found: {path}")
    size = path.stat().st_size
    if size > MAX_RESULTS_BYTES:
        raise UsageError(
            f"results: {path} is {size:,} bytes, over the limit of {MAX_RESULTS_BYTES:,}"
        )
    text = path.read_text(encoding="utf-8", errors="replace")
    if not text.strip():
        return []
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]  # cut short mid-write: the answer was never confirmed
    reader = csv.DictReader(io.StringIO("".join(lines)))
    missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
    if missing:
        raise UsageError(
            f"results: {path} is not a survey results file: missing column(s) {', '.join(missing)}"
        )
    return [_parse(values, f"{path}:{i}") for i, values in enumerate(reader, start=2)]


class ResultsFile:
    """Append-only results CSV (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.exists() and not self.path.is_file():
            raise UsageError(f"results: {self.path} exists and is not a file")
        #: bytes of an unconfirmed, cut-short last line removed when the file was opened
        self.dropped_bytes = 0
        if self.path.is_file() and self.path.stat().st_size > 0:
            read_rows(self.path)  # refuses a file of another kind before anything is added
            self.dropped_bytes = _drop_torn_tail(self.path)

    def rows(self) -> list[ResultRow]:
        return read_rows(self.path) if self.path.is_file() else []

    def answered(self, participant: str, design: str) -> dict[tuple, ResultRow]:
        """This participant's answers under ``design``, by trial key.

        Raises :class:`UsageError` if the participant has answers under another design
        (resume continues only the same sequence; use a new id for a new design).
        """
        check_participant(participant)
        mine = [r for r in self.rows() if r.participant == participant]
        other = sorted({r.design for r in mine if r.design != design})
        if other:
            raise UsageError(
                f"participant: {participant} already has answers in {self.path} under another "
                f"survey design ({', '.join(other)}; this one is {design}); use a new "
                "participant id, or the same options as before to resume"
            )
        return {r.key: r for r in mine}

    def append(self, row: ResultRow) -> None:
        """Write one answer and sync it to disk before returning."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.is_file() or self.path.stat().st_size == 0
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        if new:
            writer.writerow(COLUMNS)
        values = asdict(row)
        writer.writerow([_fmt(values[c]) for c in COLUMNS])
        data = buf.getvalue()
        with open(self.path, "a", encoding="utf-8", newline="") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def _drop_torn_tail(path: Path) -> int:
    """Cut a last line that has no newline (a write cut short: its answer was never
    confirmed, :meth:`ResultsFile.append` had not returned); returns the bytes cut."""
    with open(path, "rb+") as fh:
        size = fh.seek(0, os.SEEK_END)
        fh.seek(max(0, size - 65536))
        tail = fh.read()
        if tail.endswith(b"\n"):
            return 0
        keep = size - len(tail) + tail.rfind(b"\n") + 1
        fh.truncate(keep)
        fh.flush()
        os.fsync(fh.fileno())
        return size - keep


def _fmt(value: object) -> str:
    return repr(value) if isinstance(value, float) else str(value)


def make_row(
    participant: str,
    design: SurveyDesign,
    trial: Trial,
    rating: str,
    response_s: float,
    triangles: int,
    device: str,
    missed_deadlines: int = 0,
) -> ResultRow:
    """The row of one answer."""
    return ResultRow(
        participant=participant,
        design=design_digest(design),
        trial=trial.index,
        shape=trial.shape,
        eps=trial.eps,
        eps_r_mm=design.eps_r_mm(trial.eps),
        mm_per_unit=design.mm_per_unit,
        condition=trial.condition,
        repeat=trial.repeat,
        rating=rating,
        response_s=round(float(response_s), 3),
        method=design.method,
        triangles=int(triangles),
        device=device,
        missed_deadlines=int(missed_deadlines),
        order=design.order,
        seed=design.seed,
    )
