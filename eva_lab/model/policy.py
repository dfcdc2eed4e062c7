"""The world-aware flow policy pi_phi (paper Sec. 3.4, Stage 2) and its sampling schedule.

Action query tokens are the embedded noised chunk, X^0 = P_a(x_tau) + E_a. Each query-transformer
block applies, in order: adaLN self-attention over the H queries, cross-attention to the
world-model context c_t, cross-attention to the projected language tokens P_l(T_e) under the
text padding mask, and an adaLN feed-forward network. The flow-time embedding
e_tau = MLP(sinusoidal(tau)) predicts the scale, shift and residual gate of both adaLN
transformations. A final norm and the linear head P_v give the velocity v_phi(x_tau, c_t, T_e, tau).

Neither c_t nor the text depends on tau or x_tau, so their projections and every block's
cross-attention keys/values are computed once per decision (:meth:`FlowPolicy.condition` ->
:class:`PolicyContext`) and reused by all S Euler steps (:meth:`FlowPolicy.sample`).
:meth:`FlowPolicy.velocity_naive` recomputes them on every call: the reference the cached path
must equal.

Text masks follow the encoders' convention: ``True`` marks a real token, ``False`` padding.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.model.attention import FeedForward, KeyValue, attend
from eva_lab.model.hooks import HookPoint
from eva_lab.validate import (
    accepted_dtypes,
    check_same_batch,
    check_tensor,
    finite_number,
    is_int,
    non_negative_int,
)

TIME_FREQUENCIES = 256
"""Number of sinusoidal features of the flow time tau (half sines, half cosines)."""

TIME_SCALE = 1000.0
"""tau in [0, 1] is scaled to [0, 1000] before the sinusoids so low frequencies still vary."""


def flow_schedule(steps: int, shift: float) -> torch.Tensor:
    """The S+1 flow times tau_S = 1 > ... > tau_0 = 0 that Euler integration visits (Sec. 3.6).

    A uniform grid u (1 -> 0) is warped by the SD3 time shift tau = s*u / (1 + (s - 1)*u)
    (Esser et al. 2024, "resolution-dependent shifting of timestep schedules"). Why: the more
    elements a sample has, the more of its signal survives a given noise level, because the
    elements are redundant and jointly identify the sample. With a uniform grid a long chunk
    is already nearly determined at mid-range tau, so the steps spent near tau = 0 are
    wasted while the coarse, high-noise decisions near tau = 1 get too few. s > 1 moves the
    grid toward tau = 1; s = 1 leaves it uniform. Returns float32 of shape ``(steps + 1,)``,
    strictly decreasing, with endpoints exactly 1 and 0 (``steps = 0``: just ``[1.0]``, the noise).
    """
    non_negative_int("steps", steps)
    finite_number("shift", shift, low=0.0, strict=True)
    u = torch.linspace(1.0, 0.0, steps + 1, dtype=torch.float64)
    tau = shift * u / (1.0 + (shift - 1.0) * u)
    tau[-1] = 0.0
    tau[0] = 1.0
    return tau.float()


def schedule_shift(config: EvaConfig) -> float:
    """s = sqrt(H * d_a / schedule_reference_dims): 1 for a chunk of the reference size (Sec. 3.4)."""
    return math.sqrt(config.action.horizon * config.action.dim / config.policy.schedule_reference_dims)


def timestep_features(tau: torch.Tensor, frequencies: int = TIME_FREQUENCIES) -> torch.Tensor:
    """Sinusoidal features ``(B, frequencies)`` of flow times ``tau`` ``(B,)`` (DiT-style, max period 1e4)."""
    half = frequencies // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=tau.device, dtype=torch.float32) / half)
    angles = (TIME_SCALE * tau.float())[:, None] * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, t, d = x.shape
    return x.view(b, t, heads, d // heads).transpose(1, 2)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    b, h, t, dh = x.shape
    return x.transpose(1, 2).reshape(b, t, h * dh)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: x * scale + shift, with ``scale`` predicted around 1 (its bias starts at 1)."""
    return torch.addcmul(shift, x, scale)


