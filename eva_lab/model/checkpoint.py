"""Checkpoints on disk: safetensors weights plus a JSON sidecar, never pickle.

A checkpoint is two files (docs/architecture.md, "The run directory"):
``checkpoints/stage2.safetensors`` holds the tensors and ``checkpoints/stage2.json`` the
configuration and metadata needed to rebuild and describe the module (stage, variant, step,
git commit, parameter count). Each file is written atomically (:func:`eva_lab.run.atomic_path`:
a temporary file in the same folder, fsync, rename), weights first and sidecar last, so a crash
never leaves a half-written file under the final name. Both files carry the same random
``checkpoint_id`` (in the safetensors header and in the sidecar): a pair is complete only when
the two match, which also exposes a crash between the two renames (new weights next to an old
sidecar).

**Integrity.** The sidecar holds ``tensors_sha256``, the SHA-256 of the tensors as written
(:func:`tensors_sha256`: each tensor's name, dtype, shape and raw bytes, in name order),
computed from the very tensors handed to safetensors, so the weights file is byte for byte
what it was without the hash. It is verified whenever tensors are read
(:func:`load_checkpoint`, :func:`load_state_dict`) and by :func:`require_checkpoint` and
:func:`find_checkpoint`, which read the file once to hash it; a mismatch (tensors overwritten
or damaged in place) is a ``ValueError`` naming the file. :func:`valid_sidecar` and
:func:`is_valid_checkpoint` only check that the pair is complete and consistent (no tensor is
read). A sidecar of format version 1, written before hashes existed, has no hash: its
tensors load unverified, as they always did; a version-2 sidecar without a hash is refused.

**Incomplete versus damaged.** A save can be cut short only between its two renames or
before the first, which leaves one file missing or the two from different saves: that is
:class:`IncompleteCheckpoint` (a ``ValueError``), which training treats as "not saved yet"
and simply redoes. Anything else -- a truncated or unreadable weights file, a sidecar that is
not JSON or not an eva-lab sidecar, tensors that do not match the hash -- is damage, a plain
``ValueError`` that names the file and is never mistaken for a missing checkpoint.

This module is the one owner of that layout: consumers look a checkpoint up with
:func:`require_checkpoint` (or :func:`find_checkpoint` where "absent" is a normal answer, or
:func:`valid_sidecar` where a cheap yes/no is enough) and delete one with :func:`remove_checkpoint`.

Training state for resuming uses the same two-file form: :func:`flatten_optimizer_state`
turns an optimizer's ``state_dict`` into named tensors plus JSON metadata that
:func:`save_state_dict` / :func:`load_state_dict` store, and
:func:`restore_optimizer_state` puts them back.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from collections.abc import Iterable, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.provenance import git_commit
from eva_lab.run import atomic_path, atomic_write_text, read_json

CHECKPOINT_FORMAT = "eva-lab.checkpoint"
"""Sidecar ``format`` of a module checkpoint written by :func:`save_checkpoint`."""

TENSORS_FORMAT = "eva-lab.tensors"
"""Sidecar ``format`` of a plain tensor file written by :func:`save_state_dict`."""

FORMAT_VERSION = 2
"""Sidecar version: 2 adds ``tensors_sha256``; version 1 sidecars (no hash) still load, unverified."""

HASH_KEY = "tensors_sha256"
OPTIMIZER_PREFIX = "optimizer."
"""Key prefix of the tensors :func:`flatten_optimizer_state` returns."""

_ID_KEY = "checkpoint_id"


class IncompleteCheckpoint(ValueError):
    """No checkpoint, or the remains of a save that did not finish (a file missing, or the two from different saves)."""


def sidecar_path(path: Path) -> Path:
    """The JSON sidecar that belongs to the weights file ``path``."""
    return Path(path).with_suffix(".json")


def _check_path(path: Path) -> Path:
    path = Path(path)
    if path.suffix != ".safetensors":
        raise ValueError(
            f"checkpoint path {str(path)!r} must end in '.safetensors' (its sidecar is the same name with '.json')"
        )
    return path


def _json_text(data: dict[str, Any], what: str) -> str:
    try:
        return json.dumps(data, indent=2, sort_keys=True) + "\n"
    except TypeError as err:
        raise ValueError(f"{what} must be JSON-serialisable (str, number, bool, None, list, dict): {err}") from None


def _storable(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Detached, contiguous CPU tensors; tensors sharing storage (tied weights) are cloned."""
    out: dict[str, torch.Tensor] = {}
    seen: set[int] = set()
    for name, tensor in tensors.items():
        if not isinstance(tensor, torch.Tensor):
            raise ValueError(f"tensor {name!r} must be a torch.Tensor, got {type(tensor).__name__}")
        t = tensor.detach().cpu().contiguous()
        storage = t.untyped_storage().data_ptr()
        if storage in seen:
            t = t.clone()
        seen.add(storage)
        out[name] = t
    return out


