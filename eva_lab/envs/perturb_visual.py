"""The visual perturbations: camera, light, background and sensor noise (paper Sec. 4.2).

Each changes what the cameras see and nothing else: an effect holds edits of the MuJoCo model and
data only while a frame is drawn (and puts every value back bit for bit), or changes each rendered
image, so the simulator state, its steps and the success check are the clean env's. An effect is
drawn once per episode by :class:`~eva_lab.envs.perturb.PerturbedEnv` from its seeded generator;
:data:`VISUAL_MAGNITUDES` sizes each category by level (:mod:`eva_lab.envs.perturb` says how).
"""

from __future__ import annotations

import contextlib
import io
import zlib
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
from PIL import Image, ImageFilter

from eva_lab.envs.base import Env

VISUAL_MAGNITUDES: dict[str, dict[str, tuple[float, ...]]] = {
    "camera": {"shift_cm": (2, 5, 10), "wrist_shift_cm": (0.5, 1, 2), "turn_deg": (3, 6, 12), "fovy_deg": (3, 6, 12)},
    "light": {"turn_deg": (15, 30, 60), "intensity_x": (1.5, 2, 3), "tint": (0.2, 0.4, 0.6)},
    "background": {"mix": (0.5, 0.75, 1.0)},
    "noise": {"blur_px": (0.4, 0.8, 1.2), "sigma": (4, 8, 16), "jpeg_quality": (60, 35, 15)},
}
"""The largest change of each visual category at levels 1, 2 and 3
(:data:`eva_lab.envs.perturb.MAGNITUDES` says how a draw uses it)."""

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


Edit = tuple[np.ndarray, Any, np.ndarray]
"""An array, an index into it and the value it holds while rendering."""


@contextlib.contextmanager
def edited(edits: Sequence[Edit]) -> Iterator[None]:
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


def surfaces(model: Any) -> dict[str, list[int]]:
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


class Effect:
    """What a perturbation does to the images of one episode: model and data edits held while
    rendering, and a change of each rendered image. The default changes nothing (physical and
    language perturbations leave the images alone)."""

    def edits(self, model: Any, data: Any) -> list[Edit]:
        return []

    def image(self, image: np.ndarray, view: int) -> np.ndarray:
        return image


class _Camera(Effect):
    """Each view's camera moved and turned in its own frame, and its field of view changed."""

    def __init__(self, rng: np.random.Generator, level: int, env: Env) -> None:
        m = {key: values[level - 1] for key, values in VISUAL_MAGNITUDES["camera"].items()}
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


class _Light(Effect):
    """Light directions turned, their intensity and colour changed, the headlight dimmed or brightened."""

    def __init__(self, rng: np.random.Generator, level: int, env: Env) -> None:
        m = {key: values[level - 1] for key, values in VISUAL_MAGNITUDES["light"].items()}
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


class _Background(Effect):
    """Table, floor and walls tinted towards palette colours; at level 3 their textures are swapped too."""

    def __init__(self, rng: np.random.Generator, level: int, env: Env) -> None:
        model = env.model
        self._surfaces = surfaces(model)
        mix = VISUAL_MAGNITUDES["background"]["mix"][level - 1]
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


class _Noise(Effect):
    """Blur, Gaussian sensor noise and JPEG compression of every rendered image."""

    def __init__(self, rng: np.random.Generator, level: int, env: Env) -> None:
        m = {key: values[level - 1] for key, values in VISUAL_MAGNITUDES["noise"].items()}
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


EFFECTS = {"camera": _Camera, "light": _Light, "background": _Background, "noise": _Noise}
