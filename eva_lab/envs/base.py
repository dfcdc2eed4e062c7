"""The one environment protocol that collection, evaluation and the dashboard share.

An :class:`Env` is a MuJoCo task seen through two cameras. ``reset(seed)`` starts a seeded
episode and ``step(action)`` advances it; both return an :class:`Observation` whose images are
uint8 ``(H, W, 3)`` arrays, upright, keyed by view name (``"agentview"``, ``"eye_in_hand"``).
Every observation also carries the flattened MuJoCo state, so any frame can be restored with
``set_state`` and re-rendered later at another resolution or from another view.

Seeds. Demonstrations and evaluations draw their starts from disjoint seed ranges so that no
evaluation start is ever seen in training: training demonstration seeds are
``DEMO_SEED_OFFSET + k``, on-policy correction episodes (a checkpoint's own rollouts labelled by
the scripted expert; training data too, so they sit at the top of the training range)
``ONPOLICY_SEED_OFFSET + k``, held-out demonstration seeds (the frames fidelity, invariance and
heatmaps are measured on, which no model trains on) ``HELDOUT_SEED_OFFSET + k``, test starts
(the reported evaluation) ``EVAL_SEED_OFFSET + k`` and validation starts (for choosing training
lengths and settings without looking at the test starts) ``VALIDATION_SEED_OFFSET + k``, for
``k = 0, 1, ...``; :func:`demo_seed`, :func:`onpolicy_seed`, :func:`heldout_seed` and
:func:`eval_seed` build them and refuse an index that would cross into another range.

:func:`eva_lab.envs.make.make_env` builds an environment of this protocol by task name.
"""

from __future__ import annotations

import abc
import atexit
import contextlib
import weakref
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, NamedTuple

import mujoco
import numpy as np

from eva_lab.validate import is_int, non_negative_int

VIEWS: tuple[str, ...] = ("agentview", "eye_in_hand")
"""The view names every environment renders, in the order the model concatenates them."""

DEMO_SEED_OFFSET = 0
"""First seed of training demonstration starts; they are ``[0, ONPOLICY_SEED_OFFSET)``."""

ONPOLICY_SEED_OFFSET = 400_000
"""First seed of on-policy correction episodes; they are ``[ONPOLICY_SEED_OFFSET, HELDOUT_SEED_OFFSET)``,
inside the training range (below the held-out and evaluation seeds) and disjoint from the demonstrations."""

HELDOUT_SEED_OFFSET = 500_000
"""First seed of held-out demonstration starts; they are ``[HELDOUT_SEED_OFFSET, EVAL_SEED_OFFSET)``."""

EVAL_SEED_OFFSET = 1_000_000
"""First seed of evaluation (test) starts; no demonstration ever uses a seed at or above it."""

VALIDATION_SEED_OFFSET = 2_000_000
"""First seed of validation starts; test starts are ``[EVAL_SEED_OFFSET, VALIDATION_SEED_OFFSET)``."""

SPLITS: tuple[str, ...] = ("test", "validation")
"""The evaluation splits: ``test`` reports results, ``validation`` is for choosing settings."""

MAX_RESOLUTION = 2048
"""Largest image side rendered: an episode keeps every frame in memory (2 views x 2048 x 2048 x 3 bytes = 25 MB
per step), and MuJoCo's offscreen framebuffer fails beyond the GL driver's limit (16384 px on Mesa's llvmpipe)."""


def check_resolution(name: str, value: Any) -> int:
    """An image side in pixels, 1 to :data:`MAX_RESOLUTION`."""
    if not (is_int(value) and 1 <= value <= MAX_RESOLUTION):
        raise ValueError(
            f"{name} must be an image side in pixels from 1 to {MAX_RESOLUTION} (MAX_RESOLUTION: every frame of an "
            f"episode is kept in memory, 25 MB per step at {MAX_RESOLUTION} px), got {value!r}"
        )
    return int(value)


def demo_seed(index: int) -> int:
    """Seed of the ``index``-th training demonstration start (``DEMO_SEED_OFFSET + index``)."""
    room = ONPOLICY_SEED_OFFSET - DEMO_SEED_OFFSET
    if not (is_int(index) and 0 <= index < room):
        raise ValueError(
            f"demonstration seed index must be an integer in [0, {room}) (on-policy seeds start at "
            f"ONPOLICY_SEED_OFFSET={ONPOLICY_SEED_OFFSET}, held-out seeds at "
            f"HELDOUT_SEED_OFFSET={HELDOUT_SEED_OFFSET}), got {index!r}"
        )
    return DEMO_SEED_OFFSET + int(index)


