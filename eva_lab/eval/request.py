"""What an evaluation is asked to do: :class:`EvalRequest`, the ``eva-lab eval`` flags, checked before anything is read.

The request is checked on its own here (names that become file names, counts, the device);
``eva_lab.eval.checks`` checks it against the run and ``eva_lab.eval.evaluate`` runs it
(docs/architecture.md, "Measurement rules"; paper Sec. 3.6).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from eva_lab.envs import EVAL_SEED_OFFSET, SPLITS, VALIDATION_SEED_OFFSET
from eva_lab.envs.perturb import Perturbation
from eva_lab.eval.rollout import MODES
from eva_lab.futures import check_executed_future
from eva_lab.validate import (
    MAX_EPISODE_STEPS,
    MAX_EULER_STEPS,
    MAX_ROUNDS,
    MAX_WORKERS,
    choice,
    count,
    device,
    flag,
    int_in_range,
    path_component,
    positive_int,
)

_STAGE = re.compile(r"stage([123])")

MAX_EPISODES_PER_TASK = VALIDATION_SEED_OFFSET - EVAL_SEED_OFFSET
"""Seeded starts a task has per split: test starts end where the validation starts begin."""

DEFAULT_EPISODES = 20
"""Episodes per task of the default request: its result's file name does not mention them."""

MAX_VIDEO_SIZE = 1024
"""The largest side, in pixels, of one panel of an episode video."""


def checkpoint_name(spec: str, field: str = "checkpoint") -> str:
    """``"stage3"`` -> ``"stage3"``; ``"stage3:no-future"`` -> ``"stage3-no-future"`` (canonical variant spelling).

    The name becomes a file name under ``checkpoints/``, so anything with a path separator
    (``../../x/stage3``) is refused here, before a path is built. ``field`` names the flag.
    """
    from eva_lab.train.variants import parse_variant

    what = "a checkpoint name like 'stage3' or 'stage3:no-future'"
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"{field} must be {what}, got {spec!r}")
    if ":" not in spec:
        return path_component(field, spec, what)
    stage, variant = spec.split(":", 1)
    match = _STAGE.fullmatch(stage)
    if match is None or not variant:
        raise ValueError(f"{field} {spec!r} must look like 'stage<1|2|3>:<variant>', e.g. 'stage3:no-future'")
    return path_component(field, parse_variant(int(match.group(1)), variant).checkpoint_name, what)


@dataclass(frozen=True)
class EvalRequest:
    """What to evaluate and how (the ``eva-lab eval`` flags; see ``eva_lab.eval.cli.evaluate`` for each).

    ``steps=None`` means the checkpoint's own Euler steps, ``max_steps=None`` the environment's
    time limit, empty ``suite`` and ``tasks`` the tasks of the run's demonstrations. A
    ``perturbation`` (``CATEGORY[:LEVEL][@SEED]``, :class:`eva_lab.envs.perturb.Perturbation`;
    empty: none) evaluates on perturbed environments from the same starts with the same flow noise, so
    the result pairs with the clean one; it is stored in its canonical spelling (``camera:1``).
    ``future`` is the refiner's future input (``eva_lab.futures.FUTURES``; ``imagined``: the paper's),
    on the same starts and flow noise, so the result pairs with the default one decision for decision.
    A task named twice is evaluated once (``tasks`` is a set; the order only orders the table).
    ``videos`` films the first that many episodes of every task (``eva_lab.eval.videos``), each
    panel ``video_size`` pixels square (None: the rendered resolution), one frame every ``video_every`` steps
    (None: ``eva_lab.eval.videos.FRAME_EVERY`` where it divides K and H, else 1), the imagination decoded by the run's
    decoder (its own, else the one cached in ``decoder_cache``, default the user cache); none of these is part
    of the result's identity.
    ``overwrite`` replaces a stored result of other settings under the same file name (a result
    written before names carried every setting); the old file is kept beside it.
    """

    checkpoint: str = "stage3"
    mode: str = "refined"
    episodes_per_task: int = DEFAULT_EPISODES
    execute: int = 8
    steps: int | None = None
    rounds: int = 1
    suite: str = ""
    tasks: tuple[str, ...] = ()
    workers: int = 1
    max_steps: int | None = None
    device: str = "cpu"
    imagine_with: str = ""
    split: str = "test"
    perturbation: str = ""
    future: str = "imagined"
    overwrite: bool = False
    videos: int = 0
    video_size: int | None = None
    video_every: int | None = None
    decoder_cache: Path | None = None

    def __post_init__(self) -> None:
        choice("mode", self.mode, MODES)
        check_executed_future(self.future, self.mode, self.rounds)
        choice("split", self.split, SPLITS)
        positive_int("execute", self.execute)
        count("episodes_per_task", self.episodes_per_task, MAX_EPISODES_PER_TASK, "the seeded starts of a split")
        count("rounds", self.rounds, MAX_ROUNDS, "MAX_ROUNDS")
        count("workers", self.workers, MAX_WORKERS, "MAX_WORKERS")
        if self.steps is not None:
            int_in_range("steps", self.steps, 0, MAX_EULER_STEPS, "MAX_EULER_STEPS; None: the checkpoint's own")
        if self.max_steps is not None:
            count("max_steps", self.max_steps, MAX_EPISODE_STEPS, "MAX_EPISODE_STEPS; None: the environment's")
        flag("overwrite", self.overwrite)
        int_in_range("videos", self.videos, 0, self.episodes_per_task, "episodes_per_task (episodes filmed per task)")
        if self.video_size is not None:
            int_in_range("video_size", self.video_size, 16, MAX_VIDEO_SIZE, "MAX_VIDEO_SIZE; None: the rendered size")
        if self.video_every is not None and self.execute % positive_int("video_every", self.video_every):
            raise ValueError(
                f"video_every {self.video_every} must divide execute (K = {self.execute}) so that every decision's "
                "frame is filmed"
            )
        checkpoint_name(self.checkpoint)
        if self.imagine_with:
            checkpoint_name(self.imagine_with, "imagine_with")
        device("device", self.device)
        if self.decoder_cache is not None and not isinstance(self.decoder_cache, (str, Path)):
            raise ValueError(f"decoder_cache must be a folder path or None, got {self.decoder_cache!r}")
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "perturbation", perturbation_spec(self.perturbation))


def perturbation_spec(text: str) -> str:
    """The canonical spelling of a ``CATEGORY[:LEVEL][@SEED]`` spec (``"camera"`` -> ``"camera:1"``); ``""``: none."""
    if not isinstance(text, str):
        raise ValueError(f"perturbation must be a string like 'camera:2' (or '' for none), got {text!r}")
    return str(Perturbation.parse(text)) if text else ""
