"""Typed, self-validating configuration for ω-EVA and its named presets.

Every field that shapes a tensor lives here (action dimension, horizon, views, resolution,
encoder names, model widths and depths), so a checkpoint's JSON sidecar is enough to rebuild
its modules. Configs are frozen dataclasses that validate themselves in ``__post_init__`` and
raise ``ValueError`` naming the offending field, its value and what was expected.

Presets (paper Sec. 4.1 "Implementation" for ``paper``):

* ``tiny``  -- synthetic-feature scale for unit tests (a few thousand parameters per module).
* ``small`` -- CPU demo scale: two 128 px Meta-World views encoded by EfficientNet-Lite0.
* ``paper`` -- d=1024, 8 heads, 12+12+12 blocks, H=16, two 256x256 views through DINOv3
  ViT-S/16 (N = 2 x 256 = 512 patch tokens of width 384), 5 Euler steps, T5 text.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

from eva_lab.json_file import read_json
from eva_lab.validate import (
    choice,
    finite_number,
    flag,
    int_in_range,
    is_number,
    non_empty_str,
    non_negative_int,
    positive_int,
)

ActionKind = Literal["delta", "absolute"]

MAX_SEED = 2**63 - 1
"""Largest seed: torch generators take 64-bit seeds, and seeds stay exact in JSON readers that use int64."""


def _normalise(config: Any, owner: str, check: Callable[[str, Any], Any], *names: str) -> None:
    """Run ``check`` on each named field of ``config`` (messages name ``owner.name``); store what it returns.

    Used for integer and flag checks, whose return values equal the inputs (NumPy scalars
    become Python ``int`` / ``bool``, so the config stays JSON-serialisable).
    """
    for name in names:
        object.__setattr__(config, name, check(f"{owner}.{name}", getattr(config, name)))


def _numbers(config: Any, owner: str, *names: str, positive: bool = True) -> None:
    """Each named field is a finite number > 0 (``positive``) or >= 0; the value is kept as given."""
    for name in names:
        finite_number(f"{owner}.{name}", getattr(config, name), low=0.0, strict=positive)


def _instance(name: str, value: Any, cls: type) -> None:
    if not isinstance(value, cls):
        raise ValueError(f"{name} must be a {cls.__name__}, got {type(value).__name__}")


@dataclass(frozen=True)
class VisionConfig:
    """Frozen vision encoder E_v and the views it sees (paper Sec. 3.2 "Input representation").

    ``patches_per_view`` and ``feature_dim`` are what the encoder emits at ``resolution``;
    the total token count is N = len(views) * patches_per_view.
    """

    encoder: str = "efficientnet-lite0"
    views: tuple[str, ...] = ("agentview", "eye_in_hand")
    resolution: int = 128
    patches_per_view: int = 64
    feature_dim: int = 112

    def __post_init__(self) -> None:
        non_empty_str("vision.encoder", self.encoder, "a non-empty registry name")
        if not (len(self.views) > 0 and all(isinstance(v, str) and v for v in self.views)):
            raise ValueError(f"vision.views must be a non-empty tuple of view names, got {self.views!r}")
        if len(set(self.views)) != len(self.views):
            raise ValueError(f"vision.views has duplicates: {self.views!r}; expected each view once")
        _normalise(self, "vision", positive_int, "resolution", "patches_per_view", "feature_dim")

    @property
    def num_tokens(self) -> int:
        """N: visual tokens across all views, concatenated in ``views`` order."""
        return len(self.views) * self.patches_per_view

    @property
    def grid_size(self) -> int:
        """Side of each view's square patch grid (used to draw heatmaps)."""
        side = math.isqrt(self.patches_per_view)
        return side if side * side == self.patches_per_view else 0


@dataclass(frozen=True)
class TextConfig:
    """Frozen text encoder E_l: tokens of width ``dim``, at most ``max_tokens`` per instruction."""

    encoder: str = "minilm"
    dim: int = 384
    max_tokens: int = 32

    def __post_init__(self) -> None:
        non_empty_str("text.encoder", self.encoder, "a non-empty registry name")
        _normalise(self, "text", positive_int, "dim", "max_tokens")


