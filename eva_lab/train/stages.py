"""The three training stages' objectives and their ablation variants (paper Sec. 3, Alg. 1, Sec. 4.3).

Each objective is an ``nn.Module`` whose ``forward(batch, generator)`` returns the loss to
minimise and its named components; the loop (:mod:`eva_lab.train.loop`) wraps it in
``DistributedDataParallel`` and optimises whatever in it still requires gradients. Frozen
modules are registered too (so they move with the objective) but have ``requires_grad=False``
and stay in eval mode.

* Stage 1 (Sec. 3.3): ``L_wm = mean |W(I_c, a^(n))_f - I_f^(n)|`` over all elements.
* Stage 2 (Sec. 3.4): ``L_fm + lambda_wm L_wm``. One joint world-model pass on the
  truncated chunk (``wm_actions``) gives both I_f_hat for L_wm and c_t for the policy: c_t is
  action-independent (the current branch never sees A), so it equals c_t of the full expert
  chunk that Alg. 1 names. ``wm-frozen``: c_t from ``encode_current`` without gradients, no
  L_wm. ``raw-features``: the policy reads the frozen encoder features through
  :class:`RawFeatureEncoder` instead of c_t (the current-representation ablation).
* Stage 3 (Sec. 3.5): W and pi frozen; per batch c_t = W's current branch, a proposal from S
  Euler steps, its imagined future from the (possibly different) imagination WM, all without
  gradients; the refiner is trained with the masked L1 of Sec. 3.5.

Variants are ``+``-joined tokens (``steps-1+wm-stage1``); :func:`parse_variant` validates them
and gives the canonical spelling used in checkpoint names (``stage3-steps-1+wm-stage1``).

Beyond the paper, on the training distribution of the refiner and the world model:

* Stage 3 ``onpolicy``: the refiner also learns from the expert-labelled decisions of the
  policy's own rollouts (``RUN/onpolicy``, DAgger's aggregated data set); only the data changes.
* Stage 3 ``future-true`` / ``future-mix`` (Sec. 3.5 extended: grounded futures): the refiner
  reads the true consequence o_{t+H} of a cached proposal, computed in the simulator
  (:mod:`eva_lab.train.grounded`), instead of its imagination -- for every sample, or for each
  sample with probability 1/2 (:data:`MIX_TRUE_FRACTION`).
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

import abc
import dataclasses
import re
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.model.eva import Eva
from eva_lab.model.features import FeatureNorm
from eva_lab.model.hooks import HookPoint
from eva_lab.model.policy import FlowPolicy
from eva_lab.model.refiner import Refiner
from eva_lab.model.world_model import CurrentState, WorldModel, _init_weights
from eva_lab.validate import MAX_EULER_STEPS, accepted_dtypes, check_tensor, choice, int_in_range

Batch = Mapping[str, torch.Tensor]
Losses = tuple[torch.Tensor, dict[str, torch.Tensor]]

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

FUTURE_SOURCES = ("imagined", "true", "mix")
"""What the Stage 3 refiner reads as the future in training (:attr:`Variant.future_source`)."""

MIX_TRUE_FRACTION = 0.5
"""``future-mix``: the probability that a sample's refiner reads the true future instead of the imagined one."""

FINETUNE_FROM = "stage3"
"""``finetune``: the checkpoint whose refiner a fine-tuned Stage 3 variant starts from (the paper's refiner)."""

_NUMBERED = {"steps-N": "proposal_steps", "seed-N": "seed", "stage2-seed-N": "stage2_seed"}
"""The tokens that carry a number, and the :class:`Variant` field it sets."""

_NUMBER = re.compile(r"(steps|seed|stage2-seed)-(\d+)")


# -- variants ------------------------------------------------------------------------------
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