@dataclass
class PolicyContext:
    """The per-decision conditioning of pi_phi: projected c_t and text plus every block's K/V.

    ``vision`` (B,N,d) is the projected c_t and ``text`` (B,L',d) = P_l(T_e) with its mask
    ``text_mask`` (B,L'): token positions that are padding in every row of the batch are
    dropped (attention gives them zero weight anyway), so L' <= L. ``vision_kv[l]`` /
    ``text_kv[l]`` are block l's cross-attention keys and values ``(B, heads, T, head_dim)``;
    ``attn_mask`` is the padding mask as ``(B, 1, 1, L')``, or ``None`` when nothing is padded.
    """

    vision: torch.Tensor
    text: torch.Tensor
    text_mask: torch.Tensor
    attn_mask: torch.Tensor | None
    vision_kv: list[KeyValue]
    text_kv: list[KeyValue]

    @property
    def batch_size(self) -> int:
        return self.vision.shape[0]


class SelfAttention(nn.Module):
    """Multi-head self-attention over the action queries; the caller applies adaLN and the gate."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.attn_weights = HookPoint()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        q, k, v = self.qkv(x).view(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4).unbind(0)
        return self.proj(_merge_heads(attend(q, k, v, None, self.attn_weights)))


class CrossAttention(nn.Module):
    """Pre-norm residual cross-attention whose keys/values come from a fixed context sequence."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.attn_weights = HookPoint()

    def keys_values(self, context: torch.Tensor) -> KeyValue:
        k, v = self.kv(context).chunk(2, dim=-1)
        return _split_heads(k, self.heads), _split_heads(v, self.heads)

    def forward(self, x: torch.Tensor, kv: KeyValue, mask: torch.Tensor | None) -> torch.Tensor:
        q = _split_heads(self.q(self.norm(x)), self.heads)
        return x + self.proj(_merge_heads(attend(q, kv[0], kv[1], mask, self.attn_weights)))


