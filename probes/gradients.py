"""Gradient attributions of the refined chunk to the refiner's inputs (captum; paper Sec. 3.5).

The refiner reads three token groups: the current state c_t (N tokens), the imagined future
I_f_hat (N tokens) and the proposal a^0 (H tokens). Its attention shares (probes/attribution.py)
say where the proposal queries look; gradients say what moves the output. Both are computed
with captum on the same scalar:

    F(x) = < R(x) - R(x_0), u >,   u = (R(x*) - R(x_0)) / ||R(x*) - R(x_0)||

the refined chunk's displacement from the baseline's chunk along the direction it actually
moved, so F(x_0) = 0 and F(x*) = ||R(x*) - R(x_0)|| (one scalar per decision; x* the decision's
inputs). The baseline x_0 (``baseline_inputs``) is each input's mean: c_t = 0 (the refiner's
LayerNorm turns it into its bias), the future = the world model's feature mean (normalised to
0), the proposal = 0 (the mean normalised action).

* Integrated gradients (Sundararajan et al. 2017): attributions whose sum over every input
  element equals F(x*) - F(x_0) (completeness, up to the Riemann error of ``steps``).
* Saliency: |dF/dx| at x* (captum's ``Saliency``), no baseline.

A token's attribution is the sum of its elements' attributions (signed, for IG) or the L2 norm
of its gradient (saliency); a group's share is the sum of its tokens' absolute attributions
over all groups' (:func:`group_shares`). Per-patch maps of the current and future tokens have
the layout of the patch-norm maps (probes/patch_norm.py), so the two can be read side by side.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from captum.attr import IntegratedGradients, Saliency

from eva_lab.model.refiner import Refiner
from eva_lab.run import RunDir
from eva_lab.stats.formatting import interval_text
from eva_lab.stats.resampling import cluster_bootstrap
from eva_lab.validate import choice, positive_int
from probes.common import write_result

METHODS = ("integrated_gradients", "saliency")
IG_STEPS = 32
N_BOOT = 10_000
INPUTS = ("current", "future", "proposal")


@dataclass
class Attributions:
    """One method's attributions of a batch of B decisions.

    ``tokens[group]`` is ``(B, tokens)`` float64 (signed for IG, >= 0 for saliency);
    ``output_change`` is F(x*) - F(x_0) per decision (IG's completeness target, ``(B,)``);
    ``completeness_error`` is |sum of IG attributions - output_change| per decision (zeros for saliency).
    """

    method: str
    tokens: dict[str, np.ndarray]
    output_change: np.ndarray
    completeness_error: np.ndarray


def baseline_inputs(refiner: Refiner, c_t: torch.Tensor, future: torch.Tensor | None, proposal: torch.Tensor):
    """The stated baseline x_0 of each input the refiner reads (module docstring), same shapes."""
    base = {"current": torch.zeros_like(c_t), "proposal": torch.zeros_like(proposal)}
    if refiner.use_future:
        base["future"] = refiner.feature_norm.mean.to(future).expand_as(future).clone()
    return base


def _groups(refiner: Refiner) -> tuple[str, ...]:
    return tuple(g for g in INPUTS if g != "future" or refiner.use_future)


def _objective(refiner: Refiner, groups: tuple[str, ...], reference: torch.Tensor, direction: torch.Tensor):
    """F as a function of the inputs in ``groups`` order (module docstring)."""

    def forward(*inputs: torch.Tensor) -> torch.Tensor:
        given = dict(zip(groups, inputs))
        refined = refiner(given["current"], given.get("future"), given["proposal"])
        batch = refined.shape[0]
        repeats = batch // reference.shape[0]
        moved = refined - reference.repeat(repeats, 1, 1)
        return (moved * direction.repeat(repeats, 1, 1)).flatten(1).sum(dim=1)

    return forward


def attribute(
    refiner: Refiner,
    c_t: torch.Tensor,
    future: torch.Tensor | None,
    proposal: torch.Tensor,
    method: str = "integrated_gradients",
    steps: int = IG_STEPS,
) -> Attributions:
    """``method``'s attributions of the refined chunk to c_t, the future and the proposal (module docstring)."""
    choice("method", method, METHODS)
    positive_int("steps", steps)
    groups = _groups(refiner)
    given = {"current": c_t, "future": future, "proposal": proposal}
    inputs = tuple(given[g].detach().float() for g in groups)
    base = baseline_inputs(refiner, c_t, future, proposal)
    baselines = tuple(base[g].detach().float() for g in groups)
    with torch.no_grad():
        reference = refiner(*_ordered(baselines, groups))
        moved = refiner(*_ordered(inputs, groups)) - reference
        direction = moved / moved.flatten(1).norm(dim=1).clamp_min(1e-12)[:, None, None]
    forward = _objective(refiner, groups, reference, direction)
    with torch.enable_grad():
        if method == "saliency":
            raw = Saliency(forward).attribute(tuple(x.clone().requires_grad_() for x in inputs), abs=True)
            tokens = {g: a.double().norm(dim=-1).numpy() for g, a in zip(groups, raw)}
            change = moved.flatten(1).norm(dim=1).double().numpy()
            return Attributions(method, tokens, change, np.zeros_like(change))
        raw, delta = IntegratedGradients(forward).attribute(
            inputs, baselines=baselines, n_steps=steps, method="gausslegendre", return_convergence_delta=True
        )
    tokens = {g: a.double().sum(dim=-1).detach().numpy() for g, a in zip(groups, raw)}
    change = moved.flatten(1).norm(dim=1).double().numpy()
    return Attributions(method, tokens, change, np.abs(delta.detach().double().numpy()))


def _ordered(values: tuple[torch.Tensor, ...], groups: tuple[str, ...]) -> tuple:
    given = dict(zip(groups, values))
    return given["current"], given.get("future"), given["proposal"]


def group_shares(attributions: Attributions) -> dict[str, np.ndarray]:
    """Per group, ``(B,)`` its share of the absolute token attributions (the shares of a decision sum to 1)."""
    totals = {g: np.abs(t).sum(axis=1) for g, t in attributions.tokens.items()}
    whole = np.maximum(sum(totals.values()), 1e-300)
    return {g: total / whole for g, total in totals.items()}


def patch_maps(attributions: Attributions, group: str, views: int, grid: int) -> np.ndarray:
    """``(B, views, grid, grid)`` absolute attributions of one image-token group (``current`` or ``future``)."""
    choice("group", group, tuple(g for g in ("current", "future") if g in attributions.tokens))
    tokens = np.abs(attributions.tokens[group])
    if tokens.shape[1] != views * grid * grid:
        raise ValueError(f"{tokens.shape[1]} {group} tokens do not form {views} views of {grid}x{grid} patches")
    return tokens.reshape(-1, views, grid, grid)


# -- the probe: shares over held-out decisions ---------------------------------------------------
@dataclass
class GradientResult:
    """Per method, per input group, the mean share {mean, low, high, ...} over decisions; the refiner's
    last-layer attention shares of the same decisions next to them; IG's completeness error."""

    frames: dict[str, Any]
    episodes: int
    groups: list[str]
    shares: dict[str, dict[str, dict[str, float]]]
    completeness: dict[str, float]
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)


