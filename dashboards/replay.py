"""A session's replay: stepping through a finished episode or a demonstration without re-simulating.

Replay steps through a finished episode of this session or a demonstration of the run
without re-simulating: the stored MuJoCo state is restored with ``env.set_state`` to pose the
scene, and the stored images are shown. On a demonstration the agent's decision at each
decision step is computed from the stored images (``eva_lab.loop.decide``, with the session's
settings) and drawn next to the expert's chunk, and the consequence error is measured for the
expert's prefix (the actions that were executed). A replay has no live simulator to branch, so a
demonstration's decisions read the imagination (their ``settings.future`` says ``imagined``) and
their oracle errors are None.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from dashboards.episodes import DecisionRecord, Episode, Frame, decision_chunks, expert_chunk
from eva_lab.data.demos import DemoFile
from eva_lab.envs.base import Env
from eva_lab.loop import decide


class Replaying:
    """The replay half of :class:`dashboards.session.Session` (see the module docstring).

    It reads the session's ``agent``, ``settings``, ``episodes``, ``live``, ``demos``,
    ``demo_keys``, ``_make_env``, ``_noise`` and ``_record``, and keeps ``replay`` (the episode on
    screen, None: the live one), ``cursor`` (its step) and the replay's own environment.
    """

    replay: Episode | None = None
    cursor: int = 0
    _replay_env: Env | None = None
    _replay_key: tuple | None = None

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
        self.replay = episode
        self.seek(0)
        return episode

    def _replay_scene(self, episode: Episode, step: int) -> Env:
        """The replay's environment for ``step``: the episode's task seen through the perturbation then in force."""
        perturbation = episode.perturbation_at(step)
        key = (episode.task, perturbation, episode.seed if perturbation is not None else None)
        if self._replay_env is None or self._replay_key != key:
            if self._replay_env is not None:
                self._replay_env.close()
            self._replay_env, self._replay_key = self._make_env(episode.task, perturbation), key
            if perturbation is not None:
                self._replay_env.reset(episode.seed or 0)  # draws the episode's perturbation parameters
        return self._replay_env

    def _load_demo(self, key: str) -> Episode:
        if self.demos is None:
            raise ValueError("this run has no demos.h5 to replay")
        with DemoFile(self.demos) as demos:
            demo = demos.read(key)
        if demo.states is None or demo.ee_pos is None:
            raise ValueError(
                f"demo {key!r} in {self.demos} stores no MuJoCo states or end-effector positions, "
                "so it cannot be replayed"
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
        restored = self._replay_scene(episode, frame.step).set_state(frame.state)
        if frame.images is None:
            frame.images = restored.images
        if episode.expert is not None:
            anchor = self.cursor - self.cursor % self.settings.execute
            if all(d.step != anchor for d in episode.decisions):
                episode.decisions.append(self._demo_decision(episode, anchor))
                episode.decisions.sort(key=lambda d: d.step)
        return frame

    def _demo_decision(self, episode: Episode, step: int) -> DecisionRecord:
        """The agent's decision on a stored demonstration frame, next to the expert's chunk.

        The decision's noise is the evaluation's for decision ``step`` of the demonstration's seed;
        the refiner reads the imagination (there is no live simulator to branch; module docstring).
        """
        settings, frame = replace(self.settings, future="imagined"), episode.frames[step]
        encoded = self.agent.encode_observation(frame.observation)
        noise = self._noise(episode, step)
        decision = decide(self.agent, frame.observation, episode.instruction, settings, noise, encoded)
        action = self.agent.config.action
        chunks = decision_chunks(decision)
        chunks["expert"] = expert_chunk(episode.expert, step, action.horizon, action.kind)
        taken = min(settings.execute, len(episode.expert[step : step + action.horizon]))
        later = step + taken
        observed = None
        if later < len(episode.frames):
            observed = self.agent.encode_observation(episode.frames[later].observation).features
        return self._record(decision, chunks, "expert", taken, frame, observed, settings)

    def render_all(self, episode: Episode) -> Episode:
        """``episode`` with the images of every frame, those never shown rendered from their stored states."""
        for frame in episode.frames:
            if frame.images is None:
                frame.images = self._replay_scene(episode, frame.step).set_state(frame.state).images
        return episode