def onpolicy_seed(index: int) -> int:
    """Seed of the ``index``-th on-policy correction episode (``ONPOLICY_SEED_OFFSET + index``)."""
    room = HELDOUT_SEED_OFFSET - ONPOLICY_SEED_OFFSET
    if not (is_int(index) and 0 <= index < room):
        raise ValueError(
            f"on-policy seed index must be an integer in [0, {room}) (held-out seeds start at "
            f"HELDOUT_SEED_OFFSET={HELDOUT_SEED_OFFSET}), got {index!r}"
        )
    return ONPOLICY_SEED_OFFSET + int(index)


def heldout_seed(index: int) -> int:
    """Seed of the ``index``-th held-out demonstration start (``HELDOUT_SEED_OFFSET + index``)."""
    room = EVAL_SEED_OFFSET - HELDOUT_SEED_OFFSET
    if not (is_int(index) and 0 <= index < room):
        raise ValueError(
            f"held-out seed index must be an integer in [0, {room}) (evaluation seeds start at "
            f"EVAL_SEED_OFFSET={EVAL_SEED_OFFSET}), got {index!r}"
        )
    return HELDOUT_SEED_OFFSET + int(index)


def eval_seed(index: int, split: str = "test") -> int:
    """Seed of the ``index``-th evaluation start of ``split``.

    ``"test"``: ``EVAL_SEED_OFFSET + index`` (index below ``VALIDATION_SEED_OFFSET -
    EVAL_SEED_OFFSET``); ``"validation"``: ``VALIDATION_SEED_OFFSET + index``.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    non_negative_int("evaluation seed index", index)
    if split == "validation":
        return VALIDATION_SEED_OFFSET + int(index)
    if index >= VALIDATION_SEED_OFFSET - EVAL_SEED_OFFSET:
        raise ValueError(
            f"test seed index must be below {VALIDATION_SEED_OFFSET - EVAL_SEED_OFFSET} "
            f"(where validation starts), got {index!r}"
        )
    return EVAL_SEED_OFFSET + int(index)


@dataclass
class Observation:
    """What an environment shows after a reset or a step.

    ``images`` maps view name to an upright uint8 ``(H, W, 3)`` image; ``ee_pos`` is the end
    effector's world position ``(3,)``; ``state`` is the flattened MuJoCo state that
    :meth:`Env.set_state` restores.
    """

    images: dict[str, np.ndarray]
    ee_pos: np.ndarray
    state: np.ndarray


class Step(NamedTuple):
    """Result of :meth:`Env.step`; unpacks as ``obs, success, done``.

    ``success`` is the task's own success test after the action; ``done`` is True once the
    episode's time limit (``max_steps``) is reached. Success does not end an episode.
    ``observation`` is ``None`` when the step was taken with ``observe=False``.
    """

    observation: Observation | None
    success: bool
    done: bool


_LIVE_RENDERERS: weakref.WeakSet[Renderer] = weakref.WeakSet()
"""Renderers holding a GL context, closed at exit by :func:`_close_live_renderers`."""


def _close_live_renderers() -> None:
    for renderer in list(_LIVE_RENDERERS):
        renderer.close()


def _close_at_exit(renderer: Renderer) -> None:
    """Close ``renderer`` at interpreter exit if nothing closed it before.

    The first GL context makes MuJoCo register the display's termination at exit; a context still
    open then fails in its ``__del__`` ("Exception ignored ... EGL"). Registering the close after the
    first context exists puts it ahead of that termination (exit handlers run last in, first out).
    """
    if not _LIVE_RENDERERS:
        atexit.unregister(_close_live_renderers)
        atexit.register(_close_live_renderers)
    _LIVE_RENDERERS.add(renderer)


class Renderer:
    """Offscreen MuJoCo rendering of named cameras at any square resolution, tuned for speed.

    Shadows and reflections are off and multisampling is disabled (``offsamples=0``), which
    makes a 128 px frame several times cheaper on a CPU rasteriser. ``flip`` names views whose
    raw image is upside down and is rotated by 180 degrees; geoms in ``hidden_groups`` (e.g.
    collision meshes) are not drawn. :meth:`segment` renders the same cameras as MuJoCo
    segmentation maps. One MuJoCo renderer (one GL context) is kept per resolution and kind;
    :meth:`close` frees them all.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        cameras: dict[str, str],
        flip: Sequence[str] = (),
        hidden_groups: Sequence[int] = (),
    ) -> None:
        missing = [cam for cam in cameras.values() if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam) < 0]
        if missing:
            raise ValueError(
                f"cameras {missing} are not in the model; it has {[model.camera(i).name for i in range(model.ncam)]}"
            )
        self._model = model
        self._cameras = dict(cameras)
        self._flip = frozenset(flip)
        self._renderers: dict[tuple[int, bool], mujoco.Renderer] = {}
        self._option = mujoco.MjvOption()
        for group in hidden_groups:
            self._option.geomgroup[group] = 0
        model.vis.quality.offsamples = 0

    def _renderer(self, resolution: int, segmentation: bool) -> mujoco.Renderer:
        key = (resolution, segmentation)
        if key not in self._renderers:
            size = self._model.vis.global_
            size.offwidth = max(size.offwidth, resolution)
            size.offheight = max(size.offheight, resolution)
            try:
                renderer = mujoco.Renderer(self._model, resolution, resolution)
            except (mujoco.FatalError, ValueError) as err:
                raise ValueError(
                    f"MuJoCo cannot render {resolution} px images offscreen on this machine ({err}); "
                    "use a smaller resolution"
                ) from None
            _close_at_exit(self)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            if segmentation:
                renderer.enable_segmentation_rendering()
            self._renderers[key] = renderer
        return self._renderers[key]

    def _draw(
        self, data: mujoco.MjData, views: Sequence[str], resolution: int, segmentation: bool
    ) -> dict[str, np.ndarray]:
        check_resolution("resolution", resolution)
        unknown = [v for v in views if v not in self._cameras]
        if unknown:
            raise ValueError(f"unknown view(s) {unknown}; expected some of {list(self._cameras)}")
        renderer = self._renderer(int(resolution), segmentation)
        frames = {}
        for view in views:
            renderer.update_scene(data, camera=self._cameras[view], scene_option=self._option)
            frame = renderer.render()
            frames[view] = np.ascontiguousarray(frame[::-1, ::-1]) if view in self._flip else frame
        return frames

    def render(self, data: mujoco.MjData, views: Sequence[str], resolution: int) -> dict[str, np.ndarray]:
        """Upright uint8 ``(resolution, resolution, 3)`` images of ``views`` for ``data``."""
        return self._draw(data, views, resolution, segmentation=False)

    def segment(self, data: mujoco.MjData, views: Sequence[str], resolution: int) -> dict[str, np.ndarray]:
        """Upright int32 ``(resolution, resolution, 2)`` segmentation maps of ``views``, aligned with :meth:`render`.

        Channel 0 is the object id and channel 1 its ``mujoco.mjtObj`` type (geoms and sites);
        background pixels are ``(-1, -1)``.
        """
        return self._draw(data, views, resolution, segmentation=True)

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        _LIVE_RENDERERS.discard(self)