ATTENTION = "attention (last refiner layer)"


def measure_gradients(
    run_dir: str | Path, checkpoint: str = "stage3", max_frames: int = 64, seed: int = 0, steps: int = IG_STEPS
) -> GradientResult:
    """IG and saliency shares of the refined chunk per input group, with the attention shares (module docstring)."""
    from probes.attribution import batch_shares
    from probes.decisions import held_out_decisions

    positive_int("steps", steps)
    held = held_out_decisions(run_dir, checkpoint, max_frames, seed)
    model, groups = held.model, list(_groups(held.model.refiner))
    per: dict[str, dict[str, list[np.ndarray]]] = {m: {g: [] for g in groups} for m in (*METHODS, ATTENTION)}
    relative = []
    for b in held.batches:
        for method in METHODS:
            found = attribute(model.refiner, b.c_t, b.future, b.proposal, method, steps)
            for g, share in group_shares(found).items():
                per[method][g].append(share)
            if method == "integrated_gradients":
                relative.append(found.completeness_error / np.maximum(found.output_change, 1e-12))
        attention = batch_shares(model, b.features, b.text, b.mask, b.noise)["refiner"][-1].numpy()
        for i, g in enumerate(groups):
            per[ATTENTION][g].append(attention[:, i])
    owners = held.episodes
    shares = {
        m: {g: cluster_bootstrap(np.concatenate(v), owners, N_BOOT, seed).to_dict() for g, v in by_group.items()}
        for m, by_group in per.items()
    }
    relative = np.concatenate(relative)
    return GradientResult(
        frames=held.frames,
        episodes=len(set(owners.tolist())),
        groups=groups,
        shares=shares,
        completeness={"max_relative_error": float(relative.max()), "mean_relative_error": float(relative.mean())},
        settings={"checkpoint": checkpoint, "max_frames": max_frames, "seed": seed, "steps": steps, "n_boot": N_BOOT},
        provenance=held.provenance,
    )


