"""The exposure gap: proposal and refiner on demonstration frames vs the states the policy visits.

Stage 3 learns the refiner R(c_t, I_f_hat, a^0) (paper Sec. 3.5) from Stage 2 proposals sampled on
demonstration frames. In closed loop (paper Sec. 3.6, Algorithm 2) the policy reaches states no
demonstration contains. Meta-World's scripted expert can label any simulator state, so the same
quantities are measured on both sources:

* ``demonstration`` -- held-out demonstration frames (:func:`probes.common.evaluation_episodes`,
  evenly subsampled to ``frames``), decided in batch from seeded flow noise with the imagination
  (:func:`probes.interventions.decide_frames`); the target is Stage 3's own (the demonstration's
  next H actions, masked where the episode ends, :func:`probes.interventions.expert_targets`);
* ``visited`` -- the decisions of closed-loop rollouts of the checkpoint in refined mode on the test
  starts, at the scale of the run's stored default evaluation (``probes.anatomy._request``), evenly
  subsampled to ``visited``; the target is the scripted expert's chunk from the decision's state,
  stepped in a branch (:func:`probes.consequence.expert_chunk`), every step valid.

Per state: the proposal's and the refined chunk's masked L1 to the target (L_refine,
:func:`probes.interventions.masked_l1`, normalised actions), the refinement gain (proposal L1 -
refined L1), the imagination error feature_mse(I_f_hat, E(o_{t+H})) of the proposal's t+H
imagination against its true consequence (the raw proposal executed from the state in a branch,
:func:`probes.interventions.true_outcomes`), and copy-current's error feature_mse(I_c, E(o_{t+H})).
Means carry 95% percentile bootstrap intervals over episodes (an episode's states resampled
together); the gap (visited - demonstration) resamples episodes within each source independently.
The rollouts are plain evaluation episodes: labels and true futures are computed afterwards on
separate simulators, so no episode is disturbed.

Moved or still: every state is also split by whether the robot moved over the
chunk -- the end effector's displacement ||ee(o_{t+H}) - ee(o_t)||_2 from the state to the true
consequence of the proposal is at least ``moved_threshold`` metres (:data:`MOVED_THRESHOLD_M`) -- and
each source's quantities are summarised for the moved and the still states apart (``motion``), so an
imagination of motion that does not happen (the gripper stuck over the button) shows as a large
error on still states.

Which world model imagines, paired: ``imagine_with`` names another checkpoint
whose world model imagines. The states are always the checkpoint's own (its rollouts, its stored
features and flow noise), measured as above (``rows``); then every state is decided again
(:func:`redecide`) by the same checkpoint with the other world model imagining
(:func:`probes.interventions.load_refining_agent`): the same policy reading the same c_t (the
checkpoint's world model) from the same noise gives the same proposal -- checked bit for bit -- the
new world model imagines it, and the refiner refines from that imagination. Target, true future,
copy-current and displacement are the state's own, so ``paired`` holds, per task and source (moved /
still too), the other world model's summary (``after``) and the paired difference after - before
per state (``difference``), its interval resampling episodes as above. The closed-loop effect of a
swap is an evaluation (``eva-lab eval --imagine-with``), not this probe.

States cache: a measurement writes its states, with what a re-decision needs (instructions, noise,
Euler steps, batch), to ``probes/exposure_states/<checkpoint>.safetensors`` (:func:`states_path`,
atomically) under an identity -- the evaluation's settings and checkpoint save, ``frames``,
``visited``, ``seed``, the demonstrations, the machine and torch's version -- and a later
measurement with the same identity (with or without ``imagine_with``) reads them instead of rolling
out, labelling and simulating again; a missing, broken or other-identity file is measured anew.
Every decision runs on one torch thread, as the rollouts' do (:func:`eva_lab.eval.rollout.single_thread`),
in the batch it was first made in: the CPU kernels round differently at other thread counts and batch
sizes, so only then does a re-decision reproduce the proposal bit for bit.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from tqdm.auto import tqdm

from eva_lab.agent import EvaAgent, policy_sidecar, raw_actions
from eva_lab.config import EvaConfig
from eva_lab.envs import eval_seed, instruction, make_env
from eva_lab.eval.rollout import single_thread
from eva_lab.futures import feature_mse
from eva_lab.loop import DecisionEvent
from eva_lab.model.checkpoint import require_checkpoint
from eva_lab.provenance import hardware
from eva_lab.run import RunDir, atomic_path, json_text
from eva_lab.stats import cluster_bootstrap, interval_text, two_sample_bootstrap
from eva_lab.validate import (
    finite_number,
    flag,
    non_negative_int,
    optional_positive_int,
    path_component,
    positive_int,
)
from probes.common import evaluation_episodes, open_run, provenance, write_result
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
"""Per-state quantities of every row (module docstring)."""

N_BOOT = 2000
"""Bootstrap resamples of every interval."""

ROLLOUT_SOURCE = "rollout"
"""``StatePoint.source`` of a visited state."""

MOVED_THRESHOLD_M = 0.01
"""Default end-effector displacement (metres) over the chunk at and above which the robot "moved".

