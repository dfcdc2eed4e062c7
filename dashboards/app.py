"""The dashboard: one :class:`Dashboard` per viser server, composing its controls and tabs.

Everything lives in the server-wide scene and GUI, so every browser tab shows the same
session, and closing a tab changes nothing. Controls act on the shared :class:`Session`
through one worker thread (the environments' offscreen GL contexts belong to the thread that
made them, and one thread also keeps the clicks of several tabs in order); after each change
:meth:`Dashboard.render` draws the session's state, each part by its own module:

* the controls panel (:mod:`dashboards.controls`): episode, decision settings, dream, perturbation,
  replay and the status, with a line naming the command that trains the decoder on when the
  decoder in use is below its target;
* the 3D scene (:class:`dashboards.scene.SceneView`): the environment's own MuJoCo model, the
  end-effector path so far and the current decision's chunks as end-effector paths;
* the tabs: Cameras (:mod:`dashboards.cameras_tab`), Imagination (:mod:`dashboards.imagination_tab`),
  Dream (:mod:`dashboards.dream_tab`), Actions (:mod:`dashboards.actions_tab`), Per decision
  (:mod:`dashboards.decision_tab`, with the oracle switch) and Patch/Steer (:mod:`dashboards.steer_tab`).

A redraw sends only what changed (:class:`dashboards.redraw.Sent`: an image, plot or scene node
equal to the one on screen is not encoded or sent again) and decodes a decision's imaginations once.
For display alone it renders or encodes only what a control asks for: the heatmap of the live frame
reads the encoding the next decision reads anyway, the clean view is rendered once per frame while
its checkbox is on, the oracle's branch is taken and each decision's executed prefix is imagined
for its consequence error only while their switches are on (viser does not tell the server which
tab a browser shows, so the tabs are drawn whichever is open). What the agent observes, and so
every decision, is the same whatever is shown (tests/test_dashboard_redraw.py,
tests/test_dashboard_speed.py).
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

import numpy as np
import viser

from dashboards.actions_tab import ActionsTab
from dashboards.cameras_tab import CamerasTab
from dashboards.checks import check_request
from dashboards.controls import LIVE, NO_PERTURBATION, Controls
from dashboards.decision_tab import DecisionTab
from dashboards.display import DISPLAY_SIZE, enlarge
from dashboards.dream_tab import DreamTab
from dashboards.episodes import DecisionRecord
from dashboards.futures import DecodedDecision, decode_decision, decoder_shortfall, load_run_decoder
from dashboards.imagination_tab import ImaginationTab
from dashboards.ports import check_port, check_served, ensure_bindable
from dashboards.recorder import Recorder, check_recording_path
from dashboards.redraw import Screen, Sent
from dashboards.scene import SceneView
from dashboards.session import Session, open_session
from dashboards.steer_tab import SteerTab
from dashboards.steering_view import fit_directions
from dashboards.video import write_episode
from eva_lab.envs.base import EVAL_SEED_OFFSET
from eva_lab.envs.perturb import Perturbation
from eva_lab.loop import DecisionSettings
from eva_lab.run import RunDir
from probes.dream import DreamRollout

__all__ = ["DISPLAY_SIZE", "LIVE", "Dashboard", "enlarge", "start"]


class Dashboard:
    """GUI, scene and play loop over one :class:`Session` on one viser server.

    ``decoder_note`` is the one line saying the decoder in use is below its target (None: it is not).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        worker: ThreadPoolExecutor,
        session: Session,
        tasks: list[str],
        decoder=None,
        run: Path | None = None,
        decoder_note: str | None = None,
    ) -> None:
        self.server, self.worker, self.session, self.decoder, self.run = server, worker, session, decoder, run
        self.decoder_note = decoder_note
        self.config = session.agent.config
        self.playing = threading.Event()
        self.rendered = 0
        self.error: str | None = None
        self.sent = Sent()
        self._decoded: tuple[DecisionRecord, object, DecodedDecision | None] | None = None
        self._stop = threading.Event()
        server.gui.configure_theme(control_width="medium", show_share_button=False)
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (0.95, 0.0, 0.75)
        server.initial_camera.look_at = (0.0, 0.62, 0.15)
        self.scene = SceneView(server.scene, self.sent)
        self.controls = Controls(server.gui, session, tasks, self.sent, can_save=run is not None)
        self._build_tabs()
        self._wire()
        self._call(self.render).result()
        self._thread = threading.Thread(target=self._play_loop, name="dashboard-play", daemon=True)
        self._thread.start()

    def _build_tabs(self) -> None:
        gui, config, session = self.server.gui, self.config, self.session
        views = config.vision.views
        blank = np.zeros((config.vision.resolution, config.vision.resolution, 3), np.uint8)
        panel = gui.add_panel()
        self.cameras = CamerasTab(gui, panel, session, self.sent, blank)
        self.imagination = ImaginationTab(gui, panel, views, self.sent, blank, self.run)
        self.dream_tab = DreamTab(gui, panel, views, self.sent, blank, self.run)
        self.actions = ActionsTab(gui, panel, config, session.can_refine, self.sent)
        euler_default = session.agent.model.config.policy.euler_steps
        self.decision = DecisionTab(gui, panel, session, self.sent, euler_default)
        self.steer = SteerTab(gui, panel, session, self.server.scene, self.sent, self._steering_directions)
        panel.dock_right()
        panel.set_width(420)
        gui.main_panel.dock_left()

    def _wire(self) -> None:
        """What each control does: on the worker thread, then a redraw."""
        controls = self.controls
        controls.reset_button.on_click(lambda _: self._call(self._reset))
        controls.play_button.on_click(lambda _: self._set_playing(not self.playing.is_set()))
        controls.step_button.on_click(lambda _: self._call(self._advance))
        controls.dream_button.on_click(lambda _: self._call(self._dream))
        controls.save_button.on_click(lambda _: self._call(self._save_video))
        for handle in (controls.k, controls.euler, controls.execute, controls.rounds, controls.future):
            handle.on_update(lambda _: self._call(self._apply_settings))
        for handle in (controls.perturb_category, controls.perturb_level):
            handle.on_update(lambda _: self._call(self._apply_perturbation))
        controls.source.on_update(lambda _: self._call(self._choose_source))
        controls.timeline.on_update(lambda _: self._call(self._seek))
        for handle in (self.cameras.overlay, self.cameras.show_clean, self.imagination.gain, *self.steer.controls):
            handle.on_update(lambda _: self._call(self.render))

    def _steering_directions(self) -> dict[str, np.ndarray]:
        """The Patch/Steer tab's probe directions, fitted on the run's training frames (none without a run)."""
        if self.run is None:
            raise ValueError("this dashboard has no run whose training frames the probes could be fitted on")
        return fit_directions(self.run, self.session.agent.model.world_model)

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
            self.sent.set(self.controls.status, "content", f"**error** {self.error}")

    def _reset(self) -> None:
        self.session.reset(self.controls.task.value, int(self.controls.seed.value))
        self.controls.source.value = LIVE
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
        self.sent.set(self.controls.status, "content", f"saved {path}")
        return path

    def _set_playing(self, playing: bool) -> None:
        (self.playing.set if playing else self.playing.clear)()
        button = self.controls.play_button
        button.label = "Pause" if playing else "Play"
        button.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY

    def _apply_settings(self) -> None:
        """The controls' settings for the next decision; a refused one is noted and its control put back."""
        session, controls = self.session, self.controls
        future, before = controls.future.value, session.settings
        try:
            session.update_settings(
                execute=int(controls.k.value),
                steps=int(controls.euler.value),
                mode=controls.execute.value,
                rounds=1 if future != "imagined" else int(controls.rounds.value),
                future=future,
            )
        except ValueError as err:
            controls.refusal = f"**refused** {err}"
            controls.future.value = session.settings.future  # its callback applies the settings in force again
        else:
            if session.settings.future != before.future:  # the note of a refusal stays until another future is chosen
                controls.refusal = None
        self.render()

    def _apply_perturbation(self) -> None:
        controls, current = self.controls, self.session.perturbation
        category = controls.perturb_category.value
        seed = 0 if current is None else current.seed  # the draw a --perturb CATEGORY:LEVEL@SEED asked for
        level = int(controls.perturb_level.value)
        chosen = None if category == NO_PERTURBATION else Perturbation(category, level, seed)
        self.session.set_perturbation(chosen)
        controls.source.value = LIVE
        self.render()

    def _choose_source(self) -> None:
        source, timeline = self.controls.source, self.controls.timeline
        if source.value == LIVE:
            self.session.replay = None
        else:
            episode = self.session.start_replay(source.value)
            timeline.max = max(1, len(episode.frames) - 1)
            timeline.value = 0
        self.render()

    def _seek(self) -> None:
        step = int(self.controls.timeline.value)
        if self.session.replay is not None and step != self.session.cursor:
            self.session.seek(step)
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
        rollout = session.dream(int(self.controls.dream_chunks.value))
        self.dream_tab.dreamed = (session.live.name, session.live.frames[-1].step, rollout)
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
            self._stop.wait(max(0.0, 1.0 / float(self.controls.speed.value) - (time.perf_counter() - start)))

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
    def screen(self) -> Screen:
        """What is on screen now: the session's episode, frame and decision, and the decision decoded (once)."""
        episode, frame = self.session.episode, self.session.frame
        record = episode.decision_at(frame.step)
        if self._decoded is None or self._decoded[0] is not record or self._decoded[1] is not self.decoder:
            decoded = None
            if self.decoder is not None and record is not None:
                decoded = decode_decision(self.decoder, record, self.config.vision.views)
            self._decoded = (record, self.decoder, decoded)
        return Screen(episode, frame, record, self._decoded[2])

    def render(self) -> None:
        """Draw the session's current state in the shared scene and GUI (only what changed is sent)."""
        screen = self.screen()
        with self.server.atomic():
            self.scene.draw(self.session.view_env, screen.episode, screen.frame, screen.record)
            self.cameras.draw(screen)
            self.imagination.draw(screen, decoder_missing=self.decoder is None)
            self.actions.draw(screen.record)
            self.decision.draw(screen)
            self.steer.draw(screen)
            self.controls.draw(screen, self.run.name if self.run else "", self.decoder_note)
        self.rendered += 1

    def draw_dream(self) -> None:
        """The Dream tab (:class:`dashboards.dream_tab.DreamTab`) for the last dream."""
        with self.server.atomic():
            self.dream_tab.draw(self.decoder)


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
    note = decoder_shortfall(run, decoder_cache) if decoder is not None else None
    return Dashboard(server, worker, session, tasks, decoder=decoder, run=Path(run), decoder_note=note)


def _stop_quietly(server: viser.ViserServer) -> None:
    with contextlib.redirect_stdout(io.StringIO()):  # viser announces the stop; the library prints nothing
        server.stop()
