"""Rerun recordings of a session: the dashboard's streams in a ``.rrd`` file, written offline.

A :class:`Recorder` is a session observer. Timelines: ``frame`` (every observed step, counted
across episodes), ``episode`` and ``episode_step``, and ``decision`` (the session's decision
counter). Entities:

=============================================  ===============================================
``camera/<view>``                              every observed frame (Image)
``world/ee``                                   end-effector position per frame (Points3D)
``world/ee_path``                              path so far, per decision (LineStrips3D)
``world/chunks/<proposal|refined|expert>``     each decision's chunk as an end-effector path
``actions/<name>``                             each decision's raw chunk (H, d_a) (Tensor)
``imagination/<name>/<view>``                  decoded imagination of the executed prefix
                                               (only with a trained decoder)
``scalars/<refinement_size|consequence_error|  per decision (Scalars; a measurement that was
persistence_error|oracle_error|                not taken, e.g. the oracle's on a replay, is
oracle_persistence|substitution_change>``,     not logged)
``timings/<phase>``
``future``                                     per decision, the future the refiner read
                                               (``DecisionSettings.future``; TextLog)
``episode``                                    a text line per episode (TextLog)
=============================================  ===============================================

The oracle scalars compare the proposal's t+H imagination and I_t with the proposal's true
consequence o_{t+H} from a branch of the simulator (``dashboards.consequence``, module docstring).

Decision entities are logged at the frame on which the decision was made. The file is written
atomically (``eva_lab.run.atomic_path``): it appears under its name when the recorder closes.
:func:`record_rollouts` is the library behind ``eva-lab record``.
"""

from __future__ import annotations

import os
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

from dashboards.checks import check_request, load_agent
from dashboards.episodes import COLORS, DecisionRecord, Episode, Frame, ee_path
from dashboards.futures import decode, load_run_decoder
from dashboards.session import session_on
from dashboards.video import write_episode
from eva_lab.envs.base import EVAL_SEED_OFFSET
from eva_lab.envs.perturb import Perturbation
from eva_lab.loop import DecisionSettings
from eva_lab.run import RunDir, atomic_path
from eva_lab.validate import positive_int

SCALARS = (
    "refinement_size",
    "consequence_error",
    "persistence_error",
    "oracle_error",
    "oracle_persistence",
    "substitution_change",
)
"""Per-decision measurements of a :class:`~dashboards.session.DecisionRecord` logged under ``scalars/``."""


class Recorder:
    """Writes what a :class:`~dashboards.session.Session` does to ``path`` (a ``.rrd`` file)."""

    def __init__(self, path: Path, views: tuple[str, ...], decoder=None, application_id: str = "eva-lab") -> None:
        self.path = Path(path)
        self.views, self.decoder = tuple(views), decoder
        self._file = ExitStack()
        self._tmp = self._file.enter_context(atomic_path(self.path))
        self.stream = rr.RecordingStream(application_id)
        try:
            self.stream.save(str(self._tmp))
        except RuntimeError as err:  # rerun's own error for a file it cannot create
            self.discard()
            raise ValueError(f"cannot write the recording {self.path}: {err}") from None
        self.frames = 0
        self.episodes = 0
        self._frame_of_step: dict[int, int] = {}

    def _at(self, frame: int, step: int) -> None:
        self.stream.set_time("frame", sequence=frame)
        self.stream.set_time("episode", sequence=self.episodes)
        self.stream.set_time("episode_step", sequence=step)

    def on_episode(self, episode: Episode) -> None:
        self.episodes += 1
        self._frame_of_step = {}
        self._at(self.frames, 0)
        self.stream.log("episode", rr.TextLog(f"{episode.name}: {episode.instruction}"))

    def on_frame(self, episode: Episode, frame: Frame) -> None:
        self._frame_of_step[frame.step] = self.frames
        self._at(self.frames, frame.step)
        for view in self.views:
            self.stream.log(f"camera/{view}", rr.Image(frame.images[view]))
        self.stream.log("world/ee", rr.Points3D([frame.ee_pos], colors=[COLORS["path"]], radii=[0.006]))
        self.frames += 1

    def on_decision(self, episode: Episode, record: DecisionRecord) -> None:
        self._at(self._frame_of_step.get(record.step, self.frames - 1), record.step)
        self.stream.set_time("decision", sequence=record.index)
        path = np.array([f.ee_pos for f in episode.frames[: record.step + 1]])
        self.stream.log("world/ee_path", rr.LineStrips3D([path], colors=[COLORS["path"]]))
        for name, chunk in record.chunks.items():
            self.stream.log(
                f"world/chunks/{name}",
                rr.LineStrips3D([ee_path(record.ee_start, chunk, episode.action_scale)], colors=[COLORS[name]]),
            )
            self.stream.log(f"actions/{name}", rr.Tensor(chunk, dim_names=("horizon", "action")))
        for name in SCALARS:
            value = getattr(record, name)
            if value is not None:
                self.stream.log(f"scalars/{name}", rr.Scalars(value))
        for phase, ms in record.timings_ms.items():
            self.stream.log(f"timings/{phase}", rr.Scalars(ms))
        self.stream.log("future", rr.TextLog(record.settings.future))
        if self.decoder is not None:
            for name, images in decode(self.decoder, record.imagined, self.views).items():
                for view, image in images.items():
                    self.stream.log(f"imagination/{name}/{view}", rr.Image(image))
        self.stream.reset_time()

    def close(self) -> Path:
        """Flush and close the file and move it to its name; returns its path."""
        self.stream.flush()
        self.stream.disconnect()
        self._file.close()
        return self.path

    def discard(self) -> None:
        """Close the stream and delete what was recorded (``path`` is left as it was)."""
        self.stream.disconnect()
        self._file.pop_all()
        self._tmp.unlink(missing_ok=True)


