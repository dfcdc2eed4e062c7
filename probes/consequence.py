"""Consequence sensitivity of the world model: does its imagination tell chunks apart?

The refiner can only use the imagination I_f_hat (paper Sec. 3.3, 3.5) if the world model imagines
different futures for chunks with different consequences. At each simulator state M candidate raw
chunks are imagined (``EvaAgent.imagine_prefix`` with all H actions kept, i.e. o_{t+H}) and
executed (:func:`eva_lab.futures.true_consequence`, in a branch, then encoded like an observation):

* ``proposal`` -- the Stage 3 agent's proposal under M - 3 different flow noises;
* ``expert`` -- a demonstration state's next H recorded actions; for any other state (e.g. one
  visited in closed loop) Meta-World's scripted expert acting from the state in a branch;
* ``noisy`` -- the first proposal plus Gaussian noise of standard deviation :data:`NOISY_STD` in
  normalised action units (per dimension, the demonstrations' spread);
* ``reversed`` -- the first proposal with the hand's xyz displacement negated (delta actions; the
  gripper channel kept); for absolute actions the stationary chunk (hold the current pose).

The current features are the state rendered and encoded the same way as the true futures (for a
demonstration frame this re-renders its stored state), so every error compares like with like.
Per state:

* imagination error -- :func:`eva_lab.futures.feature_mse` of each candidate's imagined vs true
  future, per candidate kind, against copy-current's error mse(I_c, true) (predicting "nothing
  changes"), as a paired difference over states;
* pairwise Spearman -- the rank correlation between the M(M-1)/2 imagined pairwise distances
  (feature MSE between two candidates' imagined futures) and the true ones: does the world model
  see which chunks lead to different places;
* ranking -- the non-expert candidates ordered by closeness to the expert's true future, once by
  their imagined and once by their true futures: Spearman per state, and whether both pick the same
  closest candidate (top-1 agreement, a rate).

Means and the top-1 rate carry percentile bootstrap intervals that resample whole episodes
(``StatePoint.key``; states of one episode are correlated), per source (``StatePoint.source``:
held-out demonstrations, rollouts; :func:`eva_lab.stats.resampling.cluster_bootstrap`). States with an undefined
Spearman (constant distances) are left out of that mean and its n says so.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from eva_lab.agent import EvaAgent, policy_sidecar
from eva_lab.data.demos import DemoFile
from eva_lab.data.episodes import Episode
from eva_lab.envs import Env
from eva_lab.futures import feature_mse, true_consequence
from eva_lab.stats.formatting import error_bars, interval_text
from eva_lab.stats.resampling import cluster_bootstrap, paired_mean_difference
from eva_lab.validate import flag, int_at_least, non_negative_int, path_component, positive_int
from probes.common import evaluation_demos, evaluation_episodes, open_run, provenance
from probes.interventions import DEMO_SOURCE, N_BOOT, text_batch
from probes.simulate import Simulators, StatePoint

KINDS = ("proposal", "expert", "noisy", "reversed")
"""Candidate kinds, in the order of each state's candidates after the M - 3 proposals."""

NOISY_STD = 0.5
"""Standard deviation of the ``noisy`` candidate's Gaussian perturbation, in normalised action units."""


@dataclass(frozen=True)
class StateFutures:
    """The M candidates at one state: their kinds, raw chunks ``(M, H, d_a)``, the current features
    ``(N, d_v)`` and the imagined and true futures ``(M, N, d_v)``."""

    point: StatePoint
    kinds: tuple[str, ...]
    chunks: np.ndarray
    current: torch.Tensor
    imagined: torch.Tensor
    true: torch.Tensor


@dataclass(frozen=True)
class ConsequenceResult:
    """Per source: errors per kind, pairwise and ranking Spearman, top-1 agreement; plus every state's values."""

    sources: list[dict[str, Any]]
    states: list[dict[str, Any]]
    frames: dict[str, Any]
    timing: dict[str, float]
    settings: dict[str, Any]
    provenance: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- states ----------------------------------------------------------------------------------------