Meta-World moves the hand's mocap target by at most 1 cm per step at full action (``action_scale``
1/100), so a chunk of H >= 8 steps that ends within 1 cm of where it started is one in which the hand
was blocked or barely commanded: the stuck-gripper states."""

MOTIONS = ("moved", "still")
"""The two halves of the motion split, in table order."""

STATES_FORMAT = 1
"""Layout version of the states cache (:func:`write_states`); part of its identity."""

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


@dataclass(frozen=True)
class ExposureResult:
    """Rows per task and overall (``rows[-1]`` is ``all``), the paired comparison with another world model
    (``None`` without ``imagine_with``), the rollouts' episodes, timing, settings, provenance.

    Each row: ``task``, ``demonstration`` and ``visited`` (``states``, ``episodes``, one interval per
    quantity and the ``motion`` split) and ``gap`` (visited - demonstration per quantity, unpaired
    bootstrap). ``paired``: ``imagine_with`` and ``rows`` aligned with ``rows``, each source holding
    ``after`` and ``difference`` (after - before) shaped like a source's entry (:func:`paired_table`).
    """

    rows: list[dict[str, Any]]
    paired: dict[str, Any] | None
    episodes: list[dict[str, Any]]
    timing: dict[str, float]
    settings: dict[str, Any]
    provenance: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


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
    from probes.anatomy import _request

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


# -- the states, measured once ---------------------------------------------------------------------
def states_path(run: RunDir, checkpoint: str) -> Path:
    """``probes/exposure_states/<checkpoint>.safetensors``: the cached states of a checkpoint (module docstring)."""
    name = path_component("checkpoint", checkpoint, "a checkpoint name")
    return run.probes / "exposure_states" / f"{name}.safetensors"


def states_identity(
    evaluation: dict[str, Any], frames: int, visited: int, seed: int, demonstrations: str
) -> dict[str, Any]:
    """What the cached states depend on (module docstring), as JSON reads it back."""
    identity = {
        "format": STATES_FORMAT,
        "evaluation": evaluation,
        "frames": frames,
        "visited": visited,
        "seed": seed,
        "demonstrations": demonstrations,
        "hardware": hardware(),
        "torch": torch.__version__,
    }
    return json.loads(json_text(identity))


def write_states(path: Path, measured: MeasuredStates) -> None:
    """The states and how they were decided, atomically: tensors ``<source>.<field>``, the rest in the metadata."""
    tensors: dict[str, torch.Tensor] = {}
    sources: dict[str, dict[str, Any]] = {}
    for source, states in measured.sources.items():
        decided = measured.decided[source]
        tensors |= {f"{source}.{name}": getattr(states, name).contiguous() for name in TENSORS}
        tensors[f"{source}.displacement"] = torch.from_numpy(np.ascontiguousarray(states.displacement))
        tensors[f"{source}.noise"] = decided.noise.contiguous()
        sources[source] = {"tasks": states.tasks, "keys": states.keys, "instructions": decided.instructions,
                           "steps": decided.steps, "batch": decided.batch}  # fmt: skip
    meta = {"identity": measured.identity, "episodes": measured.episodes, "settings": measured.settings,
            "seconds": measured.seconds, "sources": sources}  # fmt: skip
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"exposure_states": json_text(meta)})


def read_states(path: Path, identity: dict[str, Any]) -> MeasuredStates | None:
    """The cached states at ``path`` if they were measured under ``identity``; None if absent, broken or other."""
    if not path.is_file():
        return None
    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = json.loads((handle.metadata() or {})["exposure_states"])
            if meta["identity"] != identity:
                return None
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}
        states, decided = {}, {}
        for source in SOURCES:
            part = meta["sources"][source]
            fields = {name: tensors[f"{source}.{name}"] for name in TENSORS}
            displacement = tensors[f"{source}.displacement"].numpy()
            states[source] = SourceStates(source, part["tasks"], part["keys"], **fields, displacement=displacement)
            decided[source] = Decided(part["instructions"], tensors[f"{source}.noise"], part["steps"], part["batch"])
    except (OSError, SafetensorError, KeyError, TypeError, ValueError):
        return None
    return MeasuredStates(
        states["demonstration"], states["visited"], decided, meta["episodes"], meta["settings"], identity,
        meta["seconds"], reused=True,
    )  # fmt: skip


def measure_states(
    run: RunDir,
    config: EvaConfig,
    checkpoint: str,
    frames: int,
    visited: int,
    episodes_per_task: int | None,
    max_steps: int | None,
    seed: int,
    progress: bool,
) -> MeasuredStates:
    """Both sources' states as the checkpoint decides them, read from the cache when it holds them, else rolled
    out, labelled and simulated and then cached (module docstring)."""
    plan, _ = rollout_plan(run, checkpoint, episodes_per_task, max_steps)
    episodes, source = evaluation_episodes(run, config)
    identity = states_identity(plan.identity, frames, visited, seed, source)
    path = states_path(run, checkpoint)
    cached = read_states(path, identity)
    if cached is not None:
        return cached
    start = time.perf_counter()
    visits = visit(run, checkpoint, episodes_per_task, max_steps, progress)
    rollout_s = time.perf_counter() - start
    demo, demo_decided = demonstration_states(visits.agent, run, episodes, frames, seed, progress)
    chosen = evenly(visits.decisions, visited)
    states = visited_states(visits.agent, chosen, visits.resolution, progress)
    settings = visits.settings | {"demonstrations": source, "decisions": len(visits.decisions)}
    measured = MeasuredStates(
        demonstration=demo,
        visited=states,
        decided={"demonstration": demo_decided, "visited": visited_decided(chosen, visits.settings["steps"])},
        episodes=visits.episodes,
        settings=settings,
        identity=identity,
        seconds={"rollout_s": rollout_s, "states_s": time.perf_counter() - start},
    )
    write_states(path, measured)
    return measured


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


# -- statistics ------------------------------------------------------------------------------------
def source_summary(values: dict[str, np.ndarray], keys: Sequence[str], seed: int) -> dict[str, Any]:
    """States, episodes and each quantity's mean with its 95% bootstrap interval over episodes."""
    episodes = len(set(keys))
    summary: dict[str, Any] = {"states": len(keys), "episodes": episodes}
    for name in QUANTITIES:
        summary[name] = cluster_bootstrap(values[name], keys, N_BOOT, seed).to_dict()
    return summary


