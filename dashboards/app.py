"""The dashboard's panels and controls: one :class:`Dashboard` per viser server.

Everything lives in the server-wide scene and GUI, so every browser tab shows the same
session, and closing a tab changes nothing. Controls act on the shared :class:`Session`
through one worker thread (the environments' offscreen GL contexts belong to the thread that
made them, and one thread also keeps the clicks of several tabs in order); after each change
:meth:`Dashboard.render` draws the session's state:

* the 3D scene (the environment's own MuJoCo model), the end-effector path so far, and the
  current decision's chunks as end-effector paths (proposal, refined, expert on a demo);
* the camera views, optionally overlaid with the patch-norm heatmap (``probes.patch_norm``, the
  heatmap probe's map) of the encoder features or of c_t for the frame on screen; under a visual
  perturbation, the clean view of the same state next to what the agent sees;
* a perturbation control (category and level, or none), applied live
  (:meth:`dashboards.session.Session.set_perturbation`);
* a future control: which future the refiner reads (``eva_lab.futures.FUTURES``; the Verify step's
  test-time interventions), disabled with a note where the agent's refiner has no future branch;
  a choice the session refuses is shown as a note and the control goes back to what is in force;
* the imagined futures of the executed prefix decoded next to the frame actually observed, the
  refined chunk's decoded future minus the proposal's, and the observed frame minus the executed
  chunk's imagination (both decoded, so the decoder's own blur cancels), each amplified
  around grey by a gain slider (:func:`dashboards.futures.amplified_difference`), with its largest
  absolute value;
* per-dimension action plots over the horizon, and per decision the refinement size, the
  consequence error of the executed prefix (with its no-change baseline) and the oracle error of
  the proposal's t+H imagination against its true consequence (with its no-change baseline);
* a dream control (R chunks and a Dream button) and the Dream tab: the world model run open-loop
  for R chunks from the live frame under the policy's own proposals
  (:meth:`dashboards.session.Session.dream`), each round's decoded dream next to the frame the
  simulator reached with the same chunks (in a branch: the live episode stays where it was), the
  latent error of the dream and of copy-current, and both against r.
"""

from __future__ import annotations

import contextlib
import io
import re
import sys
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import viser

from dashboards.futures import (
    NOT_TRAINED,
    DecodedDecision,
    amplified_difference,
    decode,
    decode_decision,
    load_run_decoder,
)
from dashboards.ports import check_port, check_served, ensure_bindable
from dashboards.recorder import Recorder, check_recording_path
from dashboards.scene import MujocoScene
from dashboards.session import (
    COLORS,
    DREAM_CHUNKS,
    DecisionRecord,
    Session,
    check_request,
    ee_path,
    open_session,
)
from dashboards.video import write_episode
from eva_lab.envs.base import EVAL_SEED_OFFSET
from eva_lab.envs.perturb import CATEGORIES, LEVELS, Perturbation
from eva_lab.futures import FUTURES
from eva_lab.loop import DecisionSettings
from eva_lab.run import RunDir
from probes.dream import DreamRollout

LABELS = {
    "proposal": "Stage 2 proposal",
    "refined": "refined chunk",
    "expert": "expert chunk",
    "path": "end-effector path so far",
}
LIVE = "live episode"
OVERLAYS = ("none", "encoder features", "c_t")
NO_PERTURBATION = "none"
DISPLAY_SIZE = 256
CAMERA_JPEG_QUALITY = 90
"""Camera and imagination images go to the browser as JPEG at this quality: encoding one costs
about a twentieth of a PNG's, which was the largest part of the redraw; the difference images,
whose grey levels are read, stay PNG."""
MAX_DREAM_CHUNKS = 12
"""The Dream slider's largest R."""
DIFFERENCE_GAIN = 8.0
"""Default gain of the Imagination tab's refined - proposal difference image."""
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


def or_zero(value: float | None) -> float:
    """A per-decision measurement for a plot (0 where it was not measured)."""
    return 0.0 if value is None else float(value)


def or_dash(value: float | None) -> str:
    """A per-decision measurement for the status line (a dash where it was not measured)."""
    return "–" if value is None else f"{value:.4f}"


