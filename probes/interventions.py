"""Does the refiner use what it imagines? Offline interventions on the Verify step.

The refiner R(c_t, I_f_hat, a^0) (paper Sec. 3.5) reads the world model's imagination I_f_hat of
the proposal a^0. Here every held-out demonstration frame is decided once per future of
:data:`eva_lab.futures.FUTURES` -- the imagination (the paper), the proposal's true consequence
(``oracle``), the current features (``current``), the training mean future (``mean``) and another
frame's imagination (``shuffled``) -- with the same flow noise per frame for every future, so the
proposal is the same and only the refiner's future input changes (paper Sec. 3.6, Algorithm 2).

Frames. The run's evaluation episodes (:func:`probes.common.evaluation_episodes`: the held-out set
when collected), every frame of Stage 3's index set (t <= T-2), evenly subsampled to ``max_frames``
when given. Their MuJoCo states and seeds come from :func:`probes.common.evaluation_demos`.

Per frame and future:

* refinement -- ||a_R - a^0||_2 over the normalised chunk (:func:`eva_lab.futures.refinement_size`);
* change -- ||a_R - a_R^imagined||_2, how far the replaced future moved the refinement (0 for
  ``imagined``);
* masked L1 -- sum_h m_h ||a_R,h - a*_h||_1 / (d_a sum_h m_h) against the expert chunk a* (the
  demonstration's next H actions, normalised, padded and masked where the episode ends exactly as
  Stage 3's sampler builds its target, ``eva_lab.data.samplers``), the refiner's own training loss
  L_refine per frame. The proposal's masked L1 is the reference row.

The oracle future of a frame is computed by setting a simulator to the frame's state
(:class:`probes.simulate.Simulators` at the demonstrations' resolution), executing the raw proposal
(clipped) in a branch (:func:`eva_lab.futures.true_consequence`) and encoding o_{t+H} with the
agent's encoder (:func:`true_outcomes`, which the exposure probe shares); this is the slow part and
is timed (``timing``). Every mean carries a percentile bootstrap interval over episodes (per-episode
means resampled), and each future's masked L1 is compared with the imagined row's as a paired
difference over episodes (:func:`eva_lab.stats.resampling.paired_mean_difference`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from eva_lab.agent import EvaAgent, policy_sidecar
from eva_lab.data.demos import DemoFile
from eva_lab.data.episodes import Episode
from eva_lab.data.samplers import _FlatEpisodes
from eva_lab.futures import FUTURES, reference_futures, refinement_size, true_consequence
from eva_lab.loop import noise_seed
from eva_lab.stats.formatting import interval_text
from eva_lab.stats.resampling import cluster_bootstrap, paired_mean_difference
from eva_lab.validate import flag, non_negative_int, optional_positive_int, path_component
from probes.common import evaluation_demos, evaluation_episodes, open_run, provenance
from probes.simulate import Simulators, StatePoint

BATCH = 64
"""Frames per batched model call."""

N_BOOT = 10_000
"""Bootstrap resamples of every interval."""

MAX_FRAMES = 400
"""Default frame budget: about 60 s of one core on the demo run's 20 held-out demonstrations (oracle ~90 ms a frame)."""

DEMO_SOURCE = "held-out demonstration"
"""``StatePoint.source`` of an evaluation demonstration's frame."""


@dataclass(frozen=True)
class FrameDecisions:
    """Normalised ``(F, H, d_a)`` chunks of F frames under one future: the proposal, the refinement
    from that future, and the refinement from the imagination (the default) of the same proposal;
    and the world model's t+H imagination of the proposal ``(F, N, d_v)``, whichever future was read."""

    proposal: torch.Tensor
    refined: torch.Tensor
    default_refined: torch.Tensor
    imagined: torch.Tensor