def motion_summary(
    values: dict[str, np.ndarray], keys: Sequence[str], displacement: np.ndarray, threshold: float, seed: int
) -> dict[str, Any]:
    """The displacement's mean (bootstrap interval) and :func:`source_summary` of the moved and the still states
    (``None`` for a half without states); moved = displacement >= ``threshold`` metres (module docstring)."""
    moved = displacement >= threshold
    summary: dict[str, Any] = {"threshold_m": threshold}
    summary["displacement_m"] = cluster_bootstrap(displacement, keys, N_BOOT, seed).to_dict()
    for name, mask in zip(MOTIONS, (moved, ~moved)):
        chosen = [k for k, m in zip(keys, mask) if m]
        summary[name] = source_summary({q: v[mask] for q, v in values.items()}, chosen, seed) if chosen else None
    return summary


def summarise(
    values: dict[str, np.ndarray], keys: Sequence[str], displacement: np.ndarray, threshold: float, seed: int
) -> dict[str, Any]:
    """:func:`source_summary` with its ``motion`` split (:func:`motion_summary`): one source's entry in a row."""
    return source_summary(values, keys, seed) | {"motion": motion_summary(values, keys, displacement, threshold, seed)}


def gap_summary(visited: tuple[dict, Sequence[str]], demo: tuple[dict, Sequence[str]], seed: int) -> dict[str, Any]:
    """Visited - demonstration per quantity, episodes resampled within each source independently."""
    return {
        name: two_sample_bootstrap(demo[0][name], demo[1], visited[0][name], visited[1], N_BOOT, seed).to_dict()
        for name in QUANTITIES
    }


