"""The rollout every browser tab watches: one environment, one agent, the decisions and the history.

A :class:`Session` steps a MuJoCo task by whole decisions (paper Sec. 3.6, receding-horizon
execution): the agent proposes, imagines and refines a chunk of H actions at o_t, the first K
actions of the chosen chunk (proposal or refined) are executed, and o_{t+K} is observed; the
episode ends at success or at the time limit. As in ``eva_lab.eval.rollout``, decision j of the
episode started from seed s draws its flow noise from (task, s, j), so the episode started
from ``eval_seed(i)`` replays evaluation episode i (up to floating-point differences between
torch thread counts). After
each decision the session measures what the dashboard plots (paper Sec. 5, "compare its
imagined consequence with the observed outcome"):

* ``refinement_size`` -- ||a_refined - a_proposal||_2 over the whole chunk, in the normalised
  action space the model works in;
* ``consequence_error`` -- the mean squared difference between the world model's imagination
  of the *executed prefix* (the chunk's first K actions, the rest padded with the stationary
  action exactly as in Stage 1) and the encoder features actually observed K steps later. A
  t+H imagination is never compared with a t+K observation (docs/architecture.md, "Horizon of an
  imagination"); ``persistence_error`` is the same distance for "nothing moves" (I_t itself),
  the baseline an imagination has to beat.

Replay steps through a finished episode of this session or a demonstration of the run
without re-simulating: the stored MuJoCo state is restored with ``env.set_state`` to pose the
scene, and the stored images are shown. On a demonstration the agent's decision at each
decision step is computed from the stored images and drawn next to the expert's chunk, and the
consequence error is measured for the expert's prefix (the actions that were executed).

A session is not thread-safe, and its environments' offscreen GL contexts belong to the thread
that created them: the dashboard makes every call on one worker thread.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
import torch

from eva_lab.data.demos import DemoFile
from eva_lab.envs import Observation
from eva_lab.envs.base import Env, make_env
from eva_lab.eval.rollout import decision_noise

Execute = Literal["refined", "proposal"]

METAWORLD_ACTION_SCALE = 1.0 / 100.0
"""Meta-World moves the end-effector mocap by ``action[:3] * action_scale`` per step."""

MAX_EPISODES = 5
"""Finished episodes kept for replay (images make an episode tens of megabytes)."""

COLORS: dict[str, tuple[int, int, int]] = {
    "proposal": (59, 130, 246),
    "refined": (234, 88, 12),
    "expert": (22, 163, 74),
    "path": (71, 85, 105),
}
"""Colours of the chunks' end-effector paths and of the path so far (dashboard and recording)."""


@dataclass(frozen=True)
class Settings:
    """How the next decision is made and executed (the dashboard's policy controls)."""

    k: int = 8
    """Execution prefix K: actions of each chunk executed before the next decision."""
    steps: int | None = None
    """Euler steps S of the proposal (None: the run's config)."""
    execute: Execute = "refined"
    """Which chunk the robot executes: the Stage 3 refinement or the Stage 2 proposal."""
    rounds: int = 1
    """Imagine -> refine rounds (paper Sec. 5, iterative imagination-refinement)."""

    def __post_init__(self) -> None:
        if self.k < 1:
            raise ValueError(f"execution prefix K must be >= 1, got {self.k}")
        if self.steps is not None and self.steps < 0:
            raise ValueError(f"Euler steps S must be >= 0, got {self.steps}")
        if self.execute not in ("refined", "proposal"):
            raise ValueError(f"execute must be 'refined' or 'proposal', got {self.execute!r}")
        if self.rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {self.rounds}")


@dataclass
class Frame:
    """One observed step of an episode."""

    step: int
    images: dict[str, np.ndarray] | None
    """None for a step between decisions that has not been shown yet (rendered on replay)."""
    ee_pos: np.ndarray
    state: np.ndarray
    success: bool = False


