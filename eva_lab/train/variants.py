"""Training variants: the ``+``-joined tokens that name what a checkpoint trains (paper Sec. 4.3).

Variants are ``+``-joined tokens (``steps-1+wm-stage1``); :func:`parse_variant` validates them
and gives the canonical spelling used in checkpoint names (``stage3-steps-1+wm-stage1``).
The paper's ablations: Stage 2 ``wm-frozen`` and ``raw-features`` (the current-representation
variants), Stage 3 ``no-future``, ``no-proposal``, ``steps-N`` (S Euler steps of the proposal) and
``wm-stage1`` (imagining with the Stage 1 world model).

Beyond the paper, on the training distribution of the refiner and the world model:

* Stage 3 ``onpolicy``: the refiner also learns from the expert-labelled decisions of the
  policy's own rollouts (``RUN/onpolicy``, DAgger's aggregated data set); only the data changes.
* Stage 3 ``future-true`` / ``future-mix`` (Sec. 3.5 extended: grounded futures): the refiner
  reads the true consequence o_{t+H} of a cached proposal, computed in the simulator
  (:mod:`eva_lab.train.grounded`), instead of its imagination -- for every sample, or for each
  sample with probability 1/2 (:data:`eva_lab.train.stages.MIX_TRUE_FRACTION`).
* Stage 1 ``onpolicy``: the world model fine-tuned, from the Stage 2 checkpoint's, on the
  demonstrations plus the on-policy episodes' real transitions; Stage 3 ``wm-onpolicy``
  imagines with it (as ``wm-stage1`` does with the Stage 1 world model).
* Stage 3 ``finetune``: the refiner starts from the trained ``stage3`` refiner instead of fresh
  weights (:data:`FINETUNE_FROM`), so a variant's new data or future can be learnt in a share of
  Stage 3's steps; ``finetune`` alone is the control (the paper's data, trained on).

Training seeds as replicates (docs/architecture.md, "Training seeds as replicates"): ``seed-N``
(N >= 1; Stages 2 and 3) trains the same variant with another training seed
(:meth:`Variant.training_seed`: weights, batches and flow noise all change with it), so
``stage3-seed-2`` is a second Stage 3 refiner on the run's Stage 2. Stage 3 ``stage2-seed-N``
trains on checkpoint ``stage2-seed-N`` instead of ``stage2`` (:attr:`Variant.upstream_checkpoint`),
so a replicate of the whole pipeline is ``stage2-seed-1`` with its own ``stage3-seed-1+stage2-seed-1``.
Seed 0 is the checkpoint without the token.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass

from eva_lab.config import EvaConfig
from eva_lab.validate import MAX_EULER_STEPS, choice, int_in_range

VARIANT_TOKENS: dict[int, tuple[str, ...]] = {
    1: ("onpolicy",),
    2: ("wm-frozen", "raw-features", "seed-N"),
    3: (
        "no-future",
        "no-proposal",
        "steps-N",
        "wm-stage1",
        "wm-onpolicy",
        "onpolicy",
        "future-true",
        "future-mix",
        "finetune",
        "seed-N",
        "stage2-seed-N",
    ),
}
"""Known variant tokens per stage, in canonical order (``steps-N``: N >= 0 Euler steps; ``seed-N`` and
``stage2-seed-N``: N >= 1, a training seed and the Stage 2 seed it builds on)."""

FINETUNE_FROM = "stage3"
"""``finetune``: the checkpoint whose refiner a fine-tuned Stage 3 variant starts from (the paper's refiner)."""

_NUMBERED = {"steps-N": "proposal_steps", "seed-N": "seed", "stage2-seed-N": "stage2_seed"}
"""The tokens that carry a number, and the :class:`Variant` field it sets."""

_NUMBER = re.compile(r"(steps|seed|stage2-seed)-(\d+)")


@dataclass(frozen=True)
class Variant:
    """A parsed training variant of one stage (empty = the paper's main model)."""

    stage: int
    wm_frozen: bool = False
    raw_features: bool = False
    no_future: bool = False
    no_proposal: bool = False
    proposal_steps: int | None = None
    wm_stage1: bool = False
    wm_onpolicy: bool = False
    onpolicy: bool = False
    future_true: bool = False
    future_mix: bool = False
    finetune: bool = False
    seed: int | None = None
    stage2_seed: int | None = None

    @property
    def tokens(self) -> tuple[str, ...]:
        """The tokens in canonical order."""
        flags = {
            "wm-frozen": self.wm_frozen,
            "raw-features": self.raw_features,
            "no-future": self.no_future,
            "no-proposal": self.no_proposal,
            "steps-N": self.proposal_steps is not None,
            "wm-stage1": self.wm_stage1,
            "wm-onpolicy": self.wm_onpolicy,
            "onpolicy": self.onpolicy,
            "future-true": self.future_true,
            "future-mix": self.future_mix,
            "finetune": self.finetune,
        }
        numbers = {token: getattr(self, key) for token, key in _NUMBERED.items()}
        flags.update({token: number is not None for token, number in numbers.items()})
        return tuple(
            t.replace("N", str(numbers[t])) if t in numbers else t for t in VARIANT_TOKENS[self.stage] if flags[t]
        )

    @property
    def name(self) -> str:
        """Canonical ``+``-joined spelling ('' for the main model)."""
        return "+".join(self.tokens)

    @property
    def checkpoint_name(self) -> str:
        """``stage{N}`` or ``stage{N}-{variant}``, the name under ``checkpoints/``."""
        return f"stage{self.stage}" + (f"-{self.name}" if self.name else "")

    @property
    def upstream_checkpoint(self) -> str | None:
        """The checkpoint whose frozen modules this stage trains on: Stage 2 ``stage1``; Stage 3 ``stage2``, or
        ``stage2-seed-N`` for ``stage2-seed-N`` (``None`` for Stage 1, which starts from nothing or its
        :attr:`init_checkpoint`)."""
        if self.stage == 1:
            return None
        if self.stage == 2:
            return "stage1"
        return "stage2" if self.stage2_seed is None else f"stage2-seed-{self.stage2_seed}"

    @property
    def replicate(self) -> Variant:
        """The variant without its seed tokens: what every seed of this one replicates."""
        return dataclasses.replace(self, seed=None, stage2_seed=None)

    def training_seed(self, base: int) -> int:
        """The RNG seed this variant trains with, given the recipe's ``base`` seed: ``base`` itself without a
        ``seed-N`` token, else a 63-bit seed hashed from (``base``, N, the Stage 2 seed), so no two replicates
        share a stream (``stage3-seed-1`` and ``stage3-seed-1+stage2-seed-1`` neither)."""
        from eva_lab.train.distributed import derive_seed

        if self.seed is None:
            return base
        stream = "replicate" if self.stage2_seed is None else f"replicate-on-stage2-seed-{self.stage2_seed}"
        return derive_seed(base, stream, self.seed)

    @property
    def imagination_checkpoint(self) -> str | None:
        """The checkpoint whose world model imagines in Stage 3 (``None``: the Stage 2 world model itself)."""
        if self.wm_stage1:
            return "stage1"
        return "stage1-onpolicy" if self.wm_onpolicy else None

    @property
    def init_checkpoint(self) -> str | None:
        """The checkpoint whose trained module this one starts from: Stage 1 ``onpolicy`` Stage 2's world model,
        ``finetune`` :data:`FINETUNE_FROM`'s refiner of the same seeds (``stage3-seed-1`` for
        ``finetune+seed-1``; ``None``: fresh weights)."""
        if self.stage == 1 and self.onpolicy:
            return "stage2"
        if not self.finetune:
            return None
        return Variant(stage=3, seed=self.seed, stage2_seed=self.stage2_seed).checkpoint_name

    @property
    def future_source(self) -> str:
        """Which future the Stage 3 refiner reads in training: ``imagined`` (the paper), ``true`` or ``mix``."""
        if self.future_true:
            return "true"
        return "mix" if self.future_mix else "imagined"

    @property
    def grounded(self) -> bool:
        """Whether training needs the simulator-grounded futures of :mod:`eva_lab.train.grounded`."""
        return self.future_true or self.future_mix

    def proposal_budget(self, config: EvaConfig) -> int | None:
        """S, the Euler steps of Stage 3 proposals (``None`` outside Stage 3)."""
        if self.stage != 3:
            return None
        return config.policy.euler_steps if self.proposal_steps is None else self.proposal_steps

    def apply(self, config: EvaConfig) -> EvaConfig:
        """The configuration the variant's modules are built (and evaluated) with.

        ``no-future`` / ``no-proposal`` switch the refiner's branches off; ``steps-N`` sets
        ``policy.euler_steps = N`` so an ``Eva`` loaded from the checkpoint samples proposals
        with the budget it was trained under (``euler_steps`` shapes no tensor).
        """
        if self.stage != 3:
            return config
        refiner = dataclasses.replace(config.refiner, use_future=not self.no_future, use_proposal=not self.no_proposal)
        policy = (
            config.policy
            if self.proposal_steps is None
            else dataclasses.replace(config.policy, euler_steps=self.proposal_steps)
        )
        return config.replace(refiner=refiner, policy=policy)


def parse_variant(stage: int, text: str) -> Variant:
    """Parse ``+``-joined variant tokens for ``stage`` (1, 2 or 3); ``ValueError`` names what is wrong."""
    choice("stage", stage, tuple(VARIANT_TOKENS))
    known = VARIANT_TOKENS[stage]
    tokens = [t.strip() for t in text.split("+")] if text.strip() else []
    fields: dict[str, object] = {}
    for token in tokens:
        number = _NUMBER.fullmatch(token)
        if number and f"{number.group(1)}-N" in known:
            key, value = _NUMBERED[f"{number.group(1)}-N"], int(number.group(2))
            if key == "proposal_steps":
                int_in_range(f"variant token {token!r}: N", value, 0, MAX_EULER_STEPS, "MAX_EULER_STEPS")
        elif token in known and token not in _NUMBERED:
            key, value = token.replace("-", "_"), True
        else:
            allowed = ", ".join(known)
            if stage == 1:
                allowed += " (Stage 1 has no variants in the paper; onpolicy, beyond it, fine-tunes on visited states)"
            raise ValueError(
                f"unknown Stage {stage} variant token {token!r} in {text!r}; expected '+'-joined tokens from: {allowed}"
            )
        if key in fields:
            raise ValueError(f"variant {text!r} names {key.replace('_', '-')} twice; expected each token at most once")
        fields[key] = value
    variant = Variant(stage=stage, **fields)  # type: ignore[arg-type]
    reason = _meaningless(variant)
    if reason:
        raise ValueError(f"variant {text!r}: {reason}")
    return variant


def _meaningless(variant: Variant) -> str:
    """Why ``variant``'s tokens do not combine into one experiment ('' when they do)."""
    return _seed_problem(variant) or _combination_problem(variant)


def _seed_problem(variant: Variant) -> str:
    """Why ``variant``'s seed tokens do not name a replicate ('' when they do)."""
    for token, number in (("seed", variant.seed), ("stage2-seed", variant.stage2_seed)):
        if number == 0:
            return f"{token}-0 is the run's own training seed; drop the token (seeds 1, 2, ... are the replicates)"
    if variant.stage2_seed is None:
        return ""
    if variant.wm_onpolicy:
        return (
            "wm-onpolicy imagines with stage1-onpolicy, fine-tuned from the run's stage2, not from "
            f"stage2-seed-{variant.stage2_seed}; drop one of them"
        )
    if variant.grounded:
        return (
            "the grounded futures are cached for the run's stage2 proposals, not for "
            f"stage2-seed-{variant.stage2_seed}'s; drop one of them"
        )
    return ""


def _combination_problem(variant: Variant) -> str:
    """Why ``variant``'s other tokens do not combine into one experiment ('' when they do)."""
    wm = "wm-stage1" if variant.wm_stage1 else "wm-onpolicy" if variant.wm_onpolicy else ""
    future = "future-true" if variant.future_true else "future-mix" if variant.future_mix else ""
    if variant.wm_frozen and variant.raw_features:
        return "raw-features bypasses the world model, so wm-frozen has no meaning with it; use one of them"
    if variant.wm_stage1 and variant.wm_onpolicy:
        return "wm-stage1 and wm-onpolicy both choose the world model that imagines; use one of them"
    if variant.no_future and wm:
        return f"{wm} changes only the imagination, which no-future removes; use one of them"
    if variant.future_true and variant.future_mix:
        return "future-true feeds the refiner the true future always, future-mix half of the time; use one of them"
    if variant.no_future and future:
        return f"{future} chooses the future the refiner reads, and no-future removes its future branch; use one"
    if variant.finetune and (variant.no_future or variant.no_proposal):
        branch = "no-future" if variant.no_future else "no-proposal"
        return (
            f"finetune starts from {FINETUNE_FROM}'s refiner, which reads the future and the proposal, but {branch} "
            "removes one of its branches; train the ablation from fresh weights (drop finetune)"
        )
    if future and variant.onpolicy:
        return (
            f"{future}'s true futures are cached for the training demonstrations' frames only, not for the "
            "on-policy decisions that onpolicy adds; train them as separate variants"
        )
    if future and wm:
        return (
            f"{wm} chooses the world model that imagines, but {future} reads true futures (future-mix: mixed with "
            "the Stage 2 world model's imagination of the same cached proposal); vary one thing at a time"
        )
    if future and variant.proposal_steps is not None:
        return (
            f"{future} trains on cached proposals sampled with the config's policy.euler_steps, so steps-N "
            "would not set their budget; drop steps-N"
        )
    return ""
