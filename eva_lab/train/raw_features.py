"""The raw-features ablation's current-state source (paper Sec. 4.3, current-representation variants).

Stage 2 ``raw-features`` trains the policy on the frozen encoder features, read through
:class:`RawFeatureEncoder` instead of the world model's c_t; its checkpoints carry it in the world
model's slot.
"""

from __future__ import annotations

import torch
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.model.features import FeatureNorm
from eva_lab.model.hooks import HookPoint
from eva_lab.model.world_model import CurrentState, WorldModel, _init_weights
from eva_lab.validate import accepted_dtypes, check_tensor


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
