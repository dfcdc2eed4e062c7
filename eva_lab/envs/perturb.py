"""LIBERO-PLUS-style perturbations of any environment (paper Sec. 4.2, robustness table).

Seven categories, each with levels 1-3 (mild, moderate, strong), seeded and deterministic: the
same perturbation and the same episode start give the same perturbed scene, so a Stage 2 and a
Stage 3 evaluation under one perturbation stay paired start by start.

========== ========== =============================================================
category   kind       what changes
========== ========== =============================================================
camera     visual     position and orientation offsets of the views, field of view
robot      physical   the robot's initial state: the hand's start position at reset
language   language   the instruction: a held-out phrasing, never trained on
light      visual     light direction, intensity, colour, headlight
background visual     table, floor and wall colours or textures from a palette
noise      visual     sensor noise on the rendered images: Gaussian noise, blur, JPEG
layout     physical   objects start beyond training: wider ranges and a distractor, moved
========== ========== =============================================================

A visual perturbation changes pixels only (the simulator state and the success check are
untouched); a physical one changes the start only. :class:`PerturbedEnv` applies one to any
:class:`~eva_lab.envs.base.Env`; ``make_env(task, perturbation="camera:2")`` builds one.

How (sizes by level in :data:`MAGNITUDES`; each draw is half to all of the level's size):

* camera: each view's camera is shifted in its own frame, turned about a random axis and its field
  of view changed, by editing ``data.cam_xpos``/``cam_xmat`` and ``model.cam_fovy`` only while drawing.
* robot: Meta-World's Sawyer follows a mocap target, so the hand's start (``hand_init_pos``) is moved
  in a random direction before Meta-World's own settle at reset; the hand starts there and the arm
  takes the posture the mocap weld gives it. Noise on the arm joints alone does not hold: within that
  settle the weld pulls the arm back to the same posture (measured), so it is not used.
* language: one of the task's held-out phrasings (:data:`LANGUAGE_LEVELS` says which per level).
* light: every light's direction (``data.light_xdir``) turned, intensity scaled and tinted
  (``model.light_*``), the headlight scaled (``model.vis.headlight``), only while drawing.
* background: the table, floor and wall geoms (:data:`SURFACES`) tinted towards palette colours
  (``model.geom_rgba``, which tints their texture), at level 3 with their materials swapped
  (``model.geom_matid``), only while drawing.
* noise: each rendered image blurred, given Gaussian noise and JPEG-compressed (Pillow); the noise is
  seeded by the episode and the clean image, so one state always gives one image.
* layout: the x-y ranges from which Meta-World draws objects and goals are widened about their
  centre (heights unchanged, clipped to the hand's reach), and free 4 cm blocks, added to the model
  with MuJoCo's MjSpec when wrapped, are put at free spots of the table at every reset.

LIBERO: camera, light, background and noise work through its MuJoCo model, and robot through its
controller (the hand carried to its offset start while the objects settle, ``LiberoEnv.reset``).
layout and language are LIBERO-PRO's own (:mod:`eva_lab.envs.libero_pro`): layout restores one of the
init states LIBERO-PRO ships with the target object moved 7 to 21 cm (LIBERO-Object), language uses
LIBERO-PRO's paraphrases of the instruction; eva-lab adds their levels and the seeded draw.

Where each part lives: this module holds the categories, their levels and sizes, the spec and the
wrapper; :mod:`eva_lab.envs.perturb_visual` the visual effects, :mod:`eva_lab.envs.perturb_start`
the start changes, :mod:`eva_lab.envs.libero_pro` what LIBERO-PRO ships.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from eva_lab.envs.base import VIEWS, Env, Observation, check_seed
from eva_lab.envs.libero_pro import LANGUAGE_LEVELS as LIBERO_LANGUAGE_LEVELS
from eva_lab.envs.libero_pro import LAYOUT_VARIANTS, check_layout, is_libero, language_phrasings, shift_cm
from eva_lab.envs.perturb_start import START_MAGNITUDES, prepare, reset_perturbed
from eva_lab.envs.perturb_visual import EFFECTS, SURFACES, VISUAL_MAGNITUDES, Effect, edited, surfaces
from eva_lab.envs.phrasings import PHRASINGS
from eva_lab.validate import choice, int_at_least, non_negative_int

CATEGORIES: tuple[str, ...] = ("camera", "robot", "language", "light", "background", "noise", "layout")
VISUAL: tuple[str, ...] = ("camera", "light", "background", "noise")
PHYSICAL: tuple[str, ...] = ("robot", "layout")
LEVELS: tuple[int, ...] = (1, 2, 3)

_SPEC = re.compile(r"([^:@]*)(?::([0-9]+))?(?:@([0-9]+))?")
"""``CATEGORY[:LEVEL][@SEED]`` with ASCII digits (the category is checked by :class:`Perturbation`)."""

MAGNITUDES: dict[str, dict[str, tuple[float, ...]]] = {**VISUAL_MAGNITUDES, **START_MAGNITUDES}
"""The largest change at levels 1, 2 and 3. A drawn change is half to all of it (random sign or
direction), so every episode is perturbed; the background mix, the JPEG quality and the layout
values are used as they are. Blur is in pixels of a 128 px image (scaled with the resolution),
noise in grey levels of 255. The wrist camera (``eye_in_hand``, a few cm from the fingers) is
shifted by ``wrist_shift_cm`` instead of ``shift_cm``."""

LANGUAGE_LEVELS: dict[int, tuple[int, ...]] = {1: (3, 0), 2: (1, 2), 3: (2, 4)}
"""Which :data:`~eva_lab.envs.phrasings.PHRASINGS` an episode draws from at each level: the polite
request and the paraphrase (1), the reordered and synonym phrasings (2), synonyms and the terse command (3)
(Meta-World; a LIBERO task's are :data:`eva_lab.envs.libero_pro.LANGUAGE_LEVELS`, :func:`language_levels`)."""


@dataclass(frozen=True)
class Perturbation:
    """One category at one level; ``seed`` picks another draw of the same category and level.

    The per-episode parameters are drawn from (category, level, seed, the episode's start seed).
    """

    category: str
    level: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        choice("perturbation category", self.category, CATEGORIES)
        int_at_least("perturbation level", self.level, 1, "1, 2 or 3")
        choice("perturbation level", self.level, LEVELS)
        non_negative_int("perturbation seed", self.seed)

    @classmethod
    def parse(cls, text: str) -> Perturbation:
        """``"camera"`` (level 1), ``"camera:2"`` or ``"camera:2@7"`` (seed 7, as ``str()`` writes it)."""
        match = _SPEC.fullmatch(str(text))
        if match is None:  # also 'noise:' (a colon without a level) and non-ASCII digits ('noise:²')
            raise ValueError(f"perturbation must look like CATEGORY[:LEVEL][@SEED], e.g. 'camera:2', got {text!r}")
        category, level, seed = match.groups()
        return cls(category, int(level) if level else 1, int(seed) if seed else 0)

    @property
    def kind(self) -> str:
        """``visual``, ``physical`` or ``language``."""
        return "visual" if self.category in VISUAL else "physical" if self.category in PHYSICAL else "language"

    def __str__(self) -> str:
        return f"{self.category}:{self.level}" + (f"@{self.seed}" if self.seed else "")


def as_perturbation(value: Any) -> Perturbation | None:
    """A :class:`Perturbation` from itself or ``"CATEGORY[:LEVEL][@SEED]"``; ``None`` for ``None`` or ``""``."""
    if value is None or value == "":
        return None
    if isinstance(value, Perturbation):
        return value
    if not isinstance(value, str):
        raise ValueError(f"perturbation must be a Perturbation, 'CATEGORY[:LEVEL]' or None, got {value!r}")
    return Perturbation.parse(value)


def language_variants(task: str) -> tuple[str, ...]:
    """The held-out phrasings of a task's instruction: five or more of a Meta-World task's (``"reach-v3"``
    or ``"reach"``, :mod:`eva_lab.envs.phrasings`), LIBERO-PRO's three of a LIBERO task's
    (:mod:`eva_lab.envs.libero_pro`)."""
    if is_libero(task):
        return language_phrasings(task)
    name = task if isinstance(task, str) and task.endswith("-v3") else f"{task}-v3"
    if name not in PHRASINGS:
        raise ValueError(
            f"no held-out phrasings for task {task!r}: language perturbations exist for the 50 Meta-World v3 "
            "tasks and the LIBERO tasks LIBERO-PRO paraphrases, e.g. 'reach-v3' or 'libero:libero_object/0'"
        )
    return PHRASINGS[name]


def language_levels(task: str) -> dict[int, tuple[int, ...]]:
    """Which of :func:`language_variants` ``(task)`` an episode draws from at each level."""
    return LIBERO_LANGUAGE_LEVELS if is_libero(task) else LANGUAGE_LEVELS


_WHAT: dict[str, str] = {
    "camera": "views moved up to {shift_cm:g} cm (the wrist view {wrist_shift_cm:g} cm), turned up to "
    "{turn_deg:g} deg, field of view changed by up to {fovy_deg:g} deg",
    "robot": "the hand starts up to {hand_cm:g} cm away from the training start",
    "light": "lights turned up to {turn_deg:g} deg, lights and headlight up to {intensity_x:g} times brighter or "
    "darker, colour tint up to {tint:g}",
    "background": "table, floor and wall colours {mix:.0%} towards palette colours",
    "noise": "blur up to {blur_px:g} px, Gaussian noise up to {sigma:g}/255, JPEG quality {jpeg_quality:g}",
    "layout": "object and goal x-y start ranges x{spread:g}, {distractors:g} distractor block(s) on the table",
}
_LANGUAGE_WHAT = {
    1: "a polite request or a paraphrase",
    2: "reordered or with synonyms",
    3: "synonyms or a terse command",
}


def _libero_layout(level: int) -> str:
    """What ``layout`` at ``level`` does on LIBERO (LIBERO-PRO's position variants)."""
    moves = sorted({shift_cm(variant) for variant in LAYOUT_VARIANTS[level]})
    span = f"{moves[0]:g}" if len(moves) == 1 else f"{moves[0]:g} to {moves[-1]:g}"
    return f"(Meta-World); the target object starts {span} cm away along x or y (LIBERO: LIBERO-PRO's init states)"


def describe(perturbation: Perturbation) -> str:
    """One line saying what ``perturbation`` does at its level (on each backend where they differ)."""
    if not isinstance(perturbation, Perturbation):
        raise ValueError(f"describe needs a Perturbation, got {perturbation!r}")
    level, category = perturbation.level, perturbation.category
    if category == "language":
        return (
            f"{perturbation}: the instruction is a held-out phrasing, {_LANGUAGE_WHAT[level]} (Meta-World); "
            f"LIBERO-PRO's paraphrase {LIBERO_LANGUAGE_LEVELS[level][0] + 1} of 3 (LIBERO)"
        )
    what = _WHAT[category].format(**{key: values[level - 1] for key, values in MAGNITUDES[category].items()})
    if category == "layout":
        what = f"{what} {_libero_layout(level)}"
    return f"{perturbation}: {what}" + (", textures swapped" if category == "background" and level == 3 else "")


def check_supported(backend: type[Env], task: str, perturbation: Perturbation) -> None:
    """ValueError unless environments of class ``backend`` for ``task`` support ``perturbation``."""
    if perturbation.kind == "physical" and perturbation.category not in backend.START_PERTURBATIONS:
        supported = [c for c in CATEGORIES if c in VISUAL or c in backend.START_PERTURBATIONS]
        raise ValueError(
            f"perturbation {perturbation.category!r} is not supported for {task!r} ({backend.__name__} cannot "
            f"change its start that way); supported: {supported}"
        )
    if perturbation.category == "layout" and is_libero(task):
        check_layout(task)
    if perturbation.kind == "language":
        language_variants(task)


def perturbed(env: Env, perturbation: Perturbation | None) -> Env:
    """``env`` under ``perturbation`` (a :class:`PerturbedEnv`), or ``env`` itself for ``None``."""
    return env if perturbation is None else PerturbedEnv(env, perturbation)


class PerturbedEnv(Env):
    """``env`` under ``perturbation``: the same protocol, on the same simulator.

    Per-episode parameters are drawn at ``reset(seed)`` from a generator of its own, seeded by
    (category, level, perturbation seed, ``seed``), so the env's own generator draws exactly what
    it draws unperturbed; before the first reset those of start seed 0 hold. A visual perturbation
    edits the MuJoCo model and data only while drawing (and puts every value back bit for bit) or
    changes the drawn images, so states, steps and the success test are the clean env's, and
    :attr:`inner` ``.render()`` draws the same state clean. A physical one changes only the start
    (:mod:`eva_lab.envs.perturb_start`: the backend's ``reset`` keywords; Meta-World's ``layout`` rebuilds
    ``env``'s scene with distractor blocks once, when wrapped). ``language`` replaces :attr:`instruction`
    by a held-out phrasing.
    Backend extras (``policy_observation``, ``check_success``, ...) are the wrapped env's.
    """

    def __init__(self, env: Env, perturbation: Perturbation) -> None:
        if not isinstance(env, Env) or isinstance(env, PerturbedEnv):
            raise ValueError(f"PerturbedEnv wraps one clean eva_lab Env, got {type(env).__name__} {env!r:.100}")
        if not isinstance(perturbation, Perturbation):
            raise ValueError(
                f"perturbation must be a Perturbation (e.g. Perturbation.parse('camera:2')), got {perturbation!r}"
            )
        check_supported(type(env), env.task, perturbation)
        if perturbation.category == "background" and not surfaces(env.model):
            raise ValueError(f"{env.task!r} has no table, floor or wall geoms to recolour (looked for {SURFACES})")
        super().__init__(env.resolution, env.views)
        self._inner, self._perturbation = env, perturbation
        prepare(env, perturbation.category, perturbation.level)
        self._instruction = env.instruction
        self._draw(0)

    @property
    def inner(self) -> Env:
        """The wrapped clean env (same simulator): ``inner.render()`` draws the current state unperturbed."""
        return self._inner

    @property
    def perturbation(self) -> Perturbation:
        return self._perturbation

    def _draw(self, seed: int) -> np.random.Generator:
        """This episode's parameters; the generator they came from (physical draws continue from it)."""
        p = self._perturbation
        rng = np.random.default_rng([CATEGORIES.index(p.category), p.level, p.seed, seed])
        effect = EFFECTS.get(p.category)
        self._effect = effect(rng, p.level, self._inner) if effect else Effect()
        if p.category == "language":
            window = language_levels(self._inner.task)[p.level]
            self._instruction = language_variants(self._inner.task)[window[rng.integers(len(window))]]
        return rng

    def reset(self, seed: int) -> Observation:
        seed = check_seed(seed)
        rng, p = self._draw(seed), self._perturbation
        reset_perturbed(self._inner, p.category, p.level, seed, rng)
        return self.observe()

    def render(self, views: Sequence[str] | None = None, resolution: int | None = None) -> dict[str, np.ndarray]:
        with edited(self._effect.edits(self.model, self.data)):
            frames = self._inner.render(views, resolution)
        return {view: self._effect.image(image, VIEWS.index(view)) for view, image in frames.items()}

    def segment(self, views: Sequence[str] | None = None, resolution: int | None = None) -> dict[str, np.ndarray]:
        """Segmentation maps aligned with :meth:`render` (a moved camera sees the scene moved)."""
        with edited(self._effect.edits(self.model, self.data)):
            return self._inner.segment(views, resolution)

    def set_state(self, state: np.ndarray) -> Observation:
        self._inner.set_state(state)
        return self.observe()

    def get_state(self) -> np.ndarray:
        return self._inner.get_state()

    def _advance(self, action: np.ndarray) -> tuple[bool, bool]:
        return self._inner._advance(action)

    def _restore_state(self, state: np.ndarray) -> None:
        self._inner._restore_state(state)

    def _branch_point(self) -> Any:
        return self._inner._branch_point()

    def _return_to(self, point: Any) -> None:
        self._inner._return_to(point)

    @property
    def instruction(self) -> str:
        return self._instruction

    @property
    def task(self) -> str:
        return self._inner.task

    @property
    def cameras(self) -> dict[str, str]:
        return self._inner.cameras

    @property
    def action_dim(self) -> int:
        return self._inner.action_dim

    @property
    def max_steps(self) -> int:
        return self._inner.max_steps

    @property
    def model(self) -> Any:
        return self._inner.model

    @property
    def data(self) -> Any:
        return self._inner.data

    @property
    def ee_pos(self) -> np.ndarray:
        return self._inner.ee_pos

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._inner, name)

    def _make_renderer(self) -> Any:
        return self._inner._make_renderer()

    def _close_simulator(self) -> None:
        self._inner.close()
