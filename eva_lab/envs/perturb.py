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
layout     physical   object start ranges widened beyond training, a distractor object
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
controller (the hand carried to its offset start while the objects settle, ``LiberoEnv.reset``);
layout and language are refused with a clear error (its objects start at the benchmark's init states).
"""

from __future__ import annotations

import contextlib
import io
import re
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image, ImageFilter

from eva_lab.envs.base import VIEWS, Env, Observation, check_seed
from eva_lab.envs.phrasings import PHRASINGS
from eva_lab.validate import choice, int_at_least, non_negative_int

CATEGORIES: tuple[str, ...] = ("camera", "robot", "language", "light", "background", "noise", "layout")
VISUAL: tuple[str, ...] = ("camera", "light", "background", "noise")
PHYSICAL: tuple[str, ...] = ("robot", "layout")
LEVELS: tuple[int, ...] = (1, 2, 3)

_SPEC = re.compile(r"([^:@]*)(?::([0-9]+))?(?:@([0-9]+))?")
"""``CATEGORY[:LEVEL][@SEED]`` with ASCII digits (the category is checked by :class:`Perturbation`)."""

MAGNITUDES: dict[str, dict[str, tuple[float, ...]]] = {
    "camera": {"shift_cm": (2, 5, 10), "wrist_shift_cm": (0.5, 1, 2), "turn_deg": (3, 6, 12), "fovy_deg": (3, 6, 12)},
    "robot": {"hand_cm": (3, 6, 10)},
    "light": {"turn_deg": (15, 30, 60), "intensity_x": (1.5, 2, 3), "tint": (0.2, 0.4, 0.6)},
    "background": {"mix": (0.5, 0.75, 1.0)},
    "noise": {"blur_px": (0.4, 0.8, 1.2), "sigma": (4, 8, 16), "jpeg_quality": (60, 35, 15)},
    "layout": {"spread": (1.5, 2.0, 3.0), "distractors": (1, 1, 2)},
}
"""The largest change at levels 1, 2 and 3. A drawn change is half to all of it (random sign or
direction), so every episode is perturbed; the background mix, the JPEG quality and the layout
values are used as they are. Blur is in pixels of a 128 px image (scaled with the resolution),
noise in grey levels of 255. The wrist camera (``eye_in_hand``, a few cm from the fingers) is
shifted by ``wrist_shift_cm`` instead of ``shift_cm``."""

LANGUAGE_LEVELS: dict[int, tuple[int, ...]] = {1: (3, 0), 2: (1, 2), 3: (2, 4)}
"""Which :data:`~eva_lab.envs.phrasings.PHRASINGS` an episode draws from at each level: the polite
request and the paraphrase (1), the reordered and synonym phrasings (2), synonyms and the terse command (3)."""

PALETTE: tuple[tuple[float, float, float], ...] = (
    (0.80, 0.25, 0.20),
    (0.20, 0.45, 0.80),
    (0.25, 0.65, 0.30),
    (0.90, 0.80, 0.30),
    (0.55, 0.35, 0.70),
    (0.15, 0.15, 0.15),
    (0.20, 0.70, 0.70),
    (0.60, 0.40, 0.25),
)
"""Background colours (RGB in [0, 1], none near white: Meta-World's textures are tinted white); table, floor
and walls each get a different one."""

SURFACES: dict[str, tuple[str, ...]] = {
    "table": ("table",),
    "floor": ("floor",),
    "wall": ("retainingwall", "wall_metal", "wall_left", "wall_right", "wall_rear", "wall_front"),
}
"""Background geoms: a geom belongs to a surface when its name, its body's or its material's name
contains one of the words (Meta-World: ``tablelink``, ``floor``, ``RetainingWall``; LIBERO/robosuite:
``table_visual``, ``floor``, ``wall_*_visual``). Task objects such as Meta-World's ``wall`` obstacle are not
background."""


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
    """The held-out phrasings of a Meta-World task's instruction (``"reach-v3"`` or ``"reach"``), five or more."""
    name = task if isinstance(task, str) and task.endswith("-v3") else f"{task}-v3"
    if name not in PHRASINGS:
        raise ValueError(
            f"no held-out phrasings for task {task!r}: language perturbations exist for the 50 Meta-World v3 "
            "tasks only, e.g. 'reach-v3'"
        )
    return PHRASINGS[name]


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


def describe(perturbation: Perturbation) -> str:
    """One line saying what ``perturbation`` does at its level."""
    if not isinstance(perturbation, Perturbation):
        raise ValueError(f"describe needs a Perturbation, got {perturbation!r}")
    level, category = perturbation.level, perturbation.category
    if category == "language":
        return f"{perturbation}: the instruction is a held-out phrasing, {_LANGUAGE_WHAT[level]}"
    what = _WHAT[category].format(**{key: values[level - 1] for key, values in MAGNITUDES[category].items()})
    return f"{perturbation}: {what}" + (", textures swapped" if category == "background" and level == 3 else "")


def check_supported(backend: type[Env], task: str, perturbation: Perturbation) -> None:
    """ValueError unless environments of class ``backend`` for ``task`` support ``perturbation``."""
    if perturbation.kind == "physical" and perturbation.category not in backend.START_PERTURBATIONS:
        supported = [c for c in CATEGORIES if c in VISUAL or c in backend.START_PERTURBATIONS]
        raise ValueError(
            f"perturbation {perturbation.category!r} is not supported for {task!r} ({backend.__name__} cannot "
            f"change its start that way); supported: {supported}"
        )
    if perturbation.kind == "language":
        language_variants(task)


def perturbed(env: Env, perturbation: Perturbation | None) -> Env:
    """``env`` under ``perturbation`` (a :class:`PerturbedEnv`), or ``env`` itself for ``None``."""
    return env if perturbation is None else PerturbedEnv(env, perturbation)


Edit = tuple[np.ndarray, Any, np.ndarray]
"""An array, an index into it and the value it holds while rendering."""


@contextlib.contextmanager
def _edited(edits: Sequence[Edit]) -> Iterator[None]:
    """Hold every edit while inside, then put each old value back bit for bit."""
    saved = [(array, index, np.copy(array[index])) for array, index, _ in edits]
    try:
        for array, index, value in edits:
            array[index] = value
        yield
    finally:
        for array, index, old in reversed(saved):
            array[index] = old


def _rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A rotation matrix about a random axis by half to all of ``max_deg`` degrees (Rodrigues)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(max_deg) * rng.uniform(0.5, 1.0)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _signed(rng: np.random.Generator, largest: float) -> float:
    """Half to all of ``largest``, with a random sign."""
    return float(rng.choice((-1.0, 1.0)) * largest * rng.uniform(0.5, 1.0))


def _surfaces(model: Any) -> dict[str, list[int]]:
    """The background geoms of ``model`` by surface (see :data:`SURFACES`); surfaces without geoms are left out."""
    found: dict[str, list[int]] = {}
    for geom in range(model.ngeom):
        mat = model.geom_matid[geom]
        material = model.material(mat).name if mat >= 0 else ""
        names = f"{model.geom(geom).name} {model.body(model.geom_bodyid[geom]).name} {material}".lower()
        surface = next((s for s, words in SURFACES.items() if any(w in names for w in words)), None)
        if surface is not None:
            found.setdefault(surface, []).append(geom)
    return found


class _Effect:
    """What a perturbation does to the images of one episode: model and data edits held while
    rendering, and a change of each rendered image. The default changes nothing (physical and
    language perturbations leave the images alone)."""

    def edits(self, model: Any, data: Any) -> list[Edit]:
        return []

    def image(self, image: np.ndarray, view: int) -> np.ndarray:
        return image


class _Camera(_Effect):
    """Each view's camera moved and turned in its own frame, and its field of view changed."""

    def __init__(self, rng: np.random.Generator, level: int, env: Env) -> None:
        m = {key: values[level - 1] for key, values in MAGNITUDES["camera"].items()}
        self._cameras = []
        for view in env.views:
            direction = rng.normal(size=3)
            largest = m["wrist_shift_cm" if view == "eye_in_hand" else "shift_cm"] / 100
            shift = direction / np.linalg.norm(direction) * largest * rng.uniform(0.5, 1.0)
            camera = env.model.camera(env.cameras[view]).id
            self._cameras.append((camera, shift, _rotation(rng, m["turn_deg"]), _signed(rng, m["fovy_deg"])))

    def edits(self, model: Any, data: Any) -> list[Edit]:
        edits: list[Edit] = []
        for camera, shift, turn, fovy in self._cameras:
            frame = data.cam_xmat[camera].reshape(3, 3)
            edits.append((data.cam_xpos, camera, data.cam_xpos[camera] + frame @ shift))
            edits.append((data.cam_xmat, camera, (frame @ turn).ravel()))
            edits.append((model.cam_fovy, camera, np.clip(model.cam_fovy[camera] + fovy, 10.0, 150.0)))
        return edits


class _Light(_Effect):
    """Light directions turned, their intensity and colour changed, the headlight dimmed or brightened."""

    def __init__(self, rng: np.random.Generator, level: int, env: Env) -> None:
        m = {key: values[level - 1] for key, values in MAGNITUDES["light"].items()}
        self._turns = [_rotation(rng, m["turn_deg"]) for _ in range(env.model.nlight)]
        self._gain = m["intensity_x"] ** _signed(rng, 1.0)
        self._tint = 1.0 - m["tint"] * rng.uniform(0.0, 1.0, size=3)
        self._headlight = m["intensity_x"] ** _signed(rng, 1.0)

    def edits(self, model: Any, data: Any) -> list[Edit]:
        every = slice(None)
        head = model.vis.headlight
        edits: list[Edit] = [
            (model.light_diffuse, every, np.clip(model.light_diffuse * self._gain * self._tint, 0, 1)),
            (model.light_ambient, every, np.clip(model.light_ambient * self._gain * self._tint, 0, 1)),
            (model.light_specular, every, np.clip(model.light_specular * self._gain, 0, 1)),
            (head.ambient, every, np.clip(head.ambient * self._headlight, 0, 1)),
            (head.diffuse, every, np.clip(head.diffuse * self._headlight * self._tint, 0, 1)),
        ]
        for light, turn in enumerate(self._turns):
            edits.append((data.light_xdir, light, turn @ data.light_xdir[light]))
        return edits


class _Background(_Effect):
    """Table, floor and walls tinted towards palette colours; at level 3 their textures are swapped too."""

    def __init__(self, rng: np.random.Generator, level: int, env: Env) -> None:
        model = env.model
        self._surfaces = _surfaces(model)
        mix = MAGNITUDES["background"]["mix"][level - 1]
        colours = rng.choice(len(PALETTE), size=len(self._surfaces), replace=False)
        names = list(self._surfaces)
        materials = {s: model.geom_matid[self._surfaces[s][0]] for s in names}
        self._edits: list[tuple[int, np.ndarray, int]] = []
        for i, surface in enumerate(names):
            swapped = materials[names[(i + 1) % len(names)]] if level == 3 else None
            for geom in self._surfaces[surface]:
                mat = model.geom_matid[geom]
                base = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[geom]
                rgba = np.append((1 - mix) * base[:3] + mix * np.array(PALETTE[colours[i]]), base[3])
                self._edits.append((geom, rgba.astype(np.float32), mat if swapped is None else swapped))

    def edits(self, model: Any, data: Any) -> list[Edit]:
        edits: list[Edit] = []
        for geom, rgba, material in self._edits:
            edits += [(model.geom_rgba, geom, rgba), (model.geom_matid, geom, np.int32(material))]
        return edits


class _Noise(_Effect):
    """Blur, Gaussian sensor noise and JPEG compression of every rendered image."""

    def __init__(self, rng: np.random.Generator, level: int, env: Env) -> None:
        m = {key: values[level - 1] for key, values in MAGNITUDES["noise"].items()}
        self._blur = m["blur_px"] * rng.uniform(0.5, 1.0)
        self._sigma = m["sigma"] * rng.uniform(0.5, 1.0)
        self._quality = int(m["jpeg_quality"])
        self._key = [int(v) for v in rng.integers(0, 2**32, size=2)]

    def image(self, image: np.ndarray, view: int) -> np.ndarray:
        """``image`` as the sensor sees it; the noise is drawn from the image itself, so a state gives one image."""
        scale = image.shape[0] / 128
        blurred = Image.fromarray(image).filter(ImageFilter.GaussianBlur(self._blur * scale))
        rng = np.random.default_rng([*self._key, view, zlib.crc32(image.tobytes())])
        noisy = np.asarray(blurred, dtype=np.float64) + rng.normal(0.0, self._sigma, size=image.shape)
        buffer = io.BytesIO()
        Image.fromarray(np.clip(np.rint(noisy), 0, 255).astype(np.uint8)).save(buffer, "JPEG", quality=self._quality)
        return np.asarray(Image.open(buffer).convert("RGB"))


_VISUAL_EFFECTS = {"camera": _Camera, "light": _Light, "background": _Background, "noise": _Noise}


class PerturbedEnv(Env):
    """``env`` under ``perturbation``: the same protocol, on the same simulator.

    Per-episode parameters are drawn at ``reset(seed)`` from a generator of its own, seeded by
    (category, level, perturbation seed, ``seed``), so the env's own generator draws exactly what
    it draws unperturbed; before the first reset those of start seed 0 hold. A visual perturbation
    edits the MuJoCo model and data only while drawing (and puts every value back bit for bit) or
    changes the drawn images, so states, steps and the success test are the clean env's, and
    :attr:`inner` ``.render()`` draws the same state clean. A physical one changes only the start
    (the backend's ``reset`` keywords; ``layout`` rebuilds ``env``'s scene with distractor blocks
    once, when wrapped). ``language`` replaces :attr:`instruction` by a held-out phrasing.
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
        if perturbation.category == "background" and not _surfaces(env.model):
            raise ValueError(f"{env.task!r} has no table, floor or wall geoms to recolour (looked for {SURFACES})")
        super().__init__(env.resolution, env.views)
        self._inner, self._perturbation = env, perturbation
        if perturbation.category == "layout":
            env.add_distractors(int(MAGNITUDES["layout"]["distractors"][perturbation.level - 1]))  # type: ignore[attr-defined]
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
        effect = _VISUAL_EFFECTS.get(p.category)
        self._effect = effect(rng, p.level, self._inner) if effect else _Effect()
        if p.category == "language":
            window = LANGUAGE_LEVELS[p.level]
            self._instruction = language_variants(self._inner.task)[window[rng.integers(len(window))]]
        return rng

    def reset(self, seed: int) -> Observation:
        seed = check_seed(seed)
        rng, p, inner = self._draw(seed), self._perturbation, self._inner
        if p.category == "robot":
            direction = rng.normal(size=3)
            reach = MAGNITUDES["robot"]["hand_cm"][p.level - 1] / 100 * rng.uniform(0.5, 1.0)
            inner.reset(seed, hand_offset=direction / np.linalg.norm(direction) * reach)  # type: ignore[call-arg]
        elif p.category == "layout":
            inner.reset(seed, spread=MAGNITUDES["layout"]["spread"][p.level - 1])  # type: ignore[call-arg]
            inner.place_distractors(rng)  # type: ignore[attr-defined]
        else:
            inner.reset(seed)
        return self.observe()

    def render(self, views: Sequence[str] | None = None, resolution: int | None = None) -> dict[str, np.ndarray]:
        with _edited(self._effect.edits(self.model, self.data)):
            frames = self._inner.render(views, resolution)
        return {view: self._effect.image(image, VIEWS.index(view)) for view, image in frames.items()}

    def segment(self, views: Sequence[str] | None = None, resolution: int | None = None) -> dict[str, np.ndarray]:
        """Segmentation maps aligned with :meth:`render` (a moved camera sees the scene moved)."""
        with _edited(self._effect.edits(self.model, self.data)):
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