def _digest(items: Iterable[tuple[str, torch.Tensor]]) -> str:
    digest = hashlib.sha256()
    for name, tensor in items:
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


def tensors_sha256(tensors: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 (hex) over ``tensors`` in name order: each name, dtype, shape and raw bytes."""
    return _digest((name, tensors[name]) for name in sorted(tensors))


def _file_sha256(path: Path) -> str:
    """:func:`tensors_sha256` of the tensors in safetensors file ``path``, read one tensor at a time."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            return _digest((name, handle.get_tensor(name)) for name in sorted(handle.keys()))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"checkpoint weights {path} are not a readable safetensors file: {err}") from None


def _check_sha256(path: Path, sidecar: dict[str, Any], digest: str) -> None:
    """``ValueError`` unless ``digest`` (of the tensors read from ``path``) is the one the sidecar recorded."""
    expected = sidecar.get(HASH_KEY)
    if expected is None and sidecar.get("version", 1) == 1:
        return  # written before hashes existed: nothing to verify against
    if expected != digest:
        what = "has no tensor hash" if expected is None else "holds another tensor hash"
        raise ValueError(
            f"checkpoint {path}: tensors do not match the hash in its sidecar {sidecar_path(path)} "
            f"(the sidecar {what}); the file was changed or damaged"
        )


def _write_pair(path: Path, tensors: dict[str, torch.Tensor], sidecar: dict[str, Any]) -> None:
    checkpoint_id = uuid.uuid4().hex
    storable = _storable(tensors)
    text = _json_text({**sidecar, _ID_KEY: checkpoint_id, HASH_KEY: tensors_sha256(storable)}, f"metadata for {path}")
    with atomic_path(path) as tmp:
        save_file(storable, str(tmp), metadata={_ID_KEY: checkpoint_id, "format": sidecar["format"]})
    atomic_write_text(sidecar_path(path), text)


def read_sidecar(path: Path) -> dict[str, Any]:
    """The sidecar of the weights file ``path``; ``IncompleteCheckpoint`` if missing, ``ValueError`` if unreadable."""
    side = sidecar_path(_check_path(path))
    try:
        data = read_json(side, "checkpoint sidecar")
    except FileNotFoundError:
        raise IncompleteCheckpoint(f"checkpoint {path} has no sidecar {side}; the save did not complete") from None
    if (
        not isinstance(data, dict)
        or data.get("format") not in (CHECKPOINT_FORMAT, TENSORS_FORMAT)
        or _ID_KEY not in data
    ):
        raise ValueError(
            f"sidecar {side} is not an eva-lab sidecar; expected a JSON object with 'format' in "
            f"{[CHECKPOINT_FORMAT, TENSORS_FORMAT]} and {_ID_KEY!r}"
        )
    return data


def _header_id(path: Path) -> str | None:
    with safe_open(str(path), framework="pt") as handle:
        return (handle.metadata() or {}).get(_ID_KEY)


def _verified_sidecar(path: Path, tensors: bool = False) -> dict[str, Any]:
    """The sidecar, after checking that the weights file exists and belongs to it (and, with ``tensors``, its hash)."""
    path = _check_path(path)
    data = read_sidecar(path)
    if not path.exists():
        raise IncompleteCheckpoint(f"checkpoint weights {path} are missing (sidecar {sidecar_path(path)} exists)")
    try:
        header_id = _header_id(path)
    except (SafetensorError, OSError) as err:
        raise ValueError(f"checkpoint weights {path} are not a readable safetensors file: {err}") from None
    if header_id != data[_ID_KEY]:
        raise IncompleteCheckpoint(
            f"checkpoint {path} and its sidecar do not belong together (weights id {header_id!r}, "
            f"sidecar id {data[_ID_KEY]!r}); the save was interrupted -- save it again"
        )
    if tensors:
        _check_sha256(path, data, _file_sha256(path))
    return data


def is_valid_checkpoint(path: Path) -> bool:
    """True when ``path`` and its sidecar exist, parse and belong to the same save."""
    return valid_sidecar(path) is not None


def valid_sidecar(path: Path) -> dict[str, Any] | None:
    """The sidecar of a complete, consistent checkpoint at ``path``; ``None`` for anything else."""
    try:
        return _verified_sidecar(path)
    except (ValueError, OSError):
        return None


def require_checkpoint(path: Path, hint: str, damaged_hint: str = "") -> dict[str, Any]:
    """The verified sidecar of checkpoint ``path`` (tensors hashed), or a ``ValueError`` saying why not.

    The one lookup every consumer of a checkpoint uses: it tells a missing checkpoint apart
    from a broken one. A missing or half-saved checkpoint raises :class:`IncompleteCheckpoint`
    ending in ``hint`` (e.g. "train it first"); a damaged one a plain ``ValueError`` with the
    reason and ``damaged_hint`` (default ``hint``; e.g. "retrain it with ... --restart").
    """
    path = _check_path(path)
    if not path.exists() and not sidecar_path(path).exists():
        raise IncompleteCheckpoint(f"no checkpoint at {path}; {hint}")
    try:
        return _verified_sidecar(path, tensors=True)
    except IncompleteCheckpoint as err:
        raise IncompleteCheckpoint(f"{err}; {hint}") from None
    except OSError as err:
        raise ValueError(f"checkpoint {path} cannot be read ({err}); {damaged_hint or hint}") from None
    except ValueError as err:
        raise ValueError(f"{err}; {damaged_hint or hint}") from None


def find_checkpoint(path: Path, damaged_hint: str) -> dict[str, Any] | None:
    """The verified sidecar of checkpoint ``path``, or ``None`` where there is none or only a half-finished save.

    A damaged checkpoint is still a ``ValueError`` (ending in ``damaged_hint``): it is never
    taken for an absent one.
    """
    try:
        return require_checkpoint(path, damaged_hint, damaged_hint)
    except IncompleteCheckpoint:
        return None


def remove_checkpoint(path: Path) -> None:
    """Delete the weights file ``path`` and its sidecar, whichever exist."""
    path = _check_path(path)
    path.unlink(missing_ok=True)
    sidecar_path(path).unlink(missing_ok=True)


def set_aside(path: Path, stamp: str) -> Path:
    """Move checkpoint ``path`` and its sidecar into the folder ``<name>.replaced-<stamp>/`` beside it; returns it.

    A replaced checkpoint is kept, never deleted (nothing finished is lost), and the folder is not
    a checkpoint name, so no command reads it as one.
    """
    path = _check_path(path)
    folder = path.with_name(f"{path.stem}.replaced-{stamp}")
    folder.mkdir(parents=True, exist_ok=True)
    for part in (path, sidecar_path(path)):
        if part.exists():
            os.replace(part, folder / part.name)
    return folder


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Parameters of ``module``, each shared tensor counted once."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def save_checkpoint(path: Path, module: nn.Module, config: EvaConfig, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``module``'s state dict to ``path`` and the sidecar to ``path.with_suffix('.json')``.

    The sidecar holds ``config`` (enough to rebuild the module), the caller's ``metadata``
    (e.g. ``{"stage": 2, "variant": "cotrain", "step": 3000}``; JSON values only), the
    parameter counts, the git commit and the time. Returns ``path``.
    """
    path = _check_path(path)
    if not isinstance(config, EvaConfig):
        raise ValueError(f"config must be an EvaConfig, got {type(config).__name__}")
    sidecar = {
        "format": CHECKPOINT_FORMAT,
        "version": FORMAT_VERSION,
        "module": type(module).__name__,
        "config": config.to_dict(),
        "metadata": dict(metadata or {}),
        "parameters": count_parameters(module),
        "trainable_parameters": count_parameters(module, trainable_only=True),
        "git_commit": git_commit(),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    _write_pair(path, module.state_dict(), sidecar)
    return path


def read_config(path: Path) -> EvaConfig:
    """The configuration a checkpoint was saved with (to rebuild its modules)."""
    data = read_sidecar(path)
    if data["format"] != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is a {data['format']!r} file, not a module checkpoint ({CHECKPOINT_FORMAT!r})")
    return EvaConfig.from_dict(data["config"])


def _first_mismatch(
    expected: dict[str, torch.Tensor], found: dict[str, tuple[int, ...]], strict: bool
) -> tuple[str, int] | None:
    problems: list[str] = []
    for name, tensor in expected.items():
        if name not in found:
            if strict:
                problems.append(f"missing tensor {name!r} (the module expects shape {tuple(tensor.shape)})")
        elif tuple(tensor.shape) != found[name]:
            problems.append(
                f"tensor {name!r} has shape {found[name]} in the checkpoint but {tuple(tensor.shape)} in the module"
            )
    if strict:
        problems += [
            f"unexpected tensor {name!r} of shape {found[name]} (the module has no such tensor)"
            for name in sorted(set(found) - set(expected))
        ]
    return (problems[0], len(problems) - 1) if problems else None


def load_checkpoint(path: Path, module: nn.Module, strict: bool = True) -> dict[str, Any]:
    """Load the weights at ``path`` into ``module`` and return the sidecar.

    Every tensor is checked before any is copied, so a mismatched module is left untouched and
    the ``ValueError`` names the first mismatch in the module's ``state_dict`` order: a missing
    tensor or a shape mismatch (both shapes); then unexpected tensors, by name. With
    ``strict=False`` missing and unexpected tensors are ignored; shapes must still match.
    """
    path = _check_path(path)
    sidecar = _verified_sidecar(path)
    if sidecar["format"] != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} is a {sidecar['format']!r} file, not a module checkpoint ({CHECKPOINT_FORMAT!r}); "
            "use load_state_dict"
        )
    expected = module.state_dict()
    with safe_open(str(path), framework="pt") as handle:
        found = {name: tuple(handle.get_slice(name).get_shape()) for name in handle.keys()}
    mismatch = _first_mismatch(expected, found, strict)
    if mismatch is not None:
        first, more = mismatch
        tail = f" (and {more} more mismatch(es))" if more else ""
        raise ValueError(
            f"checkpoint {path} does not fit {type(module).__name__}: {first}{tail}; was it saved with another config?"
        )
    tensors = _read_tensors(path, sidecar)
    module.load_state_dict({k: v for k, v in tensors.items() if k in expected}, strict=strict)
    return sidecar


def save_state_dict(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, Any] | None = None) -> Path:
    """Write named ``tensors`` and JSON ``metadata`` in the checkpoint's two-file form."""
    path = _check_path(path)
    sidecar = {"format": TENSORS_FORMAT, "version": FORMAT_VERSION, "metadata": dict(metadata or {})}
    _write_pair(path, dict(tensors), sidecar)
    return path


def load_state_dict(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The tensors (on the CPU) and metadata written by :func:`save_state_dict`."""
    path = _check_path(path)
    sidecar = _verified_sidecar(path)
    return _read_tensors(path, sidecar), sidecar["metadata"]


def _read_tensors(path: Path, sidecar: dict[str, Any]) -> dict[str, torch.Tensor]:
    """Every tensor of ``path`` (on the CPU), verified against the sidecar's hash."""
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"checkpoint weights {path} are not a readable safetensors file: {err}") from None
    try:
        _check_sha256(path, sidecar, tensors_sha256(tensors))
    except ValueError as err:
        raise ValueError(f"{err} -- rerun the step that wrote it") from None
    return tensors


def _split_tensors(value: Any, key: str, tensors: dict[str, torch.Tensor]) -> Any:
    """``value`` with every tensor moved into ``tensors[key]`` and replaced by a reference."""
    if isinstance(value, torch.Tensor):
        tensors[key] = value
        return {"tensor": key}
    if isinstance(value, tuple):
        return {"tuple": [_split_tensors(v, f"{key}.{i}", tensors) for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_split_tensors(v, f"{key}.{i}", tensors) for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {"dict": [[k, _split_tensors(v, f"{key}.{k}", tensors)] for k, v in value.items()]}
    return value


def _join_tensors(value: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(value, list):
        return [_join_tensors(v, tensors) for v in value]
    if isinstance(value, dict):
        if "tensor" in value:
            if value["tensor"] not in tensors:
                raise ValueError(
                    f"optimizer state refers to tensor {value['tensor']!r}, "
                    f"which is not among the {len(tensors)} tensors given"
                )
            return tensors[value["tensor"]]
        if "tuple" in value:
            return tuple(_join_tensors(v, tensors) for v in value["tuple"])
        return {k: _join_tensors(v, tensors) for k, v in value["dict"]}
    return value


def flatten_optimizer_state(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """An optimizer's ``state_dict`` as named tensors plus JSON-serialisable metadata.

    For AdamW the tensors are ``optimizer.state.{i}.exp_avg``, ``.exp_avg_sq`` and ``.step``
    per parameter ``i``; hyper-parameters and the parameter grouping go to the metadata, with
    tuples (``betas``) and integer keys kept exactly. Store both with :func:`save_state_dict`.
    """
    tensors: dict[str, torch.Tensor] = {}
    meta = _split_tensors(optimizer.state_dict(), OPTIMIZER_PREFIX.rstrip("."), tensors)
    _json_text({"optimizer": meta}, f"state of {type(optimizer).__name__}")
    return tensors, {"optimizer": type(optimizer).__name__, "state_dict": meta}


def restore_optimizer_state(
    optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]
) -> None:
    """Load the state :func:`flatten_optimizer_state` produced into ``optimizer``.

    ``optimizer`` must be built over the same parameters, in the same order and groups.
    """
    kind = meta.get("optimizer") if isinstance(meta, dict) else None
    if kind != type(optimizer).__name__ or "state_dict" not in meta:
        raise ValueError(
            f"optimizer state was saved from {kind!r}; "
            f"expected state of a {type(optimizer).__name__} from flatten_optimizer_state"
        )
    optimizer.load_state_dict(_join_tensors(meta["state_dict"], tensors))
