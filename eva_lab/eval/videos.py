"""Episode videos of an evaluation (``eva-lab eval --videos N``; docs/architecture.md, "Episode videos").

The first N episodes of every task are filmed: played in this process with one step in
:func:`frame_every` rendered (every other step by default: rendering is most of what filming costs,
docs/video-budget.md) while a film observes each decision (``eva_lab.films`` entry point, ``dashboards.films``, which
draws and writes the mp4s; ``eva_lab`` never imports it). Rendering and observing never change
the simulation, so a filmed episode is the episode the result records. An episode the result
already holds (an up-to-date result, or one resumed from its partial file) is played again for
its video, and ``videos.json`` says whether its outcome matched the stored one. Videos are not
part of a result's identity: asking for them never changes which result file is read or written.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from eva_lab.eval.rollout import EpisodeResult, run_episodes
from eva_lab.run import atomic_write_json, read_json

FILMS = "eva_lab.films"
"""The entry-point group of the film maker (``episodes``: ``dashboards.films:episode_film``)."""

Key = tuple[str, int]

FRAME_EVERY = 2
"""Steps per video frame by default, where it divides K and H (else 1): every other step is filmed."""


def frame_every(every: int | None, execute: int, horizon: int) -> int:
    """Steps per video frame: ``every`` (it must divide K = ``execute`` and H = ``horizon``, so that every decision's
    frame and the real frame H steps after it are filmed), None: :data:`FRAME_EVERY` where it divides both, else 1."""
    if every is None:
        return FRAME_EVERY if execute % FRAME_EVERY == 0 and horizon % FRAME_EVERY == 0 else 1
    if execute % every or horizon % every:
        raise ValueError(
            f"video_every {every} must divide K = {execute} and H = {horizon} (so that every decision's frame and the "
            "real frame H steps after it are filmed)"
        )
    return every


def film_maker() -> Callable[..., Any]:
    """The registered film maker ``(run, path_of, views, horizon, size, decoder_cache, every) -> film`` (``observe``,
    ``finish``)."""
    found = {ep.name: ep for ep in entry_points(group=FILMS)}
    if "episodes" not in found:
        raise ValueError(
            f"--videos needs a film maker registered as 'episodes' in the {FILMS!r} entry points (the dashboards "
            "package of eva-lab); reinstall eva-lab with `pip install -e .`"
        )
    return found["episodes"].load()


def outcome(episode: EpisodeResult | dict[str, Any]) -> tuple[bool, int, int]:
    """What filming must leave unchanged: success, steps and decisions."""
    data = episode.to_dict() if isinstance(episode, EpisodeResult) else episode
    return bool(data["success"]), int(data["steps"]), int(data["decisions"])


def read_index(plan) -> dict[Key, dict[str, Any]]:
    """The filmed episodes of this evaluation's identity recorded in ``videos.json`` whose file is there."""
    path = plan.run.eval_video_index(plan.path.name)
    if not path.is_file():
        return {}
    data = read_json(path, "episode videos of `eva-lab eval --videos`")
    every = frame_every(plan.request.video_every, plan.request.execute, plan.config.action.horizon)
    if not isinstance(data, dict) or data.get("settings") != plan.identity or data.get("every", 1) != every:
        return {}
    entries = {(e["task"], e["episode"]): e for e in data.get("episodes", [])}
    return {key: e for key, e in entries.items() if plan.run.eval_video(plan.path.name, *key).is_file()}


def unfilmed(plan) -> list[Key]:
    """The episodes to film (the first ``request.videos`` of every task) that have no video yet."""
    filmed = read_index(plan)
    return [key for key in plan.episodes if key[1] < plan.request.videos and key not in filmed]


def film_episodes(
    plan,
    keys: list[Key],
    stored: dict[Key, EpisodeResult | dict[str, Any]],
    factories: tuple[Callable, Callable],
    references: Any = None,
    on_result: Callable[[EpisodeResult], None] | None = None,
) -> Path:
    """Play ``keys`` filmed; ``on_result`` gets the episodes not in ``stored``; returns ``videos.json``'s path."""
    run, name = plan.run, plan.path.name
    index_path = run.eval_video_index(name)
    index_path.parent.mkdir(parents=True, exist_ok=True)
    every = frame_every(plan.request.video_every, plan.request.execute, plan.config.action.horizon)
    film = film_maker()(
        run.root,
        lambda task, i: run.eval_video(name, task, i),
        plan.config.vision.views,
        plan.config.action.horizon,
        plan.request.video_size,
        plan.request.decoder_cache,
        every,
    )
    entries = read_index(plan)
    order = {key: i for i, key in enumerate(plan.episodes)}

    def finished(result: EpisodeResult) -> None:
        key = (result.task, result.episode)
        video = film.finish(result.task, result.episode, result.seed)
        before = stored.get(key)
        entries[key] = {
            "task": result.task,
            "episode": result.episode,
            "seed": result.seed,
            "success": result.success,
            "steps": result.steps,
            "matches_result": before is None or outcome(before) == outcome(result),
            **video,
        }
        rows = [entries[k] for k in sorted(entries, key=lambda k: order.get(k, len(order)))]
        atomic_write_json(index_path, {"result": name, "settings": plan.identity, "every": every, "episodes": rows})
        if before is None and on_result is not None:
            on_result(result)

    agent_factory, env_factory = factories
    run_episodes(
        keys,
        plan.settings,
        agent_factory,
        env_factory,
        observer=film.observe,
        on_result=finished,
        progress=False,
        references=references,
        render_frames=every,
    )
    return index_path