class PolicyBlock(nn.Module):
    """One query-transformer block G^l (Sec. 3.4): adaLN self-attn, vision and text cross-attn, adaLN FFN.

    ``modulation(e_tau)`` predicts (shift, scale, gate) for the self-attention and for the FFN.
    Scale and gate biases start at 1 and shift biases at 0, so every block begins as a plain
    pre-norm block and all parameters receive gradient from the first step; DiT's
    zero-initialised gates would leave the self-attention and FFN weights without gradient.
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.dim = dim
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.self_attn = SelfAttention(dim, heads)
        self.vision_attn = CrossAttention(dim, heads)
        self.text_attn = CrossAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.ffn = FeedForward(dim, mlp_ratio)
        self.out = HookPoint()

    def init_modulation(self) -> None:
        with torch.no_grad():
            bias = self.modulation[1].bias.view(6, self.dim)
            bias.zero_()
            bias[[1, 2, 4, 5]] = 1.0

    def forward(
        self,
        x: torch.Tensor,
        modulation: torch.Tensor,
        vision_kv: KeyValue,
        text_kv: KeyValue,
        text_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        """``modulation`` is ``self.modulation(e_tau)`` as (B, 1, 6*dim), computed by the caller."""
        shift1, scale1, gate1, shift2, scale2, gate2 = modulation.chunk(6, dim=-1)
        x = torch.addcmul(x, gate1, self.self_attn(_modulate(self.norm1(x), shift1, scale1)))
        x = self.vision_attn(x, vision_kv, None)
        x = self.text_attn(x, text_kv, text_mask)
        x = torch.addcmul(x, gate2, self.ffn(_modulate(self.norm2(x), shift2, scale2)))
        return self.out(x)


class FlowPolicy(nn.Module):
    """pi_phi: velocity field over normalised action chunks, conditioned on c_t and text (Sec. 3.4)."""

    def __init__(self, config: EvaConfig):
        super().__init__()
        pc, action = config.policy, config.action
        self.horizon, self.action_dim, self.dim = action.horizon, action.dim, pc.dim
        self.num_tokens, self.context_dim, self.text_dim = (
            config.vision.num_tokens,
            config.world_model.dim,
            config.text.dim,
        )
        self.shift = schedule_shift(config)
        self.proj_context = nn.Sequential(nn.LayerNorm(self.context_dim), nn.Linear(self.context_dim, pc.dim))
        self.proj_text = nn.Linear(self.text_dim, pc.dim)  # P_l
        self.proj_action = nn.Sequential(
            nn.Linear(action.dim, pc.dim), nn.GELU(approximate="tanh"), nn.Linear(pc.dim, pc.dim)
        )  # P_a
        self.pos_action = nn.Parameter(torch.zeros(action.horizon, pc.dim))  # E_a
        self.time_mlp = nn.Sequential(nn.Linear(TIME_FREQUENCIES, pc.dim), nn.SiLU(), nn.Linear(pc.dim, pc.dim))
        self.blocks = nn.ModuleList(PolicyBlock(pc.dim, pc.heads, pc.mlp_ratio) for _ in range(pc.depth))
        self.norm = nn.LayerNorm(pc.dim)
        self.head = nn.Linear(pc.dim, action.dim)  # P_v
        self.apply(_init_linear)
        nn.init.trunc_normal_(self.pos_action, std=0.02)
        for block in self.blocks:
            block.init_modulation()

    # -- input checks -------------------------------------------------------------------
    def _check_conditioning(self, c_t: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor) -> None:
        dtypes = accepted_dtypes(self.head.weight)
        check_tensor("c_t", c_t, ("B", self.num_tokens, self.context_dim), dtype=dtypes)
        check_tensor("text", text, ("B", "L", self.text_dim), dtype=dtypes)
        check_tensor("text_mask", text_mask, (text.shape[0], text.shape[1]), dtype_kind="bool")
        check_same_batch(c_t=c_t, text=text)
        empty = (~text_mask.any(dim=1)).nonzero().flatten().tolist()
        if empty:
            raise ValueError(
                f"text_mask has no real token in batch row(s) {empty}; "
                "every instruction needs at least one True entry in text_mask (B, L)"
            )

    def _check_actions(self, name: str, x: torch.Tensor, batch: int | None = None) -> None:
        expected = ("B" if batch is None else batch, self.horizon, self.action_dim)
        check_tensor(name, x, expected, dtype=accepted_dtypes(self.head.weight))

    def _flow_times(self, tau: torch.Tensor | float, batch: int, like: torch.Tensor) -> torch.Tensor:
        if is_int(tau) or isinstance(tau, float):
            tau = torch.full((batch,), float(tau), device=like.device, dtype=like.dtype)
        check_tensor("tau", tau, (batch,))
        if bool(((tau < 0) | (tau > 1)).any()):
            raise ValueError(f"tau must lie in [0, 1], got values from {tau.min().item()} to {tau.max().item()}")
        return tau

    # -- conditioning (once per decision) -----------------------------------------------
    def condition(self, c_t: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor) -> PolicyContext:
        """Project c_t (B,N,d_wm) and text (B,L,d_t) and compute every block's cross-attention K/V."""
        self._check_conditioning(c_t, text, text_mask)
        return self._condition(c_t, text, text_mask)

    def _condition(self, c_t: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor) -> PolicyContext:
        keep = text_mask.any(dim=0)
        if not bool(keep.all()):
            text, text_mask = text[:, keep], text_mask[:, keep]
        vision = self.proj_context(c_t)
        text_tokens = self.proj_text(text)
        return PolicyContext(
            vision=vision,
            text=text_tokens,
            text_mask=text_mask,
            attn_mask=None if bool(text_mask.all()) else text_mask[:, None, None, :],
            vision_kv=[block.vision_attn.keys_values(vision) for block in self.blocks],
            text_kv=[block.text_attn.keys_values(text_tokens) for block in self.blocks],
        )

    # -- velocity field -----------------------------------------------------------------
    def _modulations(self, tau: torch.Tensor, dtype: torch.dtype) -> list[torch.Tensor]:
        """Every block's adaLN parameters (M, 1, 6*dim) for flow times ``tau`` (M,)."""
        e_tau = self.time_mlp(timestep_features(tau).to(dtype))
        return [block.modulation(e_tau).unsqueeze(1) for block in self.blocks]

    def _run(self, x: torch.Tensor, modulations: list[torch.Tensor], context: PolicyContext) -> torch.Tensor:
        h = self.proj_action(x) + self.pos_action
        for block, modulation, vision_kv, text_kv in zip(self.blocks, modulations, context.vision_kv, context.text_kv):
            h = block(h, modulation, vision_kv, text_kv, context.attn_mask)
        return self.head(self.norm(h))

    def _velocity(self, x: torch.Tensor, tau: torch.Tensor, context: PolicyContext) -> torch.Tensor:
        return self._run(x, self._modulations(tau, x.dtype), context)

    def velocity(self, x: torch.Tensor, tau: torch.Tensor | float, context: PolicyContext) -> torch.Tensor:
        """v_phi(x_tau, c_t, T_e, tau) ``(B,H,d_a)`` from a cached :class:`PolicyContext`; tau is (B,) or a float."""
        self._check_actions("x", x, context.batch_size)
        return self._velocity(x, self._flow_times(tau, x.shape[0], x), context)

    def velocity_naive(
        self, x: torch.Tensor, tau: torch.Tensor | float, c_t: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor
    ) -> torch.Tensor:
        """Reference velocity: recomputes the projections and cross-attention K/V on every call."""
        return self.velocity(x, tau, self.condition(c_t, text, text_mask))

    # -- training objective -------------------------------------------------------------
    def loss(
        self,
        actions: torch.Tensor,
        c_t: torch.Tensor,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """L_fm = ||v_phi(x_tau) - (eps - a)||^2, mean over all elements (Sec. 3.4).

        tau = sigmoid(xi), xi ~ N(0, 1); x_tau = (1 - tau) a + tau eps. Every chunk position is
        a target: positions past the episode end hold the stationary padding action.
        """
        self._check_actions("actions", actions)
        context = self.condition(c_t, text, text_mask)
        check_same_batch(actions=actions, c_t=c_t)
        batch = actions.shape[0]
        tau = torch.sigmoid(_randn((batch,), generator, actions))
        eps = _randn(actions.shape, generator, actions)
        t = tau[:, None, None]
        x_tau = (1 - t) * actions + t * eps
        return (self._velocity(x_tau, tau, context) - (eps - actions)).pow(2).mean()

    # -- sampling -----------------------------------------------------------------------
    def _initial_noise(self, batch: int, noise: torch.Tensor | None, generator: torch.Generator | None) -> torch.Tensor:
        if noise is not None:
            self._check_actions("noise", noise, batch)
            return noise
        return _randn((batch, self.horizon, self.action_dim), generator, self.head.weight)

    @staticmethod
    def _euler(
        x: torch.Tensor, taus: list[float], velocity: Callable[[torch.Tensor, int], torch.Tensor]
    ) -> torch.Tensor:
        """x_{tau_{s-1}} = x_{tau_s} + (tau_{s-1} - tau_s) v_s along ``taus``; ``velocity(x, i)`` at taus[i]."""
        for i, (tau, tau_next) in enumerate(zip(taus[:-1], taus[1:])):
            x = torch.add(x, velocity(x, i), alpha=tau_next - tau)
        return x

    def sample(
        self,
        context: PolicyContext,
        steps: int,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """The proposal a^0 = x_{tau_0} ``(B,H,d_a)``: ``steps`` Euler steps from tau = 1 to 0 (Sec. 3.4, Alg. 2).

        ``noise`` (B,H,d_a) is x_{tau_S}; drawn from N(0, I) (with ``generator``) when omitted.
        ``steps = 0`` returns the initial noise itself (the random-proposal control of Sec. 4.3).
        The flow times are known in advance, so the adaLN parameters of all steps are computed
        in one batched pass, like the cross-attention K/V in ``context``.
        """
        taus = flow_schedule(steps, self.shift)
        x = self._initial_noise(context.batch_size, noise, generator)
        batch = x.shape[0]
        modulations = self._modulations(taus[:-1].to(x.device).repeat_interleave(batch), x.dtype)
        return self._euler(
            x, taus.tolist(), lambda x, i: self._run(x, [m[i * batch : (i + 1) * batch] for m in modulations], context)
        )

    def sample_naive(
        self,
        c_t: torch.Tensor,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        steps: int,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Reference sampler: the same Euler steps with the projections and K/V recomputed at every step."""
        taus = flow_schedule(steps, self.shift).tolist()
        self._check_conditioning(c_t, text, text_mask)
        x = self._initial_noise(c_t.shape[0], noise, generator)
        return self._euler(
            x,
            taus,
            lambda x, i: self._velocity(
                x,
                torch.full((x.shape[0],), taus[i], device=x.device, dtype=x.dtype),
                self._condition(c_t, text, text_mask),
            ),
        )


def _randn(shape: tuple[int, ...] | torch.Size, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """Standard normal noise on ``like``'s device and dtype, drawn on the generator's device."""
    device = generator.device if generator is not None else like.device
    return torch.randn(tuple(shape), generator=generator, device=device).to(device=like.device, dtype=like.dtype)


def _init_linear(module: nn.Module) -> None:
    """Linear layers: truncated normal (std 0.02), zero bias -- the world model's initialisation."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