# -- the raw-features current-state source -------------------------------------------------
class RawFeatureEncoder(WorldModel):
    """The raw-features ablation's c_t: frozen encoder features through a dimension-matched interface.

    Paper Sec. 4.3 ("Policy performance with current-representation variants"): the policy reads
    the generic visual features instead of the world model's c_t. The interface is the one the
    world model's current branch starts from -- a linear projection d_v -> d_wm plus a learned
    per-token position embedding -- so the policy gets the same token layout and width and the
    comparison isolates what Stage 1 training adds, not where a patch is.

    It stands in :class:`~eva_lab.model.eva.Eva`'s ``world_model`` slot (which accepts a
    ``WorldModel``) as the current-state source: :meth:`encode_current` returns a
    :class:`CurrentState` with ``c_t`` and no keys/values. It has no action or future branch:
    imagination goes to ``Eva.imagine_world_model`` (the Stage 1 WM in these checkpoints), and
    the naive joint pass (``Eva.act(fast=False)``) is not available.
    """

    def __init__(self, config: EvaConfig):
        nn.Module.__init__(self)
        vision, action = config.vision, config.action
        self.num_tokens, self.horizon = vision.num_tokens, action.horizon
        self.feature_dim, self.action_dim, self.dim = vision.feature_dim, action.dim, config.world_model.dim
        self.feature_norm = FeatureNorm(vision.feature_dim)  # the Stage 1 world model's statistics
        self.proj_vision = nn.Linear(vision.feature_dim, self.dim)
        self.pos_current = nn.Parameter(torch.zeros(self.num_tokens, self.dim))
        self.current_out = HookPoint()
        self.apply(_init_weights)
        nn.init.trunc_normal_(self.pos_current, std=0.02)

    def encode_current(self, features: torch.Tensor) -> CurrentState:
        """c_t = P(I_c) + E ``(B, N, d_wm)`` from features ``(B, N, d_v)``."""
        dtypes = accepted_dtypes(self.proj_vision.weight, promoted_by=self.feature_norm.mean)
        check_tensor("features", features, ("B", self.num_tokens, self.feature_dim), dtype=dtypes)
        return CurrentState(
            features=features,
            c_t=self.current_out(self.proj_vision(self.feature_norm.normalize(features)) + self.pos_current),
            kv=[],
        )

    def forward(self, features: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise ValueError(
            "RawFeatureEncoder has no joint world-model pass (raw-features variant); "
            "use encode_current, and Eva(fast=True)"
        )

    def imagine(self, current: CurrentState, actions: torch.Tensor) -> torch.Tensor:
        raise ValueError(
            "RawFeatureEncoder cannot imagine (raw-features variant); imagination needs Eva.imagine_world_model"
        )

    def dummy_actions(
        self, batch: int, device: torch.device | None = None, dtype: torch.dtype | None = None
    ) -> torch.Tensor:
        """Zero chunk (as the WM's), so a naive ``Eva.act(fast=False)`` reaches :meth:`forward`'s clear error."""
        weight = self.proj_vision.weight
        return torch.zeros(
            batch, self.horizon, self.action_dim, device=device or weight.device, dtype=dtype or weight.dtype
        )


# -- objectives ----------------------------------------------------------------------------
def l1(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute error over all elements, computed in float32 (L_wm, Sec. 3.3)."""
    return (predicted.float() - target.float()).abs().mean()


class Objective(nn.Module, abc.ABC):
    """Base of the stage objectives: frozen submodules never train and stay in eval mode."""

    def __init__(self) -> None:
        super().__init__()
        self._frozen: list[nn.Module] = []

    def freeze(self, *modules: nn.Module) -> None:
        for module in modules:
            module.requires_grad_(False)
            module.eval()
            self._frozen.append(module)

    def train(self, mode: bool = True) -> Objective:
        super().train(mode)
        for module in self._frozen:
            module.eval()
        return self

    @abc.abstractmethod
    def forward(self, batch: Batch, generator: torch.Generator) -> Losses:
        """``(loss, {component: detached value})`` for one batch; ``generator`` draws flow noise."""

    @abc.abstractmethod
    def export(self) -> nn.Module:
        """The inference modules this stage produces, as saved in its checkpoint."""


class WorldModelObjective(Objective):
    """Stage 1: variable-horizon L_wm (Sec. 3.3, Alg. 1 lines 2-6)."""

    def __init__(self, world_model: WorldModel):
        super().__init__()
        self.world_model = world_model

    def forward(self, batch: Batch, generator: torch.Generator) -> Losses:
        predicted, _ = self.world_model(batch["current"], batch["actions"])
        loss = l1(predicted, batch["future"])
        return loss, {"wm": loss.detach()}

    def export(self) -> nn.Module:
        return nn.ModuleDict({"world_model": self.world_model})


class PolicyObjective(Objective):
    """Stage 2: L_fm (+ lambda_wm L_wm when the world model is co-trained), Sec. 3.4.

    ``current`` is the world model (co-trained, or frozen with ``freeze_world_model``) or a
    :class:`RawFeatureEncoder`. ``imagine_world_model`` (frozen, unused by the loss) is the world
    model that imagines futures for a raw-features policy at inference; it is exported with it.
    """

    def __init__(
        self,
        config: EvaConfig,
        current: WorldModel,
        policy: FlowPolicy,
        lambda_wm: float,
        freeze_world_model: bool = False,
        imagine_world_model: WorldModel | None = None,
    ):
        super().__init__()
        self.config = config
        self.current = current
        self.policy = policy
        self.lambda_wm = lambda_wm
        self.raw = isinstance(current, RawFeatureEncoder)
        if self.raw and imagine_world_model is None:
            raise ValueError(
                "a raw-features policy needs imagine_world_model (the Stage 1 WM) so its Eva can imagine proposals"
            )
        self.co_train = not self.raw and not freeze_world_model
        self.imagine_world_model = imagine_world_model
        if freeze_world_model:
            self.freeze(current)
        if imagine_world_model is not None:
            self.freeze(imagine_world_model)

    def forward(self, batch: Batch, generator: torch.Generator) -> Losses:
        parts: dict[str, torch.Tensor] = {}
        if self.co_train:
            predicted, c_t = self.current(batch["current"], batch["wm_actions"])
            loss_wm = l1(predicted, batch["future"])
            parts["wm"] = loss_wm.detach()
        elif self.raw:
            c_t = self.current.encode_current(batch["current"]).c_t
        else:
            with torch.no_grad():
                c_t = self.current.encode_current(batch["current"]).c_t
        loss_fm = self.policy.loss(batch["actions"], c_t, batch["text"], batch["text_mask"], generator=generator)
        parts["fm"] = loss_fm.detach()
        loss = loss_fm + self.lambda_wm * loss_wm if self.co_train else loss_fm
        return loss, parts

    def export(self) -> nn.Module:
        return Eva.from_modules(self.config, self.current, self.policy, imagine_world_model=self.imagine_world_model)


class RefinerObjective(Objective):
    """Stage 3: masked L1 of the refined chunk; W, pi (and the imagination WM) frozen (Sec. 3.5).

    Per batch and without gradients: c_t from the world model's current branch (the dummy-action
    pass of Alg. 1), a proposal from ``proposal_steps`` Euler steps of the frozen policy, and its
    imagined future from ``imagine_world_model`` (fast path: ``encode_current`` + ``imagine``).
    The refiner without a future branch skips the imagination.

    Grounded futures (``future_source`` ``true`` or ``mix``): the batch carries a cached
    ``proposal`` (normalised) and its simulated consequence ``true_future``, so no proposal is
    sampled. ``true`` feeds the refiner ``true_future``; ``mix`` draws, per sample from the
    training ``generator``, the true future with probability :data:`MIX_TRUE_FRACTION` and else
    the world model's imagination of the same cached proposal.
    """

    def __init__(
        self,
        config: EvaConfig,
        world_model: WorldModel,
        policy: FlowPolicy,
        refiner: Refiner,
        proposal_steps: int,
        imagine_world_model: WorldModel | None = None,
        future_source: str = "imagined",
    ):
        super().__init__()
        self.config = config
        self.world_model = world_model
        self.policy = policy
        self.refiner = refiner
        self.proposal_steps = proposal_steps
        self.imagine_world_model = imagine_world_model if imagine_world_model is not world_model else None
        self.future_source = choice("future_source", future_source, FUTURE_SOURCES)
        if self.future_source != "imagined" and self.imagine_world_model is not None:
            raise ValueError(
                f"future_source {future_source!r} imagines (if at all) with the Stage 2 world model; "
                "expected imagine_world_model=None"
            )
        self.freeze(*(m for m in (world_model, policy, self.imagine_world_model) if m is not None))

    def forward(self, batch: Batch, generator: torch.Generator) -> Losses:
        current = batch["current"]
        with torch.no_grad():
            state = self.world_model.encode_current(current)
            if self.future_source == "imagined":
                context = self.policy.condition(state.c_t, batch["text"], batch["text_mask"])
                proposal = self.policy.sample(context, self.proposal_steps, generator=generator)
            else:
                proposal = batch["proposal"]
            future = None
            if self.refiner.use_future:
                future = self._future(batch, state, proposal, generator)
        refined = self.refiner(state.c_t, future, proposal)
        loss = self.refiner.loss(refined.float(), batch["actions"], batch["valid"])
        return loss, {"refine": loss.detach()}

    def _future(
        self, batch: Batch, state: CurrentState, proposal: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor:
        """The future the refiner reads: imagined (the paper), true, or per sample either (``mix``)."""
        if self.future_source == "true":
            return batch["true_future"]
        imaginer = self.world_model if self.imagine_world_model is None else self.imagine_world_model
        imagined_state = state if self.imagine_world_model is None else imaginer.encode_current(batch["current"])
        imagined = imaginer.imagine(imagined_state, proposal)
        if self.future_source == "imagined":
            return imagined
        true = batch["true_future"]
        use_true = torch.rand(true.shape[0], generator=generator, device=generator.device) < MIX_TRUE_FRACTION
        return torch.where(use_true.to(true.device)[:, None, None], true, imagined.to(true.dtype))

    def export(self) -> nn.Module:
        return Eva.from_modules(
            self.config, self.world_model, self.policy, self.refiner, imagine_world_model=self.imagine_world_model
        )
