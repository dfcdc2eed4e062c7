"""Attention attribution of the Verify step: where do the refiner's proposal tokens look?

A refiner that uses what it imagines must at least attend to the imagined future. This probe
reads the attention probabilities of the existing named hooks (``eva_lab/model/hooks.py``;
``refiner.blocks.{l}.attn_weights`` and ``world_model.blocks.{l}.attn_weights``, each
``(B, heads, T_q, T_k)``) and reports, per layer, the share of one token group's attention that
falls on each group of keys:

* refiner (paper Sec. 3.5): the proposal queries U (the last H rows of every block: the joint
  sequence is current C (N), future F (N), proposal U (H), no mask; the last block queries U alone)
  on current / future / proposal keys;
* world model (paper Sec. 3.3): the future queries Q (the last N rows: the sequence is current
  C (N), action A (H), future Q (N) under the mask M, which lets Q see all three; the last block
  queries Q alone) on current / action / future keys -- how much of the imagination is read from
  the chunk it is asked about.

Each share is averaged over heads and the group's queries per frame; the shares of a frame sum to
1. The trivial reference is the uniform share: a group's tokens over all tokens the queries see.

Frames: up to ``max_frames`` evaluation frames (:func:`probes.common.evaluation_episodes`, the
held-out set when the run has one), evenly spaced. At each frame the decision is the agent's: the
proposal a^0 from flow noise drawn with ``seed`` (Euler steps of the checkpoint), its imagination
I_f_hat = W(I_c, a^0) by the world model that imagines (the joint pass, whose imagination equals
the fast path's) and the refinement R(c_t, I_f_hat, a^0). Every mean carries a 95% percentile
bootstrap interval that resamples episodes (frames of one episode are not independent).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from eva_lab.data.episodes import Episode
from eva_lab.model.attention import WORLD_MODEL_BRANCHES
from eva_lab.model.eva import Eva
from eva_lab.model.hooks import capture
from eva_lab.model.world_model import WorldModel
from eva_lab.stats.resampling import cluster_bootstrap
from eva_lab.validate import non_negative_int, path_component, positive_int
from probes.common import FrameSource, evaluation_episodes, open_run, provenance
from probes.heatmap import pick_frames

N_BOOT = 10_000
BATCH = 32
"""Frames per forward pass (attention probabilities are materialised: (B, heads, T, T) per layer)."""
MODULES = ("refiner", "world_model")
QUERIES = {"refiner": "proposal", "world_model": "future"}
"""The token group whose attention each module's shares describe."""
LABELS = {"refiner": "refiner (proposal queries)", "world_model": "world model (future queries)"}
GROUPS = ("current", "future", "action", "proposal")
"""Every key group either module has, in table column order."""


@dataclass
class ModuleAttribution:
    """One module's shares: ``layers[l][group]`` is {mean, low, high} (fractions of 1) over frames.

    ``groups`` in sequence order with their ``tokens``; ``uniform[group]`` = tokens / all tokens seen.
    """

    module: str
    queries: str
    groups: list[str]
    tokens: dict[str, int]
    uniform: dict[str, float]
    layers: list[dict[str, dict[str, float]]]


@dataclass
class AttributionResult:
    frames: dict[str, Any]
    episodes: int
    modules: dict[str, ModuleAttribution]
    checks: dict[str, float]
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- shares ----------------------------------------------------------------------------------------
def group_shares(weights: torch.Tensor, query_rows: int, sizes: Sequence[int]) -> torch.Tensor:
    """``(B, groups)``: the last ``query_rows`` queries' attention on each key group, mean over heads and queries.

    ``weights`` ``(B, heads, T_q, T_k)`` are attention probabilities; ``sizes`` split the T_k keys
    into consecutive groups (the sequence order of the module).
    """
    if weights.ndim != 4 or sum(sizes) != weights.shape[-1] or not 0 < query_rows <= weights.shape[-2]:
        raise ValueError(
            f"attention weights {tuple(weights.shape)} do not fit {query_rows} query rows and key groups {list(sizes)}"
        )
    per_key = weights[:, :, -query_rows:, :].double().mean(dim=(1, 2))
    return torch.stack([part.sum(dim=-1) for part in per_key.split(list(sizes), dim=-1)], dim=-1)


# -- the decision at a batch of frames ---------------------------------------------------------
def _imaginer_name(model: Eva) -> str:
    return "world_model" if model.imagine_world_model is None else "imagine_world_model"


@torch.no_grad()
def batch_shares(
    model: Eva, features: torch.Tensor, text: torch.Tensor, mask: torch.Tensor, noise: torch.Tensor
) -> dict[str, list[torch.Tensor]]:
    """Per module, per layer, ``(B, groups)`` shares of one batch of decisions (module docstring)."""
    refiner, imaginer = model.refiner, model.imaginer
    decision = model.act(features, text, mask, mode="proposal", noise=noise)
    with capture(model, [f"{_imaginer_name(model)}.blocks.*.attn_weights"]) as wm_cache:
        future, _ = imaginer(features, decision.proposal)
    with capture(model, ["refiner.blocks.*.attn_weights"]) as refiner_cache:
        refiner(decision.c_t, future, decision.proposal)
    n, h = imaginer.num_tokens, imaginer.horizon
    wm_sizes = [n, h, n]
    refiner_sizes = [n] * (len(refiner.branch_names) - 1) + [h]
    return {
        "world_model": [group_shares(w[0], n, wm_sizes) for w in _by_layer(wm_cache)],
        "refiner": [group_shares(w[0], h, refiner_sizes) for w in _by_layer(refiner_cache)],
    }