def _task_masks(demo: SourceStates, visited: SourceStates) -> list[tuple[str, dict[str, np.ndarray]]]:
    """Each task present in both sources, then ``all``, with the mask of its states in each source."""
    tasks = [t for t in dict.fromkeys(demo.tasks) if t in set(visited.tasks)]
    return [
        (task, {s.source: np.ones(len(s.keys), bool) if task == "all" else np.asarray(s.tasks) == task
                for s in (demo, visited)})
        for task in [*tasks, "all"]
    ]  # fmt: skip


def _masked(values: dict[str, np.ndarray], keys: Sequence[str], mask: np.ndarray) -> tuple[dict, list[str]]:
    return {k: v[mask] for k, v in values.items()}, [k for k, m in zip(keys, mask) if m]


def exposure_table(
    demo: SourceStates, visited: SourceStates, seed: int, threshold: float = MOVED_THRESHOLD_M
) -> list[dict[str, Any]]:
    """One row per task present in both sources, then ``all`` (module docstring); each source's summary
    holds its ``motion`` split at ``threshold`` metres (:func:`motion_summary`)."""
    states = {s.source: s for s in (demo, visited)}
    values = {source: s.values() for source, s in states.items()}
    rows = []
    for task, masks in _task_masks(demo, visited):
        parts = {source: _masked(values[source], states[source].keys, mask) for source, mask in masks.items()}
        row: dict[str, Any] = {"task": task}
        for source, (vals, keys) in parts.items():
            row[source] = summarise(vals, keys, states[source].displacement[masks[source]], threshold, seed)
        rows.append(row | {"gap": gap_summary(parts["visited"], parts["demonstration"], seed)})
    return rows


def paired_table(
    before: tuple[SourceStates, SourceStates],
    after: tuple[SourceStates, SourceStates],
    seed: int,
    threshold: float = MOVED_THRESHOLD_M,
) -> list[dict[str, Any]]:
    """The rows of :func:`exposure_table` for the same states decided twice (``before``, ``after``: demonstration
    and visited each): per task and source the ``after`` summary and the paired ``difference`` (after - before per
    state, episodes resampled), each with its motion split at the states' own displacement."""
    for old, new in zip(before, after):
        if old.source != new.source or old.keys != new.keys:
            raise ValueError(f"a paired comparison needs the same states twice; got {old.source} and {new.source}")
    states = {s.source: s for s in before}
    values = {s.source: (s.values(), new.values()) for s, new in zip(before, after)}
    rows = []
    for task, masks in _task_masks(*before):
        row: dict[str, Any] = {"task": task}
        for source, mask in masks.items():
            old, new = values[source]
            difference = {q: new[q] - old[q] for q in QUANTITIES}
            displacement = states[source].displacement[mask]
            row[source] = {
                name: summarise(*_masked(vals, states[source].keys, mask), displacement, threshold, seed)
                for name, vals in (("after", new), ("difference", difference))
            }
        rows.append(row)
    return rows


# -- the measurement -------------------------------------------------------------------------------
def check_request(
    checkpoint,
    frames,
    visited,
    episodes_per_task,
    max_steps,
    seed,
    progress,
    imagine_with="",
    moved_threshold=MOVED_THRESHOLD_M,
) -> None:
    """``ValueError`` naming the first bad argument of :func:`measure_exposure`, before any work."""
    path_component("checkpoint", checkpoint, "a checkpoint name")
    if imagine_with != "":
        path_component("imagine_with", imagine_with, "a checkpoint name (or '' for the checkpoint's own)")
    finite_number("moved_threshold", moved_threshold, low=0.0, strict=True)
    positive_int("frames", frames)
    positive_int("visited", visited)
    optional_positive_int("episodes_per_task", episodes_per_task, "the stored evaluation's")
    optional_positive_int("max_steps", max_steps, "the stored evaluation's")
    non_negative_int("seed", seed)
    flag("progress", progress)


