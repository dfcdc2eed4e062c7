"""The deployable ω-EVA policy: observation + instruction -> raw action chunk (paper Sec. 3.6).

An :class:`EvaAgent` owns everything a decision needs: the frozen vision and text encoders
named by the run's config, the run's action normaliser and the trained :class:`Eva` model.
One call to :meth:`EvaAgent.decide` is one Envision-Verify-Act interaction (Alg. 2): encode
I_c = E_v(o_t) (and T_e = E_l(l)), let the model propose, imagine and refine, and return the
chunk in the robot's raw action units. Which prefix of the chunk is executed is the decision
loop's choice (``eva_lab.loop``, docs/architecture.md "The decision loop"), not the agent's.
:meth:`EvaAgent.imagine_prefix` imagines the consequence of an executed prefix.

Text tokens are computed once per instruction and cached: the instruction does not change
within an episode, so T_e is not part of a decision's latency. Tokens are trimmed to the
instruction's real tokens, as in the feature cache the model was trained on. The frozen
encoders themselves are built once per process and device (:func:`frozen_encoders`), so
evaluating two checkpoints in one process loads them once.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from eva_lab.config import EvaConfig
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.encoders import TextEncoder, VisionEncoder, encode_views, text_encoder, vision_encoder
from eva_lab.envs import Observation
from eva_lab.futures import refinement_size
from eva_lab.model.checkpoint import require_checkpoint
from eva_lab.model.eva import Decision, Eva
from eva_lab.run import RunDir
from eva_lab.validate import device as check_device
from eva_lab.validate import flag, is_int

POLICY_STAGES = (2, 3)
"""Training stages whose checkpoints hold a trained policy (Stage 1 trains the world model alone)."""


SubstituteFuture = Callable[[np.ndarray, torch.Tensor, torch.Tensor], torch.Tensor]
"""``future(proposal, imagined, features) -> future``: the refiner's future input instead of the imagination.

Called inside :meth:`EvaAgent.decide` with the proposal in raw action units ``(H, d_a)``, its
imagined future and the current features ``(N, d_v)`` on the CPU (batched ``(B, ...)`` for a batch
of observations); returns a future shaped like ``imagined`` (``eva_lab.futures``).
"""


@dataclass(frozen=True)
class Encoded:
    """Encoder features I_c = E_v(o) on the CPU and the milliseconds the encoding took.

    ``features`` is ``(N, d_v)`` for one observation and ``(B, N, d_v)`` for a batch, as
    :meth:`EvaAgent.encode_observation` returns them; :meth:`EvaAgent.decide` accepts them
    instead of encoding the observation again (docs/architecture.md, "The decision loop").
    """

    features: torch.Tensor
    ms: float


@dataclass
class AgentDecision:
    """One decision: the model's :class:`Decision` plus what the robot and the dashboard need.

    ``actions`` is the executed chunk un-normalised to raw action units, numpy float32;
    ``features`` are the encoded current features I_c (the dashboard compares them with
    imaginations). Both are ``(H, d_a)`` / ``(N, d_v)`` for a single observation and
    ``(B, H, d_a)`` / ``(B, N, d_v)`` for a batch; ``decision`` is always batched.
    ``encode_ms`` is the vision encoding time of this decision. :attr:`proposal_actions` and
    :attr:`refined_actions` are the proposal and the (last) refined chunk in raw units, shaped
    like ``actions``, whichever of them was executed.
    """

    decision: Decision
    actions: np.ndarray
    features: torch.Tensor
    encode_ms: float
    normalizer: ActionNormalizer
    single: bool

    @property
    def timings_ms(self) -> dict[str, float]:
        """Milliseconds per phase: ``encode`` (vision) and the model's own phases (``PHASES``)."""
        return {"encode": self.encode_ms, **self.decision.timings_ms}

    @functools.cached_property
    def proposal_actions(self) -> np.ndarray:
        """The Stage 2 proposal in raw action units."""
        return raw_actions(self.normalizer, self.decision.proposal, self.single)

    @functools.cached_property
    def refinement_size(self) -> float | None:
        """||a_refined - a_proposal||_2 of the first refinement, normalised (one observation; None: no refinement)."""
        refined = self.decision.refined
        return None if refined is None else float(refinement_size(refined, self.decision.proposal)[0])

    @functools.cached_property
    def substitution_change(self) -> float | None:
        """||a_refined - a_default||_2: how far a substituted future moved the refinement (None: not substituted)."""
        decision = self.decision
        if not decision.substituted:
            return None
        return float(refinement_size(decision.refined, decision.default_refined)[0])

    @functools.cached_property
    def refined_actions(self) -> np.ndarray | None:
        """The last round's refined chunk in raw action units; None when no refinement ran."""
        decision = self.decision
        if decision.refined is None:
            return None
        last = decision.rounds[-1][1] if decision.rounds else decision.refined
        return raw_actions(self.normalizer, last, self.single)


