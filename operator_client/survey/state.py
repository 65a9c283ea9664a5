"""The survey as a state machine: consent, trials, done - no UI, no haptics, no threads.

::

    consent --agree--> trial --rate--> trial ... --rate--> done
       |                 |
       +--decline--> declined      +--stop--> stopped   (from consent or any trial)

A UI shows what :attr:`SurveyState.phase` and :attr:`SurveyState.current` say and
calls :meth:`~SurveyState.consent`, :meth:`~SurveyState.rate` and
:meth:`~SurveyState.stop`; the haptic driver presents :attr:`~SurveyState.current`.
Each answer is in the results file (synced) before :meth:`~SurveyState.rate`
returns. Started again with the same participant id and design, the state skips
the trials already answered (resume); a declined consent writes nothing.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from operator_client.survey.design import RATINGS, SurveyDesign, Trial, trial_sequence
from operator_client.survey.results import ResultRow, ResultsFile, design_digest, make_row

CONSENT, TRIAL, DONE, STOPPED, DECLINED = "consent", "trial", "done", "stopped", "declined"
PHASES = (CONSENT, TRIAL, DONE, STOPPED, DECLINED)


class SurveyStateError(RuntimeError):
    """An action that the current phase does not allow (a UI bug, or a double click)."""


@dataclass(frozen=True)
class Command:
    """A UI action: ``kind`` is ``consent`` (value: bool), ``rate`` (value: a rating;
    ``trial``: the index of the trial the UI showed) or ``stop``."""

    kind: str
    value: object = None
    trial: int | None = None


class SurveyState:
    """One participant's pass through a design (see the module docstring).

    Parameters
    ----------
    design : SurveyDesign
    participant : anonymous id (checked)
    results : ResultsFile the answers are appended to
    device : device kind, recorded with every answer
    clock : seconds, monotonic (injectable for tests)
    """

    def __init__(
        self,
        design: SurveyDesign,
        participant: str,
        results: ResultsFile,
        device: str,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.design = design
        self.participant = participant
        self.results = results
        self.device = device
        self.clock = clock
        self.sequence = trial_sequence(design)
        self.digest = design_digest(design)
        done = results.answered(participant, self.digest)  # checks the id and the design
        self.resumed = len(done)
        self.remaining: list[Trial] = [t for t in self.sequence if t.key not in done]
        self.answers: list[ResultRow] = []
        self.phase = CONSENT
        self.started_at: float | None = None
        #: increases on every change (a UI redraws when it moves)
        self.version = 0

    # -- what to show ----------------------------------------------------------------
    @property
    def current(self) -> Trial | None:
        """The trial to present now (None outside the trial phase)."""
        return self.remaining[0] if self.phase == TRIAL and self.remaining else None

    @property
    def answered_total(self) -> int:
        """Answers in the file for this participant and design, this run's included."""
        return self.resumed + len(self.answers)

    @property
    def n_trials(self) -> int:
        return len(self.sequence)

    @property
    def finished(self) -> bool:
        return self.phase in (DONE, STOPPED, DECLINED)

    # -- actions ---------------------------------------------------------------------
    def consent(self, agreed: bool) -> None:
        """The consent screen's answer: agreeing starts the first (remaining) trial."""
        self._need(CONSENT)
        if not agreed:
            self._go(DECLINED)
            return
        self._go(TRIAL if self.remaining else DONE)
        self.started_at = self.clock()

    def rate(self, rating: str, triangles: int, missed_deadlines: int = 0) -> ResultRow:
        """Record ``rating`` for the current trial (synced to disk), then advance.

        ``triangles``: of the felt mesh; ``missed_deadlines``: haptic ticks that came
        late while the trial ran (both recorded with the answer)."""
        self._need(TRIAL)
        if rating not in RATINGS:
            raise ValueError(f"rating: choose from {', '.join(RATINGS)}, got {rating!r}")
        trial = self.remaining[0]
        now = self.clock()
        row = make_row(
            self.participant,
            self.design,
            trial,
            rating,
            now - (self.started_at if self.started_at is not None else now),
            triangles,
            self.device,
            missed_deadlines,
        )
        self.results.append(row)  # on disk before the state moves on
        self.answers.append(row)
        self.remaining.pop(0)
        self.started_at = now
        self._go(TRIAL if self.remaining else DONE)
        return row

    def apply(
        self,
        cmd: Command,
        triangles: Callable[[Trial], int],
        missed_deadlines: Callable[[], int] = lambda: 0,
    ) -> ResultRow | None:
        """Carry out a UI command if the phase allows it; returns the row a rating wrote.

        A rating for another trial than the current one (a second click that arrived
        after the first had moved on) and a consent outside the consent phase are
        ignored, so a double click never answers two trials.
        """
        if cmd.kind == "consent":
            if self.phase == CONSENT:
                self.consent(bool(cmd.value))
        elif cmd.kind == "rate":
            t = self.current
            if t is not None and cmd.trial == t.index:
                return self.rate(str(cmd.value), triangles(t), missed_deadlines())
        elif cmd.kind == "stop":
            self.stop()
        else:
            raise ValueError(f"command: unknown kind {cmd.kind!r}")
        return None

    def stop(self) -> None:
        """The participant stops: every answer given so far stays in the file."""
        if not self.finished:
            self._go(STOPPED)

    def _need(self, phase: str) -> None:
        if self.phase != phase:
            raise SurveyStateError(f"survey: cannot do that in the {self.phase!r} phase")

    def _go(self, phase: str) -> None:
        self.phase = phase
        self.version += 1