def measure_exposure(
    run_dir: str | Path,
    checkpoint: str = "stage3",
    frames: int = 200,
    visited: int = 200,
    episodes_per_task: int | None = None,
    max_steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
    imagine_with: str = "",
    moved_threshold: float = MOVED_THRESHOLD_M,
) -> ExposureResult:
    """The exposure gap on ``frames`` demonstration frames and ``visited`` closed-loop states (module docstring).

    ``imagine_with`` names the checkpoint whose world model imagines in the paired re-decision of the same states
    (empty: none); ``moved_threshold`` (metres, > 0) splits the states into moved and still.
    """
    check_request(
        checkpoint, frames, visited, episodes_per_task, max_steps, seed, progress, imagine_with, moved_threshold
    )
    start = time.perf_counter()
    run, config = open_run(run_dir)
    sidecars = {checkpoint: policy_sidecar(run.root, checkpoint)}
    if imagine_with:
        sidecars[imagine_with] = require_checkpoint(run.checkpoint(imagine_with), "the imagination's world model")
    measured = measure_states(run, config, checkpoint, frames, visited, episodes_per_task, max_steps, seed, progress)
    before = (measured.demonstration, measured.visited)
    paired, redecide_s = None, 0.0
    if imagine_with:
        redecide_start = time.perf_counter()
        other, _ = load_refining_agent(run.root, checkpoint, imagine_with)
        after = tuple(redecide(other, states, measured.decided[states.source]) for states in before)
        paired = {"imagine_with": imagine_with, "rows": paired_table(before, after, seed, moved_threshold)}
        redecide_s = time.perf_counter() - redecide_start
    seeds = (
        f"test split: episode i from seed {eval_seed(0, 'test')} + i, decision noise from noise_seed(task, seed, j); "
        f"demonstration noise and bootstrap seed {seed}"
    )
    where = states_path(run, checkpoint).relative_to(run.root)
    settings = measured.settings | {
        "frames": frames, "visited": visited, "seed": seed, "seeds": seeds, "moved_threshold_m": moved_threshold,
        "imagine_with": imagine_with or None, "states": f"{'reused' if measured.reused else 'measured'}: {where}",
    }  # fmt: skip
    rollout_s = 0.0 if measured.reused else measured.seconds["rollout_s"]
    return ExposureResult(
        rows=exposure_table(*before, seed, moved_threshold),
        paired=paired,
        episodes=measured.episodes,
        timing={
            "total_s": time.perf_counter() - start,
            "rollout_s": rollout_s,
            "redecide_s": redecide_s,
            "states_s": measured.seconds["states_s"],
        },
        settings=settings,
        provenance=provenance(run, config, sidecars, seed),
    )


def run_probe(
    run_dir: str | Path,
    checkpoint: str = "stage3",
    frames: int = 200,
    visited: int = 200,
    episodes_per_task: int | None = None,
    max_steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
    imagine_with: str = "",
    moved_threshold: float = MOVED_THRESHOLD_M,
) -> tuple[ExposureResult, Path]:
    """:func:`measure_exposure`, written to ``probes/exposure.json``."""
    result = measure_exposure(
        run_dir,
        checkpoint,
        frames,
        visited,
        episodes_per_task,
        max_steps,
        seed,
        progress,
        imagine_with,
        moved_threshold,
    )
    return result, write_result(RunDir(run_dir), "exposure", result)


# -- tables and readings ---------------------------------------------------------------------------
QUANTITY_HEADERS = [
    "proposal masked L1",
    "refined masked L1",
    "refinement gain",
    "imagination error",
    "copy-current error",
]
HEADERS = ["task", "source", "n states (episodes)", *QUANTITY_HEADERS]


def _count(part: dict[str, Any] | None) -> str:
    return "0 (0)" if part is None else f"{part['states']} ({part['episodes']})"


def exposure_rows(data: dict) -> tuple[list[str], list[list[str]]]:
    """Headers and rows: per task (then ``all``) demonstration, visited and the gap visited - demonstration."""
    rows = []
    for row in data["rows"]:
        for source in (*SOURCES, "gap"):
            part = row[source]
            first = part[QUANTITIES[0]]
            count = f"{first['n']} ({first['clusters']})"
            label = "gap (visited - demonstration)" if source == "gap" else source
            cells = [interval_text(part[q], 4, sign=source == "gap") for q in QUANTITIES]
            rows.append([row["task"], label, count, *cells])
    return HEADERS, rows


