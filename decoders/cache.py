"""One diagnostic decoder per encoder, trained once and reused by every run.

The decoder inverts the frozen vision encoder, so it depends on the encoder's name, its
resolution and the views -- the :class:`DecoderKey` -- and on nothing else of a run. It is stored
once in a user cache and every run, probe, report and the dashboard with that key reuses it.

**Where.** The cache root is, in this order: the ``--decoder-cache DIR`` flag of a command (the
``cache_dir`` argument of the functions here), the environment variable ``EVA_LAB_DECODER_CACHE``,
``$XDG_CACHE_HOME/eva-lab/decoders``, ``~/.cache/eva-lab/decoders``. ``EVA_LAB_DECODER_CACHE=off``
(or ``none``, ``0``, ``false``, ``no``, or empty) switches the cache off: a run then trains and
uses its own decoder (``checkpoints/decoder.safetensors``); so does a run whose
cache root cannot be written (training) or does not hold the key (loading).

**Layout.** One folder per key, ``ROOT/<encoder>-<R>px-<view>+<view>-<sha256 of the key, 12 hex>``
(:attr:`DecoderKey.folder_name`), holding ``key.json``, ``decoder.safetensors`` + ``decoder.json``
(the checkpoint pair of :mod:`eva_lab.model.checkpoint`, whose sidecar records the tensors' SHA-256
and, in its metadata, the key), ``decoder.resume.safetensors`` while a training is unfinished,
``frames/`` (:mod:`decoders.frames`) and ``curve/`` (:mod:`decoders.curve`).

**Which decoder a run uses** (:func:`find_decoder`): the run's own ``checkpoints/decoder.safetensors``
when it trained one, else the cached decoder of its key. A cached decoder whose tensors do not match
the hash its sidecar recorded, or whose recorded key is not the run's, is refused with a
``ValueError`` that says what, where and how to fix it. :func:`open_decoder` loads the choice and
records it in the run (``RUN/decoder.json``, :attr:`eva_lab.run.RunDir.decoder_record`: source,
path, key and tensor hash), so every result made with it can name the decoder.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from eva_lab.config import EvaConfig, VisionConfig
from eva_lab.model.checkpoint import HASH_KEY, find_checkpoint
from eva_lab.run import RunDir, atomic_write_json, read_json
from eva_lab.validate import path_component

CACHE_ENV = "EVA_LAB_DECODER_CACHE"
"""Environment variable naming the cache root; one of :data:`OFF_VALUES` switches the cache off."""

OFF_VALUES = ("", "off", "none", "0", "false", "no")

TARGET_SSIM = 0.80
"""The held-out SSIM (the decoder's own held-out frames, both views, ``metadata["held_out"]["ssim"]``) a cached
decoder must reach to count as finished: what 15 minutes of one session on the project's Intel Xeon reached
(agentview 0.91, eye-in-hand 0.70), so a machine's demos reach it in about four 3-minute sessions (the curve gains
about 0.06 per tripling of steps; 0.85 would take about ten). One below it is named by :func:`shortfall`, and
``eva-lab decoder train --if-missing`` (the demo's step) trains it on for its budget rather than reusing it, so the
demos of a machine take it to the target a few minutes at a time."""


@dataclass(frozen=True)
class DecoderKey:
    """What a decoder depends on: the frozen vision encoder, its input resolution and the views."""

    encoder: str
    resolution: int
    views: tuple[str, ...]

    def __post_init__(self) -> None:
        from eva_lab.encoders.registry import check_name
        from eva_lab.envs.base import VIEWS, check_resolution

        check_name("vision", self.encoder)  # before any path is built from it
        object.__setattr__(self, "resolution", check_resolution("resolution", self.resolution))
        views = tuple(self.views)
        if not views or len(set(views)) != len(views) or any(v not in VIEWS for v in views):
            raise ValueError(f"views must be distinct names from {VIEWS}, got {self.views!r}")
        object.__setattr__(self, "views", views)

    @classmethod
    def of(cls, config: EvaConfig | VisionConfig) -> DecoderKey:
        """The key of a run configuration (or of its vision settings)."""
        vision = config.vision if isinstance(config, EvaConfig) else config
        return cls(vision.encoder, int(vision.resolution), tuple(vision.views))

    def to_dict(self) -> dict[str, Any]:
        return {"encoder": self.encoder, "resolution": self.resolution, "views": list(self.views)}

    @property
    def digest(self) -> str:
        """The first 12 hex digits of the SHA-256 of the key as sorted JSON."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:12]

    @property
    def folder_name(self) -> str:
        """``<encoder>-<R>px-<view>+<view>-<digest>``: readable, and unique through the digest."""
        name = f"{self.encoder}-{self.resolution}px-{'+'.join(self.views)}-{self.digest}"
        return path_component("decoder cache folder", name)

    def __str__(self) -> str:
        return f"{self.encoder} at {self.resolution} px, views {'+'.join(self.views)}"


def cache_root(cache_dir: Path | None = None) -> Path | None:
    """The cache root (see the module docstring), or None when the cache is switched off."""
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    value = os.environ.get(CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in OFF_VALUES else Path(value).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "eva-lab" / "decoders"


def writable(root: Path) -> bool:
    """Whether files can be created in ``root`` (created if missing): a real test write, not a permission guess."""
    try:
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=root, prefix=".write-test-"):
            return True
    except OSError:
        return False


@dataclass(frozen=True)
class CacheEntry:
    """The folder of one key in a cache root, and the paths in it."""

    root: Path
    key: DecoderKey

    @property
    def folder(self) -> Path:
        return self.root / self.key.folder_name

    @property
    def decoder(self) -> Path:
        return self.folder / "decoder.safetensors"

    @property
    def resume(self) -> Path:
        """Weights and optimizer state of an unfinished training session."""
        return self.folder / "decoder.resume.safetensors"

    @property
    def frames(self) -> Path:
        return self.folder / "frames"

    @property
    def curve(self) -> Path:
        return self.folder / "curve"

    def write_key(self) -> None:
        """``key.json``: the key in words, for a person browsing the cache."""
        atomic_write_json(self.folder / "key.json", self.key.to_dict())

    def fix_hint(self, run: Path | None = None) -> str:
        """How to replace this entry's decoder."""
        train = f"`eva-lab decoder train --run {run}`" if run is not None else "`eva-lab decoder train`"
        return (
            f"delete {self.folder} and run {train} to train it again, or set {CACHE_ENV}=off "
            "to have the run train its own"
        )


@dataclass(frozen=True)
class DecoderChoice:
    """The decoder a run uses: where it comes from, its checkpoint, key, tensor hash and training record."""

    source: Literal["run", "cache"]
    path: Path
    key: DecoderKey
    tensors_sha256: str
    metadata: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """What ``RUN/decoder.json`` and a probe's settings record."""
        record = asdict(self)
        record.update(path=str(self.path), key=self.key.to_dict())
        record["metadata"] = {k: v for k, v in self.metadata.items() if k != "sessions"}
        return record


def shortfall(metadata: dict[str, Any]) -> str | None:
    """One line when a cached decoder's held-out SSIM is below :data:`TARGET_SSIM` (or was never measured), else None.

    It names the ceiling reached, the steps it took, and the seconds spent training and rendering."""
    ssim = (metadata.get("held_out") or {}).get("ssim")
    if isinstance(ssim, (int, float)) and ssim >= TARGET_SSIM:
        return None
    reached = "no held-out SSIM" if not isinstance(ssim, (int, float)) else f"held-out SSIM {ssim:.3f}"
    spent = f"{metadata.get('seconds', 0.0):.0f} s training, {metadata.get('render_seconds', 0.0):.0f} s rendering"
    return (
        f"the cached decoder has {reached} after {metadata.get('steps')} steps ({spent}), below the target "
        f"{TARGET_SSIM}; `eva-lab decoder train --if-missing --minutes M` trains it on"
    )


def cached_choice(entry: CacheEntry, run: Path | None = None) -> DecoderChoice | None:
    """The entry's decoder, verified (tensor hash, key), or None when it has none (or only a half-finished save)."""
    sidecar = find_checkpoint(entry.decoder, entry.fix_hint(run))
    if sidecar is None:
        return None
    recorded = sidecar.get("metadata", {}).get("key")
    if recorded != entry.key.to_dict():
        raise ValueError(
            f"the cached decoder {entry.decoder} was trained for the key {recorded}, "
            f"not for {entry.key.to_dict()} that its folder stands for; {entry.fix_hint(run)}"
        )
    return DecoderChoice("cache", entry.decoder, entry.key, sidecar[HASH_KEY], sidecar["metadata"])


def find_decoder(run: Path, cache_dir: Path | None = None) -> DecoderChoice | None:
    """The decoder run ``run`` uses: its own when it trained one, else the cache's for its key; None if neither.

    A damaged checkpoint (either one), a cached decoder of another key, or a ``cache_dir`` named
    explicitly (``--decoder-cache``) that is not a folder is a ``ValueError``, never taken for a missing one.
    """
    rundir = RunDir(run)
    key = DecoderKey.of(rundir.config())
    own = find_checkpoint(
        rundir.decoder, f"delete it and run `eva-lab decoder train --run {run} --own --force` to train it again"
    )
    if own is not None:
        return DecoderChoice("run", rundir.decoder, key, own[HASH_KEY], own.get("metadata", {}))
    root = cache_root(cache_dir)
    if cache_dir is not None and not root.is_dir():
        raise ValueError(f"--decoder-cache {root} is not a folder; pass the folder `eva-lab decoder train` wrote")
    if root is None or not root.is_dir():
        return None
    return cached_choice(CacheEntry(root, key), run)


def run_shortfall(run: Path, cache_dir: Path | None = None) -> str | None:
    """:func:`shortfall` of the cached decoder ``run`` uses; None when it uses its own, none, or one at the target."""
    choice = find_decoder(run, cache_dir)
    return shortfall(choice.metadata) if choice is not None and choice.source == "cache" else None


def record_decoder(run: Path, choice: DecoderChoice) -> None:
    """Write ``RUN/decoder.json`` (the decoder the run uses) unless it already says exactly that."""
    path = RunDir(run).decoder_record
    record = choice.to_dict()
    if path.is_file() and read_json(path, "decoder record") == json.loads(json.dumps(record)):
        return
    atomic_write_json(path, record)