def raw_actions(normalizer: ActionNormalizer, chunk: torch.Tensor, single: bool) -> np.ndarray:
    """A batched normalised chunk ``(B, H, d_a)`` in raw action units, float32; ``(H, d_a)`` when ``single``."""
    actions = normalizer.unnormalize(chunk.detach().float().cpu().numpy()).astype(np.float32)
    return actions[0] if single else actions


def train_policy_hint(run_dir: str | Path) -> str:
    """What to run for a checkpoint an agent can act with."""
    return f"train one with `eva-lab train --run {run_dir} --stage 2` (and `--stage 3` for the refiner)"


def check_policy_stage(run_dir: str | Path, checkpoint: str, sidecar: dict) -> None:
    """``ValueError`` unless ``sidecar`` is that of a Stage 2 or 3 checkpoint (a trained policy)."""
    stage = sidecar.get("metadata", {}).get("stage")
    if stage not in POLICY_STAGES:
        raise ValueError(
            f"checkpoint {checkpoint!r} of run {run_dir} is not a Stage 2 or 3 policy (its stage is {stage!r}), "
            f"so an agent cannot act with it; pick a stage2/stage3 checkpoint or {train_policy_hint(run_dir)}"
        )


def policy_sidecar(run_dir: str | Path, checkpoint: str) -> dict:
    """The verified sidecar of ``checkpoint``, a Stage 2 or 3 checkpoint of ``run_dir``, read before any loading.

    ``ValueError`` naming the checkpoint and what to train when it is missing, broken or of Stage 1.
    """
    sidecar = require_checkpoint(RunDir(Path(run_dir)).checkpoint(checkpoint), train_policy_hint(run_dir))
    check_policy_stage(run_dir, checkpoint, sidecar)
    return sidecar


def frozen_encoders(
    vision_name: str, text_name: str, device: str | torch.device = "cpu"
) -> tuple[VisionEncoder, TextEncoder]:
    """The registry's frozen vision and text encoders on ``device``, built once per process.

    Sharing is safe because frozen encoders never change: eval mode, no gradients.
    """
    return _frozen_encoders(vision_name, text_name, str(torch.device(device)))