@dataclass(frozen=True)
class InterventionRow:
    """One future (or ``proposal``, the reference) over the frames: means with 95% intervals over episodes.

    ``refinement`` and ``change`` are ``None`` for the proposal row; ``l1_minus_imagined`` is the
    paired difference mean(L1 of this row - L1 of the imagined row) over per-episode means.
    """

    future: str
    frames: int
    episodes: int
    refinement: dict[str, float] | None
    change: dict[str, float] | None
    l1: dict[str, float]
    l1_minus_imagined: dict[str, float] | None


@dataclass(frozen=True)
class InterventionResult:
    """What :func:`measure_interventions` measured: frames, one row per future, references, timing, provenance."""

    frames: dict[str, Any]
    rows: list[InterventionRow]
    references: dict[str, Any]
    timing: dict[str, float]
    settings: dict[str, Any]
    provenance: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- frames and targets ----------------------------------------------------------------------------
def pick_frames(episodes: Sequence[Episode], max_frames: int | None) -> list[tuple[int, int]]:
    """``(episode, t)`` of Stage 3's index set (t <= T-2), evenly subsampled to ``max_frames`` when given."""
    frames = [(e, t) for e, episode in enumerate(episodes) for t in range(episode.length - 1)]
    if not frames:
        raise ValueError(f"none of the {len(episodes)} evaluation episodes has 2 frames; expected T >= 2")
    if max_frames is None or max_frames >= len(frames):
        return frames
    return [frames[i] for i in np.unique(np.linspace(0, len(frames) - 1, max_frames).round().astype(int))]


def expert_targets(agent: EvaAgent, episodes: Sequence[Episode], frames: Sequence[tuple[int, int]]):
    """Stage 3's target chunk and mask of each frame: ``(F, H, d_a)`` normalised and ``(F, H)`` bool.

    The same construction as ``Sampler.sample`` for stages 2 and 3 (``eva_lab.data.samplers``): the
    expert's next min(H, T - t) actions, padded with the stationary action, valid where t + h <= T-1.
    """
    data = _FlatEpisodes(episodes, agent.config, agent.normalizer)
    episode = torch.tensor([e for e, _ in frames], dtype=torch.long)
    t = torch.tensor([t for _, t in frames], dtype=torch.long)
    keep = (data.length[episode] - t).clamp(max=agent.horizon)
    return data.chunk(data.positions(episode, t), keep)


