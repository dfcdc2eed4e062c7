"""The cached decoder's own frames: rendered from many Meta-World tasks and starts, encoded once.

The decoder depends only on the frozen encoder, so it learns from any rendered frame, not only from
one run's demonstrations. Frames come from Meta-World's scripted experts with Gaussian action noise
(so the arm and the objects reach states the clean expert never shows), one frame every ``stride``
steps and at most ``per_episode`` of them per episode, over the tasks of a suite (all 50 by
default) or of a list.

Seeds (docs/architecture.md, "Data splits"; :mod:`eva_lab.envs.base`): decoder frames use
``[DECODER_SEED_OFFSET, ONPOLICY_SEED_OFFSET) = [300_000, 400_000)``, inside the training range
and disjoint from every held-out, evaluation, validation and on-policy seed: training frames are
``[300_000, 390_000)`` (:data:`DECODER_SEED_OFFSET`), the decoder's own held-out frames -- what its
ceiling is measured on -- ``[390_000, 400_000)`` (:data:`DECODER_EVAL_SEED_OFFSET`). (A run
collecting 300,000 demonstrations per task would reach them; none comes close.)

Layout: ``ENTRY/frames/settings.json`` (the :class:`FrameSettings` and the key, fixed at the first
render), and one shard per task visit, ``ENTRY/frames/{split}-{index:05d}.safetensors`` (+ sidecar,
:func:`eva_lab.model.checkpoint.save_state_dict`: tensors hashed, written atomically) holding
``features`` (F, N, d_v) float16 and ``images`` (F, views, 3, R, R) uint8. Shard ``j`` of the
training split holds ``episodes_per_shard`` episodes of task ``tasks[j % len(tasks)]``, so the
first ``len(tasks)`` shards visit every task once; the held-out split has one episode per task,
rendered in the same environment as that task's first training shard (:func:`ensure_frames`).
A finished shard is never rendered again: an interrupted render resumes at the first missing shard,
and asking for more frames only adds shards.
"""

from __future__ import annotations

import json
import time
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from eva_lab.config import VisionConfig
from eva_lab.envs.base import ONPOLICY_SEED_OFFSET
from eva_lab.model.checkpoint import load_state_dict, save_state_dict, valid_sidecar
from eva_lab.run import atomic_write_json, read_json
from eva_lab.validate import is_number, non_negative_int, positive_int

DECODER_SEED_OFFSET = 300_000
"""First seed of the decoder's training frames: ``[DECODER_SEED_OFFSET, DECODER_EVAL_SEED_OFFSET)``."""

DECODER_EVAL_SEED_OFFSET = 390_000
"""First seed of the decoder's own held-out frames: ``[DECODER_EVAL_SEED_OFFSET, ONPOLICY_SEED_OFFSET)``."""

SPLITS = ("train", "eval")


