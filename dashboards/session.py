"""The rollout every browser tab watches: one environment, one agent, the decisions and the history.

A :class:`Session` steps a MuJoCo task by whole decisions through the decision loop
(:class:`eva_lab.loop.DecisionLoop`, docs/architecture.md "The decision loop"; paper Sec. 3.6;
the step itself is :mod:`dashboards.deciding`, what each decision is measured by
:mod:`dashboards.consequence`); the episode ends at success or at the time limit. Evaluation drives
the same loop, so the episode started from ``eval_seed(i)`` replays evaluation episode i (up to
floating-point differences between torch thread counts). A refiner, when the agent has one, always
runs, so the refined chunk is shown while the proposal is executed. The oracle's true consequence
is computed only while ``Session.query_oracle`` is set (the dashboard sets it while its oracle plot
is switched on) or when the refiner reads the oracle future; the executed prefix's consequence is
measured at once only while ``Session.measure_consequence`` is set (likewise, its plot), else when
first read.

Which future the refiner reads is ``DecisionSettings.future`` (``eva_lab.futures.FUTURES``,
paper Sec. 3.5 and 3.6: the Verify step's test-time interventions). A future other than
``imagined`` needs one round of a refiner with a future branch (:func:`session_settings` refuses
it otherwise); ``mean`` and ``shuffled`` read the run's reference futures
(``eva_lab.futures.reference_futures``), built once per session on first use. The proposal, and
so everything measured of it, is the same whichever future the refiner reads.

A dream (:meth:`Session.dream`) runs the world model open-loop from the live frame
for R chunks under the policy's own proposals, each proposed from the last dream (paper Sec. 3.3,
the imagination fed back as the current features; :func:`probes.dream.dream_rollout`), next to
what a branch of the live simulator does with the same chunks; the episode is left as it was.

Replay (:class:`dashboards.replay.Replaying`) steps through a finished episode or a
demonstration without re-simulating. The frames and decisions are :mod:`dashboards.episodes`; a
request is checked before anything loads by :func:`dashboards.checks.check_request`.

The camera overlay is the patch-norm heatmap of ``probes.patch_norm``, the one the heatmap
probe draws.

A perturbation (:class:`eva_lab.envs.perturb.Perturbation`, or none) builds the session's
environments the way ``eva-lab eval --perturb`` builds its own (``make_env(task, ...,
perturbation=...)`` through the same factory), so the live episode from ``eval_seed(i)`` under a
perturbation replays that evaluation's episode i. :meth:`Session.set_perturbation` switches it
live: between two perturbations that leave the start alone (visual, language or none) the episode
goes on from its current state in an environment of the new one (reset with the episode's seed,
which draws its perturbation parameters, then set to the current state), so the next decision sees
the same state differently; a physical perturbation (robot, layout) changes the start only, so
switching to or from one restarts the live episode from its seed. The clean view of the live
state is ``env.inner.render()`` (:meth:`Session.clean_images`).

A session is not thread-safe, and its environments' offscreen GL contexts belong to the thread
that created them: the dashboard makes every call on one worker thread.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from dashboards.checks import can_branch, check_request, default_task, load_agent, session_settings
from dashboards.deciding import Deciding
from dashboards.episodes import METAWORLD_ACTION_SCALE, Episode, Frame, Observer, starts_alike
from dashboards.replay import Replaying
from eva_lab.data.demos import DemoFile
from eva_lab.envs.base import Env
from eva_lab.envs.make import make_env
from eva_lab.envs.perturb import Perturbation, as_perturbation
from eva_lab.futures import NEEDS_REFERENCES, FutureReferences, reference_futures
from eva_lab.loop import DecisionLoop, DecisionSettings
from eva_lab.run import RunDir
from eva_lab.validate import flag
from probes.dream import DreamRollout, dream_rollout
from probes.patch_norm import heatmap_images, patch_activation

__all__ = ["Session", "check_request", "open_session", "session_on", "session_settings"]  # check_request: as before

DREAM_CHUNKS = 4
"""Chunks R a dream runs ahead by default (the dashboard's Dream slider starts here)."""

MAX_EPISODES = 5
"""Finished episodes kept for replay (images make an episode tens of megabytes)."""

TOKEN_KINDS = ("features", "c_t")
"""Tokens a heatmap can show: the encoder features I or the world model's c_t."""


class Session(Deciding, Replaying):
    """One live rollout (or replay) shared by every viewer; see the module docstring."""

    def __init__(
        self,
        agent,
        task: str,
        seed: int = 0,
        settings: DecisionSettings | None = None,
        demos: Path | None = None,
        env_factory: Callable[..., Env] = make_env,
        observers: list[Observer] | None = None,
        perturbation: Perturbation | str | None = None,
        run: Path | None = None,
        query_oracle: bool = True,
        measure_consequence: bool = True,
    ) -> None:
        self.agent = agent
        self.perturbation = as_perturbation(perturbation)
        self.run = None if run is None else Path(run)
        self.query_oracle = flag("query_oracle", query_oracle)
        self.measure_consequence = flag("measure_consequence", measure_consequence)
        self.references: FutureReferences | None = None
        self.loop: DecisionLoop | None = None
        self.settings = self._checked(session_settings(settings or DecisionSettings(), **self._abilities))
        self.demos = Path(demos) if demos is not None and Path(demos).is_file() else None
        self.demo_keys: list[str] = []
        if self.demos is not None:
            with DemoFile(self.demos) as file:
                self.demo_keys = file.keys()
        self._episodes_started = 0
        self.observers = list(observers or [])
        self.decisions_made = 0
        self._env_factory = env_factory
        self.env: Env | None = None
        self._env_perturbation: Perturbation | None = None
        self._replay_env: Env | None = None
        self._replay_key: tuple | None = None
        self._heat: tuple[Frame, str, torch.Tensor] | None = None
        self.episodes: list[Episode] = []
        self.live: Episode | None = None
        self.replay: Episode | None = None
        self.cursor = 0
        self.reset(task, seed)

    # -- environment and episodes --------------------------------------------------------
    @property
    def can_refine(self) -> bool:
        return self.agent.model.refiner is not None

    @property
    def can_substitute(self) -> bool:
        """Whether the refiner reads a future that another one can replace (``DecisionSettings.future``)."""
        return self.can_refine and bool(self.agent.model.refiner.use_future)

    @property
    def _abilities(self) -> dict[str, bool]:
        return {"can_refine": self.can_refine, "reads_future": self.can_substitute}

    def _checked(self, settings: DecisionSettings) -> DecisionSettings:
        """``settings``, with the run's reference futures built first when their future reads them."""
        if settings.future in NEEDS_REFERENCES and self.references is None:
            if self.run is None:
                raise ValueError(
                    f"future={settings.future!r} reads the run's reference futures, but the session has no run"
                )
            self.references = reference_futures(self.run, self.agent)
            if self.loop is not None:
                self.loop.references = self.references
        return settings

    @property
    def action_scale(self) -> float:
        return float(getattr(self.env, "action_scale", METAWORLD_ACTION_SCALE))

    @property
    def ended(self) -> bool:
        """Whether the live episode is over (success, or its time limit)."""
        return self.loop.finished

    @property
    def episode(self) -> Episode:
        """What is on screen: the replayed episode, else the live one."""
        return self.replay if self.replay is not None else self.live

    @property
    def frame(self) -> Frame:
        episode = self.episode
        return episode.frames[self.cursor if self.replay is not None else -1]

    @property
    def view_env(self) -> Env:
        """The environment whose MuJoCo model and data are on screen: the replay's, else the live one."""
        return self._replay_env if self.replay is not None else self.env

    def _make_env(self, task: str, perturbation: Perturbation | None = None) -> Env:
        """An environment of ``task`` from the factory, as ``eva-lab eval`` builds it (perturbed, if asked).

        It renders the views the agent reads, and only those (the Cameras tab shows the same ones).
        """
        vision = self.agent.config.vision
        options = {} if perturbation is None else {"perturbation": perturbation}
        return self._env_factory(task, resolution=vision.resolution, views=vision.views, **options)

    def _use_task(self, task: str) -> None:
        same_task = self.env is not None and task in (self.env.task, self.env.task.removesuffix("-v3"))
        if not same_task or self._env_perturbation != self.perturbation:
            if self.env is not None:
                self.env.close()
            self.env, self._env_perturbation = self._make_env(task, self.perturbation), self.perturbation

    def reset(self, task: str | None = None, seed: int | None = None) -> Episode:
        """Start a live episode (same task and seed as the current one where not given)."""
        task = task or self.env.task
        seed = self.live.seed if seed is None else seed
        self._use_task(task)
        self.loop = DecisionLoop(self.agent, self.env, self.settings, keep_states=True, references=self.references)
        observation = self.loop.reset(seed)
        self.loop.query_oracle = self.query_oracle and can_branch(self.env)
        if self.live is not None and self.live.frames:
            self.episodes = (self.episodes + [self.live])[-MAX_EPISODES:]
        self._episodes_started += 1
        name = f"episode {self._episodes_started}: {self.env.task} seed {seed}"
        if self.perturbation is not None:
            name += f" under {self.perturbation}"
        self.live = Episode(
            name=name,
            task=self.env.task,
            instruction=self.env.instruction,
            seed=seed,
            action_scale=self.action_scale,
            perturbations={0: self.perturbation},
        )
        self.replay, self.cursor = None, 0
        self._notify("on_episode", self.live)
        self._append(Frame(0, observation.images, observation.ee_pos, observation.state))
        return self.live

    def _append(self, frame: Frame) -> None:
        self.live.frames.append(frame)
        self._notify("on_frame", self.live, frame)

    def _notify(self, event: str, *args) -> None:
        for observer in self.observers:
            getattr(observer, event)(*args)

    def close(self) -> None:
        for env in (self.env, self._replay_env):
            if env is not None:
                env.close()
        self.env = self._replay_env = None

    # -- perturbation -------------------------------------------------------------------
    def set_perturbation(self, perturbation: Perturbation | str | None) -> Perturbation | None:
        """See the scene through ``perturbation`` (None: clean) from now on; see the module docstring.

        Goes on from the live state when neither the current nor the new perturbation changes the
        start, and restarts the live episode from its seed otherwise. Leaves replay.
        """
        perturbation = as_perturbation(perturbation)
        if perturbation == self.perturbation:
            return perturbation
        before, self.perturbation = self.perturbation, perturbation
        self.replay = None
        if not starts_alike(before, perturbation) or self.ended:
            self.reset()
            return perturbation
        state, frame = self.env.get_state(), self.live.frames[-1]
        env = self._make_env(self.live.task, perturbation)
        env.reset(self.live.seed)  # draws this episode's perturbation parameters
        observation = env.set_state(state)
        self.env.close()
        self.env, self._env_perturbation = env, perturbation
        self.loop.use_env(env, observation)
        self.live.perturbations[frame.step] = perturbation
        self.live.instruction = env.instruction
        self.live.frames[-1] = Frame(
            frame.step, observation.images, observation.ee_pos, observation.state, frame.success
        )
        self._notify("on_frame", self.live, self.live.frames[-1])
        return perturbation

    def clean_images(self) -> dict[str, np.ndarray] | None:
        """The live state drawn without the perturbation (``env.inner.render()``); None when clean or replaying."""
        if self.replay is not None or self.perturbation is None or self.perturbation.kind != "visual":
            return None
        return self.env.inner.render()

    # -- dream ---------------------------------------------------------------------------
    @property
    def can_dream(self) -> bool:
        """Whether the live environment can branch its simulator, which a dream's simulator truth needs."""
        return self.env is not None and can_branch(self.env)

    def dream(self, chunks: int = DREAM_CHUNKS) -> DreamRollout:
        """Dream ``chunks`` chunks ahead of the live episode's current frame (:func:`probes.dream.dream_rollout`).

        The policy's proposals (with the session's Euler steps) are imagined one after the other by
        the world model and executed in one branch of the live simulator, so the live episode, and
        its next decision, are exactly as they were; the flow noise is :func:`probes.dream.dream_noise`
        of the live episode's task and seed. Works while a replay is on screen (the live episode
        dreams) and after the episode ended (a branch lifts the time limit).
        """
        if not self.can_dream:
            raise ValueError(
                f"the live environment of {self.live.task} cannot branch its simulator, so a dream has no "
                "simulator truth to be compared with; expected a Meta-World task"
            )
        return dream_rollout(
            self.agent,
            self.env,
            self.loop.current_observation(),
            self.live.instruction,
            chunks=chunks,
            seed=self.live.seed or 0,
            steps=self.settings.steps,
            encoded=self.loop.current_encoding(),
        )

    # -- what the panels show -----------------------------------------------------------
    def frame_tokens(self, frame: Frame, kind: str) -> torch.Tensor:
        """Encoder features I ``(N, d_v)`` (``kind="features"``) or c_t ``(N, d)`` (``"c_t"``) of a frame.

        The live frame's features are the ones the next decision reads (encoded once, not again for display).
        """
        if kind not in TOKEN_KINDS:
            raise ValueError(f"kind must be one of {TOKEN_KINDS}, got {kind!r}")
        if self._heat is None or self._heat[0] is not frame or self._heat[1] != kind:
            live = self.replay is None and frame is self.live.frames[-1]
            encoded = self.loop.current_encoding() if live else self.agent.encode_observation(frame.observation)
            features = encoded.features
            self._heat = (frame, kind, features if kind == "features" else self.agent.current_tokens(features))
        return self._heat[2]

    def patch_scores(self, frame: Frame, kind: str) -> np.ndarray:
        """The patch norms s_p ``(views, g, g)`` of a frame's tokens (``probes.patch_norm.patch_activation``)."""
        vision = self.agent.config.vision
        return patch_activation(self.frame_tokens(frame, kind), len(vision.views), vision.grid_size)

    def heatmap(self, frame: Frame, kind: str) -> dict[str, np.ndarray]:
        """``{view: uint8 image}`` of a frame with the patch-norm map of its tokens overlaid (``probes.patch_norm``)."""
        vision = self.agent.config.vision
        return heatmap_images(frame.images, self.frame_tokens(frame, kind), vision.views, vision.grid_size)

    def update_settings(self, **changes) -> DecisionSettings:
        """New settings for the next decision; a replayed demo's decisions are recomputed with them.

        ``ValueError`` (and the settings stay as they were) for a future this agent cannot use or
        whose reference futures the run cannot provide (:func:`session_settings`).
        """
        self.settings = self._checked(session_settings(self.settings, **self._abilities, **changes))
        if self.replay is not None and self.replay.expert is not None:
            self.replay.decisions.clear()
            self.seek(self.cursor)
        return self.settings


def open_session(
    run: Path,
    task: str = "",
    seed: int = 0,
    settings: DecisionSettings | None = None,
    checkpoint: str = "",
    max_steps: int | None = None,
    observers: list[Observer] | None = None,
    device: str = "cpu",
    perturbation: Perturbation | str | None = None,
) -> Session:
    """A session on ``run``'s agent (see :func:`load_agent`) and task (see :func:`default_task`)."""
    agent = load_agent(run, checkpoint, device)
    return session_on(agent, run, task, seed, settings, max_steps, observers, perturbation)


def session_on(
    agent,
    run: Path,
    task: str = "",
    seed: int = 0,
    settings: DecisionSettings | None = None,
    max_steps: int | None = None,
    observers: list[Observer] | None = None,
    perturbation: Perturbation | str | None = None,
    query_oracle: bool = True,
) -> Session:
    """A session of ``agent`` on ``run``'s task (see :func:`default_task`), demonstrations and reference futures.

    Environments are ``make_env(task, resolution, max_steps=..., perturbation=...)``, as
    ``eva-lab eval`` makes them; ``query_oracle=False`` skips each decision's true consequence.
    """
    factory = make_env if max_steps is None else functools.partial(make_env, max_steps=max_steps)
    return Session(
        agent,
        task or default_task(run),
        seed=seed,
        settings=settings,
        demos=RunDir(Path(run)).demos,
        env_factory=factory,
        observers=observers,
        perturbation=perturbation,
        run=Path(run),
        query_oracle=query_oracle,
    )