def run_probe(run_dir: str | Path, **settings: Any) -> tuple[GradientResult, Path]:
    """:func:`measure_gradients`, written to ``probes/gradients.json``."""
    result = measure_gradients(run_dir, **settings)
    return result, write_result(RunDir(run_dir), "gradients", result)


LABELS = {"integrated_gradients": "integrated gradients", "saliency": "saliency |dF/dx|", ATTENTION: ATTENTION}


def _percent(share: dict[str, float]) -> str:
    return interval_text({k: 100 * share[k] for k in ("mean", "low", "high")}, digits=1) + "%"


def gradient_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table: one row per method, the share of each input group (95% interval over episodes)."""
    headers = ["method", *data["groups"], "n (decisions / episodes)"]
    rows = []
    for method in (*METHODS, ATTENTION):
        by_group = data["shares"][method]
        first = next(iter(by_group.values()))
        cells = [_percent(by_group[g]) for g in data["groups"]]
        rows.append([LABELS[method], *cells, f"{first['n']} / {first['clusters']}"])
    return headers, rows


def gradient_reading(data: dict[str, Any]) -> str:
    """Where integrated gradients put the refined chunk's change, against where the attention goes."""
    ig, attention = data["shares"]["integrated_gradients"], data["shares"][ATTENTION]
    top = max(data["groups"], key=lambda g: ig[g]["mean"])
    parts = [f"Integrated gradients put {100 * ig[top]['mean']:.1f}% of the refined chunk's change on the {top} input"]
    if "future" in ig:
        f, a = ig["future"], attention["future"]
        overlap = f["low"] <= a["high"] and a["low"] <= f["high"]
        parts.append(
            f"the imagined future gets {_percent(f)} of it "
            f"against {100 * a['mean']:.1f}% of the last layer's attention"
            + (" (intervals overlap)" if overlap else " (intervals apart)")
        )
    error = data["completeness"]["max_relative_error"]
    return "; ".join(parts) + f". IG completeness holds to {100 * error:.2g}% of the change at worst."


def command(run: Path, checkpoint: str = "stage3", frames: int = 64, ig_steps: int = IG_STEPS, seed: int = 0) -> int:
    """Gradient attributions of the refined chunk: integrated gradients and saliency per input group.

    Shares of the refined chunk's change from the baseline's chunk on the current state c_t, the
    imagined future and the proposal (captum; baseline: each input's mean), next to the refiner's
    last-layer attention shares of the same held-out decisions; 95% intervals over episodes.
    Writes probes/gradients.json.

    Args:
        run: The run directory (runs/NAME).
        checkpoint: A Stage 3 checkpoint (with a refiner).
        frames: Held-out frames measured (>= 1).
        ig_steps: Integration steps of integrated gradients (>= 1).
        seed: Seed of the flow noise and the bootstrap (>= 0).
    """
    from rich.console import Console
    from rich.table import Table

    result, path = run_probe(run, checkpoint=checkpoint, max_frames=frames, steps=ig_steps, seed=seed)
    data = asdict(result)
    headers, rows = gradient_rows(data)
    table = Table(title=f"gradient attributions ({result.frames['frames']} held-out frames)")
    for header in headers:
        table.add_column(header, justify="left" if header == "method" else "right")
    for row in rows:
        table.add_row(*row)
    console = Console()
    console.print(table)
    console.print(gradient_reading(data))
    console.print(f"probe gradients: wrote {path}")
    return 0