def text_tokens(encoder: TextEncoder, instruction: str, max_tokens: int) -> torch.Tensor:
    """T_e = E_l(l) of one instruction, ``(L, d_t)``: its real tokens only, as the feature cache stores them."""
    tokens, mask = encoder.encode([instruction], max_tokens)
    return tokens[0, mask[0]]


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
                f"vision encoder {vision.name!r} emits d_v={vision.feature_dim}; "
                f"config {config.name!r} expects {config.vision.feature_dim}"
            )
        if text.dim != config.text.dim:
            raise ValueError(
                f"text encoder {text.name!r} emits d_t={text.dim}; config {config.name!r} expects {config.text.dim}"
            )
        self.config = config
        self.device = torch.device(check_device("device", device))
        self.model = model.to(self.device).eval()
        self.vision = vision.to(self.device)
        self.text = text.to(self.device)
        self.normalizer = normalizer
        self._text_cache: dict[str, torch.Tensor] = {}

    @classmethod
    def from_run(
        cls, run_dir: str | Path, checkpoint: str = "stage3", device: str | torch.device = "cpu", imagine_with: str = ""
    ) -> EvaAgent:
        """The agent of ``run_dir``: ``checkpoints/<checkpoint>``, the encoders its config names and the normaliser.

        The config is the checkpoint's effective one (variant switches applied, e.g. a
        ``steps-N`` variant's Euler steps), which shares the run's encoders and shapes.
        ``imagine_with`` swaps the imagination world model (see ``load_eva``).
        """
        from eva_lab.train.load import load_eva

        check_device("device", device)
        run = RunDir(Path(run_dir))
        model, sidecar = load_eva(run.root, name=checkpoint, imagine_with=imagine_with)
        check_policy_stage(run_dir, checkpoint, sidecar)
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
            tokens = text_tokens(self.text, instruction, self.config.text.max_tokens)
            self._text_cache[instruction] = tokens.to(self.device)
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
        check_observations(observations, views)
        images = {view: np.stack([obs.images[view] for obs in observations]) for view in views}
        return encode_views(self.vision, images, views, resolution=self.config.vision.resolution).to(self.device)

    def _timed_encode(self, observations: Sequence[Observation]) -> tuple[torch.Tensor, float]:
        start = time.perf_counter()
        features = self.encode(observations)
        return features, (time.perf_counter() - start) * 1000.0

    def encode_observation(self, observation: Observation | Sequence[Observation]) -> Encoded:
        """I_c of one observation ``(N, d_v)`` or a batch ``(B, N, d_v)``, on the CPU, with its encoding time.

        Pass the result to :meth:`decide` as ``encoded`` to decide without encoding again: the
        dashboard encodes each frame once, as the previous decision's observed consequence and
        as the next decision's input.
        """
        single, observations = _as_batch(observation)
        features, ms = self._timed_encode(observations)
        features = features.detach().cpu()
        return Encoded(features=features[0] if single else features, ms=ms)

    def decide(
        self,
        observation: Observation | Sequence[Observation],
        instruction: str | Sequence[str],
        mode: str = "refined",
        steps: int | None = None,
        rounds: int = 1,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        refine: bool = False,
        encoded: Encoded | None = None,
        future: SubstituteFuture | None = None,
    ) -> AgentDecision:
        """One Envision-Verify-Act decision for one observation or a batch (one per env), paper Alg. 2.

        ``instruction``: one for all, or one per observation. ``mode="proposal"`` executes the
        Stage 2 proposal, ``"refined"`` the Stage 3 refinement; ``refine=True`` also refines in
        proposal mode (the chunk is returned, not executed); ``steps``: Euler steps S (None: the
        config's); ``noise`` ``(B, H, d_a)`` fixes the flow's initial sample (paired evaluations
        pass the same noise to both modes); ``encoded``: the features from :meth:`encode_observation`;
        ``future`` substitutes the refiner's future input (:data:`SubstituteFuture`, ``eva_lab.futures``).
        """
        single, observations = _as_batch(observation)
        texts = _instructions(instruction, len(observations))
        flag("refine", refine)
        self._check_sampling(noise, generator, encoded)
        if noise is not None:
            noise = noise.to(self.device)
        if encoded is None:
            features, encode_ms = self._timed_encode(observations)
        else:
            features, encode_ms = self._encoded_batch(encoded, single, len(observations)), encoded.ms
        tokens, mask = self._text_batch(texts)
        with torch.no_grad():
            decision = self.model.act(
                features,
                tokens,
                mask,
                steps=steps,
                rounds=rounds,
                mode=mode,
                noise=noise,
                generator=generator,
                refine=refine,
                future_for=None if future is None else self._future_for(future, features, single),
            )
        features = features.detach().cpu()
        return AgentDecision(
            decision=decision,
            actions=raw_actions(self.normalizer, decision.executed, single),
            features=features[0] if single else features,
            encode_ms=encode_ms,
            normalizer=self.normalizer,
            single=single,
        )

    def _future_for(self, future: SubstituteFuture, features: torch.Tensor, single: bool):
        """The model-level ``future_for`` of :meth:`Eva.act` that calls ``future`` in raw units on the CPU."""
        if not callable(future):
            raise ValueError(f"future must be a callable (proposal, imagined, features) -> future, got {future!r}")

        def future_for(proposal: torch.Tensor, imagined: torch.Tensor) -> torch.Tensor:
            unbatch = (lambda x: x[0]) if single else (lambda x: x)
            raw = raw_actions(self.normalizer, proposal, single)
            out = future(raw, unbatch(imagined.cpu()), unbatch(features.cpu()))
            return out[None] if single and isinstance(out, torch.Tensor) else out

        return future_for

    def imagine_proposals(
        self, features: torch.Tensor, instructions: Sequence[str], noise: torch.Tensor
    ) -> torch.Tensor:
        """Imagined futures ``(B, N, d_v)`` (CPU) of the proposals at features I_c ``(B, N, d_v)`` from ``noise``."""
        tokens, mask = self._text_batch(_instructions(list(instructions), features.shape[0]))
        with torch.no_grad():
            decision = self.model.act(
                features.to(self.device), tokens, mask, mode="proposal", noise=noise.to(self.device), imagine=True
            )
        return decision.proposal_future.cpu()

    def _check_sampling(
        self, noise: torch.Tensor | None, generator: torch.Generator | None, encoded: Encoded | None
    ) -> None:
        """The types :meth:`decide` needs (shapes and values are checked by the model itself)."""
        expected = f"a float32 torch.Tensor of shape (B, H={self.horizon}, d_a={self.action_dim})"
        if noise is not None and not (isinstance(noise, torch.Tensor) and noise.dtype == torch.float32):
            got = f"dtype {noise.dtype}" if isinstance(noise, torch.Tensor) else type(noise).__name__
            raise ValueError(f"noise must be {expected}, got {got}")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        if encoded is not None and not isinstance(encoded, Encoded):
            raise ValueError(f"encoded must be what encode_observation returns (Encoded), got {type(encoded).__name__}")

    def _encoded_batch(self, encoded: Encoded, single: bool, batch: int) -> torch.Tensor:
        features = encoded.features[None] if single else encoded.features
        expected = (batch, self.config.vision.num_tokens, self.config.vision.feature_dim)
        if tuple(features.shape) != expected or features.dtype != torch.float32:
            raise ValueError(
                f"encoded features have shape {tuple(encoded.features.shape)} and dtype {encoded.features.dtype}; "
                f"expected those of encode_observation (float32) for the {batch} observation(s) decided on"
            )
        return features.to(self.device)

    def prefix_chunk(self, chunk: np.ndarray, keep: int) -> torch.Tensor:
        """A raw ``(H, d_a)`` chunk as a normalised world-model input that executes only its first ``keep`` actions.

        Positions ``h >= keep`` hold the stationary action (raw zero for ``delta`` actions, the
        last kept action for ``absolute``), normalised -- Stage 1's padding (paper Sec. 3.3).
        """
        if not (is_int(keep) and 1 <= keep <= self.horizon):
            raise ValueError(f"keep must be an integer in [1, H={self.horizon}], got {keep!r}")
        raw = np.asarray(chunk, dtype=np.float32)
        if raw.shape != (self.horizon, self.action_dim):
            raise ValueError(f"a chunk must have shape (H={self.horizon}, d_a={self.action_dim}), got {raw.shape}")
        if not np.isfinite(raw).all():
            raise ValueError(f"a chunk must hold finite actions, got {int((~np.isfinite(raw)).sum())} NaN/inf")
        normalised = self.normalizer.normalize(raw).copy()
        normalised[keep:] = self.normalizer.stationary(self.config.action.kind, raw[keep - 1])
        return torch.from_numpy(normalised)

    def imagine_prefix(self, features: torch.Tensor, chunks: Sequence[np.ndarray], keep: int) -> torch.Tensor:
        """The world model's I_f_hat ``(C, N, d_v)`` (CPU) for each raw chunk truncated to ``keep`` actions.

        ``features`` ``(N, d_v)`` are I_c of the frame the chunks were decided on. The result
        is compared with the features observed ``keep`` steps later, never with an H-step
        imagination (docs/architecture.md, "Horizon of an imagination").
        """
        check_features(features, self.config)
        prefixes = torch.stack([self.prefix_chunk(chunk, keep) for chunk in chunks]).to(self.device)
        imaginer = self.model.imaginer
        with torch.no_grad():
            state = imaginer.encode_current(features[None].to(self.device)).repeat_interleave(len(chunks))
            return imaginer.imagine(state, prefixes).cpu()

    def current_tokens(self, features: torch.Tensor) -> torch.Tensor:
        """The world model's current-state tokens c_t ``(N, d)`` (CPU) for features I_c ``(N, d_v)``."""
        check_features(features, self.config)
        with torch.no_grad():
            return self.model.world_model.encode_current(features[None].to(self.device)).c_t[0].cpu()