def image_row(images: list[np.ndarray], gap: int = 2) -> np.ndarray:
    """Images of one height side by side with a white gap."""
    height = images[0].shape[0]
    spacer = np.full((height, gap, 3), 255, np.uint8)
    parts = [part for image in images for part in (image, spacer)][:-1]
    return np.concatenate(parts, axis=1)


def image_column(images: list[np.ndarray], gap: int = 2) -> np.ndarray:
    """Images of one width stacked top to bottom with a white gap."""
    return np.swapaxes(image_row([np.swapaxes(image, 0, 1) for image in images], gap), 0, 1)


def enlarge(image: np.ndarray, size: int = DISPLAY_SIZE) -> np.ndarray:
    """Nearest-neighbour upscaling by a whole factor so a small camera image shows at about ``size`` px."""
    factor = max(1, size // max(image.shape[:2]))
    if factor == 1:
        return image
    return cv2.resize(image, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)


def _rgb(name: str) -> str:
    return "rgb({}, {}, {})".format(*COLORS[name])


class Dashboard:
    """GUI, scene and play loop over one :class:`Session` on one viser server."""

    def __init__(
        self,
        server: viser.ViserServer,
        worker: ThreadPoolExecutor,
        session: Session,
        tasks: list[str],
        decoder=None,
        run: Path | None = None,
    ) -> None:
        self.server, self.worker, self.session, self.decoder, self.run = server, worker, session, decoder, run
        self.config = session.agent.config
        self.euler_default = session.agent.model.config.policy.euler_steps
        self.playing = threading.Event()
        self.rendered = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._scene: MujocoScene | None = None
        self._scene_model = None
        server.gui.configure_theme(control_width="medium", show_share_button=False)
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (0.95, 0.0, 0.75)
        server.initial_camera.look_at = (0.0, 0.62, 0.15)
        self._build_controls(tasks)
        self._build_panels()
        self._call(self.render).result()
        self._thread = threading.Thread(target=self._play_loop, name="dashboard-play", daemon=True)
        self._thread.start()

    # -- GUI ----------------------------------------------------------------------------
    def _build_controls(self, tasks: list[str]) -> None:
        gui, session, config = self.server.gui, self.session, self.config
        self.title = gui.add_markdown("")
        with gui.add_folder("Episode"):
            self.task = gui.add_dropdown("Task", tasks, initial_value=session.live.task, hint="applies on Reset")
            self.seed = gui.add_number(
                "Start seed", session.live.seed, min=0, step=1, hint="applies on Reset; later episodes count up"
            )
            self.reset_button = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.step_button = gui.add_button("Single step", icon=viser.Icon.PLAYER_TRACK_NEXT)
            self.speed = gui.add_slider("Speed (decisions/s)", 0.5, 30.0, 0.5, 10.0)
            self.save_button = gui.add_button(
                "Save episode as mp4",
                icon=viser.Icon.MOVIE,
                disabled=self.run is None,
                hint="the episode on screen as RUN/videos/<episode>.mp4, drawn like `eva-lab eval --videos`",
            )
        with gui.add_folder("Decision"):
            self.k = gui.add_slider(
                "Execution prefix K", 1, config.action.horizon, 1, min(session.settings.execute, config.action.horizon)
            )
            self.euler = gui.add_slider(
                "Euler steps S",
                0,
                max(10, 2 * self.euler_default),
                1,
                self.euler_default if session.settings.steps is None else session.settings.steps,
            )
            self.execute = gui.add_dropdown(
                "Execute",
                ("refined", "proposal"),
                initial_value=session.settings.mode,
                disabled=not session.can_refine,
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
        self._refusal: str | None = None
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
        self.dreamed: tuple[str, int, DreamRollout] | None = None
        self._build_perturbation_controls()
        with gui.add_folder("Replay"):
            self.source = gui.add_dropdown("Source", (LIVE, *session.replay_sources()), initial_value=LIVE)
            self.timeline = gui.add_slider("Timeline step", 0, 1, 1, 0, disabled=True)
        self.status = gui.add_markdown("")
        gui.add_html(legend_html())

        self.reset_button.on_click(lambda _: self._call(self._reset))
        self.play_button.on_click(lambda _: self._set_playing(not self.playing.is_set()))
        self.step_button.on_click(lambda _: self._call(self._advance))
        self.dream_button.on_click(lambda _: self._call(self._dream))
        self.save_button.on_click(lambda _: self._call(self._save_video))
        for handle in (self.k, self.euler, self.execute, self.rounds, self.future):
            handle.on_update(lambda _: self._call(self._apply_settings))
        self.source.on_update(lambda _: self._call(self._choose_source))
        self.timeline.on_update(lambda _: self._call(self._seek))

    def _build_perturbation_controls(self) -> None:
        gui, current = self.server.gui, self.session.perturbation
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
        for handle in (self.perturb_category, self.perturb_level):
            handle.on_update(lambda _: self._call(self._apply_perturbation))

    def _build_panels(self) -> None:
        gui, config = self.server.gui, self.config
        blank = np.zeros((config.vision.resolution, config.vision.resolution, 3), np.uint8)
        panel = gui.add_panel()
        with panel.add_tab("Cameras", viser.Icon.CAMERA):
            self.overlay = gui.add_dropdown(
                "Heatmap", OVERLAYS, initial_value="none", hint="||z_p||_2 per patch, each view normalised on its own"
            )
            self.show_clean = gui.add_checkbox(
                "Clean view next to it", True, hint="under a visual perturbation: the same state without it"
            )
            self.camera_caption = gui.add_markdown("")
            self.views = {
                view: gui.add_image(blank, label=view, format="jpeg", jpeg_quality=CAMERA_JPEG_QUALITY)
                for view in config.vision.views
            }
        with panel.add_tab("Imagination", viser.Icon.BULB):
            self.imagination_caption = gui.add_markdown("")
            self.imagination = {
                view: gui.add_image(image_row([blank] * 3), label=view, format="jpeg", jpeg_quality=CAMERA_JPEG_QUALITY)
                for view in config.vision.views
            }
            self.gain = gui.add_slider(
                "Difference gain", 0.0, 64.0, 1.0, DIFFERENCE_GAIN, hint="0.5 + gain * (b - a), clipped"
            )
            self.difference_caption = gui.add_markdown("")
            self.differences = {
                view: gui.add_image(blank, label=f"{view}: refined - proposal", format="png")
                for view in config.vision.views
            }
            self.observed_caption = gui.add_markdown("")
            self.observed_differences = {
                view: gui.add_image(blank, label=f"{view}: observed - imagined", format="png")
                for view in config.vision.views
            }
        self._build_dream_tab(panel, blank)
        with panel.add_tab("Actions", viser.Icon.CHART_LINE):
            horizon = np.arange(config.action.horizon, dtype=np.float64)
            zeros = np.zeros_like(horizon)
            self.action_plots = [
                gui.add_uplot(
                    (horizon, zeros, zeros, zeros),
                    self._action_series(show_refined=self.session.can_refine, show_expert=False),
                    title=f"action dim {dim}",
                    scales={"x": {"time": False}},
                    aspect=2.6,
                )
                for dim in range(config.action.dim)
            ]
        self._build_decision_tab(panel)
        panel.dock_right()
        panel.set_width(420)
        gui.main_panel.dock_left()
        for handle in (self.overlay, self.show_clean, self.gain):
            handle.on_update(lambda _: self._call(self.render))

    def _build_decision_tab(self, panel) -> None:
        """The Per decision tab: the oracle switch, the per-decision plot and the decision's timings."""
        gui = self.server.gui
        with panel.add_tab("Per decision", viser.Icon.TIMELINE):
            self.oracle = gui.add_checkbox(
                "Oracle consequence",
                initial_value=False,
                hint="each decision also runs its proposal in a branch of the simulator (H steps, rendered and "
                "encoded) for the oracle error; off, only a refiner reading the oracle future pays for it",
            )
            self.session.query_oracle = self.oracle.value
            self.oracle.on_update(lambda _: setattr(self.session, "query_oracle", bool(self.oracle.value)))
            self.decision_plot = gui.add_uplot(
                tuple(np.zeros(1) for _ in range(6)),
                (
                    {"label": "decision"},
                    {"label": "||a_ref - a_prop||", "stroke": _rgb("refined"), "width": 2, "scale": "size"},
                    {"label": "consequence error", "stroke": _rgb("proposal"), "width": 2, "scale": "err"},
                    {"label": "no-change baseline", "stroke": _rgb("path"), "width": 1, "dash": [4, 4], "scale": "err"},
                    {"label": "oracle error (t+H)", "stroke": _rgb("expert"), "width": 2, "scale": "err"},
                    {"label": "oracle no-change", "stroke": _rgb("expert"), "width": 1, "dash": [4, 4], "scale": "err"},
                ),
                title="per decision",
                scales={"x": {"time": False}, "size": {"auto": True}, "err": {"auto": True}},
                axes=(
                    {},
                    {"scale": "size", "label": "refinement size"},
                    {"scale": "err", "side": 1, "label": "feature MSE", "grid": {"show": False}},
                ),
                aspect=1.4,
            )
            self.timings = gui.add_markdown("")

    def _build_dream_tab(self, panel, blank: np.ndarray) -> None:
        gui = self.server.gui
        with panel.add_tab("Dream", viser.Icon.MOON):
            self.dream_caption = gui.add_markdown("No dream yet: press **Dream** in the Dream folder.")
            self.dream_images = {
                view: gui.add_image(blank, label=view, format="png", visible=False) for view in self.config.vision.views
            }
            self.dream_errors = gui.add_markdown("")
            self.dream_plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1), np.zeros(1)),
                (
                    {"label": "chunks r"},
                    {"label": "dream", "stroke": _rgb("refined"), "width": 2},
                    {"label": "copy-current", "stroke": _rgb("path"), "width": 2, "dash": [4, 4]},
                ),
                title="latent error (feature MSE) against r",
                scales={"x": {"time": False}},
                aspect=1.6,
            )

    @staticmethod
    def _action_series(show_refined: bool, show_expert: bool) -> tuple[dict, ...]:
        return (
            {"label": "horizon step"},
            {"label": "proposal", "stroke": _rgb("proposal"), "width": 2},
            {"label": "refined", "stroke": _rgb("refined"), "width": 2, "show": show_refined},
            {"label": "expert", "stroke": _rgb("expert"), "width": 2, "show": show_expert},
        )

    # -- controls (run on the worker thread) ---------------------------------------------
    def _call(self, fn: Callable[[], object]) -> Future:
        """Run ``fn`` on the worker thread; a failure is printed and shown in the status panel."""
        future = self.worker.submit(fn)
        future.add_done_callback(self._report)
        return future

    def _report(self, future: Future) -> None:
        error = future.exception()
        if error is not None:
            traceback.print_exception(error, file=sys.stderr)
            self.error = f"{type(error).__name__}: {error}"
            self.status.content = f"**error** {self.error}"

    def _reset(self) -> None:
        self.session.reset(self.task.value, int(self.seed.value))
        self.source.value = LIVE
        self.render()

    def save_video(self) -> Path:
        """Write the episode on screen as ``RUN/videos/<episode>.mp4`` (``dashboards.video``); returns the path."""
        return self._call(self._save_video).result()

    def _save_video(self) -> Path:
        if self.run is None:
            raise ValueError("this dashboard has no run directory to save videos into")
        episode = self.session.render_all(self.session.episode)
        name = re.sub(r"[^A-Za-z0-9_.+-]+", "-", episode.name).strip("-.") or "episode"
        path = RunDir(self.run).episode_video(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_episode(episode, path, self.config.vision.views, self.config.action.horizon, self.decoder)
        self.status.content = f"saved {path}"
        return path

    def _set_playing(self, playing: bool) -> None:
        (self.playing.set if playing else self.playing.clear)()
        self.play_button.label = "Pause" if playing else "Play"
        self.play_button.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY

    def _apply_settings(self) -> None:
        """The controls' settings for the next decision; a refused one is noted and its control put back."""
        session, future = self.session, self.future.value
        before = session.settings
        try:
            session.update_settings(
                execute=int(self.k.value),
                steps=int(self.euler.value),
                mode=self.execute.value,
                rounds=1 if future != "imagined" else int(self.rounds.value),
                future=future,
            )
        except ValueError as err:
            self._refusal = f"**refused** {err}"
            self.future.value = session.settings.future  # its callback applies the settings in force again
        else:
            if session.settings.future != before.future:  # the note of a refusal stays until another future is chosen
                self._refusal = None
        self.render()

    def _apply_perturbation(self) -> None:
        category, current = self.perturb_category.value, self.session.perturbation
        seed = 0 if current is None else current.seed  # the draw a --perturb CATEGORY:LEVEL@SEED asked for
        chosen = None if category == NO_PERTURBATION else Perturbation(category, int(self.perturb_level.value), seed)
        self.session.set_perturbation(chosen)
        self.source.value = LIVE
        self.render()

    def _choose_source(self) -> None:
        if self.source.value == LIVE:
            self.session.replay = None
        else:
            episode = self.session.start_replay(self.source.value)
            self.timeline.max = max(1, len(episode.frames) - 1)
            self.timeline.value = 0
        self.render()

    def _seek(self) -> None:
        if self.session.replay is not None and int(self.timeline.value) != self.session.cursor:
            self.session.seek(int(self.timeline.value))
            self.render()

    def advance(self) -> DecisionRecord | None:
        """One tick, as the single-step button does it; waits for it and returns its decision."""
        return self._call(self._advance).result()

    def _advance(self) -> DecisionRecord | None:
        """A decision on the live episode (a new episode once the last one ended), or K steps forward in a replay."""
        session, record = self.session, None
        if session.replay is not None:
            session.seek(session.cursor + session.settings.execute)
        elif session.ended:
            session.reset(seed=session.live.seed + 1)
        else:
            record = session.step()
        self.render()
        return record

    def dream(self) -> DreamRollout:
        """A dream of the slider's R chunks from the live frame, as the Dream button makes it; waits for it."""
        return self._call(self._dream).result()

    def _dream(self) -> DreamRollout:
        session = self.session
        rollout = session.dream(int(self.dream_chunks.value))
        self.dreamed = (session.live.name, session.live.frames[-1].step, rollout)
        self.draw_dream()
        return rollout

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            if not self.playing.wait(timeout=0.1):
                continue
            start = time.perf_counter()
            failed = self._call(self._advance).exception() is not None  # reported by _report
            replay = self.session.replay
            if failed or replay is not None and self.session.cursor >= len(replay.frames) - 1:
                self._set_playing(False)
            self._stop.wait(max(0.0, 1.0 / float(self.speed.value) - (time.perf_counter() - start)))

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'localhost' if host in ('0.0.0.0', '::') else host}:{self.server.get_port()}"

    def close(self) -> None:
        """Stop the play loop, the session (and its recording, if any), the worker and the server."""
        self._stop.set()
        self.playing.clear()
        self._thread.join(timeout=30)
        self.worker.submit(self.session.close).result()
        self.worker.shutdown()
        for observer in self.session.observers:
            observer.close()
        _stop_quietly(self.server)

    # -- drawing ------------------------------------------------------------------------
    def render(self) -> None:
        """Draw the session's current state in the shared scene and GUI."""
        session = self.session
        episode, frame = session.episode, session.frame
        record = episode.decision_at(frame.step)
        overlay = self._overlay_images(frame) if self.overlay.value != "none" else frame.images
        decoded = (
            decode_decision(self.decoder, record, self.config.vision.views)
            if self.decoder is not None and record is not None
            else None
        )
        imagined = decoded.imagined if decoded is not None else {}
        clean = session.clean_images() if self.show_clean.value else None
        with self.server.atomic():
            self._draw_scene(session.view_env, episode, frame, record)
            for view, handle in self.views.items():
                shown = [enlarge(overlay[view])] + ([enlarge(clean[view])] if clean is not None else [])
                handle.image = image_row(shown) if len(shown) > 1 else shown[0]
            self.camera_caption.content = "*what the agent sees | the same state, clean*" if clean is not None else ""
            self._draw_imagination(episode, record, imagined)
            self._draw_difference(imagined)
            self._draw_observed_difference(record, decoded)
            self._draw_actions(record)
            self._draw_decisions(episode, record)
            self._draw_text(episode, frame, record)
        self.rendered += 1

    def draw_dream(self) -> None:
        """The Dream tab: per round r, the decoded dream next to the simulator's frame, the errors and their plot."""
        if self.dreamed is None:
            return
        name, step, rollout = self.dreamed
        views, rounds = self.config.vision.views, rollout.rounds
        decoded = {}
        if self.decoder is not None:
            decoded = decode(self.decoder, {f"r{d.r}": d.dreamed for d in rounds}, views)
        columns = "decoded dream | simulator" if decoded else "simulator"
        lines = [
            f"**{columns}**, r = 1..{len(rounds)} top to bottom",
            f"Dreamed from step {step} of {name}: the policy proposes from each dream, the world model "
            f"imagines the chunk (H = {rollout.horizon}); the simulator executed the same chunks in a branch.",
        ]
        if self.decoder is None:
            lines.append(f"*{NOT_TRAINED.format(run=self.run)}*")
        table = ["| r | steps ahead | dream error | copy-current error |", "|---|---|---|---|"]
        table += [f"| {d.r} | {d.r * rollout.horizon} | {d.latent_error:.4f} | {d.copy_error:.4f} |" for d in rounds]
        with self.server.atomic():
            self.dream_caption.content = "\n\n".join(lines)
            for view, handle in self.dream_images.items():
                handle.image = dream_grid(rollout, decoded, view)
                handle.visible = True
            self.dream_errors.content = "feature MSE against the simulator's o(t+rH)\n\n" + "\n".join(table)
            self.dream_plot.data = (
                np.array([d.r for d in rounds], dtype=np.float64),
                np.array([d.latent_error for d in rounds]),
                np.array([d.copy_error for d in rounds]),
            )

    def _draw_scene(self, env, episode, frame, record: DecisionRecord | None) -> None:
        scene = self.server.scene
        if self._scene is None or self._scene_model is not env.model:
            if self._scene is not None:
                self._scene.remove()
            self._scene, self._scene_model = MujocoScene.build(scene, env.model, env.data), env.model
        else:
            self._scene.update(env.data)
        path = np.array([f.ee_pos for f in episode.frames[: frame.step + 1]])
        segments = np.stack([path[:-1], path[1:]], axis=1) if len(path) > 1 else np.repeat(path[:, None], 2, axis=1)
        scene.add_line_segments("/paths/ee", segments, COLORS["path"], thickness=0.005)
        for name in ("proposal", "refined", "expert"):
            chunk = record.chunks.get(name) if record is not None else None
            if chunk is None:
                scene.remove_by_name(f"/paths/{name}")
                scene.remove_by_name(f"/paths/{name}_points")
                continue
            points = ee_path(record.ee_start, chunk, episode.action_scale)
            scene.add_line_segments(
                f"/paths/{name}", np.stack([points[:-1], points[1:]], axis=1), COLORS[name], thickness=0.004
            )
            scene.add_point_cloud(
                f"/paths/{name}_points", points[1:], COLORS[name], point_size=0.01, point_shape="circle"
            )

    def _overlay_images(self, frame) -> dict[str, np.ndarray]:
        return self.session.heatmap(frame, "c_t" if self.overlay.value == "c_t" else "features")

    def _draw_imagination(self, episode, record: DecisionRecord | None, decoded: dict) -> None:
        if record is None:
            self.imagination_caption.content = "No decision yet: press **Single step**."
            return
        k = record.executed_steps
        later = record.step + k
        observed = episode.frames[later].images if later < len(episode.frames) else None
        columns = [f"imagined · {name}" for name in decoded] + (["observed"] if observed is not None else [])
        lines = [
            f"**{' | '.join(columns)}**",
            f"The world model's o(t+{k}) for the first {k} actions of each chunk (the rest stationary), "
            f"next to the frame observed after executing the {record.executed} prefix.",
        ]
        if self.decoder is None:
            lines.append(f"*{NOT_TRAINED.format(run=self.run)}*")
        self.imagination_caption.content = "\n\n".join(lines)
        for view, handle in self.imagination.items():
            cells = [images[view] for images in decoded.values()] + ([observed[view]] if observed is not None else [])
            handle.visible = bool(cells)
            if cells:
                handle.image = image_row([enlarge(cell, DISPLAY_SIZE // 2) for cell in cells])

    def _draw_difference(self, decoded: dict) -> None:
        """The refined chunk's decoded future minus the proposal's, amplified by the gain slider, per view."""
        shown = "proposal" in decoded and "refined" in decoded
        for handle in self.differences.values():
            handle.visible = shown
        if not shown:
            self.difference_caption.content = ""
            return
        gain = float(self.gain.value)
        largest = self._show_differences(self.differences, decoded["proposal"], decoded["refined"], gain)
        self.difference_caption.content = f"**refined − proposal** (decoded, ×{gain:g} around grey) · max |Δ| {largest}"

    def _draw_observed_difference(self, record: DecisionRecord | None, decoded: DecodedDecision | None) -> None:
        """The observed frame minus the executed chunk's imagination, both decoded (the decoder's blur cancels)."""
        shown = decoded is not None and decoded.observed is not None and record.executed in decoded.imagined
        for handle in self.observed_differences.values():
            handle.visible = shown
        if not shown:
            self.observed_caption.content = ""
            return
        gain = float(self.gain.value)
        imagined = decoded.imagined[record.executed]
        largest = self._show_differences(self.observed_differences, imagined, decoded.observed, gain)
        self.observed_caption.content = (
            f"**observed − imagined · {record.executed}** (o(t+{record.executed_steps}): both decoded, so the "
            f"decoder's own blur cancels; ×{gain:g} around grey) · max |Δ| {largest}"
        )

    @staticmethod
    def _show_differences(handles: dict, a: dict[str, np.ndarray], b: dict[str, np.ndarray], gain: float) -> str:
        """Draw ``b - a`` amplified by ``gain`` into each view's handle; the largest |b - a| per view, as text."""
        largest = []
        for view, handle in handles.items():
            difference = amplified_difference(a[view], b[view], gain)
            handle.image = enlarge(difference.to_uint8(), DISPLAY_SIZE // 2)
            largest.append(f"{view} {difference.max_abs:.4f}")
        return " · ".join(largest)

    def _draw_actions(self, record: DecisionRecord | None) -> None:
        if record is None:
            return
        zeros = np.zeros_like(record.chunks["proposal"])
        proposal = record.chunks["proposal"]
        refined = record.chunks.get("refined", zeros)
        expert = record.chunks.get("expert", zeros)
        horizon = np.arange(len(proposal), dtype=np.float64)
        series = self._action_series("refined" in record.chunks, "expert" in record.chunks)
        for dim, plot in enumerate(self.action_plots):
            plot.data = (horizon, proposal[:, dim], refined[:, dim], expert[:, dim])
            plot.series = series

    def _draw_decisions(self, episode, record: DecisionRecord | None) -> None:
        shown = [d for d in episode.decisions if record is not None and d.step <= record.step]
        if not shown:
            return
        self.decision_plot.data = (
            np.arange(len(shown), dtype=np.float64),
            np.array([or_zero(d.refinement_size) for d in shown]),
            np.array([or_zero(d.consequence_error) for d in shown]),
            np.array([or_zero(d.persistence_error) for d in shown]),
            np.array([or_zero(d.oracle_error) for d in shown]),
            np.array([or_zero(d.oracle_persistence) for d in shown]),
        )
        timings = " · ".join(f"{name} {ms:.1f}" for name, ms in record.timings_ms.items())
        steps = self.euler_default if record.settings.steps is None else record.settings.steps
        self.timings.content = (
            f"Decision {record.index} (K={record.executed_steps}, S={steps}, rounds {record.settings.rounds}, "
            f"refiner read the {record.settings.future} future) timings (ms): {timings}"
        )

    def _draw_text(self, episode, frame, record: DecisionRecord | None) -> None:
        session = self.session
        self.title.content = f"**ω-EVA** · run `{self.run.name if self.run else ''}`\n\n*{episode.instruction}*"
        mode = f"replay of {episode.name}" if session.replay is not None else episode.name
        lines = [
            f"**{mode}**",
            f"step {frame.step} · decisions {session.decisions_made}"
            + (" · **success**" if frame.success else "")
            + (" · ended" if session.replay is None and session.ended else ""),
        ]
        if record is not None:
            lines.append(
                f"‖Δa‖ {or_dash(record.refinement_size)} · consequence error {or_dash(record.consequence_error)} "
                f"(no-change {or_dash(record.persistence_error)}) · oracle error {or_dash(record.oracle_error)} "
                f"(no-change {or_dash(record.oracle_persistence)})"
            )
            if record.substitution_change is not None:
                lines.append(f"‖a_ref − a_default‖ {record.substitution_change:.4f} ({record.settings.future} future)")
        self.status.content = "\n\n".join(lines)
        self.perturb_note.content = perturbation_note(session.perturbation)
        self.future_note.content = self._refusal or future_note(session)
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


def dream_grid(rollout: DreamRollout, decoded: dict, view: str, size: int = DISPLAY_SIZE // 2) -> np.ndarray:
    """One row per round r of ``view``: the decoded dream (``decoded["r<r>"]``, when decoded) next to the
    simulator's frame o(t+rH)."""
    rows = []
    for d in rollout.rounds:
        cells = ([decoded[f"r{d.r}"][view]] if decoded else []) + [d.true_images[view]]
        rows.append(image_row([enlarge(cell, size) for cell in cells]))
    return image_column(rows)


def future_note(session: Session) -> str:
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


def start(
    run: Path,
    task: str = "",
    seed: int = EVAL_SEED_OFFSET,
    host: str = "127.0.0.1",
    port: int = 8080,
    record: Path | None = None,
    checkpoint: str = "",
    settings: DecisionSettings | None = None,
    max_steps: int | None = None,
    device: str = "cpu",
    perturbation: Perturbation | str | None = None,
    decoder_cache: Path | None = None,
) -> Dashboard:
    """Load ``run``'s agent, open a session and serve the dashboard (port 0 picks a free port).

    ``settings`` are the first decisions' (default :class:`~eva_lab.loop.DecisionSettings`);
    ``perturbation`` (``CATEGORY[:LEVEL]``, as ``eva-lab eval --perturb``) the first episode's;
    ``decoder_cache`` the root of the decoder cache (default: :func:`decoders.cache.cache_root`).
    Every input is checked first (the port is range-checked and bound once as a test: one in
    use is an error, never replaced by another), so a bad one fails before any thread, file
    or server starts; whatever was started when a later step fails is stopped again.
    """
    check_port(port)
    checkpoint = check_request(run, task, seed, settings, checkpoint, max_steps, device, perturbation)
    if record is not None:
        record = check_recording_path(record, "--record")
    ensure_bindable(host, port)
    started = contextlib.ExitStack()
    try:
        app = _start(
            started,
            run,
            task,
            seed,
            host,
            port,
            record,
            checkpoint,
            settings,
            max_steps,
            device,
            perturbation,
            decoder_cache,
        )
    except BaseException:
        started.close()
        raise
    started.pop_all()
    return app


def _start(
    started: contextlib.ExitStack,
    run: Path,
    task: str,
    seed: int,
    host: str,
    port: int,
    record: Path | None,
    checkpoint: str,
    settings: DecisionSettings | None,
    max_steps: int | None,
    device: str,
    perturbation: Perturbation | str | None,
    decoder_cache: Path | None,
) -> Dashboard:
    """:func:`start` after its checks; everything started is registered in ``started`` to stop it on failure."""
    from eva_lab.envs.metaworld_env import TASKS

    config = RunDir(Path(run)).config()
    decoder = load_run_decoder(run, decoder_cache)
    worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="eva-dashboard")
    started.callback(worker.shutdown)
    observers = []
    if record is not None:
        observers.append(Recorder(record, config.vision.views, decoder=decoder))
        started.callback(observers[-1].discard)
    session = worker.submit(
        open_session, run, task, seed, settings, checkpoint, max_steps, observers, device, perturbation
    ).result()
    started.callback(lambda: worker.submit(session.close).result())
    with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own banner; the CLI prints one URL line
        server = viser.ViserServer(host=host, port=port, label="eva-lab", verbose=False)
    started.callback(_stop_quietly, server)
    check_served(port, server.get_port(), host)
    tasks = list(TASKS) if session.live.task in TASKS else [session.live.task]
    return Dashboard(server, worker, session, tasks, decoder=decoder, run=Path(run))


def _stop_quietly(server: viser.ViserServer) -> None:
    with contextlib.redirect_stdout(io.StringIO()):  # viser announces the stop; the library prints nothing
        server.stop()
