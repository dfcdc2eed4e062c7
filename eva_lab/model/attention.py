"""Multi-branch joint attention and the branch-visibility mask (paper Sec. 3.3 and 3.5).

A :class:`MultiBranchBlock` keeps independent norms, QKV projections, output projections and
feed-forward networks per token group ("branch") while computing attention jointly over the
concatenated keys and values. Which branch may see which is a small boolean matrix over
branches; :func:`branch_visibility_mask` expands it to a token-level mask. The world model
uses the paper's lower-triangular matrix M (rows/cols: current, action, future); the refiner
uses no mask.

A branch can be *context-only* in a block (the world model's action branch in its last block):
it still offers keys and values to the others but has no queries, output projection or FFN,
because its output would feed nothing -- parameters there would never receive a gradient (the
same reason as the ``context_pre_only`` last block of SD3's MM-DiT).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from eva_lab.model.hooks import HookPoint
from eva_lab.validate import is_int

WORLD_MODEL_BRANCHES: tuple[str, ...] = ("current", "action", "future")
"""Token-group order of the world model; rows and columns of :data:`WORLD_MODEL_VISIBILITY`."""

WORLD_MODEL_VISIBILITY: tuple[tuple[bool, ...], ...] = (
    (True, False, False),
    (True, True, False),
    (True, True, True),
)
"""The paper's block mask M: current sees current; action sees current + action; future sees all."""


def branch_visibility_mask(sizes: Sequence[int], visibility: Sequence[Sequence[bool]]) -> torch.Tensor:
    """Expand a branch-level visibility matrix to a ``(T, T)`` token mask, ``T = sum(sizes)``.

    ``visibility[i][j]`` says whether tokens of branch ``i`` (queries, rows) may attend to tokens
    of branch ``j`` (keys, columns). The result is ``True`` where attention is allowed, the
    convention of :func:`torch.nn.functional.scaled_dot_product_attention`. Pure: no state.
    """
    n = len(sizes)
    if n == 0 or any(not is_int(s) or s < 0 for s in sizes):
        raise ValueError(f"sizes must be a non-empty sequence of non-negative ints, got {list(sizes)!r}")
    if len(visibility) != n or any(len(row) != n for row in visibility):
        raise ValueError(
            f"visibility must be a {n}x{n} matrix for {n} branches, got {[len(r) for r in visibility]} rows"
        )
    rows = []
    for i, size_i in enumerate(sizes):
        cols = [torch.full((size_i, size_j), bool(visibility[i][j])) for j, size_j in enumerate(sizes)]
        rows.append(torch.cat(cols, dim=1))
    return torch.cat(rows, dim=0)


def attend(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None, weights_hook: HookPoint | None = None
) -> torch.Tensor:
    """Scaled dot-product attention over ``(B, heads, T, head_dim)`` tensors.

    ``mask`` is boolean, broadcastable to ``(B, heads, T_q, T_k)``, ``True`` = may attend. When
    ``weights_hook`` is listened to, the probabilities are computed explicitly and passed
    through it; otherwise the fused kernel runs.
    """
    if weights_hook is not None and weights_hook.active:
        scores = (q @ k.transpose(-2, -1)) * (q.shape[-1] ** -0.5)
        if mask is not None:
            scores = scores.masked_fill(~mask, float("-inf"))
        weights = weights_hook(scores.softmax(dim=-1))
        return weights @ v
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


class FeedForward(nn.Sequential):
    def __init__(self, dim: int, mlp_ratio: float):
        hidden = int(dim * mlp_ratio)
        super().__init__(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))


class Branch(nn.Module):
    """The parameters one token group owns inside a block: norms, QKV, output projection, FFN."""

    def __init__(self, dim: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, mlp_ratio)