def decoder_seed(index: int, split: str = "train") -> int:
    """Seed of the ``index``-th decoder episode of ``split`` ("train" or "eval"); refuses one outside its range."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    start, end = (
        (DECODER_SEED_OFFSET, DECODER_EVAL_SEED_OFFSET)
        if split == "train"
        else (DECODER_EVAL_SEED_OFFSET, ONPOLICY_SEED_OFFSET)
    )
    non_negative_int("decoder episode index", index)
    if index >= end - start:
        raise ValueError(
            f"decoder {split} episode index must be below {end - start} (its seeds are [{start}, {end})), got {index}"
        )
    return start + int(index)


@dataclass(frozen=True)
class FrameSettings:
    """How the decoder's frames are rendered; fixed for a cache entry at its first render."""

    suite: str = "mt50"
    """Meta-World task list (:data:`eva_lab.envs.metaworld_env.SUITES`)."""
    tasks_only: tuple[str, ...] = ()
    """These Meta-World tasks instead of the suite's (when not empty)."""
    stride: int = 5
    """One frame every ``stride`` environment steps (and the first one)."""
    per_episode: int = 30
    """At most this many frames per training episode."""
    action_noise: float = 0.3
    """Standard deviation of the Gaussian noise added to the expert's actions (then clipped to [-1, 1])."""
    episodes_per_shard: int = 3
    """Training episodes of one task per shard."""
    eval_per_episode: int = 10
    """Frames per held-out episode (one episode per task, ``stride * per_episode / eval_per_episode`` apart)."""

    def __post_init__(self) -> None:
        from eva_lab.envs.metaworld_env import canonical_task, suite_tasks

        suite_tasks(self.suite)
        object.__setattr__(self, "tasks_only", tuple(canonical_task(task) for task in self.tasks_only))
        for name in ("stride", "per_episode", "episodes_per_shard", "eval_per_episode"):
            positive_int(name, getattr(self, name))
        if not (is_number(self.action_noise) and 0 <= self.action_noise < 1):
            raise ValueError(f"action_noise must be a standard deviation in [0, 1), got {self.action_noise!r}")

    @property
    def tasks(self) -> list[str]:
        from eva_lab.envs.metaworld_env import suite_tasks

        return list(self.tasks_only) if self.tasks_only else suite_tasks(self.suite)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class FrameSet:
    """Features (F, N, d_v) float16 and images (F, views, 3, R, R) uint8 of a set of frames."""

    features: torch.Tensor
    images: torch.Tensor

    def __len__(self) -> int:
        return self.features.shape[0]

    def batch(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.features[index].float(), self.images[index].float() / 255.0

    @staticmethod
    def join(parts: Sequence[FrameSet]) -> FrameSet:
        """The frames of ``parts`` in order (an empty set when there are none)."""
        if not parts:
            return FrameSet(torch.empty(0), torch.empty(0))
        return FrameSet(torch.cat([p.features for p in parts]), torch.cat([p.images for p in parts]))


@dataclass(frozen=True)
class Shard:
    """One shard's place: its split, index, task and the episodes (seeds) it holds."""

    split: str
    index: int
    task: str
    seeds: tuple[int, ...]

    def path(self, folder: Path) -> Path:
        return folder / f"{self.split}-{self.index:05d}.safetensors"


def shard_of(settings: FrameSettings, split: str, index: int) -> Shard:
    """Shard ``index`` of ``split``: its task (the suite in turn) and episode seeds."""
    tasks = settings.tasks
    per_shard = settings.episodes_per_shard if split == "train" else 1
    seeds = tuple(decoder_seed(index * per_shard + e, split) for e in range(per_shard))
    return Shard(split, index, tasks[index % len(tasks)], seeds)


def episode_frames(env, policy, seed: int, stride: int, count: int, action_noise: float) -> dict[str, np.ndarray]:
    """``{view: (F, R, R, 3)}``: the first frame and one every ``stride`` steps of a noisy expert episode, F <= count.

    The expert acts from seeded start ``seed``; noise comes from a generator seeded by (seed, task),
    so a shard renders the same frames every time. Steps between kept frames are not rendered.
    """
    obs = env.reset(seed)
    rng = np.random.default_rng([seed, zlib.crc32(env.task.encode())])
    low, high = env.action_bounds
    frames = [obs.images]
    for t in range(env.max_steps):
        if len(frames) >= count:
            break
        action = policy(env)
        if action_noise > 0:
            action = np.clip(action + rng.normal(0.0, action_noise, size=action.shape), low, high)
        observe = (t + 1) % stride == 0
        step = env.step(np.asarray(action, np.float32), observe=observe)
        if observe:
            frames.append(step.observation.images)
        if step.done:
            break
    return {view: np.stack([f[view] for f in frames]) for view in env.views}


def _render_shard(env, shard: Shard, settings: FrameSettings, vision: VisionConfig, encoder) -> FrameSet:
    """Render and encode every episode of ``shard`` in ``env`` (an environment of the shard's task)."""
    from decoders.model import images_to_tensor
    from eva_lab.encoders.vision import encode_views
    from eva_lab.envs.metaworld_env import expert

    held_out = shard.split == "eval"
    count = settings.eval_per_episode if held_out else settings.per_episode
    spread = max(1, settings.per_episode // settings.eval_per_episode) if held_out else 1
    policy, parts = expert(shard.task), []
    for seed in shard.seeds:
        images = episode_frames(env, policy, seed, settings.stride * spread, count, settings.action_noise)
        features = encode_views(encoder, images, vision.views, resolution=vision.resolution)
        pixels = (images_to_tensor(images, vision.views, vision.resolution) * 255).round().to(torch.uint8)
        parts.append(FrameSet(features.to(torch.float16), pixels))
    return FrameSet.join(parts)


def _check_settings(folder: Path, settings: FrameSettings, key: dict[str, Any]) -> None:
    """Write ``settings.json`` on the first render; afterwards refuse other settings (the shards would mix)."""
    path = folder / "settings.json"
    wanted = json.loads(json.dumps({"settings": settings.to_dict(), "key": key}))  # as stored: lists, not tuples
    if not path.exists():
        atomic_write_json(path, wanted)
        return
    stored = read_json(path, "decoder frame settings")
    if stored != wanted:
        raise ValueError(
            f"the decoder frames in {folder} were rendered with {stored}, not {wanted}; keep their settings, "
            f"or delete {folder} to render new frames"
        )


@dataclass(frozen=True)
class RenderResult:
    """What :func:`ensure_frames` found and added in one split: frames and shards it holds, shards rendered now."""

    frames: int
    shards: int
    rendered_shards: int


def _shard_frames(path: Path) -> int | None:
    """Frames in the finished shard ``path``, or None when it is not there (or half-written; its tensors are
    hashed when they are loaded)."""
    sidecar = valid_sidecar(path)
    return None if sidecar is None else int(sidecar["metadata"]["frames"])


@dataclass
class _Tally:
    """Frames and shards one split holds so far, and how many this call rendered."""

    frames: int = 0
    shards: int = 0
    rendered: int = 0

    def result(self) -> RenderResult:
        return RenderResult(self.frames, self.shards, self.rendered)


def _save_shard(folder: Path, shard: Shard, made: FrameSet, key: dict[str, Any]) -> None:
    metadata = {"task": shard.task, "seeds": list(shard.seeds), "frames": len(made), "key": key}
    save_state_dict(shard.path(folder), {"features": made.features, "images": made.images}, metadata)


def ensure_frames(
    folder: Path,
    vision: VisionConfig,
    settings: FrameSettings,
    frames: int,
    deadline: float | None = None,
    key: dict[str, Any] | None = None,
    progress: bool = True,
    minimum: int = 1,
) -> dict[str, RenderResult]:
    """Render into ``folder`` every task's held-out shard and training shards until they hold ``frames`` frames.

    Visit ``j`` renders task ``tasks[j % T]``'s missing shards -- its held-out one (first round only) and
    training shard ``j`` -- in one environment, so the first round pays each task's start-up once.
    ``deadline`` (a ``time.monotonic()`` value, checked between visits, and only once ``minimum``
    training frames are there) ends the training frames early; the held-out shards are always all
    rendered. Training shards stay contiguous (a later call continues after the last). Returns the
    tally per split ("eval", "train"); prints nothing but a tqdm bar.
    """
    from eva_lab.encoders.registry import vision_encoder
    from eva_lab.envs.metaworld_env import MetaWorldEnv

    positive_int("frames", frames)
    folder.mkdir(parents=True, exist_ok=True)
    _check_settings(folder, settings, key or {})
    tasks, encoder = settings.tasks, None
    tally, open_train, index = {"eval": _Tally(), "train": _Tally()}, True, 0
    total = len(tasks) * settings.eval_per_episode + frames
    with tqdm(total=total, desc="decoder frames", unit="frame", disable=not progress) as bar:
        while index < len(tasks) or (open_train and tally["train"].frames < frames):
            shards = [shard_of(settings, "eval", index)] if index < len(tasks) else []
            if open_train and tally["train"].frames < frames:
                late = deadline is not None and time.monotonic() >= deadline and tally["train"].frames >= minimum
                train = shard_of(settings, "train", index)
                open_train = not (late and _shard_frames(train.path(folder)) is None)
                shards += [train] if open_train else []
            missing = [shard for shard in shards if _shard_frames(shard.path(folder)) is None]
            if missing:
                encoder = encoder or vision_encoder(vision.encoder)
                with MetaWorldEnv(missing[0].task, resolution=vision.resolution, views=vision.views) as env:
                    for shard in missing:
                        _save_shard(folder, shard, _render_shard(env, shard, settings, vision, encoder), key or {})
                        tally[shard.split].rendered += 1
            for shard in shards:
                found = _shard_frames(shard.path(folder))
                tally[shard.split].frames += found
                tally[shard.split].shards += 1
                bar.update(found)
            index += 1
    return {split: counts.result() for split, counts in tally.items()}


def load_frame_set(folder: Path, split: str, limit: int | None = None) -> FrameSet:
    """Every finished shard of ``split`` in ``folder``, in index order, up to the first gap or ``limit`` frames."""
    parts, have, index = [], 0, 0
    while limit is None or have < limit:
        path = folder / f"{split}-{index:05d}.safetensors"
        if _shard_frames(path) is None:
            break
        tensors, _ = load_state_dict(path)
        parts.append(FrameSet(tensors["features"], tensors["images"]))
        have, index = have + len(parts[-1]), index + 1
    joined = FrameSet.join(parts)
    if limit is not None and len(joined) > limit:
        joined = FrameSet(joined.features[:limit], joined.images[:limit])
    return joined