def _half_label(half: str, threshold: float) -> str:
    return f"moved (>= {100 * threshold:.1f} cm)" if half == "moved" else f"still (< {100 * threshold:.1f} cm)"


def motion_rows(data: dict) -> tuple[list[str], list[list[str]]]:
    """Headers and rows of the motion split: per task (then ``all``) and source, the moved and the still states."""
    threshold = data["settings"]["moved_threshold_m"]
    rows = []
    for row in data["rows"]:
        for source in SOURCES:
            for half in MOTIONS:
                part = row[source]["motion"][half]
                cells = [interval_text(None if part is None else part[q], 4) for q in QUANTITIES]
                rows.append([row["task"], source, _half_label(half, threshold), _count(part), *cells])
    return ["task", "source", "hand over the chunk", "n states (episodes)", *QUANTITY_HEADERS], rows


def _halves(summary: dict[str, Any]) -> dict[str, dict[str, Any] | None]:
    """A source's summary as ``all``, ``moved`` and ``still`` parts."""
    return {"all": summary} | {half: summary["motion"][half] for half in MOTIONS}


def paired_rows(data: dict) -> tuple[list[str], list[list[str]]]:
    """Headers and rows of the paired world-model comparison: per task, source and half (all / moved / still),
    the imagination error and the refinement gain with the checkpoint's own world model, with ``imagine_with``'s
    and their paired difference, and copy-current's error (the same states, so the same reference)."""
    other = data["paired"]["imagine_with"]
    threshold = data["settings"]["moved_threshold_m"]
    headers = ["task", "source", "states", "n states (episodes)"]
    for what in ("imagination error", "refinement gain"):
        headers += [f"{what}: own WM", f"{what}: {other} WM", f"{what}: difference"]
    headers.append("copy-current error")
    rows = []
    for row, paired in zip(data["rows"], data["paired"]["rows"]):
        for source in SOURCES:
            own = _halves(row[source])
            after, difference = (_halves(paired[source][name]) for name in ("after", "difference"))
            for half in ("all", *MOTIONS):
                label = "all" if half == "all" else _half_label(half, threshold)
                cells = [row["task"], source, label, _count(own[half])]
                for q in ("imagination_error", "gain"):
                    parts = (own[half], after[half], difference[half])
                    cells += [interval_text(None if p is None else p[q], 4, sign=i == 2) for i, p in enumerate(parts)]
                rows.append([*cells, interval_text(None if own[half] is None else own[half]["copy_error"], 4)])
    return headers, rows


def _stated(stats: dict[str, Any], what: str, digits: int = 3, sign: bool = False) -> str:
    """``what`` is X [lo, hi]; "not distinguishable at n = ..." exactly when the interval contains 0."""
    text = interval_text(stats, digits, sign)
    if stats["low"] <= 0.0 <= stats["high"]:
        return f"{what} is not distinguishable at n = {stats['n']} states ({stats['clusters']} episodes; {text})"
    return f"{what} is {text}"


def exposure_reading(data: dict) -> str:
    """Two sentences from the ``all`` row: the refiner's gain on visited states against demonstrations, the gaps."""
    row = data["rows"][-1]
    visited, demo, gap = row["visited"], row["demonstration"], row["gap"]
    first = (
        f"On visited states the refiner's gain is {interval_text(visited['gain'], sign=True)} against "
        f"{interval_text(demo['gain'], sign=True)} on demonstrations; "
        + _stated(gap["gain"], "the gap", sign=True)
        + "."
    )
    second = (
        " Visited minus demonstration: "
        + _stated(gap["proposal_l1"], "the proposal's masked L1", sign=True)
        + "; "
        + _stated(gap["imagination_error"], "the imagination error", 4, sign=True)
        + " (copy-current's "
        + _stated(gap["copy_error"], "gap", 4, sign=True)
        + ")."
    )
    return first + second


def _errors(part: dict[str, Any]) -> str:
    return f"{interval_text(part['imagination_error'], 4)} (copy-current {interval_text(part['copy_error'], 4)})"


