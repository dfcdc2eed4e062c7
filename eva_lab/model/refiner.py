"""The imagined-interaction action refiner R_psi (paper Sec. 3.5, Stage 3).

Three aligned token groups -- current C^0 = proj(c_t) + E_c, imagined future
F^0 = proj(I_f_hat) + E_f and proposal U^0 = P_r(a^0) + E_a -- pass through L_r multi-branch
blocks (independent norms, QKV, output projections and FFNs per branch, joint attention with
no mask). A final norm and the linear head P_out on the proposal branch give the refined
chunk directly: no residual offset, no flow time, no second denoising process.

The branch switches of the input-branch ablation (Sec. 4.3, Table "Stage 3 input-branch
ablation") come from :class:`~eva_lab.config.RefinerConfig`:

* ``use_future=False`` ("w/o imagined future") removes the future branch and its parameters;
  the refiner sees R(c_t, a^0).
* ``use_proposal=False`` ("w/o action proposal") replaces the proposal tokens by learned
  action queries (+ E_a); the refined chunk is read from them and the refiner sees
  R(c_t, I_f_hat). The proposal still produces I_f_hat upstream (:class:`eva_lab.model.eva.Eva`).

The branch keeps the name ``proposal`` in both cases, so hook names
(``refiner.blocks.{l}.out.{current|future|proposal}``) do not depend on the ablation.

Only U^{L_r} is read, so the last block updates the proposal branch alone
(``MultiBranchBlock(..., context_only=...)``): the current and future tokens contribute their
keys and values to the joint attention, exactly as in a full tri-branch block, but their output
projections and FFNs -- whose results nothing would read -- do not exist. Its hook points are
therefore ``blocks.{L_r-1}.out.proposal`` and ``blocks.{L_r-1}.attn_weights``.
"""

from __future__ import annotations

import torch
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.model.attention import MultiBranchBlock
from eva_lab.model.features import FeatureNorm
from eva_lab.validate import accepted_dtypes, check_tensor


class Refiner(nn.Module):
    """R_psi: ``forward(c_t, future, proposal) -> refined (B,H,d_a)``, trained with masked L1."""

    def __init__(self, config: EvaConfig):
        super().__init__()
        rc, action = config.refiner, config.action
        self.use_future, self.use_proposal = rc.use_future, rc.use_proposal
        self.num_tokens, self.context_dim, self.feature_dim = (
            config.vision.num_tokens,
            config.world_model.dim,
            config.vision.feature_dim,
        )
        self.horizon, self.action_dim = action.horizon, action.dim
        self.branch_names = ("current",) + (("future",) if rc.use_future else ()) + ("proposal",)
        self.proj_current = nn.Sequential(nn.LayerNorm(self.context_dim), nn.Linear(self.context_dim, rc.dim))
        self.pos_current = nn.Parameter(torch.zeros(self.num_tokens, rc.dim))  # E_c
        if rc.use_future:
            self.feature_norm = FeatureNorm(self.feature_dim)  # the world model's statistics (set by Stage 3)
            self.proj_future = nn.Linear(self.feature_dim, rc.dim)
            self.pos_future = nn.Parameter(torch.zeros(self.num_tokens, rc.dim))  # E_f
        if rc.use_proposal:
            self.proj_proposal = nn.Linear(action.dim, rc.dim)  # P_r
        else:
            self.action_queries = nn.Parameter(torch.zeros(action.horizon, rc.dim))
        self.pos_action = nn.Parameter(torch.zeros(action.horizon, rc.dim))  # E_a
        self.blocks = nn.ModuleList(
            MultiBranchBlock(
                self.branch_names, rc.dim, rc.heads, rc.mlp_ratio, context_only=self.branch_names[:-1] if last else ()
            )
            for last in [False] * (rc.depth - 1) + [True]
        )
        self.norm = nn.LayerNorm(rc.dim)
        self.head = nn.Linear(rc.dim, action.dim)  # P_out
        self.apply(_init_linear)
        for name, p in self.named_parameters():
            if name.startswith(("pos_", "action_queries")):
                nn.init.trunc_normal_(p, std=0.02)

    def _tokens(
        self, c_t: torch.Tensor, future: torch.Tensor | None, proposal: torch.Tensor | None
    ) -> dict[str, torch.Tensor]:
        batch = c_t.shape[0]
        xs = {"current": self.proj_current(c_t) + self.pos_current}
        if self.use_future:
            xs["future"] = self.proj_future(self.feature_norm.normalize(future)) + self.pos_future
        if self.use_proposal:
            xs["proposal"] = self.proj_proposal(proposal) + self.pos_action
        else:
            xs["proposal"] = (self.action_queries + self.pos_action).unsqueeze(0).expand(batch, -1, -1)
        return xs

    def forward(self, c_t: torch.Tensor, future: torch.Tensor | None, proposal: torch.Tensor | None) -> torch.Tensor:
        """a_hat = P_out(U^{L_r}) ``(B,H,d_a)`` from c_t (B,N,d_wm), I_f_hat (B,N,d_v) and a^0 (B,H,d_a).

        ``future`` may be ``None`` when the future branch is off and ``proposal`` when the
        proposal branch is off; an input given to a switched-off branch is checked and ignored.
        """
        dtypes = accepted_dtypes(self.head.weight)
        check_tensor("c_t", c_t, ("B", self.num_tokens, self.context_dim), dtype=dtypes)
        batch = c_t.shape[0]
        future_dtypes = accepted_dtypes(self.head.weight, self.feature_norm.mean) if self.use_future else dtypes
        for name, x, used, expected, accepted in (
            ("future", future, self.use_future, (batch, self.num_tokens, self.feature_dim), future_dtypes),
            ("proposal", proposal, self.use_proposal, (batch, self.horizon, self.action_dim), dtypes),
        ):
            if x is None and used:
                raise ValueError(
                    f"{name} is None but the refiner's {name} branch is on; expected a tensor of shape {expected}"
                )
            if x is not None:
                check_tensor(name, x, expected, dtype=accepted)
        xs = self._tokens(c_t, future, proposal)
        for block in self.blocks:
            xs = block(xs)
        return self.head(self.norm(xs["proposal"]))

    def loss(self, refined: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """L_refine = sum_h m_h ||a_hat_h - a_h||_1 / (d_a sum_h m_h) (Sec. 3.5).

        Sums run over the batch as well: the mean absolute error over all valid action
        elements of the batch. ``valid`` (B,H) is bool, True for steps inside the episode.
        """
        expected = ("B", self.horizon, self.action_dim)
        check_tensor("refined", refined, expected)
        check_tensor("target", target, (refined.shape[0], self.horizon, self.action_dim))
        check_tensor("valid", valid, (refined.shape[0], self.horizon), dtype_kind="bool")
        count = valid.sum()
        if int(count) == 0:
            raise ValueError(
                f"valid has no True entry (shape {tuple(valid.shape)}); "
                "the masked L1 needs at least one valid action step"
            )
        per_step = (refined - target).abs().sum(dim=-1)
        return (per_step * valid).sum() / (self.action_dim * count)


def _init_linear(module: nn.Module) -> None:
    """Linear layers: truncated normal (std 0.02), zero bias -- the world model's initialisation."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
