"""A session's decision step: decide at o_t, execute K actions, observe o_{t+K}, record what happened.

One :meth:`Deciding.step` is one decision of the decision loop (:class:`eva_lab.loop.DecisionLoop`,
docs/architecture.md "The decision loop"; paper Sec. 3.6): the agent proposes, imagines and refines
a chunk of H actions at o_t, the first K actions of the chosen chunk (proposal or refined) are
executed, and o_{t+K} is observed. Each frame is encoded once: the features of o_{t+K} are the
decision's observed consequence and the next decision's input. The step spends nothing on what no
one looks at:

* the oracle's true consequence (H simulator steps in a branch, their renders and an encoding) is
  taken only while ``query_oracle`` is set or the refiner reads the oracle future;
* the executed prefix's consequence (:class:`dashboards.consequence.Consequence`, one world-model
  pass) is measured at once only while ``measure_consequence`` is set, else on first request;
* only the last frame of the prefix is rendered unless an observer records every frame, and only
  the views the agent reads (the environments are built with them, :meth:`Session._make_env`).

What the agent decides is the same whichever of these is on (tests/test_dashboard_speed.py).
"""

from __future__ import annotations

import time

import torch

from dashboards.checks import can_branch
from dashboards.consequence import decision_record, measure_oracle
from dashboards.episodes import DecisionRecord, Episode, Frame, decision_chunks
from eva_lab.loop import DecisionEvent, DecisionSettings, decision_noise


class Deciding:
    """The decision-step half of :class:`dashboards.session.Session` (see the module docstring).

    It reads the session's ``agent``, ``loop``, ``env``, ``live``, ``settings``, ``observers``,
    ``replay``, ``ended``, ``_append`` and ``_notify``, and counts ``decisions_made``.
    """

    query_oracle: bool = True
    measure_consequence: bool = True
    decisions_made: int = 0

    def step(self) -> DecisionRecord | None:
        """One decision on the live episode: decide at o_t, execute K actions, observe o_{t+K}.

        Returns None (and does nothing) once the episode has ended; leaves replay first. Every
        frame is rendered while an observer records them; otherwise only the frames decisions
        read (the others keep their state and are rendered when replayed).
        """
        self.replay = None
        if self.ended:
            return None
        start, tick = self.live.frames[-1], time.perf_counter()
        self.loop.settings, self.loop.render_every_step = self.settings, bool(self.observers)
        self.loop.query_oracle = self.query_oracle and can_branch(self.env)
        event = self.loop.step()
        for frame in self._frames(event, start.step):
            self._append(frame)
        observed = self.loop.current_encoding().features  # also the next decision's input
        stepped = time.perf_counter()
        chunks = decision_chunks(event.decision)
        record = self._record(
            event.decision, chunks, self.settings.mode, len(event.executed), start, observed, self.settings
        )
        if self.measure_consequence:
            record.consequence.measure()
        if event.true_future is not None:
            measure_oracle(self.agent, record, event.decision, event.true_future)
        done = time.perf_counter()
        record.timings_ms.update(
            execute=(stepped - tick) * 1e3 - event.latency_ms, measure=(done - stepped) * 1e3, step=(done - tick) * 1e3
        )
        self.live.decisions.append(record)
        self._notify("on_decision", self.live, record)
        return record

    def _frames(self, event: DecisionEvent, first: int) -> list[Frame]:
        """The frames after each executed action; the last one always with its images."""
        frames = []
        for i, step in enumerate(event.frames):
            observation = self.loop.current_observation() if i == len(event.frames) - 1 else step.observation
            if observation is None:
                frames.append(Frame(first + i + 1, None, step.ee_pos, step.state, step.success))
            else:
                frames.append(
                    Frame(first + i + 1, observation.images, observation.ee_pos, observation.state, step.success)
                )
        return frames

    def _noise(self, episode: Episode, decision: int) -> torch.Tensor:
        """The evaluation's flow noise for this decision (``eva_lab.loop.decision_noise``)."""
        config = self.agent.config.action
        return decision_noise(episode.task, episode.seed or 0, decision, config.horizon, config.dim)

    def _record(
        self,
        decision,
        chunks,
        executed: str,
        executed_steps: int,
        start: Frame,
        observed: torch.Tensor | None,
        settings: DecisionSettings,
    ) -> DecisionRecord:
        """The next :func:`dashboards.consequence.decision_record` of this session (its index counted)."""
        record = decision_record(
            self.agent, decision, chunks, executed, executed_steps, start, observed, settings, self.decisions_made
        )
        self.decisions_made += 1
        return record
