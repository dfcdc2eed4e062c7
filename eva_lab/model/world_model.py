"""The action-conditioned latent world model W_theta (paper Sec. 3.3, Stage 1).

Three token groups -- current-state tokens C (N), action tokens A (H) and learned future
queries Q (N) -- pass through L multi-branch blocks under the visibility mask M
(:data:`~eva_lab.model.attention.WORLD_MODEL_VISIBILITY`). The outputs are the imagined
future features I_f_hat = P_f(Q^L) in the frozen encoder's feature space and the
dynamics-shaped current representation c_t = C^{L-1}, the current tokens the last block's
future queries read (see "Every parameter is trained" below).

Because the current branch never attends to A or Q, c_t is a function of I_c alone. Inference
exploits this (paper Sec. 3.6, "a dummy zero-action input"): :meth:`WorldModel.encode_current`
runs the current branch once and keeps its per-layer keys/values; :meth:`WorldModel.imagine`
runs only the action and future branches against them, once per candidate chunk. The joint
:meth:`WorldModel.forward` is the reference those two must equal.

Every parameter is trained by L_wm (paper Sec. 3.3 defines c_t = C^L; this is a deliberate
deviation, docs/architecture.md "The model and the paper"). In the paper's block stack, the last
block's current-branch query, output projection and FFN only produce C^L, which nothing in the
world model reads: L_wm never trains them, so a Stage 1 c_t = C^L -- the "Stage 1 c_t" heatmap
and the frozen world model of the ``wm-frozen`` variant -- would pass through a randomly
initialised sublayer. Here the last block's current and action branches are both
*context-only* (a norm and a key/value projection that the future queries attend to), and
c_t = C^{L-1}: the current tokens that block reads, every parameter of which L_wm trains
(``tests/test_world_model.py`` checks that each parameter receives an L_wm gradient).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.model.attention import (
    WORLD_MODEL_BRANCHES,
    WORLD_MODEL_VISIBILITY,
    KeyValue,
    MultiBranchBlock,
    branch_visibility_mask,
)
from eva_lab.model.features import FeatureNorm
from eva_lab.model.hooks import HookPoint
from eva_lab.validate import accepted_dtypes, check_same_batch, check_tensor


@dataclass
class CurrentState:
    """The action-independent half of a world-model pass: c_t and the current branch's K/V.

    ``kv[l]`` holds the keys and values (B, heads, N, head_dim) the current tokens expose at
    block l; :meth:`WorldModel.imagine` attends to them instead of recomputing them.
    """

    features: torch.Tensor
    c_t: torch.Tensor
    kv: list[KeyValue]

    @property
    def batch_size(self) -> int:
        return self.c_t.shape[0]

    def repeat_interleave(self, repeats: int) -> CurrentState:
        """The same states, each repeated ``repeats`` times along the batch (several candidates per state)."""
        return CurrentState(
            features=self.features.repeat_interleave(repeats, 0),
            c_t=self.c_t.repeat_interleave(repeats, 0),
            kv=[(k.repeat_interleave(repeats, 0), v.repeat_interleave(repeats, 0)) for k, v in self.kv],
        )


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


class WorldModel(nn.Module):
    """W_theta: ``forward(I_c, actions) -> (I_f_hat, c_t)`` with a fast two-part inference path."""

    def __init__(self, config: EvaConfig):
        super().__init__()
        wm, vision, action = config.world_model, config.vision, config.action
        self.num_tokens, self.horizon = vision.num_tokens, action.horizon
        self.feature_dim, self.action_dim, self.dim = vision.feature_dim, action.dim, wm.dim
        self.feature_norm = FeatureNorm(vision.feature_dim)
        self.proj_vision = nn.Linear(vision.feature_dim, wm.dim)  # P_v
        self.proj_action = nn.Linear(action.dim, wm.dim)  # P_a
        self.future_queries = nn.Parameter(torch.zeros(self.num_tokens, wm.dim))  # Q
        self.pos_current = nn.Parameter(torch.zeros(self.num_tokens, wm.dim))
        self.pos_action = nn.Parameter(torch.zeros(self.horizon, wm.dim))
        self.pos_future = nn.Parameter(torch.zeros(self.num_tokens, wm.dim))
        # C^L and A^L would feed nothing, so the last block's current and action branches only
        # offer keys/values to Q, and c_t = C^{L-1} (module docstring).
        self.blocks = nn.ModuleList(
            MultiBranchBlock(
                WORLD_MODEL_BRANCHES,
                wm.dim,
                wm.heads,
                wm.mlp_ratio,
                context_only=("current", "action") if layer == wm.depth - 1 else (),
            )
            for layer in range(wm.depth)
        )
        self.norm_future = nn.LayerNorm(wm.dim)
        self.head = nn.Linear(wm.dim, vision.feature_dim)  # P_f
        self.current_out = HookPoint()
        self.future_out = HookPoint()
        sizes = [self.num_tokens, self.horizon, self.num_tokens]
        self.register_buffer("mask", branch_visibility_mask(sizes, WORLD_MODEL_VISIBILITY), persistent=False)
        self.apply(_init_weights)
        for p in (self.future_queries, self.pos_current, self.pos_action, self.pos_future):
            nn.init.trunc_normal_(p, std=0.02)

    # -- input checks -------------------------------------------------------------------
    def _check_features(self, features: torch.Tensor, name: str = "features") -> None:
        dtypes = accepted_dtypes(self.head.weight, promoted_by=self.feature_norm.mean)
        check_tensor(name, features, ("B", self.num_tokens, self.feature_dim), dtype=dtypes)

    def _check_actions(self, actions: torch.Tensor) -> None:
        check_tensor("actions", actions, ("B", self.horizon, self.action_dim), dtype=accepted_dtypes(self.head.weight))

    # -- token groups ------------------------------------------------------------------
    def _current_tokens(self, features: torch.Tensor) -> torch.Tensor:
        return self.proj_vision(self.feature_norm.normalize(features)) + self.pos_current

    def _action_tokens(self, actions: torch.Tensor) -> torch.Tensor:
        return self.proj_action(actions) + self.pos_action

    def _future_tokens(self, batch: int) -> torch.Tensor:
        return (self.future_queries + self.pos_future).unsqueeze(0).expand(batch, -1, -1)

    def _predict(self, future_tokens: torch.Tensor) -> torch.Tensor:
        return self.future_out(self.feature_norm.unnormalize(self.head(self.norm_future(future_tokens))))

    # -- reference: the joint pass under M ---------------------------------------------
    def forward(self, features: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Joint pass over (C, A, Q) under M: returns ``(I_f_hat (B,N,d_v), c_t (B,N,d))``."""
        self._check_features(features)
        self._check_actions(actions)
        batch = check_same_batch(features=features, actions=actions)
        xs = {
            "current": self._current_tokens(features),
            "action": self._action_tokens(actions),
            "future": self._future_tokens(batch),
        }
        for block in self.blocks:
            xs = {**xs, **block(xs, mask=self.mask)}  # a context-only group keeps its input
        return self._predict(xs["future"]), self.current_out(xs["current"])

    # -- fast inference path -----------------------------------------------------------
    def encode_current(self, features: torch.Tensor) -> CurrentState:
        """Run the current branch alone (it sees only itself under M) and keep its K/V per block."""
        self._check_features(features)
        current = self._current_tokens(features)
        kv: list[KeyValue] = []
        for block in self.blocks:
            out, block_kv = block({"current": current}, return_kv=True)
            current = out.get("current", current)  # the last block only reads C^{L-1}
            kv.append(block_kv)
        return CurrentState(features=features, c_t=self.current_out(current), kv=kv)

    def imagine(self, current: CurrentState, actions: torch.Tensor) -> torch.Tensor:
        """I_f_hat for ``actions`` from a cached :class:`CurrentState`; equals ``forward(...)[0]``."""
        self._check_actions(actions)
        batch = check_same_batch(current=current.c_t, actions=actions)
        rows = self.mask[self.num_tokens :]
        xs = {"action": self._action_tokens(actions), "future": self._future_tokens(batch)}
        for block, kv in zip(self.blocks, current.kv):
            xs = block(xs, mask=rows, prefix_kv=kv)
        return self._predict(xs["future"])

    def dummy_actions(
        self, batch: int, device: torch.device | None = None, dtype: torch.dtype | None = None
    ) -> torch.Tensor:
        """The zero-action chunk of paper Sec. 3.6 (any chunk gives the same c_t)."""
        return torch.zeros(
            batch,
            self.horizon,
            self.action_dim,
            device=device or self.head.weight.device,
            dtype=dtype or self.head.weight.dtype,
        )
