"""The evaluation's episode film: an observer of the decision loop that writes each episode as an mp4.

``eva-lab eval --videos N`` (``eva_lab.eval.videos``) finds :func:`episode_film` through the
``eva_lab.films`` entry point, so ``eva_lab`` never imports this package. The film keeps the
decision events of the episode being played and, when the episode's result arrives, draws it with
the one composer (``dashboards.video``) and writes it; it reads nothing the loop computes from, so
an episode's outcome is the same filmed or not.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dashboards.futures import load_run_decoder
from dashboards.video import film, tape_of_events, write_poster, write_video


class EpisodeFilm:
    """Films the episodes it observes into ``path_of(task, episode) -> .mp4 path``."""

    def __init__(
        self, path_of, views: tuple[str, ...], horizon: int, decoder=None, size: int | None = None, every: int = 1
    ):
        self.path_of, self.views, self.horizon = path_of, tuple(views), horizon
        self.decoder, self.size, self.every = decoder, size, every
        self.events: list[Any] = []

    def observe(self, event: Any) -> None:
        """Keep one decision event of the episode being played (``eva_lab.loop.DecisionEvent``)."""
        if self.events and (self.events[0].task, self.events[0].seed) != (event.task, event.seed):
            self.events = []
        self.events.append(event)

    def finish(self, task: str, episode: int, seed: int) -> dict[str, Any]:
        """Write the kept episode and its last frame as the poster PNG beside it; returns their description."""
        events = [e for e in self.events if (e.task, e.seed) == (task, seed)]
        if not events:
            raise ValueError(f"no decisions of {task} episode {episode} (seed {seed}) were observed")
        self.events = []
        tape = tape_of_events(task, self.views, self.horizon, events, self.every)
        frames = film(tape, self.decoder, self.size)
        video = write_video(self.path_of(task, episode), frames)
        return {**video.to_dict(), "poster": write_poster(video.path.with_suffix(".png"), frames[-1]).name}


def episode_film(
    run: Path,
    path_of,
    views: tuple[str, ...],
    horizon: int,
    size: int | None = None,
    decoder_cache: Path | None = None,
    every: int = 1,
) -> EpisodeFilm:
    """The ``eva_lab.films`` entry point: a film of one frame every ``every`` steps with the run's decoder (its own,
    else the one cached in ``decoder_cache``, default the user cache; none: the imagination panel says so)."""
    return EpisodeFilm(path_of, views, horizon, load_run_decoder(Path(run), decoder_cache), size, every)