class Env(abc.ABC):
    """A seeded MuJoCo task rendered from two views; also a context manager that closes itself.

    Subclasses implement the simulator-specific parts; rendering, view checks and the
    observation assembly live here so every backend behaves the same.
    """

    START_PERTURBATIONS: tuple[str, ...] = ()
    """Physical perturbation categories (:mod:`eva_lab.envs.perturb`) the backend's ``reset`` supports."""

    def __init__(self, resolution: int, views: Sequence[str]) -> None:
        check_resolution("resolution", resolution)
        views = tuple(views)
        if not views or len(set(views)) != len(views) or any(v not in VIEWS for v in views):
            raise ValueError(f"views must be distinct names from {VIEWS}, got {views!r}")
        self._resolution = int(resolution)
        self._views = views
        self._renderer: Renderer | None = None

    # --- what a backend provides -------------------------------------------------------------
    @property
    @abc.abstractmethod
    def task(self) -> str:
        """The task's canonical name (what ``make_env`` accepts)."""

    @property
    @abc.abstractmethod
    def instruction(self) -> str:
        """One-line natural-language instruction for the task."""

    @property
    @abc.abstractmethod
    def cameras(self) -> dict[str, str]:
        """The MuJoCo camera that renders each view name."""

    @property
    @abc.abstractmethod
    def action_dim(self) -> int:
        """Length of an action vector."""

    @property
    @abc.abstractmethod
    def max_steps(self) -> int:
        """Time limit of an episode in steps."""

    @property
    @abc.abstractmethod
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model (the dashboard draws the scene from it)."""

    @property
    @abc.abstractmethod
    def data(self) -> mujoco.MjData:
        """The MuJoCo data of the current step."""

    @property
    @abc.abstractmethod
    def ee_pos(self) -> np.ndarray:
        """End-effector world position ``(3,)`` now."""

    @abc.abstractmethod
    def reset(self, seed: int) -> Observation:
        """Start an episode from the seeded start ``seed``; the same seed gives the same start."""

    @abc.abstractmethod
    def _advance(self, action: np.ndarray) -> tuple[bool, bool]:
        """Apply one checked action to the simulator and return ``(success, done)``."""

    @abc.abstractmethod
    def get_state(self) -> np.ndarray:
        """The flattened MuJoCo state (float64 vector) that :meth:`set_state` restores."""

    @abc.abstractmethod
    def set_state(self, state: np.ndarray) -> Observation:
        """Restore a state from :meth:`get_state` (or a stored ``states`` row) and observe it."""

    def _restore_state(self, state: np.ndarray) -> None:
        """:meth:`set_state` without the observation (a backend overrides it to skip the rendering)."""
        self.set_state(state)

    def _branch_point(self) -> Any:
        """Everything :meth:`branch` must put back besides :meth:`get_state` (step counts, bookkeeping)."""
        raise NotImplementedError(
            f"{type(self).__name__} ({self.task}) cannot branch a copy of its simulator, which oracle futures "
            "need; Meta-World environments can"
        )

    def _return_to(self, point: Any) -> None:
        """Restore what :meth:`_branch_point` saved (the physics is restored by :meth:`set_state`)."""
        raise NotImplementedError(type(self).__name__)

    @abc.abstractmethod
    def _make_renderer(self) -> Renderer:
        """A :class:`Renderer` for this model's cameras, one per view name."""

    @abc.abstractmethod
    def _close_simulator(self) -> None:
        """Release the simulator's own resources."""

    # --- shared behaviour ---------------------------------------------------------------------
    @property
    def resolution(self) -> int:
        return self._resolution

    @property
    def views(self) -> tuple[str, ...]:
        return self._views

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bound of every action component (both backends use [-1, 1])."""
        return -np.ones(self.action_dim, np.float32), np.ones(self.action_dim, np.float32)

    def render(self, views: Sequence[str] | None = None, resolution: int | None = None) -> dict[str, np.ndarray]:
        """Upright uint8 images of the current state (default: this env's views and resolution)."""
        return self._draw("render", views, resolution)

    def segment(self, views: Sequence[str] | None = None, resolution: int | None = None) -> dict[str, np.ndarray]:
        """Segmentation maps of the current state, aligned with :meth:`render` (see :meth:`Renderer.segment`)."""
        return self._draw("segment", views, resolution)

    def _draw(self, kind: str, views: Sequence[str] | None, resolution: int | None) -> dict[str, np.ndarray]:
        if self._renderer is None:
            self._renderer = self._make_renderer()
        draw = getattr(self._renderer, kind)
        return draw(
            self.data,
            self._views if views is None else tuple(views),
            self._resolution if resolution is None else resolution,
        )

    def step(self, action: np.ndarray, observe: bool = True) -> Step:
        """Apply one action and return ``(observation, success, done)``.

        ``observe=False`` skips rendering (the observation is ``None``): receding-horizon
        execution only needs images where it re-plans, and rendering two views costs ten
        times the physics step.
        """
        success, done = self._advance(self._check_action(action))
        return Step(self.observe() if observe else None, success, done)

    @contextlib.contextmanager
    def branch(self) -> Iterator[Env]:
        """A copy of the simulator to step in: on exit the episode is back where it was, bit for bit.

        Inside the block :meth:`step` continues from the current state with the time limit lifted
        (an oracle may look past the episode's end); on exit the MuJoCo state, the step count and
        the backend's own bookkeeping are restored, so the episode goes on exactly as if the block
        had not run (docs/architecture.md, "The decision loop": copies of the simulator never
        disturb the episode). ``NotImplementedError`` for a backend that cannot (LIBERO).
        """
        point, state = self._branch_point(), self.get_state()
        try:
            yield self
        finally:
            self._restore_state(state)
            self._return_to(point)

    def observe(self) -> Observation:
        """The observation of the current state without stepping."""
        return Observation(images=self.render(), ee_pos=np.array(self.ee_pos, dtype=np.float64), state=self.get_state())

    def _check_action(self, action: Any) -> np.ndarray:
        expected = f"a finite float vector of shape ({self.action_dim},)"
        try:
            array = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action must be {expected}, got {type(action).__name__} {action!r:.200}") from None
        if array.shape != (self.action_dim,):
            raise ValueError(f"action must be {expected}, got shape {array.shape}")
        if not np.all(np.isfinite(array)):
            raise ValueError(f"action must be {expected}, got non-finite values {array.tolist()}")
        return array

    def close(self) -> None:
        """Free the renderers and the simulator; safe to call twice."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._close_simulator()

    def __enter__(self) -> Env:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def check_seed(seed: Any) -> int:
    """``seed`` as an int, or ValueError if it is not a non-negative integer."""
    return non_negative_int("seed", seed)
