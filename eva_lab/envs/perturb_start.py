"""The physical perturbations: the robot's start and the objects' layout (paper Sec. 4.2).

Each changes only where an episode starts, through the backend's ``reset`` keywords, from the
episode's seeded generator (:class:`~eva_lab.envs.perturb.PerturbedEnv` draws it):

* robot: the hand's start moved in a random direction by half to all of the level's ``hand_cm``
  (Meta-World moves the mocap target before its own settle; LIBERO carries the hand there during its
  settle, ``LiberoEnv.reset``).
* layout on Meta-World: the x-y ranges from which objects and goals are drawn widened by the level's
  ``spread`` about their centre, and the level's ``distractors`` free blocks (added to the model once,
  when wrapped) put at free spots of the table at every reset.
* layout on LIBERO: one of LIBERO-PRO's object-position variants' init states restored in the task's
  scene (:func:`eva_lab.envs.libero_pro.layout_start`), then the benchmark's settle.
"""

from __future__ import annotations

import numpy as np

from eva_lab.envs.base import Env
from eva_lab.envs.libero_pro import is_libero, layout_start

START_MAGNITUDES: dict[str, dict[str, tuple[float, ...]]] = {
    "robot": {"hand_cm": (3, 6, 10)},
    "layout": {"spread": (1.5, 2.0, 3.0), "distractors": (1, 1, 2)},
}
"""The largest change of each physical category at levels 1, 2 and 3 (Meta-World's layout values are used as
they are; LIBERO's layout sizes are LIBERO-PRO's variants, :data:`eva_lab.envs.libero_pro.LAYOUT_VARIANTS`)."""


def prepare(env: Env, category: str, level: int) -> None:
    """Change ``env``'s scene once for a start perturbation, when wrapped: Meta-World's layout adds its blocks."""
    if category == "layout" and not is_libero(env.task):
        env.add_distractors(int(START_MAGNITUDES["layout"]["distractors"][level - 1]))  # type: ignore[attr-defined]


def reset_perturbed(env: Env, category: str, level: int, seed: int, rng: np.random.Generator) -> None:
    """Reset ``env`` to start ``seed`` changed by ``category`` at ``level`` (a visual one changes nothing here)."""
    if category == "robot":
        direction = rng.normal(size=3)
        reach = START_MAGNITUDES["robot"]["hand_cm"][level - 1] / 100 * rng.uniform(0.5, 1.0)
        env.reset(seed, hand_offset=direction / np.linalg.norm(direction) * reach)  # type: ignore[call-arg]
    elif category == "layout" and is_libero(env.task):
        env.reset(seed, start=layout_start(env.task, level, seed, rng))  # type: ignore[call-arg]
    elif category == "layout":
        env.reset(seed, spread=START_MAGNITUDES["layout"]["spread"][level - 1])  # type: ignore[call-arg]
        env.place_distractors(rng)  # type: ignore[attr-defined]
    else:
        env.reset(seed)