@dataclass(frozen=True)
class Recording:
    """What :func:`record_rollouts` wrote: ``episodes`` episodes with ``decisions`` decisions to ``path``
    (under ``perturbation``, ``CATEGORY:LEVEL``, when there was one), the refiner reading ``future``."""

    path: Path
    episodes: int
    decisions: int
    successes: int
    perturbation: str | None = None
    future: str = "imagined"
    videos: tuple[Path, ...] = ()


def check_recording_path(out: Path, flag: str = "--out") -> Path:
    """``out`` if a recording can be written there: a ``.rrd`` file name in an existing, writable folder.

    Checked before any work, so a rejected recording leaves nothing on disk (the folder is
    never created: a missing one is more likely a typo than a request).
    """
    path = Path(out)
    if path.is_dir():
        raise ValueError(f"{flag} {str(path)!r} is a directory; expected a .rrd file to write, e.g. {path / 'x.rrd'}")
    if path.suffix != ".rrd":
        raise ValueError(f"{flag} {str(path)!r} must name a rerun recording ending in .rrd, got suffix {path.suffix!r}")
    folder = path.parent
    if not folder.is_dir():
        raise ValueError(f"{flag} {str(path)!r}: the folder {str(folder)!r} does not exist; create it first")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {str(path)!r}: the folder {str(folder)!r} is not writable")
    return path


def record_rollouts(
    run: Path,
    out: Path,
    episodes: int = 1,
    task: str = "",
    seed: int = EVAL_SEED_OFFSET,
    checkpoint: str = "",
    settings: DecisionSettings | None = None,
    max_steps: int | None = None,
    device: str = "cpu",
    perturbation: Perturbation | str | None = None,
    decoder_cache: Path | None = None,
    mp4: Path | None = None,
) -> Recording:
    """Roll out ``episodes`` live episodes of ``run`` (seeds ``seed``, ``seed + 1``, ...) into a rerun file ``out``.

    The session is the dashboard's (:func:`dashboards.session.session_on`), so the recording
    holds exactly the streams the dashboard shows; under ``perturbation`` (``CATEGORY[:LEVEL]``)
    the environments are those of ``eva-lab eval --perturb``, so episode i from ``eval_seed(i)``
    is that evaluation's episode i; ``decoder_cache`` is the decoder cache's root (default: the user
    cache). ``settings.future`` is the future the refiner reads (``mean`` and
    ``shuffled`` build the run's reference futures first). Every input is checked before the agent is loaded, and the
    file is created only after it is, so a rejected or failed recording leaves no ``.rrd`` behind. ``mp4``, an
    existing folder, also receives every episode as ``<task>_<seed>.mp4``, drawn like `eva-lab eval --videos`
    (``dashboards.video``).
    """
    positive_int("episodes", episodes)
    out = check_recording_path(out)
    if mp4 is not None and not Path(mp4).is_dir():
        raise ValueError(f"--mp4 {str(mp4)!r} must be an existing folder to write the episode videos into")
    checkpoint = check_request(run, task, seed, settings, checkpoint, max_steps, device, perturbation)
    config = RunDir(Path(run)).config()
    decoder = load_run_decoder(run, decoder_cache)
    agent = load_agent(run, checkpoint, device)
    recorder = Recorder(out, config.vision.views, decoder=decoder)
    session = None
    try:
        session = session_on(agent, run, task, seed, settings, max_steps, [recorder], perturbation)
        videos: list[Path] = []

        def film(episode: Episode) -> None:
            path = Path(mp4) / f"{episode.task}_{episode.seed}.mp4"
            videos.append(write_episode(episode, path, config.vision.views, agent.horizon, decoder).path)

        successes = _roll_out(session, episodes, seed) if mp4 is None else _roll_out(session, episodes, seed, film)
    except BaseException:
        if session is not None:
            session.close()
        recorder.discard()
        raise
    session.close()
    recorder.close()
    under = None if session.perturbation is None else str(session.perturbation)
    return Recording(out, episodes, session.decisions_made, successes, under, session.settings.future, tuple(videos))


def _roll_out(session, episodes: int, seed: int, ended=None) -> int:
    """Run ``episodes`` live episodes to their end, each handed to ``ended`` (if given); returns how many succeeded."""
    successes = 0
    for episode in range(episodes):
        if episode:
            session.reset(seed=seed + episode)
        while not session.ended:
            session.step()
        if ended is not None:
            ended(session.live)
        successes += any(frame.success for frame in session.live.frames)
    return successes
