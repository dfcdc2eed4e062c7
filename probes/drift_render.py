"""The drift probe's frames and renders (:mod:`probes.drift`).

The chosen evaluation frames with their stored MuJoCo states, rendered by a plain env (the
reference), clean and perturbed in the perturbed env of their task (the visual categories), and
the fresh starts of the physical categories, clean against perturbed from the same seed; each
render keeps the robot/object class maps the localisation reads.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from eva_lab.data.demos import DemoFile
from eva_lab.envs import Env, eval_seed, make_env
from eva_lab.envs.perturb import Perturbation
from probes.common import evaluation_demos
from probes.drift_plan import DriftPlan
from probes.heatmap import FrameRef, Segmenter


@dataclass
class StoredFrame:
    """A chosen frame: where it is from, the demo's start seed, its state, the state H steps on and its chunk."""

    ref: FrameRef
    seed: int
    state: np.ndarray
    future: np.ndarray
    chunk: torch.Tensor


def stored_frames(plan: DriftPlan) -> tuple[list[StoredFrame], int]:
    """The chosen frames with their stored states, and the resolution their images were rendered at."""
    horizon, frames = plan.config.action.horizon, []
    with DemoFile(evaluation_demos(plan.run)) as demos:
        first = plan.episodes[plan.chosen[0][0]]
        resolution = int(demos.read_images(first.key, plan.config.vision.views[0], 0).shape[0])
        for e in dict.fromkeys(e for e, _ in plan.chosen):
            episode = plan.episodes[e]
            demo = demos.read(episode.key, images=False)
            if demo.states is None:
                raise ValueError(
                    f"demo {episode.key!r} in {demos.path} stores no MuJoCo states, so its frames cannot be "
                    "re-rendered under a perturbation"
                )
            for t in (t for i, t in plan.chosen if i == e):
                chunk = plan.normalizer.normalize(episode.actions[t : t + horizon].float())
                frames.append(
                    StoredFrame(
                        FrameRef(episode.key, demo.task, t),
                        demo.seed or 0,
                        demo.states[t],
                        demo.states[t + horizon],
                        chunk,
                    )
                )
    return frames, resolution


class Rendered:
    """Images and robot/object class maps of a sequence of samples, per view."""

    def __init__(self, views: Sequence[str]) -> None:
        self.views = tuple(views)
        self.images: dict[str, list[np.ndarray]] = {view: [] for view in self.views}
        self.classes: dict[str, list[np.ndarray]] = {view: [] for view in self.views}

    def add(self, images: dict[str, np.ndarray], segmenter: Segmenter | None) -> None:
        for view in self.views:
            self.images[view].append(images[view])
            if segmenter is not None:
                self.classes[view].append(segmenter.classes(view))

    def stacked(self) -> dict[str, np.ndarray]:
        return {view: np.stack(self.images[view]) for view in self.views}

    def same_images(self, other: Rendered) -> bool:
        return all(np.array_equal(a, b) for view in self.views for a, b in zip(self.images[view], other.images[view]))


def perturbed_env(task: str, resolution: int, perturbation: Perturbation) -> Env:
    """``task`` under ``perturbation``, built as ``eva-lab eval --perturb`` builds it (``make_env``)."""
    return make_env(task, resolution=resolution, perturbation=perturbation)


def by_task(frames: Sequence[StoredFrame]) -> dict[str, list[StoredFrame]]:
    tasks: dict[str, list[StoredFrame]] = {}
    for frame in frames:
        tasks.setdefault(frame.ref.task, []).append(frame)
    return tasks


def render_reference(plan: DriftPlan, frames: Sequence[StoredFrame], resolution: int) -> tuple[Rendered, Rendered]:
    """Every frame and its future (the state H steps on) rendered by a plain, unperturbed env."""
    views = plan.config.vision.views
    now, future = Rendered(views), Rendered(views)
    for task, group in by_task(frames).items():
        with make_env(task, resolution=resolution) as env:
            segmenter = Segmenter(env, resolution)
            for frame in group:
                now.add(env.set_state(frame.state).images, segmenter)
                future.add(env.set_state(frame.future).images, None)
    return now, future


def render_stored(
    plan: DriftPlan, perturbation: Perturbation, frames: Sequence[StoredFrame], resolution: int
) -> tuple[Rendered, Rendered]:
    """(clean, perturbed) renders of every frame's stored state in a perturbed env of its task."""
    views = plan.config.vision.views
    clean, perturbed = Rendered(views), Rendered(views)
    for task, group in by_task(frames).items():
        env = perturbed_env(task, resolution, perturbation)
        try:
            inner, outer = Segmenter(env.inner, resolution), Segmenter(env, resolution)
            seed = None
            for frame in group:
                if frame.seed != seed:
                    env.reset(frame.seed)  # draws this episode's perturbation parameters
                    seed = frame.seed
                perturbed.add(env.set_state(frame.state).images, outer)
                clean.add(env.inner.render(), inner)
        finally:
            env.close()
    return clean, perturbed


def start_seeds(plan: DriftPlan, count: int) -> list[tuple[str, int]]:
    """``count`` fresh starts: the run's evaluation tasks in turn, the i-th start of a task from ``eval_seed(i)``."""
    tasks = list(dict.fromkeys(e.task for e in plan.episodes))
    return [(tasks[i % len(tasks)], eval_seed(i // len(tasks))) for i in range(count)]


def render_starts(
    plan: DriftPlan, perturbation: Perturbation, starts: Sequence[tuple[str, int]], resolution: int
) -> tuple[Rendered, Rendered]:
    """(clean, perturbed) first observations of each start, from a plain and a perturbed env of its task."""
    views = plan.config.vision.views
    clean, perturbed = Rendered(views), Rendered(views)
    for task in dict.fromkeys(task for task, _ in starts):
        with make_env(task, resolution=resolution) as plain:
            env = perturbed_env(task, resolution, perturbation)
            try:
                plain_segmenter, segmenter = Segmenter(plain, resolution), Segmenter(env, resolution)
                for _, seed in (s for s in starts if s[0] == task):
                    clean.add(plain.reset(seed).images, plain_segmenter)
                    perturbed.add(env.reset(seed).images, segmenter)
            finally:
                env.close()
    return clean, perturbed
