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
correlated), and the differences are paired by episode (:func:`eva_lab.stats.resampling.paired_mean_difference`).

:func:`probes.dream_chain.dream_chain` is the same chaining for one frame and a list of raw chunks;
:func:`dream_rollout` (the dashboard's "dream" mode) chains the policy's own proposals and has the
simulator execute them. :func:`measure_dream` returns the :class:`probes.dream_measure.DreamResult`;
:func:`run_probe` also writes ``probes/dream.json``, ``probes/dream.png`` and
``probes/dream_filmstrip.png`` (decoded imagination above, reality below; both drawn by
:mod:`probes.dream_figures`). The command prints the table of :mod:`probes.dream_table`, which the
report's section (:mod:`reports.dream`) shows too.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eva_lab.agent import Encoded, EvaAgent
from eva_lab.futures import feature_mse
from eva_lab.loop import DecisionSettings, decision_noise
from eva_lab.model.checkpoint import valid_sidecar
from eva_lab.validate import (
    non_negative_int,
    optional_positive_int,
    path_component,
    positive_int,
)
from probes.common import open_run, save_figure, short_commit, write_result
from probes.dream_figures import draw_dream, draw_filmstrip
from probes.dream_measure import FIGURE, FILMSTRIP, DreamPlan, DreamResult, measure
from probes.dream_table import dream_reading, dream_rows

CHAINS = 4
MAX_STEPS = 200
"""The rollouts' default time limit, that of the demo run's evaluations (``eval/*_t200.json``)."""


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
    :func:`probes.dream_chain.dream_chain` of the proposed chunks. The simulator executes the same
    chunks (clipped) one after the other inside one ``env.branch()``, so ``env`` is left exactly
    where it was, and o_{t+rH} after each is encoded to score the dream. ``noise``: one ``(1, H, d_a)`` flow sample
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