def demo_states(run_dir: Path, episodes: Sequence[Episode], points: int, horizon: int) -> list[StatePoint]:
    """``points`` evaluation-demonstration frames, evenly over episodes and time, never among the last H frames."""
    frames = [(e, t) for e, episode in enumerate(episodes) for t in range(episode.length - horizon)]
    if not frames:
        raise ValueError(f"no evaluation demonstration is longer than H={horizon} steps; expected T > H somewhere")
    chosen = [
        frames[i] for i in np.unique(np.linspace(0, len(frames) - 1, min(points, len(frames))).round().astype(int))
    ]
    states = []
    with DemoFile(evaluation_demos(run_dir)) as demos:
        for e, t in chosen:
            demo = demos.read(episodes[e].key, images=False)
            if demo.states is None or demo.seed is None:
                raise ValueError(f"demo {demo.key!r} of {demos.path} stores no MuJoCo states or seed; recollect it")
            states.append(StatePoint(demo.task, demo.seed, t, demo.states[t], DEMO_SOURCE, demo.key))
    return states


def demo_resolution(run_dir: Path) -> int:
    """The pixel resolution the evaluation demonstrations were rendered at (states are re-rendered alike)."""
    with DemoFile(evaluation_demos(run_dir)) as demos:
        stored = demos.attrs.get("resolution")
        if stored:
            return int(stored)
        key = demos.keys()[0]
        return int(demos.read_images(key, demos.views(key)[0], 0).shape[0])


def expert_chunk(env: Env, point: StatePoint, horizon: int, demos: DemoFile | None) -> np.ndarray:
    """The expert's raw ``(H, d_a)`` chunk from ``point``: the demonstration's next H actions for a
    demonstration frame, else Meta-World's scripted expert stepping in a branch of ``env``."""
    if point.source == DEMO_SOURCE and demos is not None:
        actions = demos.read(point.key, images=False).actions[point.t : point.t + horizon]
        if len(actions) != horizon:
            raise ValueError(f"demo {point.key!r} has no {horizon} actions after t={point.t}; pick an earlier frame")
        return np.asarray(actions, dtype=np.float32)
    from eva_lab.envs.metaworld_env import expert_chunk as scripted_chunk

    return scripted_chunk(env, horizon)


# -- candidates and futures ------------------------------------------------------------------------
def candidate_chunks(
    agent: EvaAgent, current: torch.Tensor, instruction: str, expert: np.ndarray, candidates: int, generator
) -> tuple[tuple[str, ...], np.ndarray]:
    """The kinds and raw chunks ``(M, H, d_a)`` of the M candidates (module docstring)."""
    proposals = candidates - 3
    noise = torch.randn((proposals, agent.horizon, agent.action_dim), generator=generator)
    tokens, mask = text_batch(agent, [instruction] * proposals)
    features = current[None].expand(proposals, -1, -1).to(agent.device)
    with torch.no_grad():
        proposal = agent.model.act(features, tokens, mask, mode="proposal", noise=noise.to(agent.device)).proposal
    proposal = proposal.cpu().numpy()
    raw = agent.normalizer.unnormalize(proposal)
    noisy = proposal[0] + NOISY_STD * torch.randn(proposal.shape[1:], generator=generator).numpy()
    if agent.config.action.kind == "delta":
        reversed_chunk = raw[0].copy()
        reversed_chunk[:, :3] *= -1.0
    else:
        reversed_chunk = np.repeat(raw[0][:1], agent.horizon, axis=0)
    chunks = [*raw, expert, agent.normalizer.unnormalize(noisy), reversed_chunk]
    kinds = ("proposal",) * proposals + ("expert", "noisy", "reversed")
    return kinds, np.stack(chunks).astype(np.float32)