@dataclass
class DecisionRecord:
    """One decision, its chunks in raw action units and what was measured after executing it.

    ``chunks`` maps ``"proposal"``, ``"refined"`` (when a refiner ran) and ``"expert"`` (on
    a demonstration) to ``(H, d_a)`` raw chunks; ``executed`` names the one whose first
    ``executed_steps`` actions were executed. ``imagined`` holds the world model's features
    ``(N, d_v)`` for each chunk truncated to that prefix, ``features`` and ``observed`` the
    encoder features of the frame decided on and of the frame the prefix led to (None at the
    end of a demonstration).
    """

    index: int
    step: int
    ee_start: np.ndarray
    chunks: dict[str, np.ndarray]
    executed: str
    executed_steps: int
    features: torch.Tensor
    imagined: dict[str, torch.Tensor]
    observed: torch.Tensor | None
    refinement_size: float | None
    consequence_error: float | None
    persistence_error: float | None
    timings_ms: dict[str, float]
    settings: Settings


@dataclass
class Episode:
    """The frames of one episode and the decisions made along it (``expert``: a demo's actions).

    ``action_scale`` converts the first three action components to end-effector metres.
    """

    name: str
    task: str
    instruction: str
    seed: int | None
    action_scale: float = METAWORLD_ACTION_SCALE
    frames: list[Frame] = field(default_factory=list)
    decisions: list[DecisionRecord] = field(default_factory=list)
    expert: np.ndarray | None = None

    def decision_at(self, step: int) -> DecisionRecord | None:
        """The decision in force at ``step``: the last one made at or before it."""
        made = [d for d in self.decisions if d.step <= step]
        return made[-1] if made else None


class Observer(Protocol):
    """Receives what a session does (the rerun recorder is one)."""

    def on_episode(self, episode: Episode) -> None: ...

    def on_frame(self, episode: Episode, frame: Frame) -> None: ...

    def on_decision(self, episode: Episode, record: DecisionRecord) -> None: ...

    def close(self) -> object: ...


def ee_path(start: np.ndarray, actions: np.ndarray, scale: float = METAWORLD_ACTION_SCALE) -> np.ndarray:
    """``(H + 1, 3)`` end-effector positions a raw delta chunk commands from ``start``.

    Each action's first three components are clipped to [-1, 1] (as the environment does) and
    move the end effector by ``scale`` times themselves.
    """
    deltas = np.clip(np.asarray(actions, dtype=np.float64)[:, :3], -1.0, 1.0) * scale
    return np.concatenate([np.asarray(start, dtype=np.float64)[None], start + np.cumsum(deltas, axis=0)], axis=0)


def prefix_chunk(normalizer, kind: str, chunk: np.ndarray, keep: int) -> torch.Tensor:
    """A raw ``(H, d_a)`` chunk truncated to its first ``keep`` actions, padded and normalised as in Stage 1."""
    raw = np.asarray(chunk, dtype=np.float32)
    normalised = normalizer.normalize(raw).copy()
    normalised[keep:] = normalizer.stationary(kind, raw[keep - 1])
    return torch.from_numpy(normalised)


def mse(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a.float() - b.float()) ** 2).mean())


