"""The exposure gap: proposal and refiner on demonstration frames vs the states the policy visits (issue 16, item 1).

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
:func:`probes.interventions.oracle_futures`), and copy-current's error feature_mse(I_c, E(o_{t+H})).
Means carry 95% percentile bootstrap intervals over episodes (an episode's states resampled
together); the gap (visited - demonstration) resamples episodes within each source independently.
The rollouts are plain evaluation episodes: labels and true futures are computed afterwards on
separate simulators, so no episode is disturbed.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from eva_lab.agent import EvaAgent  # noqa: E402
from eva_lab.envs import eval_seed, make_env  # noqa: E402
from eva_lab.futures import feature_mse  # noqa: E402
from eva_lab.loop import DecisionEvent  # noqa: E402
from eva_lab.run import RunDir  # noqa: E402
from eva_lab.validate import flag, non_negative_int, optional_positive_int, path_component, positive_int  # noqa: E402
from probes.common import evaluation_episodes, open_run, provenance, write_result  # noqa: E402
from probes.consequence import expert_chunk  # noqa: E402
from probes.interventions import (  # noqa: E402
    decide_frames,
    expert_targets,
    frame_points,
    interval_text,
    load_refining_agent,
    masked_l1,
    oracle_futures,
    pick_frames,
)
from probes.simulate import Simulators, StatePoint  # noqa: E402

SOURCES = ("demonstration", "visited")
"""The two kinds of state, in table order."""

QUANTITIES = ("proposal_l1", "refined_l1", "gain", "imagination_error", "copy_error")
"""Per-state quantities of every row (module docstring)."""

N_BOOT = 2000
"""Bootstrap resamples of every interval."""

ROLLOUT_SOURCE = "rollout"
"""``StatePoint.source`` of a visited state."""


@dataclass(frozen=True)
class VisitedDecision:
    """One closed-loop decision: its state, raw proposal and refined chunk ``(H, d_a)``, its flow noise,
    the current features I_c and the proposal's t+H imagination, both ``(N, d_v)``."""

    point: StatePoint
    proposal: np.ndarray
    refined: np.ndarray
    noise: torch.Tensor
    features: torch.Tensor
    imagined: torch.Tensor


@dataclass(frozen=True)
class SourceStates:
    """The states of one source: task and episode key per state, normalised chunks ``(S, H, d_a)``
    (proposal, refined, expert target) with the target's mask ``(S, H)``, and ``(S, N, d_v)`` futures."""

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
class ExposureResult:
    """Rows per task and overall (``rows[-1]`` is ``all``), the rollouts' episodes, timing, settings, provenance.

    Each row: ``task``, ``demonstration`` and ``visited`` (``states``, ``episodes`` and one interval
    per quantity) and ``gap`` (visited - demonstration per quantity, unpaired bootstrap).
    """

    rows: list[dict[str, Any]]
    episodes: list[dict[str, Any]]
    timing: dict[str, float]
    settings: dict[str, Any]
    provenance: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- demonstration frames --------------------------------------------------------------------------
def demonstration_states(
    agent: EvaAgent, run: RunDir, episodes: Sequence[Any], frames: int, seed: int, progress: bool
) -> SourceStates:
    """``frames`` held-out frames decided from seeded noise, with Stage 3's targets and the true futures."""
    chosen = pick_frames(episodes, frames)
    points, resolution = frame_points(run.root, episodes, chosen)
    features = torch.stack([episodes[e].features[t].float() for e, t in chosen])
    instructions = [episodes[e].instruction for e, _ in chosen]
    noise = torch.randn((len(chosen), agent.horizon, agent.action_dim), generator=torch.Generator().manual_seed(seed))
    decided = decide_frames(agent, features, instructions, noise, None)
    imagined = agent.imagine_proposals(features, instructions, noise)
    raw = agent.normalizer.unnormalize(decided.proposal.numpy())
    true = oracle_futures(agent, points, raw, resolution, progress)
    target, valid = expert_targets(agent, episodes, chosen)
    return SourceStates(
        "demonstration", [p.task for p in points], [p.key for p in points],
        decided.proposal, decided.refined, target, valid, imagined, true, features,
    )  # fmt: skip


