"""The survey's browser UI on a :class:`~operator_client.viewer.scene_view.SceneView`.

Three panels in viser's control panel, one visible at a time:

* **consent** - what the survey is for, what is recorded (an anonymous id and the
  ratings; no personal data), that taking part is voluntary and stopping is
  possible at any time without losing earlier answers; *I agree* / *I do not agree*;
* **trial** - "Trial k of N", a progress bar, the three rating buttons with the
  study's definitions, and *Stop the survey*. The tolerance is not shown (the
  participant judges by touch alone), and the scene shows a high-resolution
  smooth render of the shape, not the felt mesh;
* **end** - thanks, and how many answers were saved.

Buttons never act on the survey directly: viser calls them on its own threads,
so each click becomes a command on :attr:`SurveyUI.commands` (a queue) that the
haptic driver applies between polls. A rating carries the index of the trial it
was given for, so a double click cannot answer the next trial too.
"""

from __future__ import annotations

import queue

from operator_client.survey.design import RATING_DEFINITIONS, RATING_LABELS, RATINGS
from operator_client.survey.state import (
    CONSENT,
    DECLINED,
    DONE,
    STOPPED,
    TRIAL,
    Command,
    SurveyState,
)
from operator_client.viewer.scene_view import SceneView

CONSENT_TEXT = """## Perceived smoothness of virtual surfaces

**What this is.** You will touch virtual objects through a haptic device and tell us
how smooth each one feels. The objects are approximated by triangle meshes of different
fineness; we want to learn how fine a mesh must be to feel smooth. It takes about
5-10 minutes.

**What is recorded.** An anonymous code (**{participant}**), which object was shown,
your rating and how many seconds you took. Nothing else: no name, no date or time of
day, nothing that identifies you. Keep the code if you may want your answers deleted.

**Your choice.** Taking part is voluntary. You can stop at any moment with the
*Stop* button; the answers you have given until then are kept (and can be deleted
on request with your code). The device pushes back with at most a few newtons;
let go of it whenever you like.

Do you agree to take part?"""

TRIAL_HELP = "\n\n".join(f"**{RATING_LABELS[r]}**: {RATING_DEFINITIONS[r]}" for r in RATINGS)


class SurveyUI:
    """The panels of the module docstring on ``view``; :meth:`render` redraws from a state."""

    def __init__(self, view: SceneView, participant: str) -> None:
        self.view = view
        self.commands: queue.Queue[Command] = queue.Queue()
        gui = view.gui
        self._shown_trial: int | None = None
        self._rendered = -1

        self.consent_text = gui.add_markdown(CONSENT_TEXT.format(participant=participant))
        self.agree = gui.add_button("I agree", color="green")
        self.decline = gui.add_button("I do not agree")
        self.agree.on_click(lambda _: self.commands.put(Command("consent", True)))
        self.decline.on_click(lambda _: self.commands.put(Command("consent", False)))

        self.trial_title = gui.add_markdown("", visible=False)
        self.progress = gui.add_progress_bar(0.0, visible=False)
        self.rate_buttons = {}
        for r in RATINGS:
            b = gui.add_button(RATING_LABELS[r], visible=False)
            b.on_click(lambda _, r=r: self._rate(r))
            self.rate_buttons[r] = b
        self.help = gui.add_markdown(TRIAL_HELP, visible=False)
        self.stop = gui.add_button("Stop the survey", color="red", visible=False)
        self.stop.on_click(lambda _: self.commands.put(Command("stop")))

        self.end_text = gui.add_markdown("", visible=False)

    def _rate(self, rating: str) -> None:
        self.commands.put(Command("rate", rating, self._shown_trial))

    def render(self, state: SurveyState) -> None:
        """Show the panel of ``state.phase`` (no-op if nothing changed since the last call)."""
        if state.version == self._rendered:
            return
        self._rendered = state.version
        consent = state.phase == CONSENT
        trial = state.phase == TRIAL and state.current is not None
        for h in (self.consent_text, self.agree, self.decline):
            h.visible = consent
        for h in (
            self.trial_title,
            self.progress,
            self.help,
            self.stop,
            *self.rate_buttons.values(),
        ):
            h.visible = trial
        if trial:
            t = state.current
            self._shown_trial = t.index
            k = state.answered_total + 1
            self.trial_title.content = (
                f"### Trial {k} of {state.n_trials}\n\nFeel the surface, then rate it."
            )
            self.progress.value = 100.0 * state.answered_total / max(1, state.n_trials)
        else:
            self._shown_trial = None
        ended = state.phase in (DONE, STOPPED, DECLINED)
        self.end_text.visible = ended
        if ended:
            saved = state.answered_total
            answers = "1 answer is" if saved == 1 else f"{saved} answers are"
            self.end_text.content = {
                DONE: f"## Thank you!\n\nAll {saved} answers are saved. You can let go of the "
                "device now.",
                STOPPED: f"## Stopped\n\nThank you. Your {answers} saved.",
                DECLINED: "## No problem\n\nNothing was recorded. Thank you for your time.",
            }[state.phase]
