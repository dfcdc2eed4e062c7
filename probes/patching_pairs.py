"""The ``object`` and ``task`` pairs of activation patching (:mod:`probes.patching`).

* ``object``: the same start with the task object moved. A is the first frame of a held-out
  episode, re-rendered from its stored MuJoCo state; B is that state with the task object's
  position moved by :data:`OBJECT_OFFSET` (robot, goal, velocities and everything else bit for bit
  A's), rendered by the same env. Both are encoded by the run's vision encoder as the feature cache
  was (``eva_lab.encoders.encode_views`` at the run's resolution), so the two features differ by the
  object's position alone. The perturbation categories (``eva_lab/envs/perturb.py``) have none that
  moves the task object alone: ``layout`` redraws objects and goal from widened ranges and adds
  distractors, so the move is made here, on the stored state.
* ``task``: two tasks. The model reads the instruction (its policy attends to the text tokens), so
  B is A's frame (features and flow noise A's) with the instruction tokens of a held-out episode of
  another task. The scene is held fixed, so the difference is the task's alone; two frames of two
  tasks would differ by the scene too, which the ``start`` pair already measures.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch

from eva_lab.data.episodes import Episode

OBJECT_OFFSET = (0.05, 0.0, 0.0)
"""How far (metres, world x-y-z) the task object is moved for the ``object`` pair: 5 cm along the table."""


class PairNotApplicable(ValueError):
    """A pair kind that the run or checkpoint cannot give (the reason is its message)."""


@dataclass
class Inputs:
    """A batch of decisions' inputs: features I_c, text and mask, flow noise, and each decision's episode."""

    features: torch.Tensor
    text: torch.Tensor
    mask: torch.Tensor
    noise: torch.Tensor
    episodes: np.ndarray


def task_object_joint(env: Any) -> int:
    """The free joint of ``env``'s task object: the root body of LIBERO's first object of interest, else the
    model's first free joint that is not a distractor block's. :class:`PairNotApplicable` when the task has none."""
    model = env.model
    free = [
        j
        for j in range(model.njnt)
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE and not model.joint(j).name.startswith("distractor")
    ]
    interest = getattr(env, "objects_of_interest", ())
    if interest:
        root = model.body(interest[0]).id
        free = [j for j in free if model.body_rootid[model.jnt_bodyid[j]] == root] or free
    if not free:
        raise PairNotApplicable(f"task {env.task!r} has no free object to move (no free joint in its model)")
    return free[0]


def moved_object_state(env: Any, state: np.ndarray, offset: Sequence[float] = OBJECT_OFFSET) -> np.ndarray:
    """``state`` with the task object's position moved by ``offset``; every other value is ``state``'s."""
    env.set_state(state)
    address = env.model.jnt_qposadr[task_object_joint(env)]
    env.data.qpos[address : address + 3] += np.asarray(offset, dtype=np.float64)
    return np.asarray(env.get_state(), dtype=np.float64)


def _start_states(
    run_dir: Path, keys: Sequence[str], views: Sequence[str]
) -> tuple[list[tuple[str, str, np.ndarray]], int]:
    """(key, task, state at frame 0) of each held-out episode ``keys``, and the resolution its images have."""
    from eva_lab.data.demos import DemoFile
    from probes.common import evaluation_demos

    starts = []
    with DemoFile(evaluation_demos(run_dir)) as demos:
        for key in keys:
            demo = demos.read(key, images=False)
            if demo.states is None:
                raise PairNotApplicable(f"demo {key!r} in {demos.path} stores no MuJoCo states to move its object in")
            starts.append((key, demo.task, demo.states[0]))
        resolution = int(demos.read_images(keys[0], views[0], 0).shape[0])
    return starts, resolution


Images = dict[str, np.ndarray]
"""Per view, a stack of images."""


def _rendered(
    starts: Sequence[tuple[str, str, np.ndarray]], resolution: int, views: Sequence[str]
) -> tuple[dict[str, tuple[Images, Images]], dict[str, str]]:
    """Per task, the images of its starts as stored (A) and with the object moved (B); the tasks that have no
    free object, with why."""
    from eva_lab.envs import make_env

    drawn, left_out = {}, {}
    for task in dict.fromkeys(task for _, task, _ in starts):
        with make_env(task, resolution=resolution) as env:
            try:
                task_object_joint(env)
            except PairNotApplicable as why:
                left_out[task] = str(why)
                continue
            images: tuple[dict[str, list], dict[str, list]] = ({v: [] for v in views}, {v: [] for v in views})
            for _, _, state in (s for s in starts if s[1] == task):
                for stack, source in zip(images, (state, moved_object_state(env, state))):
                    frame = env.set_state(source).images
                    for view in views:
                        stack[view].append(frame[view])
        drawn[task] = tuple({v: np.stack(frames) for v, frames in views_of.items()} for views_of in images)
    return drawn, left_out


def object_pairs(
    run_dir: Path, config: Any, sources: Sequence[Episode], used: Sequence[int], seed: int
) -> tuple[list[tuple[Inputs, Inputs]], dict[str, str]]:
    """(A, B) inputs of the ``object`` pair at the first frame of each held-out episode ``used`` (module
    docstring), one batch per task (its episodes share the instruction's length), and the tasks left out (no
    free object) with why; :class:`PairNotApplicable` when no task is left."""
    from eva_lab.encoders import encode_views
    from eva_lab.encoders.registry import vision_encoder

    views = config.vision.views
    starts, resolution = _start_states(run_dir, [sources[e].key for e in used], views)
    drawn, left_out = _rendered(starts, resolution, views)
    if not drawn:
        raise PairNotApplicable("; ".join(left_out.values()))
    encoder = vision_encoder(config.vision.encoder)
    generator = torch.Generator().manual_seed(seed)
    pairs = []
    for task, images in drawn.items():
        owners = np.array([e for e, (_, t, _) in zip(used, starts) if t == task])
        text = torch.stack([sources[e].text_tokens.float() for e in owners])
        mask = torch.stack([sources[e].text_mask for e in owners])
        noise = torch.randn((len(owners), config.action.horizon, config.action.dim), generator=generator)
        a, b = (encode_views(encoder, i, views, resolution=config.vision.resolution).float() for i in images)
        pairs.append((Inputs(a, text, mask, noise, owners), Inputs(b, text, mask, noise, owners)))
    return pairs, left_out


def task_partner(batches: Sequence[Any], tasks: Sequence[str], index: int) -> Any:
    """The B of the ``task`` pair for batch ``index``: its frames with the instruction of a batch of another
    task (the next such batch, cyclically). ``tasks[i]`` is batch ``i``'s task; :class:`PairNotApplicable` with one
    task."""
    a, own = batches[index], tasks[index]
    others = [i for i in range(index + 1, len(batches))] + list(range(index))
    other = next((i for i in others if tasks[i] != own), None)
    if other is None:
        raise PairNotApplicable(f"the held-out decisions are all of task {own!r}; the task pair needs two tasks")
    b, n = batches[other], len(a.episodes)
    return replace(a, text=b.text[:1].expand(n, -1, -1), mask=b.mask[:1].expand(n, -1))