class Session:
    """One live rollout (or replay) shared by every viewer; see the module docstring."""

    def __init__(
        self,
        agent,
        task: str,
        seed: int = 0,
        settings: Settings = Settings(),
        demos: Path | None = None,
        env_factory: Callable[..., Env] = make_env,
        observers: list[Observer] | None = None,
    ) -> None:
        self.agent = agent
        self.settings = settings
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
        self._replay_env: Env | None = None
        self._features: tuple[torch.Tensor, float] | None = None
        self.episodes: list[Episode] = []
        self.live: Episode | None = None
        self.replay: Episode | None = None
        self.cursor = 0
        self.ended = False
        self.reset(task, seed)

    # -- environment and episodes --------------------------------------------------------
    @property
    def can_refine(self) -> bool:
        return self.agent.model.refiner is not None

    @property
    def action_scale(self) -> float:
        return float(getattr(self.env, "action_scale", METAWORLD_ACTION_SCALE))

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

    def _make_env(self, task: str) -> Env:
        return self._env_factory(task, resolution=self.agent.config.vision.resolution)

    def _use_task(self, task: str) -> None:
        if self.env is None or task not in (self.env.task, self.env.task.removesuffix("-v3")):
            if self.env is not None:
                self.env.close()
            self.env = self._make_env(task)

    def reset(self, task: str | None = None, seed: int | None = None) -> Episode:
        """Start a live episode (same task and seed as the current one where not given)."""
        task = task or self.env.task
        seed = self.live.seed if seed is None else seed
        self._use_task(task)
        observation = self.env.reset(seed)
        if self.live is not None and self.live.frames:
            self.episodes = (self.episodes + [self.live])[-MAX_EPISODES:]
        self._episodes_started += 1
        name = f"episode {self._episodes_started}: {self.env.task} seed {seed}"
        self.live = Episode(
            name=name, task=self.env.task, instruction=self.env.instruction, seed=seed, action_scale=self.action_scale
        )
        self.replay, self.cursor, self.ended = None, 0, False
        self._features = None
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

    # -- one decision -------------------------------------------------------------------
    def _encode(self, frame: Frame) -> tuple[torch.Tensor, float]:
        """Encoder features I ``(N, d_v)`` of a frame, and the milliseconds it took."""
        start = time.perf_counter()
        features = self.agent.encode([Observation(images=frame.images, ee_pos=frame.ee_pos, state=frame.state)])[
            0
        ].cpu()
        return features, (time.perf_counter() - start) * 1e3

    def _decide(self, features: torch.Tensor, instruction: str, settings: Settings, noise: torch.Tensor):
        """The model's decision on features I_t from flow noise ``noise``, and its chunks in raw action units.

        The same computation as ``EvaAgent.decide`` on already-encoded features: the features
        of o_{t+K} measure the previous decision's consequence and are this decision's input,
        so each frame is encoded once. A refiner, when there is one, always runs, so the
        refined chunk can be shown while the proposal is executed.
        """
        agent = self.agent
        tokens = agent.instruction_tokens(instruction)[None]
        mask = torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device)
        mode = "refined" if self.can_refine else "proposal"
        rounds = settings.rounds if self.can_refine else 1
        with torch.no_grad():
            decision = agent.model.act(
                features[None].to(agent.device),
                tokens,
                mask,
                steps=settings.steps,
                rounds=rounds,
                mode=mode,
                noise=noise.to(agent.device),
            )
        raw = lambda chunk: agent.normalizer.unnormalize(chunk[0].float().cpu().numpy()).astype(np.float32)
        chunks = {"proposal": raw(decision.proposal)}
        if decision.refined is not None:
            chunks["refined"] = raw(decision.executed)
        return decision, chunks

    def _noise(self, episode: Episode, decision: int) -> torch.Tensor:
        """The evaluation's flow noise for this decision (``eva_lab.eval.rollout.decision_noise``).

        A live episode from ``eval_seed(i)`` therefore starts like evaluation episode i.
        """
        config = self.agent.config.action
        return decision_noise(episode.task, episode.seed or 0, decision, config.horizon, config.dim)

    def _measure(self, features: torch.Tensor, chunks: dict[str, np.ndarray], keep: int) -> dict[str, torch.Tensor]:
        """World-model features imagined for each chunk truncated to ``keep`` actions."""
        model, config = self.agent.model, self.agent.config
        names = list(chunks)
        prefixes = torch.stack(
            [prefix_chunk(self.agent.normalizer, config.action.kind, chunks[name], keep) for name in names]
        ).to(self.agent.device)
        with torch.no_grad():
            state = model.imaginer.encode_current(features[None].to(self.agent.device)).repeat_interleave(len(names))
            futures = model.imaginer.imagine(state, prefixes).cpu()
        return dict(zip(names, futures))

    def _record(
        self,
        decision,
        features,
        chunks,
        executed: str,
        executed_steps: int,
        step: int,
        ee_start,
        observed,
        settings,
        encode_ms: float,
    ) -> DecisionRecord:
        imagined = self._measure(features, chunks, executed_steps) if executed_steps > 0 else {}
        refinement = None
        if decision.refined is not None:
            refinement = float(torch.linalg.vector_norm((decision.refined - decision.proposal).float()))
        consequence = persistence = None
        if observed is not None and executed in imagined:
            consequence = mse(imagined[executed], observed)
            persistence = mse(features, observed)
        record = DecisionRecord(
            index=self.decisions_made,
            step=step,
            ee_start=np.asarray(ee_start, dtype=np.float64),
            chunks=chunks,
            executed=executed,
            executed_steps=executed_steps,
            features=features,
            imagined=imagined,
            observed=observed,
            refinement_size=refinement,
            consequence_error=consequence,
            persistence_error=persistence,
            timings_ms={**decision.timings_ms, "encode": encode_ms},
            settings=settings,
        )
        self.decisions_made += 1
        return record

    def step(self) -> DecisionRecord | None:
        """One decision on the live episode: decide at o_t, execute K actions, observe o_{t+K}.

        Returns None (and does nothing) once the episode has ended; leaves replay first.
        """
        self.replay = None
        if self.ended:
            return None
        settings, start = self.settings, self.live.frames[-1]
        if self._features is None:
            self._features = self._encode(start)
        features, encode_ms = self._features
        decision, chunks = self._decide(
            features, self.live.instruction, settings, self._noise(self.live, len(self.live.decisions))
        )
        executed = settings.execute if settings.execute in chunks else "proposal"
        low, high = self.env.action_bounds
        taken = 0
        chunk = chunks[executed][: settings.k]
        for i, action in enumerate(chunk):
            # Images are rendered where the next decision reads them (or for an observer that
            # records every frame); the frames between keep their state and are re-rendered
            # on demand when replayed.
            render = bool(self.observers) or i == len(chunk) - 1
            observation, success, done = self.env.step(np.clip(action, low, high), observe=render)
            taken += 1
            if observation is None and (success or done):
                observation = self.env.observe()
            if observation is None:
                frame = Frame(
                    start.step + taken, None, np.array(self.env.ee_pos, dtype=np.float64), self.env.get_state(), success
                )
            else:
                frame = Frame(start.step + taken, observation.images, observation.ee_pos, observation.state, success)
            self._append(frame)
            if success or done:
                self.ended = True
                break
        self._features = self._encode(self.live.frames[-1])
        record = self._record(
            decision,
            features,
            chunks,
            executed,
            taken,
            start.step,
            start.ee_pos,
            self._features[0],
            settings,
            encode_ms,
        )
        self.live.decisions.append(record)
        self._notify("on_decision", self.live, record)
        return record

    # -- replay -------------------------------------------------------------------------
    def replay_sources(self) -> list[str]:
        """Names :meth:`start_replay` accepts: finished and live episodes, then ``demo:<key>``."""
        names = [episode.name for episode in [*self.episodes, self.live] if len(episode.frames) > 1]
        return names + [f"demo:{key}" for key in self.demo_keys]

    def start_replay(self, source: str) -> Episode:
        """Replay a source from :meth:`replay_sources`, at its first step."""
        if source.startswith("demo:"):
            episode = self._load_demo(source.removeprefix("demo:"))
        else:
            matches = [e for e in [*self.episodes, self.live] if e.name == source]
            if not matches:
                raise ValueError(f"no episode named {source!r}; expected one of {self.replay_sources()}")
            episode = matches[0]
        if self._replay_env is None or self._replay_env.task != episode.task:
            if self._replay_env is not None:
                self._replay_env.close()
            self._replay_env = self._make_env(episode.task)
        self.replay = episode
        self.seek(0)
        return episode

    def _load_demo(self, key: str) -> Episode:
        if self.demos is None:
            raise ValueError("this run has no demos.h5 to replay")
        with DemoFile(self.demos) as demos:
            demo = demos.read(key)
        if demo.states is None or demo.ee_pos is None:
            raise ValueError(
                f"demo {key!r} in {self.demos} stores no MuJoCo states or end-effector positions, so it cannot be replayed"
            )
        views = list(demo.images)
        frames = [
            Frame(
                t,
                {view: demo.images[view][t] for view in views},
                np.asarray(demo.ee_pos[t]),
                np.asarray(demo.states[t]),
            )
            for t in range(len(demo.actions))
        ]
        return Episode(
            name=f"demo:{key}",
            task=demo.task,
            instruction=demo.instruction,
            seed=demo.seed,
            frames=frames,
            expert=np.asarray(demo.actions, dtype=np.float32),
        )

    def seek(self, step: int) -> Frame:
        """Show step ``step`` of the replayed episode: restore its state for the scene, keep its images."""
        if self.replay is None:
            raise RuntimeError("seek needs a replay; call start_replay(source) first")
        episode = self.replay
        self.cursor = int(np.clip(step, 0, len(episode.frames) - 1))
        frame = episode.frames[self.cursor]
        restored = self._replay_env.set_state(frame.state)
        if frame.images is None:
            frame.images = restored.images
        if episode.expert is not None:
            anchor = self.cursor - self.cursor % self.settings.k
            if all(d.step != anchor for d in episode.decisions):
                episode.decisions.append(self._demo_decision(episode, anchor))
                episode.decisions.sort(key=lambda d: d.step)
        return frame

    def _demo_decision(self, episode: Episode, step: int) -> DecisionRecord:
        """The agent's decision on a stored demonstration frame, next to the expert's chunk."""
        settings = self.settings
        frame = episode.frames[step]
        features, encode_ms = self._encode(frame)
        decision, chunks = self._decide(features, episode.instruction, settings, self._noise(episode, step))
        horizon = self.agent.config.action.horizon
        expert = episode.expert[step : step + horizon]
        taken = min(settings.k, len(expert))
        stationary = expert[-1:] if self.agent.config.action.kind == "absolute" else np.zeros_like(expert[-1:])
        chunks["expert"] = np.concatenate(
            [expert, np.repeat(stationary, horizon - len(expert), axis=0)]
        )  # past the episode's end
        later = step + taken
        observed = self._encode(episode.frames[later])[0] if later < len(episode.frames) else None
        return self._record(
            decision, features, chunks, "expert", taken, step, frame.ee_pos, observed, settings, encode_ms
        )

    def frame_tokens(self, frame: Frame, kind: str) -> np.ndarray:
        """Encoder features I ``(N, d_v)`` (``kind="features"``) or c_t ``(N, d)`` (``"c_t"``) of a frame."""
        if kind not in ("features", "c_t"):
            raise ValueError(f"kind must be 'features' or 'c_t', got {kind!r}")
        features = self._encode(frame)[0]
        if kind == "features":
            return features.numpy()
        with torch.no_grad():
            return (
                self.agent.model.world_model.encode_current(features[None].to(self.agent.device)).c_t[0].cpu().numpy()
            )

    def update_settings(self, **changes) -> Settings:
        """New settings for the next decision; a replayed demo's decisions are recomputed with them."""
        self.settings = replace(self.settings, **changes)
        if self.replay is not None and self.replay.expert is not None:
            self.replay.decisions.clear()
            self.seek(self.cursor)
        return self.settings