def check_features(features: object, config: EvaConfig) -> None:
    """``features`` are one observation's float32 I_c ``(N, d_v)``, as :meth:`EvaAgent.encode_observation` gives."""
    expected = (config.vision.num_tokens, config.vision.feature_dim)
    if not (isinstance(features, torch.Tensor) and tuple(features.shape) == expected):
        got = f"shape {tuple(features.shape)}" if isinstance(features, torch.Tensor) else type(features).__name__
        raise ValueError(f"features must be one observation's I_c, a tensor of shape (N, d_v)={expected}, got {got}")
    if features.dtype != torch.float32:
        raise ValueError(f"features must be float32 like encode_observation's, got dtype {features.dtype}")


def _check_image(name: str, image: object) -> None:
    """``image`` is a non-empty uint8 ``(H, W, 3)`` array (the environments' observation images)."""
    ok = isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    if not (ok and image.size):
        got = type(image).__name__
        if isinstance(image, np.ndarray):
            got = f"an array of dtype {image.dtype} and shape {image.shape}"
        raise ValueError(f"{name} must be a uint8 (H, W, 3) image, got {got}")


def check_observations(observations: Sequence[Observation], views: Sequence[str]) -> None:
    """Each observation holds, for every view the model was trained on, a uint8 ``(H, W, 3)`` image."""
    for i, observation in enumerate(observations):
        where = "observation" if len(observations) == 1 else f"observation {i}"
        images = observation.images
        if not isinstance(images, Mapping):
            raise ValueError(f"{where}.images must map view names to images, got {type(images).__name__}")
        missing = [view for view in views if view not in images]
        if missing:
            raise ValueError(
                f"{where} lacks the view(s) {missing} the model was trained on: it has {sorted(images)}, "
                f"expected {list(views)}"
            )
        for view in views:
            _check_image(f"{where}.images[{view!r}]", images[view])
    for view in views:
        sizes = {observations[i].images[view].shape for i in range(len(observations))}
        if len(sizes) > 1:
            raise ValueError(f"the {view!r} images of one batch must share one size, got {sorted(sizes)}")


def _instructions(instruction: str | Sequence[str], count: int) -> list[str]:
    """One instruction per observation: ``instruction`` repeated, or the ``count`` given ones."""
    if not isinstance(instruction, (str, Sequence)) or not all(isinstance(t, str) for t in instruction):
        raise ValueError(f"instruction must be a string or a sequence of strings, got {instruction!r}")
    texts = [instruction] * count if isinstance(instruction, str) else list(instruction)
    if len(texts) != count:
        raise ValueError(
            f"got {len(texts)} instructions for {count} observations; expected one, or one per observation"
        )
    return texts


def _as_batch(observation: Observation | Sequence[Observation]) -> tuple[bool, list[Observation]]:
    """``(single, observations)``: one observation as a batch of one, or the batch itself (never empty)."""
    single = isinstance(observation, Observation)
    observations = [observation] if single else list(observation) if isinstance(observation, Sequence) else None
    if observations is None or not all(isinstance(obs, Observation) for obs in observations):
        raise ValueError(
            f"expected an eva_lab.envs.Observation or a sequence of them, got {type(observation).__name__}"
        )
    if not observations:
        raise ValueError("decide needs at least one observation, got an empty batch")
    return single, observations
