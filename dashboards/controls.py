"""The dashboard's controls panel: the Episode, Decision, Dream, Perturbation and Replay folders, the status.

* Episode: task and start seed (applied on Reset), play/pause, single step, speed, save as mp4;
* Decision: K, Euler steps S, which chunk is executed, imagine->refine rounds, and which future the
  refiner reads (``eva_lab.futures.FUTURES``; the Verify step's test-time interventions), disabled
  with a note where the agent's refiner has no future branch; a choice the session refuses is shown
  as a note and the control goes back to what is in force;
* Dream: R chunks and a Dream button (the Dream tab shows it);
* Perturbation: category and level, or none, applied live
  (:meth:`dashboards.session.Session.set_perturbation`);
* Replay: the episode or demonstration on screen and its timeline;
* the status: the episode, its step and decisions, the decision's measurements, and one line naming
  the command that trains the decoder on when the decoder in use is below its target
  (:func:`dashboards.futures.decoder_shortfall`).

What the controls do is the :class:`dashboards.app.Dashboard`'s; this module builds and draws them.
"""

from __future__ import annotations

import viser

from dashboards.episodes import COLORS
from dashboards.redraw import Screen, Sent
from dashboards.session import DREAM_CHUNKS
from eva_lab.envs.perturb import CATEGORIES, LEVELS, Perturbation
from eva_lab.futures import FUTURES

LABELS = {
    "proposal": "Stage 2 proposal",
    "refined": "refined chunk",
    "expert": "expert chunk",
    "path": "end-effector path so far",
}
LIVE = "live episode"
NO_PERTURBATION = "none"
MAX_DREAM_CHUNKS = 12
"""The Dream slider's largest R."""
FUTURE_NOTES = {
    "imagined": "the world model's imagination of the proposal (the paper)",
    "oracle": "the proposal's true consequence o(t+H), from a branch of the simulator",
    "current": "the current features I_t: nothing changes",
    "mean": "the training demonstrations' mean future",
    "shuffled": "the imagination of a training frame's proposal",
}
"""What the refiner reads under each future, for the Decision folder."""

LEGEND_ROW = (
    '<div style="display:flex;align-items:center;gap:6px;font-size:0.8em">'
    '<span style="display:inline-block;width:18px;height:4px;background:rgb{color}"></span>{label}</div>'
)


def legend_html() -> str:
    rows = "".join(LEGEND_ROW.format(color=COLORS[name], label=LABELS[name]) for name in COLORS)
    return f"<div>{rows}</div>"


def or_dash(value: float | None) -> str:
    """A per-decision measurement for the status line (a dash where it was not measured)."""
    return "–" if value is None else f"{value:.4f}"


def future_note(session) -> str:
    """What the refiner reads now, or why the future control is off, for the Decision folder."""
    if not session.can_substitute:
        missing = "no refiner" if not session.can_refine else "a refiner without a future branch"
        return f"*the agent has {missing}: only the imagination*"
    return f"*the refiner reads {FUTURE_NOTES[session.settings.future]}*"


def perturbation_note(perturbation: Perturbation | None) -> str:
    """What the perturbation in force does, for the Perturbation folder."""
    if perturbation is None:
        return "*clean: no perturbation*"
    from eva_lab.envs.perturb import describe

    return f"**{describe(perturbation)}** ({perturbation.kind})"


def status_lines(session, screen: Screen, decoder_note: str | None) -> list[str]:
    """The status panel: what is on screen, its step and decisions, the decision's measurements, the decoder."""
    episode, frame, record = screen.episode, screen.frame, screen.record
    mode = f"replay of {episode.name}" if session.replay is not None else episode.name
    lines = [
        f"**{mode}**",
        f"step {frame.step} · decisions {session.decisions_made}"
        + (" · **success**" if frame.success else "")
        + (" · ended" if session.replay is None and session.ended else ""),
    ]
    if record is not None:
        measured = session.measure_consequence  # else the consequence is not measured for the status alone
        consequence, persistence = (record.consequence_error, record.persistence_error) if measured else (None, None)
        lines.append(
            f"‖Δa‖ {or_dash(record.refinement_size)} · consequence error {or_dash(consequence)} "
            f"(no-change {or_dash(persistence)}) · oracle error {or_dash(record.oracle_error)} "
            f"(no-change {or_dash(record.oracle_persistence)})"
        )
        if record.substitution_change is not None:
            lines.append(f"‖a_ref − a_default‖ {record.substitution_change:.4f} ({record.settings.future} future)")
    if decoder_note is not None:
        lines.append(f"*{decoder_note}*")
    return lines


