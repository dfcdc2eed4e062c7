"""DAgger's mixture in the one decision loop: the expert's label at every decision, the seeded draw that
executes it, and one on-policy episode with every frame kept.

Mixing rule (DAgger; Ross, Gordon and Bagnell 2011). DAgger's round i executes the mixture
pi_i = beta_i pi* + (1 - beta_i) pi_hat_i of the expert pi* and the learned policy pi_hat_i and
labels every visited state with the expert's action. Here the mixture is drawn per decision of the
one decision loop (:class:`eva_lab.loop.DecisionLoop`, wrapped around the run's agent by
:class:`MixingAgent`):

1. the checkpoint decides at o_t with the loop's own flow noise (:func:`eva_lab.loop.decision_noise`);
   ``stage3`` checkpoints decide their refined chunk, ``stage2`` ones their proposal;
2. the scripted expert's raw H-chunk from that very state is computed in a branch of the simulator
   (:func:`eva_lab.envs.metaworld_env.expert_chunk`), which leaves the episode as it was, bit for bit;
3. with probability beta -- :func:`mixing_draw`, seeded by (task, seed, decision) under a tag of its
   own, so independent of the flow noise -- the decision executes the expert's chunk, else the
   policy's; the loop executes its first K actions, clipped, and decides again.

With DAgger's schedule beta_i = p^i and p = 0.5, the first round after training on demonstrations
(i = 1) is the default beta = 0.5; beta = 0 is the pure policy (the episode is then the plain
decision loop's, bit for bit) and beta = 1 the expert alone. The scripted expert reads nothing but
the state, so executing its label chunk *is* the expert acting for K steps.

Beyond the paper (Method, "Stage 3: Imagined-Interaction Action Refiner" trains on demonstration
frames); :mod:`eva_lab.data.onpolicy` collects these episodes into ``RUN/onpolicy/``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from eva_lab.data.demos import Demo
from eva_lab.data.labels import DecisionLabels
from eva_lab.envs.base import Observation
from eva_lab.envs.metaworld_env import MetaWorldEnv, expert_chunk
from eva_lab.loop import Agent, DecisionEvent, DecisionLoop, DecisionSettings
from eva_lab.validate import non_negative_int, probability

MIXING_TAG = "dagger-mix"
"""Tag of :func:`mixing_draw`'s hash, so its draws are independent of the flow noise's (``eva_lab.loop.noise_seed``)."""


def mixing_draw(task: str, seed: int, decision: int) -> float:
    """The uniform [0, 1) draw that decides whether decision ``decision`` of the episode (``task``, ``seed``)
    executes the expert's chunk (when it is below beta); a stable hash, the same in every process."""
    digest = hashlib.sha256(f"{MIXING_TAG}|{task}|{seed}|{decision}".encode()).digest()
    return int.from_bytes(digest[:8], "little") / 2.0**64


@dataclass(frozen=True)
class MixedDecision:
    """One decision of the mixture: the policy's own decision, the expert's label and what is executed.

    ``actions`` (raw ``(H, d_a)``) is the expert's chunk ``expert_actions`` when ``executed_expert``,
    else the policy's chunk ``policy.actions``.
    """

    policy: Any
    actions: np.ndarray
    expert_actions: np.ndarray
    executed_expert: bool

    @property
    def timings_ms(self) -> dict[str, float]:
        """The policy's per-phase timings (the loop's latency includes the expert's labelling)."""
        return self.policy.timings_ms


class MixingAgent:
    """The decision loop's :class:`~eva_lab.loop.Agent` for DAgger's mixture (module docstring, steps 1-3).

    Wraps ``agent`` and labels the states of ``env``, the environment the loop drives; call
    :meth:`begin` with the start seed right after the loop's ``reset``, so the mixing draws are the
    episode's own.
    """

    def __init__(self, agent: Agent, env: MetaWorldEnv, beta: float) -> None:
        self.agent, self.env, self.beta = agent, env, probability("beta", beta)
        self._seed: int | None = None
        self._decision = 0

    @property
    def horizon(self) -> int:
        return self.agent.horizon

    @property
    def action_dim(self) -> int:
        return self.agent.action_dim

    def begin(self, seed: int) -> None:
        """Start the mixing draws of the episode started from ``seed``."""
        self._seed, self._decision = non_negative_int("seed", seed), 0

    def decide(
        self,
        observation: Observation,
        instruction: str,
        mode: str,
        steps: int | None,
        rounds: int,
        noise: torch.Tensor | None,
        refine: bool,
        encoded: Any,
        future: Any = None,
    ) -> MixedDecision:
        """The wrapped agent's decision (same noise), the expert's label from the state, and the mixture's choice."""
        if self._seed is None:
            raise RuntimeError("MixingAgent.begin(seed) must start the episode before its first decision")
        policy = self.agent.decide(
            observation,
            instruction,
            mode=mode,
            steps=steps,
            rounds=rounds,
            noise=noise,
            refine=refine,
            encoded=encoded,
            future=future,
        )
        label = expert_chunk(self.env, self.horizon)
        take = mixing_draw(self.env.task, self._seed, self._decision) < self.beta
        self._decision += 1
        executed = label if take else np.asarray(policy.actions, dtype=np.float32)
        return MixedDecision(policy=policy, actions=executed, expert_actions=label, executed_expert=take)

    def encode_observation(self, observation: Observation) -> Any:
        return self.agent.encode_observation(observation)


def roll_episode(agent: Agent, env: MetaWorldEnv, seed: int, settings: DecisionSettings, beta: float) -> Demo:
    """The on-policy episode of ``env.task`` from start ``seed``: the mixed decision loop, every frame kept."""
    mixer = MixingAgent(agent, env, beta)
    loop = DecisionLoop(mixer, env, settings, render_every_step=True)
    first = loop.reset(seed)
    mixer.begin(seed)
    events = []
    while not loop.finished:
        events.append(loop.step())
    return episode_demo(env, seed, first, events)


def episode_demo(env: MetaWorldEnv, seed: int, first: Observation, events: list[DecisionEvent]) -> Demo:
    """The stored episode: frame t is the observation a_t was chosen from, T frames for T executed actions."""
    after = [frame.observation for event in events for frame in event.frames]
    frames = [first, *after[:-1]]  # the observation after the last action is not stored (as in demonstrations)
    actions = np.concatenate([event.executed for event in events]).astype(np.float32)
    dones = np.zeros(len(actions), dtype=bool)
    dones[-1] = True
    labels = DecisionLabels(
        steps=np.array([event.t for event in events], dtype=np.int64),
        expert_actions=np.stack([event.decision.expert_actions for event in events]),
        executed_expert=np.array([event.decision.executed_expert for event in events], dtype=bool),
    )
    return Demo(
        key="",
        actions=actions,
        images={view: np.stack([frame.images[view] for frame in frames]) for view in env.views},
        ee_pos=np.stack([frame.ee_pos for frame in frames]),
        states=np.stack([frame.state for frame in frames]),
        dones=dones,
        task=env.task,
        instruction=env.instruction,
        seed=seed,
        success=bool(events[-1].success),
        labels=labels,
    )
