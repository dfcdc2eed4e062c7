"""Chained imagination: the world model dreaming over many chunks.

The world model imagines one chunk ahead, I_f_hat = W(I_c, a_{t:t+H}) (paper Sec. 3.3, "world
model"; Sec. 4.3 scores that one step). Here its imagination is fed back as the next current
features, under the actions that were actually executed:

    I_hat_{t+H} = W(I_t, a_{t:t+H}),   I_hat_{t+(r+1)H} = W(I_hat_{t+rH}, a_{t+rH:t+(r+1)H}),  r = 1..R-1,

and each I_hat_{t+rH} is compared with the encoded frame that really followed, I_{t+rH}: latent
L1, MSE and per-token cosine, and the SSIM of its decoding by the run's diagnostic decoder D
against the true frame image (torchmetrics, data_range=1.0, per image, mean over views, as
:mod:`probes.fidelity` computes it). Next to it: copy-current (I_t itself as the prediction of
I_{t+rH}, decoded D(I_t)) and the decoder ceiling D(I_{t+rH}) (SSIM only).

Trajectories. (a) The run's held-out demonstrations (:func:`probes.common.evaluation_episodes`:
features from the cache, the expert's raw actions, which were executed to make the next frames;
images from :func:`probes.common.evaluation_demos`). (b) Closed-loop rollouts of the checkpoint
from the first ``rollouts`` test starts of every task (``eval_seed(i)``, the flow noise of
:func:`eva_lab.loop.decision_noise`, as ``eva-lab eval`` runs them), recorded through
:class:`eva_lab.loop.DecisionLoop`: the clipped actions it executed and, at every t that is a
multiple of H, the rendered observation and its encoding (with K dividing H these are decision
frames, encoded once for the decision anyway). Both are sampled at t = 0, H, 2H, ...; a chain
starts at each such point with at least one chunk ahead (at most ``starts`` per trajectory) and
runs until R chunks or the end of the trajectory, so later r have fewer chains: every row says
its n (episodes and chains), and each imagination-minus-copy difference is paired on the same chains.

Intervals. Per source and r, every metric is averaged per episode first; the mean over episodes
and its 95% percentile bootstrap interval resample episodes (chains of one episode are
correlated), and the differences are paired by episode (:func:`eva_lab.stats.paired_mean_difference`).

:func:`dream_chain` is the same chaining for one frame and a list of raw chunks (the dashboard's
"dream" mode). :func:`measure_dream` returns the :class:`DreamResult`; :func:`run_probe` also
writes ``probes/dream.json``, ``probes/dream.png`` (:func:`draw_dream`) and
``probes/dream_filmstrip.png`` (:func:`draw_filmstrip`: decoded imagination above, reality below).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from eva_lab.agent import Encoded, EvaAgent, check_features
from eva_lab.config import EvaConfig
from eva_lab.envs import eval_seed, make_env
from eva_lab.futures import feature_mse
from eva_lab.loop import DecisionLoop, DecisionSettings, decision_noise
from eva_lab.model.checkpoint import valid_sidecar
from eva_lab.run import RunDir
from eva_lab.stats import cluster_bootstrap, error_bars, interval_text, paired_mean_difference
from eva_lab.validate import (
    non_negative_int,
    optional_positive_int,
    path_component,
    positive_int,
)
from probes.common import (
    FrameSource,
    evaluation_demos,
    evaluation_episodes,
    open_run,
    provenance,
    save_figure,
    short_commit,
    write_result,
)

SOURCES: tuple[str, ...] = ("demos", "rollouts")
SOURCE_LABELS = {"demos": "held-out demos", "rollouts": "closed-loop rollouts"}
PREDICTIONS: tuple[str, ...] = ("dream", "copy_current")
"""The latent predictions of I_{t+rH}: the chained imagination and the current features."""
SSIM_CONDITIONS: tuple[str, ...] = ("dream", "copy_current", "ceiling")
LABELS = {"dream": "chained imagination", "copy_current": "copy-current", "ceiling": "decoder ceiling"}
METRICS: tuple[str, ...] = ("latent_l1", "latent_mse", "latent_cosine", "ssim")
CHAINS = 4
N_BOOT = 10_000
FIGURE, FILMSTRIP = "dream", "dream_filmstrip"
MAX_STEPS = 200
"""The rollouts' default time limit, that of the demo run's evaluations (``eval/*_t200.json``)."""


# -- the chain -----------------------------------------------------------------------------------
@torch.no_grad()
def imagine_next(imaginer: Any, features: torch.Tensor, chunks: torch.Tensor) -> torch.Tensor:
    """One link of the chain: W(features, chunks) for ``(B, N, d_v)`` features and normalised ``(B, H, d_a)`` chunks."""
    return imaginer.imagine(imaginer.encode_current(features), chunks)


def dream_chain(agent: EvaAgent, features: torch.Tensor, chunks: Sequence[np.ndarray]) -> list[torch.Tensor]:
    """The imagined features ``(N, d_v)`` (CPU) after each raw ``(H, d_a)`` chunk, each imagined from the last.

    ``features`` are I_c ``(N, d_v)`` of the start frame; the first output is
    ``agent.imagine_prefix(features, [chunks[0]], H)[0]``, the r-th is W(output r-1, chunks[r]).
    """
    check_features(features, agent.config)
    if isinstance(chunks, np.ndarray) or not isinstance(chunks, Sequence) or not chunks:
        raise ValueError(f"chunks must be a non-empty list of raw (H, d_a) chunks, got {type(chunks).__name__}")
    normalised = [agent.prefix_chunk(chunk, agent.horizon).to(agent.device) for chunk in chunks]
    current, out = features[None].to(agent.device), []
    for chunk in normalised:
        current = imagine_next(agent.model.imaginer, current, chunk[None])
        out.append(current[0].cpu())
    return out


# -- the dashboard's dream mode: dreaming ahead of the simulator --------------------------------
DREAM_NOISE_OFFSET = 10_000
"""Round r of :func:`dream_rollout` draws the flow noise of decision ``DREAM_NOISE_OFFSET + r``
(:func:`eva_lab.loop.decision_noise`), a decision index no episode reaches, so a dream never
reuses a live decision's noise and is the same every time it is made from the same state."""


def dream_noise(task: str, seed: int, chunks: int, horizon: int, action_dim: int) -> list[torch.Tensor]:
    """The flow noise ``(1, H, d_a)`` of rounds r = 1..``chunks`` of a dream in an episode of ``task`` from ``seed``."""
    positive_int("chunks", chunks)
    return [decision_noise(task, seed, DREAM_NOISE_OFFSET + r, horizon, action_dim) for r in range(1, chunks + 1)]


@dataclass
class DreamRound:
    """Round ``r`` of a dream: the raw chunk the policy proposed from the dreamed features I_hat_{t+(r-1)H},
    the world model's I_hat_{t+rH} ``dreamed`` ``(N, d_v)``, and what the simulator did with the same chunks:
    ``true_images`` ``{view: (h, w, 3)}`` uint8 of o_{t+rH} and their ``true_features`` ``(N, d_v)``;
    ``latent_error`` = feature_mse(dreamed, true) and ``copy_error`` = feature_mse(I_t, true)."""

    r: int
    chunk: np.ndarray
    dreamed: torch.Tensor
    true_images: dict[str, np.ndarray]
    true_features: torch.Tensor
    latent_error: float
    copy_error: float

    def to_dict(self) -> dict[str, Any]:
        """The round's chunk and errors (features and images are left out: they are large)."""
        return {
            "r": self.r,
            "chunk": self.chunk.tolist(),
            "latent_error": self.latent_error,
            "copy_error": self.copy_error,
        }


@dataclass
class DreamRollout:
    """A dream of ``len(rounds)`` chunks from features ``start`` ``(N, d_v)`` of o_t, with its flow-noise ``seed``."""

    task: str
    seed: int
    horizon: int
    start: torch.Tensor
    rounds: list[DreamRound]

    @property
    def chunks(self) -> list[np.ndarray]:
        """The raw ``(H, d_a)`` chunks in the order they were proposed (and executed)."""
        return [round_.chunk for round_ in self.rounds]

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "seed": self.seed,
            "horizon": self.horizon,
            "noise_decisions": [DREAM_NOISE_OFFSET + round_.r for round_ in self.rounds],
            "error": "feature_mse (mean squared difference of the (N, d_v) features)",
            "rounds": [round_.to_dict() for round_ in self.rounds],
        }


def dream_rollout(
    agent: EvaAgent,
    env: Any,
    observation: Any,
    instruction: str,
    chunks: int = CHAINS,
    noise: Sequence[torch.Tensor] | None = None,
    seed: int = 0,
    steps: int | None = None,
    encoded: Encoded | None = None,
) -> DreamRollout:
    """Dream ``chunks`` chunks ahead of o_t (``observation``, the state ``env`` is in) under the policy's own proposals.

    Round r: the policy proposes a chunk (Stage 2, ``mode="proposal"``, ``steps`` Euler steps) from
    the current features -- I_t for r = 1, the dream I_hat_{t+(r-1)H} after that -- and the world
    model imagines it, I_hat_{t+rH} = W(I_hat_{t+(r-1)H}, a), so the dreamed features are
    :func:`dream_chain` of the proposed chunks. The simulator executes the same chunks (clipped)
    one after the other inside one ``env.branch()``, so ``env`` is left exactly where it was, and
    o_{t+rH} after each is encoded to score the dream. ``noise``: one ``(1, H, d_a)`` flow sample
    per round (None: :func:`dream_noise` of ``env.task`` and ``seed``); ``encoded``: I_t if
    already encoded (None: encode ``observation``).
    """
    positive_int("chunks", chunks)
    noise = dream_noise(env.task, seed, chunks, agent.horizon, agent.action_dim) if noise is None else list(noise)
    if len(noise) != chunks:
        raise ValueError(f"noise must hold one flow sample per round ({chunks}), got {len(noise)}")
    start = (encoded or agent.encode_observation(observation)).features
    features, proposed, dreamed = start, [], []
    for sample in noise:
        decision = agent.decide(
            observation, instruction, mode="proposal", steps=steps, noise=sample, encoded=Encoded(features, 0.0)
        )
        proposed.append(decision.proposal_actions)
        features = agent.imagine_prefix(features, [proposed[-1]], agent.horizon)[0]
        dreamed.append(features)
    truths = simulate_chunks(env, proposed)
    rounds = []
    for r, (chunk, dream, truth) in enumerate(zip(proposed, dreamed, truths), start=1):
        true = agent.encode_observation(truth).features
        rounds.append(
            DreamRound(
                r, chunk, dream, truth.images, true, float(feature_mse(dream, true)), float(feature_mse(start, true))
            )
        )
    return DreamRollout(task=env.task, seed=seed, horizon=agent.horizon, start=start, rounds=rounds)


def simulate_chunks(env: Any, chunks: Sequence[np.ndarray]) -> list[Any]:
    """The observation after each raw ``(H, d_a)`` chunk (clipped), executed one after the other in one branch
    of ``env``'s simulator (:meth:`eva_lab.envs.Env.branch`: the episode is left exactly as it was)."""
    low, high = env.action_bounds
    out = []
    with env.branch():
        for chunk in chunks:
            actions = np.clip(np.asarray(chunk, dtype=np.float64), low, high)
            for i, action in enumerate(actions):
                step = env.step(action, observe=i == len(actions) - 1)
            out.append(step.observation)
    return out


# -- trajectories --------------------------------------------------------------------------------
@dataclass
class Trajectory:
    """One executed trajectory sampled every H steps.

    ``features`` ``(P, N, d_v)`` and ``images`` ``{view: (P, h, w, 3)}`` uint8 at t = 0, H, ..., (P-1)H;
    ``chunks`` ``(P-1, H, d_a)`` the raw actions executed between consecutive points.
    """

    source: str
    key: str
    task: str
    features: torch.Tensor
    chunks: np.ndarray
    images: dict[str, np.ndarray]
    success: bool | None = None

    @property
    def points(self) -> int:
        return int(self.features.shape[0])


def demo_trajectories(run: RunDir, config: EvaConfig) -> tuple[list[Trajectory], str]:
    """The evaluation demonstrations as trajectories (cached features, expert actions, stored images)."""
    from eva_lab.data.demos import DemoFile

    episodes, source = evaluation_episodes(run, config)
    horizon, out = config.action.horizon, []
    with DemoFile(evaluation_demos(run)) as demos:
        for episode in episodes:
            points = (episode.length - 1) // horizon + 1
            actions = episode.actions[: (points - 1) * horizon].numpy()
            dim = actions.shape[1]
            out.append(
                Trajectory(
                    source="demos",
                    key=episode.key,
                    task=episode.task,
                    features=episode.features[::horizon][:points].float(),
                    chunks=actions.reshape(points - 1, horizon, dim),
                    images={
                        v: demos.read_images(episode.key, v, slice(0, points * horizon, horizon))
                        for v in config.vision.views
                    },
                )
            )
    return out, source


def rollout_trajectory(agent: EvaAgent, env: Any, seed: int, settings: DecisionSettings) -> Trajectory:
    """One closed-loop episode from ``seed``: the executed actions and, every H steps, the frame and its features."""
    horizon, loop = agent.horizon, DecisionLoop(agent, env, settings)
    loop.reset(seed)
    features, images, actions = [], [], []
    while True:
        if loop.t % horizon == 0:
            features.append(loop.current_encoding().features)
            images.append(loop.current_observation().images)
        if loop.finished:
            break
        actions.extend(loop.step().executed)
    points = len(features)
    chunks = np.asarray(actions[: (points - 1) * horizon], dtype=np.float32)
    return Trajectory(
        source="rollouts",
        key=f"{env.task}/seed{seed}",
        task=env.task,
        features=torch.stack(features).float(),
        chunks=chunks.reshape(points - 1, horizon, agent.action_dim),
        images={v: np.stack([frame[v] for frame in images]) for v in agent.config.vision.views},
        success=loop.success,
    )


def rollout_trajectories(
    agent: EvaAgent, tasks: Sequence[str], rollouts: int, settings: DecisionSettings, resolution: int, progress: bool
) -> list[Trajectory]:
    """``rollouts`` closed-loop episodes per task from the test starts ``eval_seed(0..rollouts-1)``."""
    plan = [(task, i) for task in tasks for i in range(rollouts)]
    out = []
    for task, i in tqdm(plan, desc="dream rollouts", unit="episode", disable=not progress):
        with make_env(task, resolution=resolution) as env:
            out.append(rollout_trajectory(agent, env, eval_seed(i), settings))
    return out


# -- measuring one trajectory --------------------------------------------------------------------
def image_ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SSIM (data_range=1.0) per image of ``(B, views, 3, R, R)`` images, averaged over views: ``(B,)``."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    values = structural_similarity_index_measure(
        pred.flatten(0, 1).clamp(0, 1), target.flatten(0, 1), data_range=1.0, reduction="none"
    )
    return values.reshape(pred.shape[0], pred.shape[1]).mean(dim=1)


def latent_errors(pred: torch.Tensor, target: torch.Tensor) -> dict[str, np.ndarray]:
    """Per sample: mean |pred - target|, mean squared error, and the mean per-token cosine similarity."""
    diff = pred.double() - target.double()
    return {
        "latent_l1": diff.abs().mean(dim=(1, 2)).numpy(),
        "latent_mse": (diff**2).mean(dim=(1, 2)).numpy(),
        "latent_cosine": F.cosine_similarity(pred.double(), target.double(), dim=-1).mean(dim=1).numpy(),
    }


@dataclass
class Samples:
    """Per-chain values of one source: ``episode``, ``start`` and ``r`` index them; ``values[condition][metric]``."""

    episode: list[int] = field(default_factory=list)
    start: list[int] = field(default_factory=list)
    r: list[int] = field(default_factory=list)
    values: dict[str, dict[str, list[float]]] = field(
        default_factory=lambda: {c: {m: [] for m in METRICS} for c in SSIM_CONDITIONS}
    )

    def add(self, episode: int, starts: Sequence[int], r: int, scores: dict[str, dict[str, np.ndarray]]) -> None:
        self.episode += [episode] * len(starts)
        self.start += list(starts)
        self.r += [r] * len(starts)
        for condition, metrics in scores.items():
            for metric, values in metrics.items():
                self.values[condition][metric] += [float(v) for v in values]


@dataclass
class Strip:
    """A decoded filmstrip: ``imagined`` / ``real`` ``(R+1, views, 3, R_px, R_px)`` at r = 0..R, SSIM per r >= 1."""

    label: str
    imagined: torch.Tensor
    real: torch.Tensor
    ssim: list[float]


@torch.no_grad()
def measure_trajectory(
    plan: DreamPlan, trajectory: Trajectory, episode: int, out: Samples, strip: bool
) -> Strip | None:
    """Every chain of one trajectory into ``out``; the decoded chain from its first point when ``strip``."""
    from decoders.model import images_to_tensor

    config, agent = plan.config, plan.agent
    starts = list(range(min(trajectory.points - 1, plan.starts or trajectory.points)))
    if not starts:
        return None
    chunks = torch.stack([agent.prefix_chunk(c, agent.horizon) for c in trajectory.chunks]).to(agent.device)
    real = images_to_tensor(trajectory.images, config.vision.views, config.vision.resolution)
    decoded_true = plan.decoder(trajectory.features)
    current = trajectory.features[starts].to(agent.device)
    imagined, scores = [decoded_true[0]], []
    for r in range(1, plan.chains + 1):
        active = [p for p in starts if p + r < trajectory.points]
        if not active:
            break
        current = imagine_next(agent.model.imaginer, current[: len(active)], chunks[[p + r - 1 for p in active]])
        target = [p + r for p in active]
        dreamed = plan.decoder(current.cpu())
        ssim = {
            "dream": image_ssim(dreamed, real[target]),
            "copy_current": image_ssim(decoded_true[active], real[target]),
            "ceiling": image_ssim(decoded_true[target], real[target]),
        }
        latent = {
            "dream": latent_errors(current.cpu(), trajectory.features[target]),
            "copy_current": latent_errors(trajectory.features[active], trajectory.features[target]),
        }
        out.add(episode, active, r, {c: {**latent.get(c, {}), "ssim": ssim[c].double().numpy()} for c in ssim})
        imagined.append(dreamed[0])
        scores.append(float(ssim["dream"][0]))
    if not strip:
        return None
    label = f"{SOURCE_LABELS[trajectory.source]}: {trajectory.key} ({trajectory.task}), t = 0"
    return Strip(label, torch.stack(imagined), real[: len(imagined)], scores)


# -- statistics ----------------------------------------------------------------------------------
def episode_means(samples: Samples, r: int, condition: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(episode ids, the mean of ``metric`` over each episode's chains at ``r``), episodes in first-seen order."""
    rs, episodes = np.asarray(samples.r), np.asarray(samples.episode)
    values = np.asarray(samples.values[condition][metric], dtype=np.float64)
    chosen = np.flatnonzero(rs == r)
    ids = np.asarray(list(dict.fromkeys(episodes[chosen].tolist())), dtype=int)
    return ids, np.array([values[chosen][episodes[chosen] == e].mean() for e in ids])


@dataclass
class DreamRow:
    """One source at one chain length r: n, the latent metrics per prediction, SSIM per condition, and
    the chained imagination minus copy-current per metric (paired by episode)."""

    source: str
    r: int
    steps_ahead: int
    episodes: int
    chains: int
    latent_l1: dict[str, dict[str, float]]
    latent_mse: dict[str, dict[str, float]]
    latent_cosine: dict[str, dict[str, float]]
    ssim: dict[str, dict[str, float]]
    dream_minus_copy: dict[str, dict[str, float]]


def source_rows(source: str, samples: Samples, chains: int, horizon: int, seed: int) -> list[DreamRow]:
    """One :class:`DreamRow` per chain length r that has at least one chain."""
    rows = []
    for r in range(1, chains + 1):
        if r not in samples.r:
            break
        means = {
            (c, m): episode_means(samples, r, c, m)[1]
            for c in SSIM_CONDITIONS
            for m in METRICS
            if m == "ssim" or c in PREDICTIONS
        }
        boot = {"n_boot": N_BOOT, "seed": seed}
        latent = {
            m: {c: cluster_bootstrap(means[c, m], **boot).to_dict() for c in PREDICTIONS}
            for m in METRICS
            if m != "ssim"
        }
        rows.append(
            DreamRow(
                source=source,
                r=r,
                steps_ahead=r * horizon,
                episodes=int(means["dream", "ssim"].size),
                chains=samples.r.count(r),
                **latent,
                ssim={c: cluster_bootstrap(means[c, "ssim"], **boot).to_dict() for c in SSIM_CONDITIONS},
                dream_minus_copy={
                    m: paired_mean_difference(means["copy_current", m], means["dream", m], **boot).to_dict()
                    for m in METRICS
                },
            )
        )
    return rows


# -- plan, measure, write ------------------------------------------------------------------------
@dataclass
class DreamPlan:
    """What the probe measures: the agent (its world model and policy), the decoder and the settings."""

    run: RunDir
    config: EvaConfig
    checkpoint: str
    agent: EvaAgent
    decoder: Any
    sidecar: dict[str, Any]
    chains: int
    starts: int | None
    rollouts: int
    settings: DecisionSettings
    seed: int


def plan_probe(
    run_dir: Path,
    checkpoint: str,
    chains: int,
    starts: int | None,
    rollouts: int,
    execute: int,
    max_steps: int | None,
    seed: int,
    decoder_cache: Path | None = None,
) -> DreamPlan:
    """Check the arguments, load the agent of ``checkpoint`` and the run's diagnostic decoder (its own, else the
    cached one of its encoder in ``decoder_cache``, default the user cache)."""
    from decoders.train import load_decoder

    path_component("checkpoint", checkpoint, "a checkpoint name")
    positive_int("chains", chains)
    optional_positive_int("starts", starts, "every point with a chunk ahead")
    non_negative_int("rollouts", rollouts)
    non_negative_int("seed", seed)
    run, config = open_run(run_dir)
    horizon = config.action.horizon
    settings = DecisionSettings(mode="refined", execute=execute, max_steps=max_steps)
    if rollouts and horizon % execute:
        raise ValueError(
            f"execute K={execute} must divide the horizon H={horizon}, so that every H-th frame of a rollout "
            "is a decision frame; pass --execute with a divisor of H"
        )
    decoder = load_decoder(run.root, decoder_cache)
    if decoder is None:
        raise ValueError(
            f"{run.root} has no diagnostic decoder; train it with `eva-lab decoder train --run {run.root}`"
        )
    agent = EvaAgent.from_run(run.root, checkpoint)
    agent.model.eval()
    sidecar = valid_sidecar(run.checkpoint(checkpoint)) or {}
    return DreamPlan(run, config, checkpoint, agent, decoder, sidecar, chains, starts, rollouts, settings, seed)


@dataclass
class DreamResult:
    """Chained-imagination error against the number of chunks, per source (module docstring).

    ``rows``: one :class:`DreamRow` per source and r; ``rollouts``: which closed-loop episodes were
    recorded (task, seed, success, points); ``figure`` / ``filmstrip``: the PNGs in ``probes/``.
    """

    frames: dict[str, Any]
    rollouts: dict[str, Any]
    horizon: int
    chains: int
    rows: list[DreamRow]
    metrics: dict[str, str]
    figure: str
    filmstrip: str
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def strip_choice(trajectories: Sequence[Trajectory], chains: int) -> int | None:
    """The first trajectory with the longest chain from t = 0 (up to ``chains``), or None when none has a chunk."""
    lengths = [min(chains, t.points - 1) for t in trajectories]
    return None if not lengths or max(lengths) == 0 else lengths.index(max(lengths))


def measure_source(plan: DreamPlan, trajectories: Sequence[Trajectory], progress: bool) -> tuple[Samples, Strip | None]:
    """Every chain of every trajectory of one source, and the filmstrip of the chosen trajectory."""
    samples, strip, chosen = Samples(), None, strip_choice(trajectories, plan.chains)
    label = f"dream {trajectories[0].source}" if trajectories else "dream"
    for e, trajectory in enumerate(tqdm(trajectories, desc=label, unit="episode", disable=not progress)):
        made = measure_trajectory(plan, trajectory, e, samples, strip=e == chosen)
        strip = made or strip
    return samples, strip


def _metric_notes(config: EvaConfig) -> dict[str, str]:
    horizon = config.action.horizon
    return {
        "chain": f"I_hat_t+H = W(I_t, a_t:t+H); I_hat_t+(r+1)H = W(I_hat_t+rH, a_t+rH:t+(r+1)H), H = {horizon}, "
        "under the actions actually executed (normalised with the run's normaliser)",
        "latent": "mean |pred - I_t+rH| (L1), mean squared error, and the mean per-token cosine similarity",
        "ssim": "torchmetrics SSIM, data_range=1.0, per image, mean over views; decoded by the run's decoder "
        "against the true frame image (resized to the encoder resolution)",
        "copy_current": "I_t as the prediction of I_t+rH (decoded D(I_t))",
        "ceiling": "D(I_t+rH), the decoded true features",
        "intervals": "per episode mean over its chains, then a 95% percentile bootstrap over episodes; "
        "differences (chained imagination minus copy-current) paired by episode",
    }


@torch.no_grad()
def measure(plan: DreamPlan, progress: bool) -> tuple[DreamResult, list[Strip]]:
    """The result (with the figure names run_probe writes) and the filmstrips of each source."""
    run, config = plan.run, plan.config
    demos, source = demo_trajectories(run, config)
    tasks = list(dict.fromkeys(t.task for t in demos))
    resolution = int(next(iter(demos[0].images.values())).shape[1])
    rollouts = rollout_trajectories(plan.agent, tasks, plan.rollouts, plan.settings, resolution, progress)
    rows, strips = [], []
    for name, trajectories in (("demos", demos), ("rollouts", rollouts)):
        samples, strip = measure_source(plan, trajectories, progress)
        rows += source_rows(name, samples, plan.chains, config.action.horizon, plan.seed)
        strips += [strip] if strip is not None else []
    made_by = provenance(run, config, {plan.checkpoint: plan.sidecar}, plan.seed)
    result = DreamResult(
        frames=FrameSource(source, tuple(t.key for t in demos), sum(t.points for t in demos)).to_dict(),
        rollouts={
            "split": "test",
            "episodes": [{"key": t.key, "task": t.task, "success": t.success, "points": t.points} for t in rollouts],
            "seeds": [eval_seed(i) for i in range(plan.rollouts)],
            "successes": sum(bool(t.success) for t in rollouts),
        },
        horizon=config.action.horizon,
        chains=plan.chains,
        rows=rows,
        metrics=_metric_notes(config),
        figure=f"{FIGURE}.png",
        filmstrip=f"{FILMSTRIP}.png",
        settings={
            "checkpoint": plan.checkpoint,
            "chains": plan.chains,
            "starts": plan.starts,
            "rollouts_per_task": plan.rollouts,
            "execute": plan.settings.execute,
            "max_steps": plan.settings.max_steps,
            "mode": plan.settings.mode,
            "images": str(evaluation_demos(run)),
        },
        provenance=made_by,
    )
    return result, strips


def measure_dream(
    run_dir: Path,
    checkpoint: str = "stage3",
    chains: int = CHAINS,
    starts: int | None = None,
    rollouts: int = 2,
    execute: int = 8,
    max_steps: int | None = MAX_STEPS,
    seed: int = 0,
    progress: bool = True,
    decoder_cache: Path | None = None,
) -> DreamResult:
    """Chain the world model's imagination along held-out demos and rollouts for r = 1..``chains`` chunks.

    ``starts``: chains per trajectory (from t = 0, every H frames; None: every point with a chunk
    ahead); ``rollouts``: closed-loop episodes per task (0: none); ``execute``: K of the rollouts
    (it must divide H); ``max_steps``: their time limit (None: the environment's); ``seed``: the
    bootstrap's; ``decoder_cache``: the decoder cache's root. Prints nothing, writes nothing.
    """
    plan = plan_probe(run_dir, checkpoint, chains, starts, rollouts, execute, max_steps, seed, decoder_cache)
    return measure(plan, progress)[0]


def run_probe(
    run_dir: Path,
    checkpoint: str = "stage3",
    chains: int = CHAINS,
    starts: int | None = None,
    rollouts: int = 2,
    execute: int = 8,
    max_steps: int | None = MAX_STEPS,
    seed: int = 0,
    progress: bool = True,
    decoder_cache: Path | None = None,
) -> tuple[DreamResult, Path]:
    """:func:`measure_dream`, then write ``probes/dream.json``, ``dream.png`` and ``dream_filmstrip.png``."""
    plan = plan_probe(run_dir, checkpoint, chains, starts, rollouts, execute, max_steps, seed, decoder_cache)
    result, strips = measure(plan, progress)
    data = result.to_dict()
    save_figure(draw_dream(data), plan.run.probe_figure(FIGURE))
    title = (
        f"run {plan.run.name} | preset {plan.config.name} | {plan.checkpoint} | H = {result.horizon} | "
        f"commit {short_commit(result.provenance['commit'])}"
    )
    save_figure(draw_filmstrip(strips, plan.config.vision.views, title), plan.run.probe_figure(FILMSTRIP))
    return result, write_result(plan.run, "dream", result)


# -- figures -------------------------------------------------------------------------------------
STYLES = {"dream": "-", "copy_current": "--", "ceiling": ":"}
COLOURS = {"demos": "tab:blue", "rollouts": "tab:orange"}


def _curve(ax: Any, rows: list[dict[str, Any]], metric: str, condition: str, source: str) -> None:
    stats = [row[metric][condition] for row in rows]
    rs = [row["r"] for row in rows]
    means = np.array([s["mean"] for s in stats])
    ax.errorbar(
        rs,
        means,
        yerr=error_bars(stats),
        linestyle=STYLES[condition],
        color=COLOURS[source],
        marker="o",
        capsize=3,
        label=f"{LABELS[condition]} ({SOURCE_LABELS[source]})",
    )


def draw_dream(data: dict[str, Any]) -> Any:
    """Latent L1, cosine and decoded SSIM against r, chained imagination vs copy-current (and the decoder
    ceiling), for demos and rollouts, with 95% bootstrap intervals over episodes."""
    from matplotlib.figure import Figure

    panels = (("latent_l1", "latent L1 to I_t+rH"), ("latent_cosine", "per-token cosine"), ("ssim", "decoded SSIM"))
    figure = Figure(figsize=(13, 3.8))
    axes = figure.subplots(1, len(panels))
    for ax, (metric, title) in zip(axes, panels):
        for source in SOURCES:
            rows = [row for row in data["rows"] if row["source"] == source]
            for condition in SSIM_CONDITIONS if metric == "ssim" else PREDICTIONS:
                if rows:
                    _curve(ax, rows, metric, condition, source)
        ax.set_xlabel(f"chained chunks r (x H = {data['horizon']} steps)")
        ax.set_title(title, fontsize=9)
        ax.xaxis.get_major_locator().set_params(integer=True)
    axes[-1].legend(fontsize=7)
    p = data["provenance"]
    figure.suptitle(
        f"chained imagination | run {p['run']} | preset {p['config']} | {data['settings']['checkpoint']} | "
        f"seed {p['seed']} | commit {short_commit(p['commit'])}",
        fontsize=8,
    )
    return figure


def draw_filmstrip(strips: Sequence[Strip], views: Sequence[str], title: str) -> Any:
    """Per strip and view: decoded imagination above, the real frames below, r = 0 (start) .. R."""
    from matplotlib.figure import Figure

    columns = max((strip.real.shape[0] for strip in strips), default=1)
    rows = [(strip, v, kind) for strip in strips for v in range(len(views)) for kind in ("imagined", "real")]
    figure = Figure(figsize=(1.6 * columns + 0.4, 1.7 * max(len(rows), 1) + 0.5))
    axes = figure.subplots(max(len(rows), 1), columns, squeeze=False, gridspec_kw={"hspace": 0.5})
    for ax in axes.flat:
        ax.set_axis_off()
    for ax_row, (strip, v, kind) in zip(axes, rows):
        images = strip.imagined if kind == "imagined" else strip.real
        for r in range(images.shape[0]):
            ax_row[r].imshow(images[r, v].clamp(0, 1).permute(1, 2, 0).numpy())
            label = "D(I_t)" if kind == "imagined" and r == 0 else f"r = {r}"
            if kind == "imagined" and r > 0:
                label += f", SSIM {strip.ssim[r - 1]:.3f}"
            ax_row[r].set_title(label, fontsize=6)
        ax_row[0].text(-0.1, 0.5, f"{kind}\n{views[v]}", transform=ax_row[0].transAxes, ha="right", fontsize=6)
    for strip, ax_row in zip(strips, axes[:: 2 * len(views)]):
        ax_row[0].annotate(strip.label, (0, 1.3), xycoords="axes fraction", fontsize=7, weight="bold")
    figure.suptitle(title, fontsize=8)
    return figure


# -- table and reading ---------------------------------------------------------------------------
HEADERS = [
    "trajectories",
    "r (steps ahead)",
    "n episodes / chains",
    "L1: imagination",
    "L1: copy-current",
    "L1 difference [95%]",
    "cosine: imagination / copy",
    "SSIM: imagination",
    "SSIM: copy-current",
    "SSIM: ceiling",
    "SSIM difference [95%]",
]


def dream_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """The table: one row per source and r (intervals: bootstrap over episodes)."""
    rows = [
        [
            SOURCE_LABELS[row["source"]],
            f"{row['r']} ({row['steps_ahead']})",
            f"{row['episodes']} / {row['chains']}",
            interval_text(row["latent_l1"]["dream"], 4),
            interval_text(row["latent_l1"]["copy_current"], 4),
            interval_text(row["dream_minus_copy"]["latent_l1"], 4, sign=True),
            f"{row['latent_cosine']['dream']['mean']:.4f} / {row['latent_cosine']['copy_current']['mean']:.4f}",
            interval_text(row["ssim"]["dream"], 3),
            interval_text(row["ssim"]["copy_current"], 3),
            interval_text(row["ssim"]["ceiling"], 3),
            interval_text(row["dream_minus_copy"]["ssim"], 3, sign=True),
        ]
        for row in data["rows"]
    ]
    return HEADERS, rows


BELOW = "below copy-current"


def _verdict(difference: dict[str, float]) -> str:
    """Where the chained imagination's L1 stands against copy-current, by the paired interval over episodes
    (one episode has no interval to read, so no verdict)."""
    if difference["n"] < 2:
        return "no verdict without an interval at n = 1"
    if difference["high"] < 0:
        return f"{BELOW} at n = {difference['n']}"
    if difference["low"] > 0:
        return f"above copy-current at n = {difference['n']}"
    return f"not distinguishable at n = {difference['n']}"


def _source_reading(rows: list[dict[str, Any]]) -> str:
    last = rows[-1]
    head = (
        f"on {SOURCE_LABELS[last['source']]}, after r = {last['r']} chunks the chained imagination's latent L1 is "
        f"{last['latent_l1']['dream']['mean']:.4f} against {last['latent_l1']['copy_current']['mean']:.4f} for "
        f"copy-current ({_verdict(last['dream_minus_copy']['latent_l1'])} episodes)"
    )
    verdicts = [_verdict(row["dream_minus_copy"]["latent_l1"]) for row in rows]
    below = next((i for i, verdict in enumerate(verdicts) if not verdict.startswith(BELOW)), len(rows))
    if below == len(rows):
        return head + f"; it stays below copy-current at every r = 1..{last['r']}"
    if not below:
        return head + f"; already at r = {rows[0]['r']} it is {verdicts[0]}"
    up_to, then = rows[below - 1]["r"], rows[below]["r"]
    return head + f"; it stays below copy-current up to r = {up_to}; at r = {then} it is {verdicts[below]}"


def dream_reading(data: dict[str, Any]) -> str:
    """One or two sentences from the rows: per source, the L1 after the longest chain against copy-current,
    and up to which r it stays below (paired 95% intervals over episodes)."""
    parts = [
        _source_reading(rows) for rows in ([row for row in data["rows"] if row["source"] == s] for s in SOURCES) if rows
    ]
    if not parts:
        return "No trajectory had a chunk ahead of any start, so nothing was chained."
    text = "; ".join(parts)
    return text[0].upper() + text[1:] + "."


# -- the command ---------------------------------------------------------------------------------
def command(
    run: Path,
    checkpoint: str = "stage3",
    chains: int = CHAINS,
    starts: int | None = None,
    rollouts: int = 2,
    execute: int = 8,
    max_steps: int | None = MAX_STEPS,
    seed: int = 0,
    decoder_cache: Path | None = None,
) -> int:
    """Chained imagination: the world model's imagination fed back as the next current features, r = 1..R chunks.

    Along held-out demonstrations and closed-loop rollouts, under the actions actually executed:
    latent error and decoded SSIM of the imagination after r chunks against the encoded frames
    that followed, next to copy-current. Writes probes/dream.json, probes/dream.png and
    probes/dream_filmstrip.png.

    Args:
        run: The run directory (runs/NAME).
        checkpoint: Checkpoint whose world model dreams and whose policy drives the rollouts.
        chains: R, the most chunks chained (>= 1).
        starts: Chains per trajectory, from t = 0 every H frames (default: every frame with a chunk ahead).
        rollouts: Closed-loop episodes per task from the test starts (0: demonstrations only).
        execute: K, the executed prefix of each rollout decision (must divide H).
        max_steps: Time limit of the rollouts (default 200, as the demo run's evaluations).
        seed: Seed of the bootstrap (>= 0).
        decoder_cache: Root of the decoder cache (overrides $EVA_LAB_DECODER_CACHE; default
            ~/.cache/eva-lab/decoders); a run's own decoder comes first.
    """
    from rich.console import Console
    from rich.table import Table

    result, path = run_probe(
        run, checkpoint, chains, starts, rollouts, execute, max_steps, seed, decoder_cache=decoder_cache
    )
    data = result.to_dict()
    headers, rows = dream_rows(data)
    table = Table(title=f"chained imagination (H = {result.horizon})", caption=dream_reading(data))
    for i, header in enumerate(headers):
        table.add_column(header, justify="left" if i == 0 else "right")
    for row in rows:
        table.add_row(*row)
    console = Console()
    console.print(table)
    console.print(f"probe dream: wrote {path}, {path.with_name(result.figure)} and {path.with_name(result.filmstrip)}")
    return 0