@dataclass(frozen=True)
class ActionConfig:
    """Action chunks a_{t:t+H} in R^{H x d_a} (paper Sec. 3.1).

    ``kind`` decides Stage 1's stationary padding (Sec. 3.3): zeros for ``delta`` actions, the
    last valid action repeated for ``absolute`` actions.
    """

    dim: int = 4
    horizon: int = 16
    kind: ActionKind = "delta"

    def __post_init__(self) -> None:
        _normalise(self, "action", positive_int, "dim", "horizon")
        choice("action.kind", self.kind, ("delta", "absolute"))


@dataclass(frozen=True)
class TransformerConfig:
    """Width, depth and heads shared by the three learned modules.

    ``section`` is the subclass's field name in :class:`EvaConfig`, used in error messages.
    """

    section: ClassVar[str] = "transformer"
    dim: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0

    def __post_init__(self) -> None:
        owner = self.section
        _normalise(self, owner, positive_int, "dim", "depth", "heads")
        if self.dim % self.heads != 0:
            raise ValueError(f"{owner}.dim={self.dim} must be divisible by {owner}.heads={self.heads}")
        _numbers(self, owner, "mlp_ratio")


@dataclass(frozen=True)
class WorldModelConfig(TransformerConfig):
    """World model W_theta (paper Sec. 3.3): L multi-branch blocks under the mask M."""

    section: ClassVar[str] = "world_model"


@dataclass(frozen=True)
class PolicyConfig(TransformerConfig):
    """Flow policy pi_phi (paper Sec. 3.4).

    ``euler_steps`` is S at inference. The sampling schedule is shifted by
    s = sqrt(H * d_a / schedule_reference_dims) (see ``eva_lab.model.policy.flow_schedule``).
    """

    section: ClassVar[str] = "policy"
    euler_steps: int = 5
    schedule_reference_dims: int = 32

    def __post_init__(self) -> None:
        super().__post_init__()
        _normalise(self, "policy", non_negative_int, "euler_steps")
        _normalise(self, "policy", positive_int, "schedule_reference_dims")


@dataclass(frozen=True)
class RefinerConfig(TransformerConfig):
    """Refiner R_psi (paper Sec. 3.5) with the branch switches of the input-branch ablation."""

    section: ClassVar[str] = "refiner"
    use_future: bool = True
    use_proposal: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        _normalise(self, "refiner", flag, "use_future", "use_proposal")


@dataclass(frozen=True)
class TrainConfig:
    """One optimisation recipe for all three stages (paper Alg. 1; AdamW with cosine decay)."""

    lr: float = 1e-4
    min_lr: float = 1e-6
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.9, 0.95)
    warmup_steps: int = 100
    batch_size: int = 64
    stage1_steps: int = 2000
    stage2_steps: int = 2000
    stage3_steps: int = 2000
    lambda_wm: float = 0.1
    grad_clip: float = 1.0
    bf16: bool = True
    seed: int = 0
    checkpoint_every: int = 500
    log_every: int = 25

    def __post_init__(self) -> None:
        _numbers(self, "train", "lr", "min_lr")
        if self.min_lr > self.lr:
            raise ValueError(f"train.min_lr={self.min_lr} must be <= train.lr={self.lr}")
        _numbers(self, "train", "weight_decay", positive=False)
        if not (
            isinstance(self.betas, tuple)
            and len(self.betas) == 2
            and all(is_number(b) and 0 <= b < 1 for b in self.betas)
        ):
            raise ValueError(f"train.betas must be two values in [0, 1), got {self.betas!r}")
        _normalise(self, "train", non_negative_int, "warmup_steps")
        object.__setattr__(
            self, "seed", int_in_range("train.seed", self.seed, 0, MAX_SEED, "a 63-bit torch generator seed")
        )
        _normalise(
            self,
            "train",
            positive_int,
            "batch_size",
            "stage1_steps",
            "stage2_steps",
            "stage3_steps",
            "checkpoint_every",
            "log_every",
        )
        _numbers(self, "train", "lambda_wm", positive=False)
        _numbers(self, "train", "grad_clip")
        _normalise(self, "train", flag, "bf16")

    def steps_for(self, stage: int) -> int:
        choice("stage", stage, (1, 2, 3))
        return getattr(self, f"stage{stage}_steps")