class ContextBranch(nn.Module):
    """A token group that only exposes keys and values in a block: a norm and a KV projection."""

    def __init__(self, dim: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.kv = nn.Linear(dim, 2 * dim)


KeyValue = tuple[torch.Tensor, torch.Tensor]


class MultiBranchBlock(nn.Module):
    """One pre-norm transformer block over several token groups with joint attention.

    ``forward`` takes the groups present (any subset of ``branches``, always in ``branches``
    order) and optionally keys/values of earlier groups computed by a previous call
    (``prefix_kv``). The fast inference path of the world model uses this: the current branch
    runs alone first, and the action and future branches later attend to its cached keys and
    values -- the same arithmetic as the joint pass under the mask M.

    Branches named in ``context_only`` contribute keys and values but are not updated: they
    have no queries and no output. ``mask`` rows always cover every group passed in (so one
    token mask serves every block); the rows of context-only groups are dropped here.
    """

    def __init__(
        self, branches: Sequence[str], dim: int, heads: int, mlp_ratio: float, context_only: Sequence[str] = ()
    ):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim={dim} must be divisible by heads={heads}")
        self.branch_names = tuple(branches)
        self.context_only = tuple(context_only)
        if set(self.context_only) - set(self.branch_names) or set(self.context_only) >= set(self.branch_names):
            raise ValueError(
                f"context_only={self.context_only} must name some, not all, of the branches {self.branch_names}"
            )
        self.heads = heads
        self.branches = nn.ModuleDict(
            {name: ContextBranch(dim) if name in self.context_only else Branch(dim, mlp_ratio) for name in branches}
        )
        self.out = nn.ModuleDict({name: HookPoint() for name in branches if name not in self.context_only})
        self.attn_weights = HookPoint()

    def _split_heads(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        return x.view(b, t, self.heads, d // self.heads).transpose(1, 2)

    def _merge_heads(self, x: torch.Tensor) -> torch.Tensor:
        b, h, t, dh = x.shape
        return x.transpose(1, 2).reshape(b, t, h * dh)

    def forward(
        self,
        xs: Mapping[str, torch.Tensor],
        mask: torch.Tensor | None = None,
        prefix_kv: KeyValue | None = None,
        return_kv: bool = False,
    ) -> dict[str, torch.Tensor] | tuple[dict[str, torch.Tensor], KeyValue]:
        names = [n for n in self.branch_names if n in xs]
        if len(names) != len(xs):
            raise ValueError(
                f"unknown branch(es) {sorted(set(xs) - set(self.branch_names))}; block has {self.branch_names}"
            )
        queried = [n for n in names if n not in self.context_only]
        if not queried and not return_kv:
            queryable = sorted(set(self.branch_names) - set(self.context_only))
            raise ValueError(
                f"branches {names} are all context-only in this block; pass at least one of {queryable} "
                "or ask for their keys and values only (return_kv=True)"
            )
        qs, ks, vs, sizes, keep_rows, start = [], [], [], [], [], 0
        for name in names:
            x = xs[name]
            branch = self.branches[name]
            if name in self.context_only:
                k, v = branch.kv(branch.norm1(x)).chunk(2, dim=-1)
            else:
                q, k, v = branch.qkv(branch.norm1(x)).chunk(3, dim=-1)
                qs.append(self._split_heads(q))
                sizes.append(x.shape[1])
                keep_rows.append((start, start + x.shape[1]))
            ks.append(self._split_heads(k))
            vs.append(self._split_heads(v))
            start += x.shape[1]
        k, v = torch.cat(ks, dim=2), torch.cat(vs, dim=2)
        own_kv = (k, v)
        if not queried:  # context-only groups alone: their keys and values are all they offer
            return {}, own_kv
        q = torch.cat(qs, dim=2)
        if prefix_kv is not None:
            k = torch.cat([prefix_kv[0], k], dim=2)
            v = torch.cat([prefix_kv[1], v], dim=2)
        if mask is not None and len(queried) < len(names):
            mask = torch.cat([mask[..., lo:hi, :] for lo, hi in keep_rows], dim=-2)
        attended = self._merge_heads(attend(q, k, v, mask, self.attn_weights)).split(sizes, dim=1)
        outputs: dict[str, torch.Tensor] = {}
        for name, a in zip(queried, attended):
            branch = self.branches[name]
            h = xs[name] + branch.proj(a)
            h = h + branch.ffn(branch.norm2(h))
            outputs[name] = self.out[name](h)
        return (outputs, own_kv) if return_kv else outputs
