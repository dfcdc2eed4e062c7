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

from dataclasses import dataclass

import numpy as np
import torch
from captum.attr import IntegratedGradients, Saliency

from eva_lab.model.refiner import Refiner
from eva_lab.validate import choice, positive_int

METHODS = ("integrated_gradients", "saliency")
IG_STEPS = 32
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