@dataclass(frozen=True)
class EvaConfig:
    """Everything needed to rebuild the ω-EVA modules and their training recipe."""

    name: str = "small"
    vision: VisionConfig = field(default_factory=VisionConfig)
    text: TextConfig = field(default_factory=TextConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    refiner: RefinerConfig = field(default_factory=RefinerConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        expected = {
            "vision": VisionConfig,
            "text": TextConfig,
            "action": ActionConfig,
            "world_model": WorldModelConfig,
            "policy": PolicyConfig,
            "refiner": RefinerConfig,
            "train": TrainConfig,
        }
        non_empty_str("config.name", self.name)
        for name, cls in expected.items():
            _instance(f"config.{name}", getattr(self, name), cls)

    def replace(self, **changes: Any) -> EvaConfig:
        """A copy with top-level fields replaced (``cfg.replace(refiner=...)``)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvaConfig:
        return _from_dict(cls, data, "config")

    @classmethod
    def from_json(cls, text: str) -> EvaConfig:
        return cls.from_dict(json.loads(text))

    @classmethod
    def from_file(cls, path: Path) -> EvaConfig:
        """The configuration in JSON file ``path`` (a run's ``config.json``); every error names the file."""
        data = read_json(Path(path), "run configuration (config.json)")
        try:
            return cls.from_dict(_completed_from_preset(data))
        except (ValueError, TypeError) as err:
            raise ValueError(f"{path}: {err}") from None


def _completed_from_preset(data: Any) -> Any:
    """A run configuration with every missing field taken from the preset it names (never a dataclass default).

    Without a ``name`` the preset is ``small`` (the one ``train`` creates a run with). A configuration
    that lacks fields and names no known preset is refused, naming them.
    """
    if not isinstance(data, dict):
        return data
    name = data.get("name", "small")
    base = PRESETS[name]().to_dict() if isinstance(name, str) and name in PRESETS else None
    if base is None:
        missing = sorted(set(_flat(EvaConfig().to_dict())) - set(_flat(data)))
        if missing:
            shown = ", ".join(missing[:4]) + (f" and {len(missing) - 4} more" if len(missing) > 4 else "")
            raise ValueError(
                f"the configuration lacks {shown} and its name {name!r} is no preset to take them from "
                f"(expected one of {sorted(PRESETS)}); add the fields"
            )
        return data
    return _merged(base, data)


def _merged(base: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
    """``data`` with the fields it lacks taken from ``base``, recursively (its unknown fields kept, to be refused)."""
    merged = dict(base)
    for key, value in data.items():
        both = isinstance(base.get(key), dict) and isinstance(value, dict)
        merged[key] = _merged(base[key], value) if both else value
    return merged


def differences(a: dict[str, Any], b: dict[str, Any], skip: Iterable[str] = ()) -> list[tuple[str, Any, Any]]:
    """``(field, value in a, value in b)`` for every dotted field (``world_model.dim``) where two nested dicts differ.

    Fields starting with one of the ``skip`` prefixes (e.g. ``"train."``) are ignored; a field
    missing on one side has the value ``None`` there.
    """
    flat_a, flat_b = _flat(a), _flat(b)
    prefixes = tuple(skip)
    keys = sorted(k for k in {**flat_a, **flat_b} if not (prefixes and k.startswith(prefixes)))
    return [(k, flat_a.get(k), flat_b.get(k)) for k in keys if flat_a.get(k) != flat_b.get(k)]


def _flat(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        out.update(_flat(value, f"{name}.") if isinstance(value, dict) else {name: value})
    return out


def _from_dict(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a JSON object for {cls.__name__}, got {type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"{where} has unknown field(s) {unknown} for {cls.__name__}; expected some of {sorted(known)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        default = getattr(cls(), name) if name in known else None
        if is_dataclass(default):
            kwargs[name] = _from_dict(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple):
            if not isinstance(value, (list, tuple)):
                raise ValueError(f"{where}.{name} must be a JSON array, got {value!r}")
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def _tiny() -> EvaConfig:
    block = dict(dim=32, depth=2, heads=2, mlp_ratio=2.0)
    return EvaConfig(
        name="tiny",
        vision=VisionConfig(
            encoder="efficientnet-lite0",
            views=("agentview", "eye_in_hand"),
            resolution=64,
            patches_per_view=16,
            feature_dim=112,
        ),
        text=TextConfig(encoder="minilm", dim=384, max_tokens=16),
        action=ActionConfig(dim=4, horizon=8, kind="delta"),
        world_model=WorldModelConfig(**block),
        policy=PolicyConfig(**block, euler_steps=3),
        refiner=RefinerConfig(**block),
        train=TrainConfig(
            warmup_steps=5,
            batch_size=16,
            stage1_steps=60,
            stage2_steps=60,
            stage3_steps=60,
            checkpoint_every=30,
            log_every=10,
            bf16=False,
        ),
    )


def _small() -> EvaConfig:
    # Sized for the 30-minute CPU demo: every stage costs about one world-model pass over
    # N + H + N = 272 tokens per sample, so width, depth and batch are what the budget buys.
    # The learning rate is raised from the paper's 1e-4 because each stage gets ~10^3 steps.
    # fp32, not bf16: at width 96 autocast's casts cost more than its matmuls save -- measured
    # on the 2-core CPU, fp32 trains 17% (Stage 1), 32% (Stage 2) and 38% (Stage 3) faster.
    # Stage 3 gets 1000 steps: at 600 the refiner's held-out L1 was still falling steeply.
    block = dict(dim=96, depth=3, heads=4, mlp_ratio=2.0)
    return EvaConfig(
        name="small",
        vision=VisionConfig(
            encoder="efficientnet-lite0",
            views=("agentview", "eye_in_hand"),
            resolution=128,
            patches_per_view=64,
            feature_dim=112,
        ),
        text=TextConfig(encoder="minilm", dim=384, max_tokens=32),
        action=ActionConfig(dim=4, horizon=16, kind="delta"),
        world_model=WorldModelConfig(**block),
        policy=PolicyConfig(**block, euler_steps=5),
        refiner=RefinerConfig(**block),
        train=TrainConfig(
            lr=3e-4,
            warmup_steps=100,
            batch_size=32,
            stage1_steps=1000,
            stage2_steps=1500,
            stage3_steps=1000,
            checkpoint_every=250,
            bf16=False,
        ),
    )


def _paper() -> EvaConfig:
    block = dict(dim=1024, depth=12, heads=8, mlp_ratio=4.0)
    return EvaConfig(
        name="paper",
        vision=VisionConfig(
            encoder="dinov3", views=("agentview", "eye_in_hand"), resolution=256, patches_per_view=256, feature_dim=384
        ),
        text=TextConfig(encoder="t5", dim=768, max_tokens=64),
        action=ActionConfig(dim=7, horizon=16, kind="delta"),
        world_model=WorldModelConfig(**block),
        policy=PolicyConfig(**block, euler_steps=5),
        refiner=RefinerConfig(**block),
        train=TrainConfig(
            warmup_steps=500,
            batch_size=256,
            stage1_steps=100_000,
            stage2_steps=100_000,
            stage3_steps=50_000,
            checkpoint_every=5000,
        ),
    )


PRESETS = {"tiny": _tiny, "small": _small, "paper": _paper}


def preset(name: str) -> EvaConfig:
    """The named preset (``tiny``, ``small`` or ``paper``)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}") from None