def masked_l1(chunk: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per chunk, sum_h m_h ||chunk_h - target_h||_1 / (d_a sum_h m_h): L_refine of one sample, ``(B,)``."""
    if chunk.shape != target.shape or valid.shape != chunk.shape[:2] or valid.dtype != torch.bool:
        raise ValueError(
            f"masked L1 needs chunk and target (B, H, d_a) and a bool mask (B, H); got {tuple(chunk.shape)}, "
            f"{tuple(target.shape)} and {tuple(valid.shape)} {valid.dtype}"
        )
    per_step = (chunk.float() - target.float()).abs().sum(dim=-1)
    return (per_step * valid).sum(dim=1) / (chunk.shape[-1] * valid.sum(dim=1).clamp_min(1))


def frame_points(run_dir: Path, episodes: Sequence[Episode], frames: Sequence[tuple[int, int]]):
    """The :class:`StatePoint` of each frame and the resolution the demonstrations were rendered at."""
    points, demos_cache = [], {}
    with DemoFile(evaluation_demos(run_dir)) as demos:
        first = episodes[frames[0][0]].key
        resolution = int(demos.attrs.get("resolution") or demos.read_images(first, demos.views(first)[0], 0).shape[0])
        for e, t in frames:
            key = episodes[e].key
            if key not in demos_cache:
                demos_cache[key] = demos.read(key, images=False)
            demo = demos_cache[key]
            if demo.states is None or demo.seed is None:
                raise ValueError(f"demo {key!r} of {demos.path} stores no MuJoCo states or seed; recollect it")
            points.append(StatePoint(demo.task, demo.seed, t, demo.states[t], DEMO_SOURCE, key))
    return points, resolution


# -- decisions -------------------------------------------------------------------------------------
def text_batch(agent: EvaAgent, instructions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """T_e of each instruction, zero-padded to the longest: ``(B, L, d_t)`` and the mask ``(B, L)``."""
    rows = [agent.instruction_tokens(text) for text in instructions]
    length = max(row.shape[0] for row in rows)
    tokens = torch.zeros(len(rows), length, agent.config.text.dim, device=agent.device)
    mask = torch.zeros(len(rows), length, dtype=torch.bool, device=agent.device)
    for i, row in enumerate(rows):
        tokens[i, : row.shape[0]], mask[i, : row.shape[0]] = row, True
    return tokens, mask


def decide_frames(
    agent: EvaAgent,
    features: torch.Tensor,
    instructions: Sequence[str],
    noise: torch.Tensor,
    future: torch.Tensor | None,
    batch: int = BATCH,
    steps: int | None = None,
) -> FrameDecisions:
    """Refined decisions of F frames from ``noise`` ``(F, H, d_a)``, the refiner reading ``future`` ``(F, N, d_v)``.

    ``future=None`` is the imagination (then ``default_refined`` is ``refined`` itself). Batches of
    ``batch`` frames, ``steps`` Euler steps (None: the checkpoint's own); the proposal depends only on
    the features, the instruction, the noise and S, so another world model imagining leaves it as it is.
    """
    parts: list[tuple[torch.Tensor, ...]] = []
    for start in range(0, features.shape[0], batch):
        rows = slice(start, start + batch)
        tokens, mask = text_batch(agent, instructions[rows])
        substitute = None if future is None else _constant_future(future[rows].to(agent.device))
        decision = agent.model.act(
            features[rows].to(agent.device), tokens, mask, steps=steps, noise=noise[rows].to(agent.device),
            imagine=True, future_for=substitute,
        )  # fmt: skip
        default = decision.refined if future is None else decision.default_refined
        parts.append(tuple(x.cpu() for x in (decision.proposal, decision.refined, default, decision.proposal_future)))
    return FrameDecisions(*(torch.cat(column) for column in zip(*parts)))


def _constant_future(future: torch.Tensor) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    return lambda proposal, imagined: future


@dataclass(frozen=True)
class TrueOutcomes:
    """What the proposals really cause: E(o_{t+H}) ``(F, N, d_v)`` and the end effector's displacement ``(F,)`` (m)."""

    features: torch.Tensor
    displacement: np.ndarray


def true_outcomes(
    agent: EvaAgent, points: Sequence[StatePoint], proposals: np.ndarray, resolution: int, progress: bool
) -> TrueOutcomes:
    """Each raw proposal ``(F, H, d_a)`` executed (clipped) from its point's state in a branch of a simulator
    (:func:`eva_lab.futures.true_consequence`; nothing else is disturbed): the encoded o_{t+H} -- the oracle
    future -- and ||ee(o_{t+H}) - ee(o_t)||_2. The one implementation of the oracle future offline."""
    observations, displacement = [], []
    with Simulators(resolution) as sims:
        for point, chunk in tqdm(list(zip(points, proposals)), desc="oracle", disable=not progress):
            env = sims.at(point)
            start = np.array(env.ee_pos, dtype=np.float64)
            observations.append(true_consequence(env, chunk))
            displacement.append(float(np.linalg.norm(observations[-1].ee_pos - start)))
    features = torch.cat(
        [agent.encode_observation(observations[i : i + BATCH]).features for i in range(0, len(observations), BATCH)]
    )
    return TrueOutcomes(features, np.asarray(displacement, dtype=np.float64))


def substitute_futures(
    agent: EvaAgent, run_dir: Path, points: Sequence[StatePoint], features: torch.Tensor, oracle: torch.Tensor
) -> tuple[dict[str, torch.Tensor | None], dict[str, Any]]:
    """The refiner's future per name of :data:`FUTURES` for every frame (``None``: the imagination), and the
    references' description. ``shuffled`` picks the bank entry by the stable key (task, seed, t)."""
    references = reference_futures(run_dir, agent)
    shuffled = torch.stack([references.shuffled(noise_seed(p.task, p.seed, p.t)) for p in points])
    futures = {
        "imagined": None,
        "oracle": oracle,
        "current": features,
        "mean": references.mean.expand_as(features),
        "shuffled": shuffled,
    }
    return {name: futures[name] for name in FUTURES}, references.description


# -- statistics ------------------------------------------------------------------------------------
def episode_means(values: torch.Tensor | np.ndarray, episode: np.ndarray) -> np.ndarray:
    """Per-episode means of per-frame ``values``, in order of first appearance of each episode."""
    values = np.asarray(values, dtype=np.float64)
    return np.array([values[episode == e].mean() for e in dict.fromkeys(episode.tolist())])


def intervention_rows(
    decisions: dict[str, FrameDecisions], target: torch.Tensor, valid: torch.Tensor, episode: np.ndarray, seed: int
) -> list[InterventionRow]:
    """The proposal's row, then one per future: refinement, change, masked L1 and L1 - imagined L1 over episodes."""
    frames, episodes = len(episode), len(set(episode.tolist()))
    proposal = decisions["imagined"].proposal
    imagined_l1 = episode_means(masked_l1(decisions["imagined"].refined, target, valid), episode)

    def row(name: str, chunk: torch.Tensor, refinement, change) -> InterventionRow:
        l1 = episode_means(masked_l1(chunk, target, valid), episode)
        return InterventionRow(
            future=name,
            frames=frames,
            episodes=episodes,
            refinement=refinement,
            change=change,
            l1=cluster_bootstrap(l1, n_boot=N_BOOT, seed=seed).to_dict(),
            l1_minus_imagined=None
            if name == "imagined"
            else paired_mean_difference(imagined_l1, l1, n_boot=N_BOOT, seed=seed).to_dict(),
        )

    rows = [row("proposal", proposal, None, None)]
    for name, d in decisions.items():
        sizes = [episode_means(refinement_size(d.refined, ref), episode) for ref in (d.proposal, d.default_refined)]
        refinement, change = (cluster_bootstrap(s, n_boot=N_BOOT, seed=seed).to_dict() for s in sizes)
        rows.append(row(name, d.refined, refinement, change))
    return rows


# -- the measurement -------------------------------------------------------------------------------
def check_request(checkpoint: str, max_frames: int | None, seed: int, progress: bool) -> None:
    """``ValueError`` naming the first bad argument of :func:`measure_interventions`, before any work."""
    path_component("checkpoint", checkpoint, "a checkpoint name")
    optional_positive_int("max_frames", max_frames, "every frame")
    non_negative_int("seed", seed)
    flag("progress", progress)


def load_refining_agent(run_dir: Path, checkpoint: str, imagine_with: str = "") -> tuple[EvaAgent, dict[str, Any]]:
    """The agent of a Stage 3 checkpoint whose refiner reads the future, and its sidecar; loaded once.

    ``imagine_with`` names another checkpoint whose world model imagines (``eva_lab.train.load.load_eva``;
    empty: the checkpoint's own); c_t, the policy and the refiner stay the checkpoint's.
    """
    sidecar = policy_sidecar(run_dir, checkpoint)
    agent = EvaAgent.from_run(run_dir, checkpoint, imagine_with=imagine_with)
    refiner = agent.model.refiner
    if refiner is None or not refiner.use_future:
        raise ValueError(
            f"checkpoint {checkpoint!r} has no refiner that reads the future, so its future cannot be replaced; "
            "pick a Stage 3 checkpoint with a future branch (e.g. stage3)"
        )
    return agent, sidecar


def measure_interventions(
    run_dir: str | Path,
    checkpoint: str = "stage3",
    max_frames: int | None = MAX_FRAMES,
    seed: int = 0,
    progress: bool = True,
) -> InterventionResult:
    """Decide every chosen held-out frame under each future of :data:`FUTURES` (module docstring)."""
    check_request(checkpoint, max_frames, seed, progress)
    start = time.perf_counter()
    run, config = open_run(run_dir)
    agent, sidecar = load_refining_agent(run.root, checkpoint)
    episodes, source = evaluation_episodes(run, config)
    frames = pick_frames(episodes, max_frames)
    points, resolution = frame_points(run.root, episodes, frames)
    features = torch.stack([episodes[e].features[t].float() for e, t in frames])
    instructions = [episodes[e].instruction for e, _ in frames]
    generator = torch.Generator().manual_seed(seed)
    noise = torch.randn((len(frames), agent.horizon, agent.action_dim), generator=generator)
    imagined = decide_frames(agent, features, instructions, noise, None)
    oracle_start = time.perf_counter()
    raw = agent.normalizer.unnormalize(imagined.proposal.numpy())
    oracle = true_outcomes(agent, points, raw, resolution, progress).features
    oracle_s = time.perf_counter() - oracle_start
    futures, references = substitute_futures(agent, run.root, points, features, oracle)
    decisions = {"imagined": imagined}
    for name in tqdm([n for n in futures if n != "imagined"], desc="futures", disable=not progress):
        decisions[name] = decide_frames(agent, features, instructions, noise, futures[name])
    target, valid = expert_targets(agent, episodes, frames)
    episode = np.array([e for e, _ in frames])
    rows = intervention_rows(decisions, target, valid, episode, seed)
    keys = sorted({episodes[e].key for e, _ in frames})
    timing = {"oracle_s": oracle_s, "oracle_ms_per_frame": 1e3 * oracle_s / len(frames)}
    return InterventionResult(
        frames={"source": source, "demo_keys": keys, "frames": len(frames), "episodes": len(keys)},
        rows=rows,
        references=references,
        timing={"total_s": time.perf_counter() - start, **timing},
        settings={"checkpoint": checkpoint, "max_frames": max_frames, "seed": seed, "resolution": resolution},
        provenance=provenance(run, config, {checkpoint: sidecar}, seed),
    )


# -- table and reading -----------------------------------------------------------------------------
def interventions_rows(data: dict) -> tuple[list[str], list[list[str]]]:
    """Headers and formatted rows of the interventions table (one row per future, the proposal first)."""
    headers = [
        "refiner's future",
        "n frames (episodes)",
        "refinement ||a_R - a^0||",
        "change vs imagined ||a_R - a_R^im||",
        "masked L1 to expert",
        "L1 - imagined L1",
    ]
    rows = [
        [
            "none (proposal a^0)" if row["future"] == "proposal" else row["future"],
            f"{row['frames']} ({row['episodes']})",
            interval_text(row["refinement"]),
            interval_text(row["change"]),
            interval_text(row["l1"]),
            interval_text(row["l1_minus_imagined"], sign=True),
        ]
        for row in data["rows"]
    ]
    return headers, rows


def _difference_text(stats: dict[str, float], what: str) -> str:
    """``what`` X [lo, hi], or "not distinguishable at n = ..." when the interval contains 0."""
    if stats["low"] <= 0.0 <= stats["high"]:
        return f"{what} is not distinguishable at n = {stats['n']} episodes"
    return f"{what} is {interval_text(stats, sign=True)}"


def interventions_reading(data: dict) -> str:
    """Two sentences: the future with the lowest masked L1, oracle vs imagined, and how far the refinement moves."""
    rows = {row["future"]: row for row in data["rows"]}
    futures = [name for name in rows if name != "proposal"]
    best = min(futures, key=lambda name: rows[name]["l1"]["mean"])
    first = (
        f"The lowest masked L1 to the expert chunk comes with the {best} future ({interval_text(rows[best]['l1'])}); "
        + _difference_text(rows["oracle"]["l1_minus_imagined"], "oracle minus imagined")
        + "."
    )
    second = (
        f" Replacing the imagination moves the refined chunk by {interval_text(rows['shuffled']['change'])} "
        f"under shuffled vs {interval_text(rows['oracle']['change'])} under oracle "
        f"(the refinement itself is {interval_text(rows['imagined']['refinement'])})."
    )
    return first + second
