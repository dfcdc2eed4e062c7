"""The deployable ω-EVA policy: observation + instruction -> raw action chunk (paper Sec. 3.6).

An :class:`EvaAgent` owns everything a decision needs: the frozen vision and text encoders
named by the run's config, the run's action normaliser and the trained :class:`Eva` model.
One call to :meth:`EvaAgent.decide` is one Envision-Verify-Act interaction (Alg. 2): encode
I_c = E_v(o_t) (and T_e = E_l(l)), let the model propose, imagine and refine, and return the
chunk in the robot's raw action units. Which prefix of the chunk is executed is the deployment
protocol's choice (``eva_lab.eval.rollout``), not the agent's.

Text tokens are computed once per instruction and cached: the instruction does not change
within an episode, so T_e is not part of a decision's latency. Tokens are trimmed to the
instruction's real tokens, as in the feature cache the model was trained on. The frozen
encoders themselves are built once per process and device (:func:`frozen_encoders`), so
evaluating two checkpoints in one process loads them once.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from eva_lab.config import EvaConfig
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.encoders import TextEncoder, VisionEncoder, encode_views, text_encoder, vision_encoder
from eva_lab.envs import Observation
from eva_lab.model.eva import Decision, Eva
from eva_lab.run import RunDir


@dataclass
class AgentDecision:
    """One decision: the model's :class:`Decision` plus what the robot and the dashboard need.

    ``actions`` is the executed chunk un-normalised to raw action units, numpy float32;
    ``features`` are the encoded current features I_c (the dashboard compares them with
    imaginations). Both are ``(H, d_a)`` / ``(N, d_v)`` for a single observation and
    ``(B, H, d_a)`` / ``(B, N, d_v)`` for a batch; ``decision`` is always batched.
    ``encode_ms`` is the vision encoding time of this decision.
    """

    decision: Decision
    actions: np.ndarray
    features: torch.Tensor
    encode_ms: float

    @property
    def timings_ms(self) -> dict[str, float]:
        """Milliseconds per phase: ``encode`` (vision) and the model's own phases (``PHASES``)."""
        return {"encode": self.encode_ms, **self.decision.timings_ms}


def frozen_encoders(
    vision_name: str, text_name: str, device: str | torch.device = "cpu"
) -> tuple[VisionEncoder, TextEncoder]:
    """The registry's frozen vision and text encoders on ``device``, built once per process.

    Sharing is safe because frozen encoders never change: eval mode, no gradients.
    """
    return _frozen_encoders(vision_name, text_name, str(torch.device(device)))


@functools.cache
def _frozen_encoders(vision_name: str, text_name: str, device: str) -> tuple[VisionEncoder, TextEncoder]:
    return vision_encoder(vision_name).to(device), text_encoder(text_name).to(device)