# -- visited states --------------------------------------------------------------------------------
class _Keeper:
    """The observer of :func:`visit`: one :class:`VisitedDecision` per closed-loop decision."""

    def __init__(self, split: str) -> None:
        self.first_seed = eval_seed(0, split)
        self.decisions: list[VisitedDecision] = []

    def observe(self, event: DecisionEvent) -> None:
        decision = event.decision
        if decision.decision.proposal_future is None:
            raise ValueError("a visited decision needs the proposal's imagination; the checkpoint must imagine")
        key = f"{event.task}#{event.seed - self.first_seed}"
        point = StatePoint(event.task, event.seed, event.t, np.asarray(event.observation.state), ROLLOUT_SOURCE, key)
        self.decisions.append(
            VisitedDecision(
                point=point,
                proposal=np.asarray(decision.proposal_actions, dtype=np.float32),
                refined=np.asarray(decision.refined_actions, dtype=np.float32),
                noise=event.noise.detach().cpu(),
                features=decision.features.detach().cpu().float(),
                imagined=decision.decision.proposal_future[0].detach().cpu().float(),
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
    sidecar: dict[str, Any]


def visit(run: RunDir, checkpoint: str, episodes_per_task: int | None, max_steps: int | None, progress: bool) -> Visits:
    """Closed-loop refined rollouts on the test starts at the stored default evaluation's scale, every decision kept."""
    from eva_lab.eval.evaluate import plan_evaluation
    from eva_lab.eval.rollout import run_episodes
    from probes.anatomy import _request

    request, _ = _request(run, checkpoint, episodes_per_task, max_steps, "test")
    plan = plan_evaluation(run, request)
    agent, sidecar = load_refining_agent(run.root, plan.name)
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
    settings = {k: plan.identity[k] for k in ("checkpoint", "mode", "steps", "execute", "max_steps", "split", "tasks")}
    settings |= {"episodes_per_task": request.episodes_per_task, "env_resolution": resolution}
    episodes = [{k: getattr(e, k) for k in keep} for e in results]
    return Visits(agent, keeper.decisions, episodes, settings, resolution, sidecar)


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
    proposals = np.stack([d.proposal for d in decisions])
    labels = expert_labels(points, agent.horizon, resolution, progress)

    def normalised(raw: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(agent.normalizer.normalize(raw), dtype=torch.float32)

    target = normalised(labels)
    return SourceStates(
        source="visited",
        tasks=[p.task for p in points],
        keys=[p.key for p in points],
        proposal=normalised(proposals),
        refined=normalised(np.stack([d.refined for d in decisions])),
        target=target,
        valid=torch.ones(target.shape[:2], dtype=torch.bool),
        imagined=torch.stack([d.imagined for d in decisions]),
        true=oracle_futures(agent, points, proposals, resolution, progress),
        current=torch.stack([d.features for d in decisions]),
    )


# -- statistics ------------------------------------------------------------------------------------
def _boot_means(values: np.ndarray, keys: Sequence[str], n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """``n_boot`` means of ``values`` over episodes drawn with replacement (an episode's states together)."""
    groups: dict[str, list[int]] = {}
    for i, key in enumerate(keys):
        groups.setdefault(key, []).append(i)
    sums = np.array([values[g].sum() for g in groups.values()])
    counts = np.array([len(g) for g in groups.values()])
    picks = rng.integers(0, len(groups), size=(n_boot, len(groups)))
    return sums[picks].sum(axis=1) / counts[picks].sum(axis=1)


def _interval(point: float, boot: np.ndarray, n: int, episodes: int) -> dict[str, Any]:
    low, high = np.quantile(boot, [0.025, 0.975])
    return {"mean": point, "low": float(low), "high": float(high), "n": n, "episodes": episodes, "n_boot": N_BOOT}


def source_summary(values: dict[str, np.ndarray], keys: Sequence[str], seed: int) -> dict[str, Any]:
    """States, episodes and each quantity's mean with its 95% bootstrap interval over episodes."""
    episodes = len(set(keys))
    summary: dict[str, Any] = {"states": len(keys), "episodes": episodes}
    for name in QUANTITIES:
        boot = _boot_means(values[name], keys, N_BOOT, np.random.default_rng(seed))
        summary[name] = _interval(float(values[name].mean()), boot, len(keys), episodes)
    return summary


def gap_summary(visited: tuple[dict, Sequence[str]], demo: tuple[dict, Sequence[str]], seed: int) -> dict[str, Any]:
    """Visited - demonstration per quantity, episodes resampled within each source independently."""
    gap = {}
    for name in QUANTITIES:
        rng = np.random.default_rng(seed)
        boot = [_boot_means(values[name], keys, N_BOOT, rng) for values, keys in (visited, demo)]
        point = float(visited[0][name].mean() - demo[0][name].mean())
        stats = _interval(point, boot[0] - boot[1], len(visited[1]) + len(demo[1]), 0)
        gap[name] = stats | {"episodes": len(set(visited[1])) + len(set(demo[1]))}
    return gap


def exposure_table(demo: SourceStates, visited: SourceStates, seed: int) -> list[dict[str, Any]]:
    """One row per task present in both sources, then ``all`` (module docstring)."""
    values = {s.source: (s.values(), np.asarray(s.tasks), s.keys) for s in (demo, visited)}
    tasks = [t for t in dict.fromkeys(demo.tasks) if t in set(visited.tasks)]
    rows = []
    for task in [*tasks, "all"]:
        parts = {}
        for source, (vals, task_of, keys) in values.items():
            mask = np.ones(len(keys), bool) if task == "all" else task_of == task
            parts[source] = ({k: v[mask] for k, v in vals.items()}, [k for k, m in zip(keys, mask) if m])
        row = {"task": task, **{s: source_summary(*parts[s], seed) for s in SOURCES}}
        rows.append(row | {"gap": gap_summary(parts["visited"], parts["demonstration"], seed)})
    return rows


# -- the measurement -------------------------------------------------------------------------------
def check_request(checkpoint, frames, visited, episodes_per_task, max_steps, seed, progress) -> None:
    """``ValueError`` naming the first bad argument of :func:`measure_exposure`, before any work."""
    path_component("checkpoint", checkpoint, "a checkpoint name")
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
) -> ExposureResult:
    """The exposure gap on ``frames`` demonstration frames and ``visited`` closed-loop states (module docstring)."""
    check_request(checkpoint, frames, visited, episodes_per_task, max_steps, seed, progress)
    start = time.perf_counter()
    run, config = open_run(run_dir)
    visits = visit(run, checkpoint, episodes_per_task, max_steps, progress)
    rollout_s = time.perf_counter() - start
    episodes, source = evaluation_episodes(run, config)
    demo = demonstration_states(visits.agent, run, episodes, frames, seed, progress)
    chosen = evenly(visits.decisions, visited)
    states = visited_states(visits.agent, chosen, visits.resolution, progress)
    seeds = (
        f"test split: episode i from seed {eval_seed(0, 'test')} + i, decision noise from noise_seed(task, seed, j); "
        f"demonstration noise and bootstrap seed {seed}"
    )
    settings = visits.settings | {"frames": frames, "visited": visited, "seed": seed, "seeds": seeds}
    return ExposureResult(
        rows=exposure_table(demo, states, seed),
        episodes=visits.episodes,
        timing={"total_s": time.perf_counter() - start, "rollout_s": rollout_s},
        settings=settings | {"demonstrations": source, "decisions": len(visits.decisions)},
        provenance=provenance(run, config, {visits.settings["checkpoint"]: visits.sidecar}, seed),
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
) -> tuple[ExposureResult, Path]:
    """:func:`measure_exposure`, written to ``probes/exposure.json``."""
    result = measure_exposure(run_dir, checkpoint, frames, visited, episodes_per_task, max_steps, seed, progress)
    return result, write_result(RunDir(run_dir), "exposure", result)


# -- table and reading -----------------------------------------------------------------------------
HEADERS = [
    "task",
    "source",
    "n states (episodes)",
    "proposal masked L1",
    "refined masked L1",
    "refinement gain",
    "imagination error",
    "copy-current error",
]


def exposure_rows(data: dict) -> tuple[list[str], list[list[str]]]:
    """Headers and rows: per task (then ``all``) demonstration, visited and the gap visited - demonstration."""
    rows = []
    for row in data["rows"]:
        for source in (*SOURCES, "gap"):
            part = row[source]
            first = part[QUANTITIES[0]]
            count = f"{first['n']} ({first['episodes']})"
            label = "gap (visited - demonstration)" if source == "gap" else source
            cells = [interval_text(part[q], 4, sign=source == "gap") for q in QUANTITIES]
            rows.append([row["task"], label, count, *cells])
    return HEADERS, rows


def _stated(stats: dict[str, Any], what: str, digits: int = 3, sign: bool = False) -> str:
    """``what`` is X [lo, hi]; "not distinguishable at n = ..." exactly when the interval contains 0."""
    text = interval_text(stats, digits, sign)
    if stats["low"] <= 0.0 <= stats["high"]:
        return f"{what} is not distinguishable at n = {stats['n']} states ({stats['episodes']} episodes; {text})"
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


def command(run: Path, checkpoint: str = "stage3", frames: int = 200, visited: int = 200, seed: int = 0) -> int:
    """Exposure gap: the proposal and the refiner on demonstration frames against the states the policy visits.

    Masked L1 of the proposal and the refined chunk to the expert's chunk (the demonstration's on held-out
    frames, Meta-World's scripted expert's from each visited state), the refinement gain and the world
    model's imagination error (with copy-current) per task, with 95% bootstrap intervals over episodes.
    Writes probes/exposure.json.

    Args:
        run: The run directory (runs/NAME).
        checkpoint: The Stage 3 checkpoint to roll out and decide with.
        frames: Held-out demonstration frames, evenly subsampled (>= 1).
        visited: Closed-loop decisions kept, evenly subsampled (>= 1).
        seed: Seed of the demonstration frames' flow noise and of the bootstrap (>= 0).
    """
    from rich.console import Console
    from rich.table import Table

    result, path = run_probe(run, checkpoint=checkpoint, frames=frames, visited=visited, seed=seed)
    headers, rows = exposure_rows(result.to_dict())
    table = Table(*headers, title="exposure gap")
    for cells in rows:
        table.add_row(*cells)
    console = Console()
    console.print(table)
    console.print(f"Reading: {exposure_reading(result.to_dict())}")
    console.print(f"probe exposure: wrote {path}")
    return 0