class Controls:
    """The controls panel's handles (module docstring) for one session; ``refusal`` is the last refused future."""

    def __init__(self, gui: viser.GuiApi, session, tasks: list[str], sent: Sent, can_save: bool) -> None:
        self.session, self.sent = session, sent
        self.refusal: str | None = None
        self.title = gui.add_markdown("")
        self._build_episode(gui, tasks, can_save)
        self._build_decision(gui)
        with gui.add_folder("Dream"):
            self.dream_chunks = gui.add_slider(
                "Dream chunks R", 1, MAX_DREAM_CHUNKS, 1, DREAM_CHUNKS, disabled=not session.can_dream
            )
            self.dream_button = gui.add_button(
                "Dream",
                icon=viser.Icon.MOON,
                disabled=not session.can_dream,
                hint="the world model dreams R chunks ahead of the live frame, next to a branch of the simulator",
            )
        self._build_perturbation(gui)
        with gui.add_folder("Replay"):
            self.source = gui.add_dropdown("Source", (LIVE, *session.replay_sources()), initial_value=LIVE)
            self.timeline = gui.add_slider("Timeline step", 0, 1, 1, 0, disabled=True)
        self.status = gui.add_markdown("")
        gui.add_html(legend_html())

    def _build_episode(self, gui: viser.GuiApi, tasks: list[str], can_save: bool) -> None:
        live = self.session.live
        with gui.add_folder("Episode"):
            self.task = gui.add_dropdown("Task", tasks, initial_value=live.task, hint="applies on Reset")
            self.seed = gui.add_number(
                "Start seed", live.seed, min=0, step=1, hint="applies on Reset; later episodes count up"
            )
            self.reset_button = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.step_button = gui.add_button("Single step", icon=viser.Icon.PLAYER_TRACK_NEXT)
            self.speed = gui.add_slider("Speed (decisions/s)", 0.5, 30.0, 0.5, 10.0)
            self.save_button = gui.add_button(
                "Save episode as mp4",
                icon=viser.Icon.MOVIE,
                disabled=not can_save,
                hint="the episode on screen as RUN/videos/<episode>.mp4, drawn like `eva-lab eval --videos`",
            )

    def _build_decision(self, gui: viser.GuiApi) -> None:
        session, config = self.session, self.session.agent.config
        euler_default = session.agent.model.config.policy.euler_steps
        with gui.add_folder("Decision"):
            self.k = gui.add_slider(
                "Execution prefix K", 1, config.action.horizon, 1, min(session.settings.execute, config.action.horizon)
            )
            self.euler = gui.add_slider(
                "Euler steps S",
                0,
                max(10, 2 * euler_default),
                1,
                euler_default if session.settings.steps is None else session.settings.steps,
            )
            self.execute = gui.add_dropdown(
                "Execute", ("refined", "proposal"), initial_value=session.settings.mode, disabled=not session.can_refine
            )
            self.rounds = gui.add_slider(
                "Imagine->refine rounds", 1, 5, 1, session.settings.rounds, disabled=not session.can_refine
            )
            self.future = gui.add_dropdown(
                "Refiner reads",
                FUTURES,
                initial_value=session.settings.future,
                disabled=not session.can_substitute,
                hint="the future the refiner reads; all but imagined need one round (the rounds slider is held at 1)",
            )
            self.future_note = gui.add_markdown("")

    def _build_perturbation(self, gui: viser.GuiApi) -> None:
        current = self.session.perturbation
        with gui.add_folder("Perturbation"):
            self.perturb_category = gui.add_dropdown(
                "Category",
                (NO_PERTURBATION, *CATEGORIES),
                initial_value=NO_PERTURBATION if current is None else current.category,
                hint="applies now; robot and layout change the start, so they restart the episode from its seed",
            )
            self.perturb_level = gui.add_slider(
                "Level", LEVELS[0], LEVELS[-1], 1, LEVELS[0] if current is None else current.level
            )
            self.perturb_note = gui.add_markdown("")

    def draw(self, screen: Screen, run_name: str, decoder_note: str | None) -> None:
        """The title, the status, the notes and the controls that follow the session's state."""
        session, set_ = self.session, self.sent.set
        set_(self.title, "content", f"**ω-EVA** · run `{run_name}`\n\n*{screen.episode.instruction}*")
        set_(self.status, "content", "\n\n".join(status_lines(session, screen, decoder_note)))
        set_(self.perturb_note, "content", perturbation_note(session.perturbation))
        set_(self.future_note, "content", self.refusal or future_note(session))
        self.rounds.disabled = not session.can_refine or session.settings.future != "imagined"
        if session.replay is None:
            options = (LIVE, *session.replay_sources())
            if tuple(self.source.options) != options:
                self.source.options = options
            self.timeline.disabled = True
        else:
            self.timeline.disabled = False
            if int(self.timeline.value) != session.cursor:
                self.timeline.value = session.cursor