class EvaAgent:
    """Frozen encoders + action normaliser + :class:`Eva`: the policy as deployed."""

    def __init__(
        self,
        config: EvaConfig,
        model: Eva,
        vision: VisionEncoder,
        text: TextEncoder,
        normalizer: ActionNormalizer,
        device: str | torch.device = "cpu",
    ) -> None:
        if normalizer.dim != config.action.dim:
            raise ValueError(
                f"action normaliser has d_a={normalizer.dim}; config {config.name!r} expects d_a={config.action.dim}"
            )
        if vision.feature_dim != config.vision.feature_dim:
            raise ValueError(
                f"vision encoder {vision.name!r} emits d_v={vision.feature_dim}; config {config.name!r} expects {config.vision.feature_dim}"
            )
        if text.dim != config.text.dim:
            raise ValueError(
                f"text encoder {text.name!r} emits d_t={text.dim}; config {config.name!r} expects {config.text.dim}"
            )
        self.config = config
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.vision = vision.to(self.device)
        self.text = text.to(self.device)
        self.normalizer = normalizer
        self._text_cache: dict[str, torch.Tensor] = {}

    @classmethod
    def from_run(
        cls, run_dir: str | Path, checkpoint: str = "stage3", device: str | torch.device = "cpu", imagine_with: str = ""
    ) -> EvaAgent:
        """The agent of ``run_dir``: ``checkpoints/<checkpoint>``, the encoders its config names, ``normalization.json``.

        The config is the checkpoint's effective one (variant switches applied, e.g. a
        ``steps-N`` variant's Euler steps), which shares the run's encoders and shapes.
        ``imagine_with`` swaps the imagination world model (see ``load_eva``).
        """
        from eva_lab.train.load import load_eva

        run = RunDir(Path(run_dir))
        model, _ = load_eva(run.root, name=checkpoint, imagine_with=imagine_with)
        config = model.config
        vision, text = frozen_encoders(config.vision.encoder, config.text.encoder, device)
        return cls(
            config=config,
            model=model,
            vision=vision,
            text=text,
            normalizer=ActionNormalizer.load(run.normalization),
            device=device,
        )

    @property
    def horizon(self) -> int:
        return self.config.action.horizon

    @property
    def action_dim(self) -> int:
        return self.config.action.dim

    def instruction_tokens(self, instruction: str) -> torch.Tensor:
        """T_e for one instruction, ``(L, d_t)`` real tokens only; encoded once, then cached."""
        if instruction not in self._text_cache:
            tokens, mask = self.text.encode([instruction], self.config.text.max_tokens)
            self._text_cache[instruction] = tokens[0, mask[0]].to(self.device)
        return self._text_cache[instruction]

    def _text_batch(self, instructions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        rows = [self.instruction_tokens(text) for text in instructions]
        length = max(row.shape[0] for row in rows)
        tokens = torch.zeros(len(rows), length, self.config.text.dim, device=self.device)
        mask = torch.zeros(len(rows), length, dtype=torch.bool, device=self.device)
        for i, row in enumerate(rows):
            tokens[i, : row.shape[0]] = row
            mask[i, : row.shape[0]] = True
        return tokens, mask

    def encode(self, observations: Sequence[Observation]) -> torch.Tensor:
        """I_c for a batch of observations: ``(B, N, d_v)`` on the agent's device, views in config order."""
        views = self.config.vision.views
        images = {view: np.stack([obs.images[view] for obs in observations]) for view in views}
        return encode_views(self.vision, images, views, resolution=self.config.vision.resolution).to(self.device)

    def decide(
        self,
        observation: Observation | Sequence[Observation],
        instruction: str | Sequence[str],
        mode: str = "refined",
        steps: int | None = None,
        rounds: int = 1,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> AgentDecision:
        """One Envision-Verify-Act decision for one observation or a batch (one per env).

        ``instruction`` is one string for all, or one per observation. ``mode="proposal"``
        executes the Stage 2 proposal, ``"refined"`` the Stage 3 refinement; ``steps`` is the
        number of Euler steps S (None: the config's); ``noise`` ``(B, H, d_a)`` fixes the flow's
        initial sample (paired evaluations pass the same noise to both modes).
        """
        single = isinstance(observation, Observation)
        observations = [observation] if single else list(observation)
        if not observations:
            raise ValueError("decide needs at least one observation, got an empty batch")
        texts = [instruction] * len(observations) if isinstance(instruction, str) else list(instruction)
        if len(texts) != len(observations):
            raise ValueError(
                f"got {len(texts)} instructions for {len(observations)} observations; expected one, or one per observation"
            )
        if noise is not None:
            noise = noise.to(self.device)
        start = time.perf_counter()
        features = self.encode(observations)
        encode_ms = (time.perf_counter() - start) * 1000.0
        tokens, mask = self._text_batch(texts)
        with torch.no_grad():
            decision = self.model.act(
                features, tokens, mask, steps=steps, rounds=rounds, mode=mode, noise=noise, generator=generator
            )
        actions = self.normalizer.unnormalize(decision.executed.detach().float().cpu().numpy()).astype(np.float32)
        features = features.detach().cpu()
        if single:
            return AgentDecision(decision=decision, actions=actions[0], features=features[0], encode_ms=encode_ms)
        return AgentDecision(decision=decision, actions=actions, features=features, encode_ms=encode_ms)