def _by_layer(cache: dict[str, list[torch.Tensor]]) -> list[list[torch.Tensor]]:
    """The cache's tensors in block order (names ``...blocks.{l}.attn_weights``)."""
    return [cache[name] for name in sorted(cache, key=lambda name: int(name.split(".")[-2]))]


def _batches(episodes: Sequence[Episode], chosen: Sequence[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    """``chosen`` frames in batches of at most :data:`BATCH`, each from one episode (one instruction)."""
    by_episode: dict[int, list[tuple[int, int]]] = {}
    for e, t in chosen:
        by_episode.setdefault(e, []).append((e, t))
    return [frames[i : i + BATCH] for frames in by_episode.values() for i in range(0, len(frames), BATCH)]


def frame_shares(
    model: Eva, episodes: Sequence[Episode], chosen: Sequence[tuple[int, int]], seed: int, progress: bool
) -> tuple[dict[str, list[np.ndarray]], np.ndarray]:
    """Per module, per layer, the ``(frames, groups)`` shares of every chosen frame, and each frame's episode."""
    generator = torch.Generator().manual_seed(seed)
    horizon, dim = model.config.action.horizon, model.config.action.dim
    collected: dict[str, list[list[torch.Tensor]]] = {m: [] for m in MODULES}
    owners = []
    for batch in tqdm(_batches(episodes, chosen), desc="attribution", disable=not progress):
        episode = episodes[batch[0][0]]
        features = torch.stack([episode.features[t] for _, t in batch]).float()
        text = episode.text_tokens.float().expand(len(batch), -1, -1)
        mask = episode.text_mask.expand(len(batch), -1)
        noise = torch.randn((len(batch), horizon, dim), generator=generator)
        for module, layers in batch_shares(model, features, text, mask, noise).items():
            collected[module].append(layers)
        owners += [e for e, _ in batch]
    shares = {m: [torch.cat(layer).numpy() for layer in zip(*parts)] for m, parts in collected.items()}
    return shares, np.asarray(owners)


# -- the measurement ---------------------------------------------------------------------------
def _module_groups(model: Eva) -> dict[str, tuple[list[str], dict[str, int]]]:
    """Key groups of each module in sequence order, with their token counts."""
    n, h = model.config.vision.num_tokens, model.config.action.horizon
    refiner_groups = list(model.refiner.branch_names)
    tokens = {"current": n, "future": n, "action": h, "proposal": h}
    return {
        "refiner": (refiner_groups, {g: tokens[g] for g in refiner_groups}),
        "world_model": (list(WORLD_MODEL_BRANCHES), {g: tokens[g] for g in WORLD_MODEL_BRANCHES}),
    }


@dataclass(frozen=True)
class MeasuredFrames:
    """What a refiner probe measures on: the run, its config, the Stage 3 Eva and its sidecar, the evaluation
    episodes (held-out demonstrations, or training ones named as such by ``source``) and the chosen frames."""

    run: Any
    config: Any
    model: Eva
    sidecar: dict[str, Any]
    episodes: list[Episode]
    source: str
    chosen: list[tuple[int, int]]


def measured_frames(run_dir: str | Path, checkpoint: str, max_frames: int, seed: int) -> MeasuredFrames:
    """The checks of a refiner probe's request, its checkpoint (which must have a refiner and a world model)
    and up to ``max_frames`` evaluation frames."""
    from eva_lab.train.load import load_eva

    path_component("checkpoint", checkpoint, "a checkpoint name")
    positive_int("max_frames", max_frames)
    non_negative_int("seed", seed)
    run, config = open_run(run_dir)
    model, sidecar = load_eva(run.root, name=checkpoint)
    if model.refiner is None:
        raise ValueError(f"checkpoint {checkpoint!r} has no refiner (a Stage 2 policy); choose a Stage 3 checkpoint")
    if not isinstance(model.imaginer, WorldModel) or not isinstance(model.world_model, WorldModel):
        raise ValueError(f"checkpoint {checkpoint!r} has no world model to attribute (raw-features c_t)")
    episodes, source = evaluation_episodes(run, config)
    chosen = pick_frames([e.length for e in episodes], max_frames)
    return MeasuredFrames(run, config, model, sidecar, episodes, source, chosen)


def measure_attribution(
    run_dir: str | Path, checkpoint: str = "stage3", max_frames: int = 256, seed: int = 0, progress: bool = True
) -> AttributionResult:
    """Per-layer attention shares of the refiner's proposal queries and the world model's future queries."""
    measured = measured_frames(run_dir, checkpoint, max_frames, seed)
    run, config, model, sidecar = measured.run, measured.config, measured.model, measured.sidecar
    episodes, source, chosen = measured.episodes, measured.source, measured.chosen
    shares, owners = frame_shares(model, episodes, chosen, seed, progress)
    modules, worst = {}, 0.0
    for module, (groups, tokens) in _module_groups(model).items():
        total = sum(tokens.values())
        layers = []
        for layer in shares[module]:
            worst = max(worst, float(np.abs(layer.sum(axis=1) - 1.0).max()))
            layers.append(
                {g: cluster_bootstrap(layer[:, i], owners, N_BOOT, seed).to_dict() for i, g in enumerate(groups)}
            )
        modules[module] = ModuleAttribution(
            module, QUERIES[module], groups, tokens, {g: tokens[g] / total for g in groups}, layers
        )
    used = sorted(set(owners.tolist()))
    frames = FrameSource(source, tuple(episodes[i].key for i in used), len(chosen))
    return AttributionResult(
        frames=frames.to_dict(),
        episodes=len(used),
        modules=modules,
        checks={"max_share_sum_error": worst},
        settings={"checkpoint": checkpoint, "max_frames": max_frames, "seed": seed, "n_boot": N_BOOT},
        provenance=provenance(run, config, {checkpoint: sidecar}, seed),
    )


# -- table, reading, figure ----------------------------------------------------------------------
def _percent(value: dict[str, float]) -> str:
    return f"{100 * value['mean']:.1f}% [{100 * value['low']:.1f}, {100 * value['high']:.1f}]"


def attribution_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table: one row per module and layer (share on each key group, 95% interval), then the uniform share."""
    headers = ["module", "layer", *GROUPS, "n (frames / episodes)"]
    rows = []
    for module in MODULES:
        part = data["modules"][module]
        for layer, shares in enumerate(part["layers"]):
            first = next(iter(shares.values()))
            cells = [_percent(shares[g]) if g in shares else "-" for g in GROUPS]
            rows.append([LABELS[module], str(layer), *cells, f"{first['n']} / {first['clusters']}"])
        uniform = [f"{100 * part['uniform'][g]:.1f}%" if g in part["uniform"] else "-" for g in GROUPS]
        rows.append([LABELS[module], "uniform", *uniform, "-"])
    return headers, rows


def _versus_uniform(share: dict[str, float], uniform: float) -> str:
    """How ``share`` compares with the uniform share: above / below, or not distinguishable (interval holds it)."""
    if share["low"] <= uniform <= share["high"]:
        return f"not distinguishable from the uniform share of {100 * uniform:.1f}% at n = {share['n']} frames"
    side, points = "above" if share["mean"] > uniform else "below", 100 * abs(share["mean"] - uniform)
    amount = f"{points:.1f}" if points >= 0.1 else f"{points:.2g}"
    return f"{amount} points {side} the uniform share of {100 * uniform:.1f}%"


def attribution_reading(data: dict[str, Any]) -> str:
    """One sentence per module on its last layer: the share on the imagined future / the action chunk vs uniform."""
    refiner, world = data["modules"]["refiner"], data["modules"]["world_model"]
    tokens, total = refiner["tokens"], sum(refiner["tokens"].values())
    last = refiner["layers"][-1]
    if "future" in last:
        share = last["future"]
        first = (
            f"In the last refiner layer the proposal tokens put {_percent(share)} of their attention on the imagined "
            f"future ({tokens['future']} future tokens of {total}), "
            f"{_versus_uniform(share, refiner['uniform']['future'])}."
        )
    else:
        first = "This refiner has no future branch, so its proposal tokens cannot attend to an imagined future."
    action = world["layers"][-1]["action"]
    wm_total, versus = sum(world["tokens"].values()), _versus_uniform(action, world["uniform"]["action"])
    second = (
        f"In the last world-model layer the future queries put {_percent(action)} on the action chunk "
        f"({world['tokens']['action']} action tokens of {wm_total}), {versus}."
    )
    return f"{first} {second}"


COLOURS = {"current": "#4c72b0", "future": "#dd8452", "action": "#55a868", "proposal": "#c44e52"}


def draw_attribution(data: dict[str, Any]) -> Any:
    """Stacked bars of the key-group shares per layer, one panel per module; the last bar is the uniform share."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(10.0, 4.2))
    axes = figure.subplots(1, len(MODULES), sharey=True)
    for ax, module in zip(axes, MODULES):
        part = data["modules"][module]
        columns = [{g: s["mean"] for g, s in layer.items()} for layer in part["layers"]] + [part["uniform"]]
        labels = [f"layer {i}" for i in range(len(part["layers"]))] + ["uniform"]
        bottom = np.zeros(len(columns))
        for group in part["groups"]:
            heights = np.array([column[group] for column in columns])
            ax.bar(labels, heights, bottom=bottom, color=COLOURS[group], label=group, edgecolor="white")
            bottom += heights
        ax.set_title(LABELS[module])
        ax.set_ylim(0, 1)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize="small", title="keys")
    axes[0].set_ylabel("share of attention")
    n = data["frames"]["frames"]
    figure.suptitle(f"Attention attribution over {n} evaluation frames of {data['episodes']} episodes")
    return figure
