"""The decision loop: decide -> clip -> execute the first K actions -> observe -> re-plan (paper Sec. 3.6, Alg. 2).

The one implementation of receding-horizon control (docs/architecture.md, "The decision loop").
Evaluation (``eva_lab.eval.rollout``), the dashboard and its rerun recorder (``dashboards``) all
drive a :class:`DecisionLoop`, one decision per :meth:`DecisionLoop.step`:

1. the agent decides at o_t (:func:`decide`; the flow's initial noise for decision j of the
   episode of task T started from seed s is :func:`decision_noise` (T, s, j), so every mode and
   every consumer of the loop sees the same noise, decision for decision);
2. the first K actions of the executed chunk are clipped to the environment's action bounds and
   applied one by one, stopping early when the task succeeds, the environment is done or the
   time limit is reached;
3. o_{t+K} is observed and the loop is ready for the next decision.

:class:`DecisionSettings` holds everything that changes what the loop does besides the agent,
the environment and the start; a test-time option is one field of it, and so reaches every
consumer at once. How much the loop looks at (every frame rendered for an observer that records
them, simulator states kept for a replay) is a constructor choice that never changes the
simulation: images are rendered only where the next decision reads them unless
``render_every_step`` asks for every frame.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch

from eva_lab.envs import Env, Observation
from eva_lab.futures import FUTURES, NEEDS_REFERENCES, FutureReferences, true_consequence
from eva_lab.validate import choice, flag, int_at_least, non_negative_int, optional_positive_int, positive_int

if TYPE_CHECKING:
    from eva_lab.agent import Encoded

MODES = ("proposal", "refined")
"""Which chunk a decision executes: the Stage 2 proposal or the Stage 3 refinement."""


@dataclass(frozen=True)
class DecisionSettings:
    """How each decision is made and executed (every consumer of the loop reads these).

    ``mode`` picks the executed chunk; ``execute`` is K, the executed prefix of each chunk;
    ``steps`` the Euler steps S (None: the model's own); ``rounds`` the imagine -> refine rounds;
    ``max_steps`` overrides the environment's time limit; ``refine`` also runs the refiner in
    ``proposal`` mode, so its chunk can be shown while the proposal is executed; ``future`` is the
    future the refiner reads (``eva_lab.futures.FUTURES``: ``imagined``, the paper's, or one of the
    Verify step's interventions, which need one round of a refiner with a future branch).
    """

    mode: str = "refined"
    execute: int = 8
    steps: int | None = None
    rounds: int = 1
    max_steps: int | None = None
    refine: bool = False
    future: str = "imagined"

    def __post_init__(self) -> None:
        choice("mode", self.mode, MODES)
        positive_int("execute", self.execute)
        positive_int("rounds", self.rounds)
        if self.steps is not None:
            int_at_least("steps", self.steps, 0, "None (the model's own) or an integer >= 0")
        optional_positive_int("max_steps", self.max_steps, "the environment's limit")
        flag("refine", self.refine)
        choice("future", self.future, FUTURES)
        if self.future != "imagined" and not (self.refines and self.rounds == 1):
            raise ValueError(
                f"future={self.future!r} replaces the refiner's future input: it needs one round (rounds=1, got "
                f"{self.rounds}) of a refinement (mode='refined' or refine=True, got mode={self.mode!r})"
            )
        if self.rounds > 1 and not self.refines:
            raise ValueError(
                f"rounds={self.rounds} imagine-refine rounds need mode='refined' or refine=True, got mode={self.mode!r}"
            )

    @property
    def refines(self) -> bool:
        """Whether the refiner runs: in ``refined`` mode, or in ``proposal`` mode with ``refine``."""
        return self.mode == "refined" or self.refine


class Agent(Protocol):
    """What the loop needs from a policy (:class:`eva_lab.agent.EvaAgent` is one)."""

    @property
    def horizon(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    def decide(
        self,
        observation: Observation,
        instruction: str,
        mode: str,
        steps: int | None,
        rounds: int,
        noise: torch.Tensor | None,
        refine: bool,
        encoded: Encoded | None,
        future: Any = None,
    ) -> Any:
        """A decision whose ``.actions`` is the raw ``(H, d_a)`` chunk and ``.timings_ms`` its phases.

        ``future`` (``eva_lab.agent.SubstituteFuture``) substitutes the refiner's future input; the
        decision then also has ``.proposal_actions``, ``.refinement_size`` and ``.substitution_change``.
        """

    def encode_observation(self, observation: Observation) -> Encoded:
        """Features of one observation (only :meth:`DecisionLoop.current_encoding` asks for them)."""


@dataclass(frozen=True)
class StepFrame:
    """What followed one executed action.

    ``observation`` is the next observation where it was rendered, else None; ``ee_pos`` and
    ``state`` are the end-effector position and the simulator state of an unrendered step when
    the loop keeps states (they are in ``observation`` otherwise).
    """

    observation: Observation | None
    success: bool
    done: bool
    ee_pos: np.ndarray | None = None
    state: np.ndarray | None = None


@dataclass
class DecisionEvent:
    """One decision and its executed prefix (what eval's observer and the dashboard see).

    ``observation`` is o_t the decision was made from; ``executed`` the k <= K clipped raw
    actions actually applied, ``frames`` what followed each of them and :attr:`observations`
    the rendered o_{t+1}, ..., o_{t+k}. Compare an imagination with the observation after the
    last executed action only for the chunk truncated to k (docs/architecture.md, "Horizon of
    an imagination"). ``latency_ms`` is the decision's wall time (encode + model, and the oracle's
    simulation when the refiner read it). ``true_consequence`` and ``true_future`` are o_{t+H} after
    the proposal's whole chunk in a branch of the simulator and its features ``(N, d_v)``: set when
    the refiner read them (``future="oracle"``) or the loop was asked to query the oracle.
    """

    task: str
    seed: int
    index: int
    t: int
    observation: Observation
    decision: Any
    noise: torch.Tensor
    executed: np.ndarray
    frames: list[StepFrame]
    success: bool
    done: bool
    latency_ms: float
    true_consequence: Observation | None = None
    true_future: torch.Tensor | None = None

    @property
    def observations(self) -> list[Observation]:
        """The rendered observations after the executed actions, in order."""
        return [frame.observation for frame in self.frames if frame.observation is not None]


def noise_seed(task: str, seed: int, decision: int) -> int:
    """The generator seed of decision ``decision`` of the episode of ``task`` started from ``seed``.

    A stable hash (not Python's salted ``hash``), so every process and every mode agrees.
    """
    digest = hashlib.sha256(f"{task}|{seed}|{decision}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


def decision_noise(task: str, seed: int, decision: int, horizon: int, action_dim: int) -> torch.Tensor:
    """The flow's initial sample x_1 ~ N(0, I) for one decision, ``(1, H, d_a)`` float32."""
    generator = torch.Generator().manual_seed(noise_seed(task, seed, decision))
    return torch.randn((1, horizon, action_dim), generator=generator)


def decide(
    agent: Agent,
    observation: Observation,
    instruction: str,
    settings: DecisionSettings,
    noise: torch.Tensor,
    encoded: Encoded | None = None,
    future: Any = None,
) -> Any:
    """The agent's decision at ``observation`` under ``settings`` (the loop's, and a replayed demo's).

    ``future`` is the refiner's substitute future input (:meth:`DecisionLoop.step` builds it from
    ``settings.future``); ``None`` lets the refiner read the imagination.
    """
    return agent.decide(
        observation,
        instruction,
        mode=settings.mode,
        steps=settings.steps,
        rounds=settings.rounds,
        noise=noise,
        refine=settings.refine,
        encoded=encoded,
        future=future,
    )


class DecisionLoop:
    """Receding-horizon control of one environment by one agent, stepped one decision at a time.

    ``loop.reset(seed)`` starts an episode; each ``loop.step()`` makes one decision, executes its
    prefix and returns the :class:`DecisionEvent`; ``loop.finished`` says when the episode is
    over (success, done, or ``t`` at the time limit). ``render_every_step`` renders every frame
    (for an observer that records them), or with ``render_stride`` N every N-th (step t with t % N == 0,
    besides the frames the decisions read); ``keep_states`` records the state of unrendered frames.
    :attr:`settings` may change between decisions. ``references`` are the futures the ``mean`` and
    ``shuffled`` interventions read (``eva_lab.futures.reference_futures``); ``query_oracle`` computes
    every decision's true consequence (:attr:`DecisionEvent.true_future`) even when the refiner does
    not read it, in a branch of the simulator that leaves the episode as it was.
    """

    def __init__(
        self,
        agent: Agent,
        env: Env,
        settings: DecisionSettings,
        *,
        render_every_step: bool = False,
        render_stride: int = 1,
        keep_states: bool = False,
        references: FutureReferences | None = None,
        query_oracle: bool = False,
    ) -> None:
        self.agent, self.env = agent, env
        self.render_every_step, self.keep_states = render_every_step, keep_states
        self.render_stride = positive_int("render_stride", render_stride)
        if references is not None and not isinstance(references, FutureReferences):
            raise ValueError(f"references must be eva_lab.futures.FutureReferences or None, got {references!r}")
        self.references, self.query_oracle = references, flag("query_oracle", query_oracle)
        self.settings = settings
        self.seed: int | None = None
        self.t = self.decisions = 0
        self.success = self.done = False
        self._observation: Observation | None = None
        self._encoding: Encoded | None = None

    @property
    def settings(self) -> DecisionSettings:
        return self._settings

    @settings.setter
    def settings(self, settings: DecisionSettings) -> None:
        if not isinstance(settings, DecisionSettings):
            raise ValueError(f"settings must be a DecisionSettings, got {type(settings).__name__}")
        if settings.execute > self.agent.horizon:
            raise ValueError(
                f"execute K={settings.execute} exceeds the chunk horizon H={self.agent.horizon}; expected 1 <= K <= H"
            )
        if settings.future in NEEDS_REFERENCES and self.references is None:
            raise ValueError(
                f"future={settings.future!r} reads the run's reference futures; build the loop with "
                "references=eva_lab.futures.reference_futures(run_dir, agent)"
            )
        self._settings = settings

    @property
    def limit(self) -> int:
        """The episode's time limit: ``settings.max_steps``, else the environment's."""
        return self.settings.max_steps if self.settings.max_steps is not None else self.env.max_steps

    @property
    def finished(self) -> bool:
        return self.success or self.done or self.t >= self.limit

    def reset(self, seed: int) -> Observation:
        """Start the episode from the seeded start ``seed``; returns o_0."""
        non_negative_int("seed", seed)
        self._observation = self.env.reset(seed)
        self.seed, self._encoding = seed, None
        self.t = self.decisions = 0
        self.success = self.done = False
        return self._observation

    def use_env(self, env: Env, observation: Observation | None = None) -> None:
        """Go on with the episode in ``env`` (e.g. the same scene seen through a perturbation).

        ``env`` must already hold the state the episode is in; the time step, the decision count
        and the seed (and so the flow noise of the next decisions) carry on. The cached
        observation and encoding are dropped, so the next decision observes ``env`` (or decides
        on ``observation``, when given: ``env``'s observation of that state).
        """
        if self.seed is None:
            raise RuntimeError("the decision loop has no episode; call reset(seed) first")
        self.env, self._observation, self._encoding = env, observation, None

    def current_observation(self) -> Observation:
        """The observation now (o_t before a decision, o_{t+k} after one), rendered on first request."""
        if self._observation is None:
            self._observation = self.env.observe()
        return self._observation

    def current_encoding(self) -> Encoded:
        """The agent's features of :meth:`current_observation`, encoded once and reused by the next decision."""
        if self._encoding is None:
            self._encoding = self.agent.encode_observation(self.current_observation())
        return self._encoding

    def step(self) -> DecisionEvent:
        """One decision at o_t, its first K clipped actions executed, o_{t+k} observed."""
        if self.seed is None:
            raise RuntimeError("the decision loop has no episode; call reset(seed) first")
        if self.finished:
            raise RuntimeError(f"the episode ended at t={self.t}; call reset(seed) to start another")
        observation, t, index = self.current_observation(), self.t, self.decisions
        noise = decision_noise(self.env.task, self.seed, index, self.agent.horizon, self.agent.action_dim)
        oracle: dict[str, Any] = {}
        tic = time.perf_counter()
        future = self._substitute(index, oracle)
        decision = decide(self.agent, observation, self.env.instruction, self.settings, noise, self._encoding, future)
        latency_ms = (time.perf_counter() - tic) * 1000.0
        if self.query_oracle and not oracle:
            self._oracle(decision.proposal_actions, oracle)
        low, high = self.env.action_bounds
        chunk = np.clip(np.asarray(decision.actions)[: self.settings.execute], low, high)
        frames = self._execute(chunk)
        self.decisions += 1
        return DecisionEvent(
            task=self.env.task,
            seed=self.seed,
            index=index,
            t=t,
            observation=observation,
            decision=decision,
            noise=noise,
            executed=chunk[: len(frames)],
            frames=frames,
            success=self.success,
            done=self.done,
            latency_ms=latency_ms,
            true_consequence=oracle.get("observation"),
            true_future=oracle.get("features"),
        )

    def _substitute(self, index: int, oracle: dict[str, Any]) -> Any:
        """The substitute future of ``settings.future`` (None: the imagination); an oracle's lands in ``oracle``."""
        future = self.settings.future
        if future == "imagined":
            return None
        if future == "oracle":
            return lambda proposal, imagined, features: self._oracle(proposal, oracle)
        if future == "current":
            return lambda proposal, imagined, features: features
        if future == "mean":
            return lambda proposal, imagined, features: self.references.mean
        key = noise_seed(self.env.task, self.seed, index)
        return lambda proposal, imagined, features: self.references.shuffled(key)

    def _oracle(self, proposal: np.ndarray, into: dict[str, Any]) -> torch.Tensor:
        """Features of the proposal's true consequence o_{t+H}, from a branch of the simulator (kept in ``into``)."""
        observation = true_consequence(self.env, proposal)
        into.update(observation=observation, features=self.agent.encode_observation(observation).features)
        return into["features"]

    def _execute(self, chunk: np.ndarray) -> list[StepFrame]:
        """Apply the clipped actions until the prefix is done or the episode ends."""
        frames = []
        for i, action in enumerate(chunk):
            last = i == len(chunk) - 1 or self.t + 1 >= self.limit  # the next decision reads these images
            filmed = self.render_every_step and (self.t + 1) % self.render_stride == 0
            step = self.env.step(action, observe=filmed or last)
            self.t += 1
            self.success, self.done = bool(step.success), bool(step.done)
            observation = step.observation
            if observation is None and self.render_every_step and self.finished:
                observation = self.env.observe()  # an observer sees the episode's last frame, filmed or not
            self._observation, self._encoding = observation, None
            frames.append(self._frame(observation))
            if self.finished:
                break
        return frames

    def _frame(self, observation: Observation | None) -> StepFrame:
        if observation is None and self.keep_states:
            ee_pos, state = np.array(self.env.ee_pos, dtype=np.float64), self.env.get_state()
            return StepFrame(None, self.success, self.done, ee_pos, state)
        return StepFrame(observation, self.success, self.done)