def motion_reading(data: dict) -> str:
    """One sentence per source from the ``all`` row: how many states moved, the imagination error per half."""
    row, threshold = data["rows"][-1], data["settings"]["moved_threshold_m"]
    sentences = []
    for source in SOURCES:
        motion = row[source]["motion"]
        moved = (motion["moved"] or {}).get("states", 0)
        halves = ("still", "moved")
        errors = [f"{_errors(motion[h])} on {h} states" for h in halves if motion[h] is not None]
        missing = "".join(f"; there is no {h} state" for h in halves if motion[h] is None)
        sentences.append(
            f"On {source} states the hand moved at least {100 * threshold:.1f} cm over the chunk in {moved} of "
            f"{row[source]['states']}; the imagination error is {' and '.join(errors)}{missing}."
        )
    return " ".join(sentences)


def paired_reading(data: dict) -> str:
    """From the ``all`` row's visited states: what imagining with ``imagine_with`` changes, overall and per half."""
    other = data["paired"]["imagine_with"]
    own, paired = data["rows"][-1]["visited"], data["paired"]["rows"][-1]["visited"]
    after, difference = (_halves(paired[name]) for name in ("after", "difference"))
    first = (
        f"On the same {own['states']} visited states ({own['episodes']} episodes), imagining with {other}'s world "
        f"model takes the imagination error from {interval_text(own['imagination_error'], 4)} to "
        f"{interval_text(after['all']['imagination_error'], 4)} (copy-current {interval_text(own['copy_error'], 4)}): "
        + _stated(difference["all"]["imagination_error"], "the paired change", 4, sign=True)
        + "; "
        + _stated(difference["all"]["gain"], "the refinement gain's change", 4, sign=True)
        + "."
    )
    halves = [
        f"on {half} states "
        + _stated(difference[half]["imagination_error"], "the imagination error's change", 4, sign=True)
        for half in MOTIONS
        if difference[half] is not None
    ]
    return first + (" By motion: " + "; ".join(halves) + "." if halves else "")


def command(
    run: Path,
    checkpoint: str = "stage3",
    frames: int = 200,
    visited: int = 200,
    seed: int = 0,
    imagine_with: str = "",
    moved_threshold: float = MOVED_THRESHOLD_M,
) -> int:
    """Exposure gap: the proposal and the refiner on demonstration frames against the states the policy visits.

    Masked L1 of the proposal and the refined chunk to the expert's chunk (the demonstration's on held-out
    frames, Meta-World's scripted expert's from each visited state), the refinement gain and the world
    model's imagination error (with copy-current) per task, with 95% bootstrap intervals over episodes,
    split by whether the hand moved. With --imagine-with, the same states decided again with another
    world model imagining, paired. Writes probes/exposure.json (the states are cached in
    probes/exposure_states/).

    Args:
        run: The run directory (runs/NAME).
        checkpoint: The Stage 3 checkpoint to roll out and decide with.
        frames: Held-out demonstration frames, evenly subsampled (>= 1).
        visited: Closed-loop decisions kept, evenly subsampled (>= 1).
        seed: Seed of the demonstration frames' flow noise and of the bootstrap (>= 0).
        imagine_with: Another checkpoint (e.g. stage1) whose world model imagines in a paired re-decision.
        moved_threshold: End-effector displacement over the chunk (m, > 0) from which a state counts as moved.
    """
    from rich.console import Console
    from rich.table import Table

    result, path = run_probe(
        run,
        checkpoint=checkpoint,
        frames=frames,
        visited=visited,
        seed=seed,
        imagine_with=imagine_with,
        moved_threshold=moved_threshold,
    )
    data = result.to_dict()
    tables = [("exposure gap", exposure_rows, exposure_reading), ("moved / still", motion_rows, motion_reading)]
    if data["paired"] is not None:
        tables.append((f"imagining with {imagine_with}, paired", paired_rows, paired_reading))
    console = Console()
    for title, rows_of, reading_of in tables:
        headers, rows = rows_of(data)
        table = Table(*headers, title=title)
        for cells in rows:
            table.add_row(*cells)
        console.print(table)
        console.print(f"Reading: {reading_of(data)}")
    console.print(f"probe exposure: wrote {path}")
    return 0