def state_futures(
    agent: EvaAgent, sims: Simulators, point: StatePoint, candidates: int, generator, demos: DemoFile | None = None
) -> StateFutures:
    """At ``point``: the M candidates, the current features and each candidate's imagined and true o_{t+H} features."""
    env = sims.at(point)
    current = agent.encode_observation(env.observe()).features
    expert = expert_chunk(env, point, agent.horizon, demos)
    kinds, chunks = candidate_chunks(agent, current, env.instruction, expert, candidates, generator)
    imagined = agent.imagine_prefix(current, list(chunks), agent.horizon)
    true = agent.encode_observation([true_consequence(env, chunk) for chunk in chunks]).features
    return StateFutures(point, kinds, chunks, current, imagined, true)


# -- per-state measures ----------------------------------------------------------------------------
def spearman(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> float:
    """Spearman's rank correlation of two equally long samples (average ranks for ties); NaN when either is constant."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.ndim != 1 or x.shape != y.shape or x.size < 2:
        raise ValueError(f"spearman needs two 1-D samples of one length >= 2, got shapes {x.shape} and {y.shape}")
    if np.ptp(x) == 0.0 or np.ptp(y) == 0.0:
        return float("nan")
    from scipy.stats import rankdata

    return float(np.corrcoef(rankdata(x), rankdata(y))[0, 1])


def pairwise(futures: torch.Tensor) -> np.ndarray:
    """Feature MSE between every pair i < j of ``(M, N, d_v)`` futures: ``(M (M - 1) / 2,)``."""
    distances = feature_mse(futures[:, None], futures[None, :])
    i, j = np.triu_indices(futures.shape[0], k=1)
    return distances.numpy()[i, j].astype(np.float64)


def state_measures(futures: StateFutures) -> dict[str, Any]:
    """One state's errors per candidate, pairwise distances, ranking Spearman and top-1 agreement (JSON-able)."""
    kinds = futures.kinds
    expert = kinds.index("expert")
    others = [i for i in range(len(kinds)) if i != expert]
    target = futures.true[expert][None]
    imagined_close = feature_mse(futures.imagined[others], target).numpy()
    true_close = feature_mse(futures.true[others], target).numpy()
    imagined_pairs, true_pairs = pairwise(futures.imagined), pairwise(futures.true)
    point = futures.point
    return {
        "source": point.source,
        "key": point.key,
        "task": point.task,
        "t": point.t,
        "kinds": list(kinds),
        "imagination_error": feature_mse(futures.imagined, futures.true).tolist(),
        "copy_error": feature_mse(futures.current[None], futures.true).tolist(),
        "imagined_pairwise": imagined_pairs.tolist(),
        "true_pairwise": true_pairs.tolist(),
        "pairwise_spearman": spearman(imagined_pairs, true_pairs),
        "ranking_spearman": spearman(imagined_close, true_close),
        "top1": bool(np.argmin(imagined_close) == np.argmin(true_close)),
    }


# -- summary over states ---------------------------------------------------------------------------
def _interval(values: Sequence[float], episodes: Sequence[str], seed: int) -> dict[str, float] | None:
    """Mean and percentile bootstrap interval over ``episodes`` (each value's) of the finite ``values``
    (None when there is none)."""
    finite = [i for i, v in enumerate(values) if np.isfinite(v)]
    if not finite:
        return None
    return cluster_bootstrap([values[i] for i in finite], [episodes[i] for i in finite], N_BOOT, seed).to_dict()


def kind_errors(states: Sequence[dict[str, Any]], seed: int) -> dict[str, dict[str, Any]]:
    """Per candidate kind: imagination error, copy-current error and their paired difference over states."""
    out, episodes = {}, [state["key"] for state in states]
    for kind in KINDS:
        imagined, copy = [], []
        for state in states:
            rows = [i for i, k in enumerate(state["kinds"]) if k == kind]
            imagined.append(float(np.mean([state["imagination_error"][i] for i in rows])))
            copy.append(float(np.mean([state["copy_error"][i] for i in rows])))
        out[kind] = {
            "imagined": _interval(imagined, episodes, seed),
            "copy_current": _interval(copy, episodes, seed),
            "imagined_minus_copy": paired_mean_difference(copy, imagined, episodes, N_BOOT, seed).to_dict(),
        }
    return out


def summarise_source(source: str, states: Sequence[dict[str, Any]], seed: int) -> dict[str, Any]:
    """One source's states: errors per kind, mean Spearman (pairwise, ranking) and the top-1 agreement rate,
    every interval resampling episodes (states of one episode are correlated)."""
    agree, episodes = sum(state["top1"] for state in states), [state["key"] for state in states]
    top1 = cluster_bootstrap([float(s["top1"]) for s in states], episodes, N_BOOT, seed)
    return {
        "source": source,
        "states": len(states),
        "errors": kind_errors(states, seed),
        "pairwise_spearman": _interval([s["pairwise_spearman"] for s in states], episodes, seed),
        "ranking_spearman": _interval([s["ranking_spearman"] for s in states], episodes, seed),
        "top1": {"agree": agree, "n": len(states), "rate": agree / len(states), "low": top1.low, "high": top1.high},
    }


# -- the measurement -------------------------------------------------------------------------------
def check_candidates(candidates: Any) -> int:
    """M, the chunks per state: at least one proposal besides the expert and its two perturbations (the one rule
    of ``probe consequence`` and ``probe verify``)."""
    expected = "an integer >= 4 (at least one proposal, the expert and two perturbed)"
    return int_at_least("candidates", candidates, 4, expected)


def check_request(checkpoint: str, states: Any, points: int, candidates: int, seed: int, progress: bool) -> None:
    """``ValueError`` naming the first bad argument of :func:`measure_consequence`, before any work."""
    path_component("checkpoint", checkpoint, "a checkpoint name")
    positive_int("points", points)
    check_candidates(candidates)
    non_negative_int("seed", seed)
    flag("progress", progress)
    if states is not None and (
        isinstance(states, (str, bytes)) or not states or not all(isinstance(p, StatePoint) for p in states)
    ):
        raise ValueError(f"states must be None or a non-empty list of probes.simulate.StatePoint, got {states!r:.200}")


def measure_consequence(
    run_dir: str | Path,
    checkpoint: str = "stage3",
    states: Sequence[StatePoint] | None = None,
    points: int = 24,
    candidates: int = 8,
    seed: int = 0,
    progress: bool = True,
) -> ConsequenceResult:
    """Imagine and execute ``candidates`` chunks at each state (module docstring); ``states`` default to
    ``points`` held-out demonstration frames."""
    check_request(checkpoint, states, points, candidates, seed, progress)
    start = time.perf_counter()
    run, config = open_run(run_dir)
    sidecar = policy_sidecar(run.root, checkpoint)
    agent = EvaAgent.from_run(run.root, checkpoint)
    episodes, source = evaluation_episodes(run, config)
    if states is None:
        states = demo_states(run.root, episodes, points, agent.horizon)
    generator = torch.Generator().manual_seed(seed)
    measured = []
    with Simulators(demo_resolution(run.root)) as sims, DemoFile(evaluation_demos(run.root)) as demos:
        for point in tqdm(states, desc="consequence", disable=not progress):
            measured.append(state_measures(state_futures(agent, sims, point, candidates, generator, demos)))
    by_source = {s["source"]: [m for m in measured if m["source"] == s["source"]] for s in measured}
    elapsed = time.perf_counter() - start
    settings = {"checkpoint": checkpoint, "points": points, "candidates": candidates, "noisy_std": NOISY_STD}
    return ConsequenceResult(
        sources=[summarise_source(name, group, seed) for name, group in by_source.items()],
        states=measured,
        frames={"source": source, "states": len(measured)},
        timing={"total_s": elapsed, "ms_per_state": 1e3 * elapsed / len(measured)},
        settings={**settings, "seed": seed},
        provenance=provenance(run, config, {checkpoint: sidecar}, seed),
    )


# -- table, reading, figure ------------------------------------------------------------------------
def consequence_rows(data: dict) -> tuple[list[str], list[list[str]]]:
    """Headers and rows: per source and candidate kind, imagination vs copy-current error; then the Spearman
    and top-1 agreement per source."""
    headers = ["source (n states)", "candidate", "imagination error", "copy-current error", "imagined - copy", "rank"]
    rows = []
    for group in data["sources"]:
        label = f"{group['source']} ({group['states']})"
        for kind, errors in group["errors"].items():
            cells = [errors["imagined"], errors["copy_current"]]
            rows.append(
                [
                    label,
                    kind,
                    *(interval_text(c, 4) for c in cells),
                    interval_text(errors["imagined_minus_copy"], 4, sign=True),
                    "",
                ]
            )
        top1 = group["top1"]
        agreement = f"top-1 {top1['agree']}/{top1['n']} [{top1['low']:.2f}, {top1['high']:.2f}]"
        pairwise_rank = f"Spearman {interval_text(group['pairwise_spearman'], 2)}"
        ranking = f"Spearman {interval_text(group['ranking_spearman'], 2)}; {agreement}"
        rows.append([label, "pairwise distances", "", "", "", pairwise_rank])
        rows.append([label, "closeness to expert", "", "", "", ranking])
    return headers, rows


def _spearman_text(stats: dict[str, float] | None) -> str:
    if stats is None:
        return "undefined (constant distances)"
    if stats["low"] <= 0.0 <= stats["high"]:
        return f"not distinguishable from 0 at n = {stats['n']} states"
    return interval_text(stats, 2)


def consequence_reading(data: dict) -> str:
    """Per source: imagined vs true pairwise-distance Spearman, and the proposal's imagination vs copy-current."""
    sentences = []
    for group in data["sources"]:
        diff = group["errors"]["proposal"]["imagined_minus_copy"]
        if diff["low"] <= 0.0 <= diff["high"]:
            versus = f"is not distinguishable from copy-current at n = {diff['n']} states"
        else:
            verb = "beats" if diff["mean"] < 0 else "is worse than"
            versus = f"{verb} copy-current (imagined - copy error {interval_text(diff, 4, sign=True)})"
        top1 = group["top1"]
        sentences.append(
            f"On {group['source']}s, imagined and true distances between candidates rank alike with Spearman "
            f"{_spearman_text(group['pairwise_spearman'])}, the imagined closest-to-expert candidate is the true one "
            f"in {top1['agree']}/{top1['n']} states, and the proposal's imagination {versus}."
        )
    return " ".join(sentences)


def draw_consequence(data: dict):
    """Left: imagined vs true pairwise distance of every candidate pair; right: error per candidate kind."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(11.0, 4.4))
    scatter, bars = figure.subplots(1, 2)
    for group in data["sources"]:
        states = [s for s in data["states"] if s["source"] == group["source"]]
        x = np.concatenate([s["true_pairwise"] for s in states])
        y = np.concatenate([s["imagined_pairwise"] for s in states])
        scatter.scatter(x, y, s=8, alpha=0.5, label=group["source"])
    scatter.set(xlabel="true distance (feature MSE)", ylabel="imagined distance", title="pairs of candidates")
    scatter.legend(fontsize=8)
    width = 0.8 / (2 * len(data["sources"]))
    for g, group in enumerate(data["sources"]):
        for c, column in enumerate(("imagined", "copy_current")):
            stats = [group["errors"][kind][column] for kind in KINDS]
            offset = (2 * g + c - len(data["sources"]) + 0.5) * width
            means = np.array([s["mean"] for s in stats])
            label = f"{column} ({group['source']})"
            bars.bar(np.arange(len(KINDS)) + offset, means, width, yerr=error_bars(stats), label=label)
    bars.set(xticks=np.arange(len(KINDS)), xticklabels=KINDS, ylabel="error vs true o_t+H (feature MSE)")
    bars.legend(fontsize=7)
    figure.tight_layout()
    return figure
