"""The exposure probe's states: demonstration frames and visited decisions, decided and labelled.

The two sources of :mod:`probes.exposure`: held-out demonstration frames decided in batch from
seeded noise, with Stage 3's targets (:func:`demonstration_states`), and the decisions of
closed-loop refined rollouts on the test starts, labelled by the scripted expert from each state
(:func:`visit`, :func:`visited_states`); each with its proposal's true future. :func:`redecide`
decides a source's states again with another world model imagining, bit for bit the same proposal.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from eva_lab.agent import EvaAgent, raw_actions
from eva_lab.envs import eval_seed, instruction, make_env
from eva_lab.eval.rollout import single_thread
from eva_lab.futures import feature_mse
from eva_lab.loop import DecisionEvent
from eva_lab.run import RunDir
from probes.consequence import expert_chunk
from probes.interventions import (
    BATCH,
    decide_frames,
    expert_targets,
    frame_points,
    load_refining_agent,
    masked_l1,
    pick_frames,
    true_outcomes,
)
from probes.simulate import Simulators, StatePoint

SOURCES = ("demonstration", "visited")
"""The two kinds of state, in table order."""

QUANTITIES = ("proposal_l1", "refined_l1", "gain", "imagination_error", "copy_error")
"""Per-state quantities of every row (:mod:`probes.exposure`)."""

ROLLOUT_SOURCE = "rollout"
"""``StatePoint.source`` of a visited state."""

TENSORS = ("proposal", "refined", "target", "valid", "imagined", "true", "current")
"""The :class:`SourceStates` tensors the states cache stores per source."""


@dataclass(frozen=True)
class VisitedDecision:
    """One closed-loop decision: its state, the normalised proposal and executed (refined) chunk ``(H, d_a)``
    as the model returned them, its flow noise ``(H, d_a)``, the current features I_c and the proposal's t+H
    imagination, both ``(N, d_v)``."""

    point: StatePoint
    proposal: torch.Tensor
    refined: torch.Tensor
    noise: torch.Tensor
    features: torch.Tensor
    imagined: torch.Tensor


@dataclass(frozen=True)
class SourceStates:
    """The states of one source: task and episode key per state, normalised chunks ``(S, H, d_a)``
    (proposal, refined, expert target) with the target's mask ``(S, H)``, ``(S, N, d_v)`` futures and
    the end effector's displacement ``(S,)`` over the proposal's true chunk
    (:class:`probes.interventions.TrueOutcomes`)."""

    source: str
    tasks: list[str]
    keys: list[str]
    proposal: torch.Tensor
    refined: torch.Tensor
    target: torch.Tensor
    valid: torch.Tensor
    imagined: torch.Tensor
    true: torch.Tensor
    current: torch.Tensor
    displacement: np.ndarray

    def values(self) -> dict[str, np.ndarray]:
        """Every quantity of :data:`QUANTITIES` per state."""
        proposal = masked_l1(self.proposal, self.target, self.valid).double().numpy()
        refined = masked_l1(self.refined, self.target, self.valid).double().numpy()
        return {
            "proposal_l1": proposal,
            "refined_l1": refined,
            "gain": proposal - refined,
            "imagination_error": feature_mse(self.imagined, self.true).double().numpy(),
            "copy_error": feature_mse(self.current, self.true).double().numpy(),
        }


@dataclass(frozen=True)
class Decided:
    """How one source's states were decided, so another world model can decide them again (:func:`redecide`):
    the instruction per state, the flow noise ``(S, H, d_a)``, the Euler steps (None: the checkpoint's own) and
    the batch of the decisions (on one torch thread)."""

    instructions: list[str]
    noise: torch.Tensor
    steps: int | None
    batch: int


@dataclass(frozen=True)
class MeasuredStates:
    """Both sources' states decided by the checkpoint itself, how each was decided, the rollouts' episodes and
    settings, the identity that makes the cache valid, the seconds the measurement took, and whether it was
    read from the cache (``reused``)."""

    demonstration: SourceStates
    visited: SourceStates
    decided: dict[str, Decided]
    episodes: list[dict[str, Any]]
    settings: dict[str, Any]
    identity: dict[str, Any]
    seconds: dict[str, float]
    reused: bool = False

    @property
    def sources(self) -> dict[str, SourceStates]:
        """The states by source, in :data:`SOURCES` order."""
        return {"demonstration": self.demonstration, "visited": self.visited}


# -- demonstration frames --------------------------------------------------------------------------
def demonstration_states(
    agent: EvaAgent, run: RunDir, episodes: Sequence[Any], frames: int, seed: int, progress: bool
) -> tuple[SourceStates, Decided]:
    """``frames`` held-out frames decided from seeded noise, with Stage 3's targets and the true futures."""
    chosen = pick_frames(episodes, frames)
    points, resolution = frame_points(run.root, episodes, chosen)
    features = torch.stack([episodes[e].features[t].float() for e, t in chosen])
    instructions = [episodes[e].instruction for e, _ in chosen]
    noise = torch.randn((len(chosen), agent.horizon, agent.action_dim), generator=torch.Generator().manual_seed(seed))
    with single_thread():
        decided = decide_frames(agent, features, instructions, noise, None, BATCH)
    raw = raw_actions(agent.normalizer, decided.proposal, single=False)
    true = true_outcomes(agent, points, raw, resolution, progress)
    target, valid = expert_targets(agent, episodes, chosen)
    states = SourceStates(
        "demonstration", [p.task for p in points], [p.key for p in points],
        decided.proposal, decided.refined, target, valid, decided.imagined, true.features, features, true.displacement,
    )  # fmt: skip
    return states, Decided(instructions, noise, None, BATCH)


# -- visited states --------------------------------------------------------------------------------
class _Keeper:
    """The observer of :func:`visit`: one :class:`VisitedDecision` per closed-loop decision."""

    def __init__(self, split: str) -> None:
        self.first_seed = eval_seed(0, split)
        self.decisions: list[VisitedDecision] = []

    def observe(self, event: DecisionEvent) -> None:
        decision = event.decision.decision
        if decision.proposal_future is None:
            raise ValueError("a visited decision needs the proposal's imagination; the checkpoint must imagine")
        key = f"{event.task}#{event.seed - self.first_seed}"
        point = StatePoint(event.task, event.seed, event.t, np.asarray(event.observation.state), ROLLOUT_SOURCE, key)
        self.decisions.append(
            VisitedDecision(
                point=point,
                proposal=decision.proposal[0].detach().cpu(),
                refined=decision.executed[0].detach().cpu(),
                noise=event.noise[0].detach().cpu(),
                features=event.decision.features.detach().cpu().float(),
                imagined=decision.proposal_future[0].detach().cpu().float(),
            )
        )


@dataclass(frozen=True)
class Visits:
    """What :func:`visit` rolled out: the agent, every decision, the episodes, the settings, the resolution."""

    agent: EvaAgent
    decisions: list[VisitedDecision]
    episodes: list[dict[str, Any]]
    settings: dict[str, Any]
    resolution: int


def rollout_plan(run: RunDir, checkpoint: str, episodes_per_task: int | None, max_steps: int | None):
    """The evaluation plan of the rollouts (refined, test starts, the stored default evaluation's scale) and its
    request; nothing runs."""
    from eva_lab.eval.evaluate import plan_evaluation
    from probes.anatomy_trace import _request

    request, _ = _request(run, checkpoint, episodes_per_task, max_steps, "test")
    return plan_evaluation(run, request), request


def visit(run: RunDir, checkpoint: str, episodes_per_task: int | None, max_steps: int | None, progress: bool) -> Visits:
    """Closed-loop refined rollouts of the checkpoint on the test starts at the stored default evaluation's scale,
    every decision kept (in process, one torch thread: :func:`eva_lab.eval.rollout.run_episodes`)."""
    from eva_lab.eval.rollout import run_episodes

    plan, request = rollout_plan(run, checkpoint, episodes_per_task, max_steps)
    agent, _ = load_refining_agent(run.root, plan.name)
    keeper = _Keeper("test")
    resolution = plan.identity["env_resolution"]
    results = run_episodes(
        plan.episodes,
        plan.settings,
        agent_factory=lambda: agent,
        env_factory=functools.partial(make_env, resolution=resolution, max_steps=request.max_steps),
        observer=keeper.observe,
        progress=progress,
        render_frames=False,
    )
    keep = ("task", "episode", "seed", "success", "steps", "decisions")
    names = ("checkpoint", "mode", "steps", "execute", "max_steps", "split", "tasks")
    settings = {k: plan.identity[k] for k in names}
    settings |= {"episodes_per_task": request.episodes_per_task, "env_resolution": resolution}
    episodes = [{k: getattr(e, k) for k in keep} for e in results]
    return Visits(agent, keeper.decisions, episodes, settings, resolution)


def evenly(items: Sequence[Any], count: int) -> list[Any]:
    """At most ``count`` of ``items``, evenly spaced, in order."""
    if count >= len(items):
        return list(items)
    return [items[i] for i in np.unique(np.linspace(0, len(items) - 1, count).round().astype(int))]


def expert_labels(points: Sequence[StatePoint], horizon: int, resolution: int, progress: bool) -> np.ndarray:
    """The scripted expert's raw ``(S, H, d_a)`` chunk from each state (stepped in a branch of a simulator)."""
    with Simulators(resolution) as sims:
        chunks = [
            expert_chunk(sims.at(point), point, horizon, None)
            for point in tqdm(points, desc="expert", disable=not progress)
        ]
    return np.stack(chunks)


def visited_states(
    agent: EvaAgent, decisions: Sequence[VisitedDecision], resolution: int, progress: bool
) -> SourceStates:
    """The visited decisions with the expert's chunk from each state as target and the proposals' true futures."""
    if not decisions:
        raise ValueError("the rollouts made no decision; expected at least one visited state")
    points = [d.point for d in decisions]
    proposal = torch.stack([d.proposal for d in decisions])
    labels = expert_labels(points, agent.horizon, resolution, progress)
    target = torch.as_tensor(agent.normalizer.normalize(labels), dtype=torch.float32)
    true = true_outcomes(agent, points, raw_actions(agent.normalizer, proposal, single=False), resolution, progress)
    return SourceStates(
        source="visited",
        tasks=[p.task for p in points],
        keys=[p.key for p in points],
        proposal=proposal,
        refined=torch.stack([d.refined for d in decisions]),
        target=target,
        valid=torch.ones(target.shape[:2], dtype=torch.bool),
        imagined=torch.stack([d.imagined for d in decisions]),
        true=true.features,
        current=torch.stack([d.features for d in decisions]),
        displacement=true.displacement,
    )


def visited_decided(decisions: Sequence[VisitedDecision], steps: int | None) -> Decided:
    """How the rollouts decided: one decision at a time from the task's instruction (the Meta-World environment's,
    :func:`eva_lab.envs.instruction`), with the decision's own noise and S."""
    return Decided([instruction(d.point.task) for d in decisions], torch.stack([d.noise for d in decisions]), steps, 1)


def redecide(agent: EvaAgent, states: SourceStates, decided: Decided) -> SourceStates:
    """``states`` decided again by ``agent`` -- the same checkpoint, another world model imagining -- from the same
    features, instructions, noise, S and batch on one torch thread: the new imagination and refined chunk, and
    everything else the states' own. ``ValueError`` unless the proposals are the same bit for bit."""
    with single_thread():
        new = decide_frames(agent, states.current, decided.instructions, decided.noise, None, decided.batch,
                            decided.steps)  # fmt: skip
    if not torch.equal(new.proposal, states.proposal):
        worst = float((new.proposal - states.proposal).abs().max())
        raise ValueError(
            f"re-deciding the {states.source} states did not give the same proposals (max |difference| {worst:.3g}); "
            "the imagining world model must leave c_t, the policy and the flow noise as they were -- pass a "
            "checkpoint whose policy and current-state world model are those of the states' checkpoint"
        )
    return replace(states, refined=new.refined, imagined=new.imagined)