def checkpoint_name(run: Path, checkpoint: str = "") -> str:
    """``checkpoint`` if given, else ``stage3`` when the run has one, else ``stage2``."""
    from eva_lab.run import RunDir

    if checkpoint:
        return checkpoint
    rundir = RunDir(Path(run))
    for name in ("stage3", "stage2"):
        if rundir.checkpoint(name).exists():
            return name
    raise ValueError(
        f"run {run} has no stage3 or stage2 checkpoint in {rundir.checkpoints}; train one with `eva-lab train --run {run} --stage 2` (and 3)"
    )


def default_task(run: Path) -> str:
    """The task of the run's first demonstration, else ``reach-v3``."""
    demos = Path(run) / "demos.h5"
    if demos.is_file():
        with DemoFile(demos) as file:
            keys = file.keys()
            if keys:
                return file.read(keys[0], images=False).task
    return "reach-v3"


def open_session(
    run: Path,
    task: str = "",
    seed: int = 0,
    settings: Settings = Settings(),
    checkpoint: str = "",
    max_steps: int | None = None,
    observers: list[Observer] | None = None,
) -> Session:
    """A session on ``run``'s agent (see :func:`checkpoint_name`) and task (see :func:`default_task`)."""
    from eva_lab.agent import EvaAgent

    agent = EvaAgent.from_run(run, checkpoint=checkpoint_name(run, checkpoint))
    factory = make_env if max_steps is None else functools.partial(make_env, max_steps=max_steps)
    return Session(
        agent,
        task or default_task(run),
        seed=seed,
        settings=settings,
        demos=Path(run) / "demos.h5",
        env_factory=factory,
        observers=observers,
    )
