"""The three training stages' objectives (paper Sec. 3, Alg. 1; the ablations' losses, Sec. 4.3).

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

Beyond the paper, Stage 3 ``future-true`` / ``future-mix`` (Sec. 3.5 extended: grounded futures):
the refiner reads the true consequence o_{t+H} of a cached proposal, computed in the simulator
(:mod:`eva_lab.train.grounded`), instead of its imagination -- for every sample, or for each
sample with probability 1/2 (:data:`MIX_TRUE_FRACTION`). Which objective a variant trains, and with
which modules, is decided by :mod:`eva_lab.train.variants` and :func:`eva_lab.train.pipeline.build_objective`.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping

import torch
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.model.eva import Eva
from eva_lab.model.policy import FlowPolicy
from eva_lab.model.refiner import Refiner
from eva_lab.model.world_model import CurrentState, WorldModel
from eva_lab.train.raw_features import RawFeatureEncoder
from eva_lab.validate import choice

Batch = Mapping[str, torch.Tensor]
Losses = tuple[torch.Tensor, dict[str, torch.Tensor]]

FUTURE_SOURCES = ("imagined", "true", "mix")
"""What the Stage 3 refiner reads as the future in training (:attr:`eva_lab.train.variants.Variant.future_source`)."""

MIX_TRUE_FRACTION = 0.5
"""``future-mix``: the probability that a sample's refiner reads the true future instead of the imagined one."""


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
