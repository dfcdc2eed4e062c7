"""Rebuild a trained :class:`~eva_lab.model.eva.Eva` from a run's checkpoint (evaluation, probes, dashboard).

A training checkpoint (``checkpoints/<name>.safetensors`` + ``<name>.json``) holds the state dict
of every module inference needs at that stage, and its sidecar the configuration they were built
with plus the training metadata (``metadata``: stage, variant, proposal_steps, step, steps,
final_loss, wall_time_s, modules, ...). :func:`load_eva` reads the sidecar, builds the modules
the variant implies and loads the weights strictly:

========================  ==============================================================
``stage1``                ``world_model`` only; the returned Eva's policy is untrained
``stage1-onpolicy``       the same: the Stage 2 world model fine-tuned on visited states
``stage2``                ``world_model`` + ``policy``
``stage2-wm-frozen``      same modules (the Stage 1 WM, unchanged)
``stage2-raw-features``   ``world_model`` is a :class:`RawFeatureEncoder`; the Stage 1 WM
                          is ``imagine_world_model`` (imagines the proposal's future)
``stage3*``               + ``refiner`` (branch switches from the sidecar config); for
                          ``wm-stage1`` the Stage 1 WM is ``imagine_world_model``, for
                          ``wm-onpolicy`` stage1-onpolicy's; ``onpolicy``, ``future-*`` and
                          ``finetune`` change only how the refiner was trained
========================  ==============================================================

The sidecar config of a ``steps-N`` variant has ``policy.euler_steps = N``, so the Eva samples
proposals with the budget it was trained under unless ``act(steps=...)`` says otherwise.

Every checkpoint is looked up with :func:`~eva_lab.model.checkpoint.require_checkpoint` (its
tensors verified against the sidecar's hash; a missing one says how to train it, a damaged one
how to retrain it with ``--restart``) and checked against the run's ``config.json``
(:func:`check_against_run`, which names every differing field), by :func:`load_eva` for
evaluation, probes and dashboards and by :func:`complete_checkpoint` for training.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any

from torch import nn

from eva_lab.config import EvaConfig, differences
from eva_lab.model.checkpoint import find_checkpoint, load_checkpoint, require_checkpoint, valid_sidecar
from eva_lab.model.eva import Eva
from eva_lab.model.policy import FlowPolicy
from eva_lab.model.refiner import Refiner
from eva_lab.model.world_model import WorldModel
from eva_lab.run import RunDir
from eva_lab.train.raw_features import RawFeatureEncoder
from eva_lab.train.variants import Variant, parse_variant

_TRAINING_KEYS = frozenset({"stage", "variant", "step", "steps"})
"""Metadata every training checkpoint's sidecar carries (written by ``eva-lab train``)."""


def run_config(run: RunDir) -> EvaConfig | None:
    """The run's ``config.json`` (any error names the file), or ``None`` while the run has none."""
    return run.config() if run.has_config() else None


def train_command(run_dir: str | Path, name: str, restart: bool = False) -> str:
    """The ``eva-lab train`` command line that writes training checkpoint ``name`` (e.g. ``stage3-no-future``)."""
    match = re.fullmatch(r"stage(\d)(?:-(.+))?", name)
    stage = f"--stage {match[1]}" + (f" --variant {match[2]}" if match and match[2] else "") if match else "--stage N"
    return f"`eva-lab train --run {run_dir} {stage}{' --restart' if restart else ''}`"


def start_point(run_dir: RunDir, variant: Variant) -> dict[str, Any] | None:
    """The checkpoint ``variant``'s training starts from, by name and save (``checkpoint_id``); ``None``: fresh."""
    name = variant.init_checkpoint
    if name is None:
        return None
    return {"checkpoint": name, "checkpoint_id": (valid_sidecar(run_dir.checkpoint(name)) or {}).get("checkpoint_id")}


def stale_start(run_dir: RunDir, variant: Variant, sidecar: dict[str, Any]) -> str:
    """Why finished checkpoint ``sidecar`` of ``variant`` no longer fits its start point ('' when it does): it was
    fine-tuned from another save of that checkpoint, or records none (trained before fine-tunes recorded it)."""
    current = start_point(run_dir, variant)
    recorded = sidecar.get("metadata", {}).get("init_from")
    if current is None or recorded == current:
        return ""
    was = "no recorded save" if recorded is None else f"save {recorded.get('checkpoint_id')}"
    return f"it was fine-tuned from {was} of {current['checkpoint']}, which is now save {current['checkpoint_id']}"


NORMALIZATION = "normalization.json"
"""The key of the run's action statistics among a checkpoint's recorded inputs."""


def file_id(path: Path) -> str | None:
    """The content id of a file (16 hex digits of its SHA-256), ``None`` while it does not exist."""
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.is_file() else None


def read_checkpoints(variant: Variant) -> list[str]:
    """Every checkpoint the training of ``variant`` reads: its start point, upstream and imagination checkpoints."""
    names = (variant.init_checkpoint, variant.upstream_checkpoint, variant.imagination_checkpoint)
    return list(dict.fromkeys(name for name in names if name))


def inputs(run_dir: RunDir, variant: Variant) -> dict[str, str | None]:
    """What the training of ``variant`` reads besides the demonstrations, by name and content id (paper Alg. 1:
    each stage builds on the previous ones): every checkpoint of :func:`read_checkpoints` (its
    ``checkpoint_id``) and the run's ``normalization.json`` (its :func:`file_id`)."""
    ids = {
        name: (valid_sidecar(run_dir.checkpoint(name)) or {}).get("checkpoint_id") for name in read_checkpoints(variant)
    }
    return ids | {NORMALIZATION: file_id(run_dir.normalization)}


def stored_demonstrations(run_dir: RunDir) -> int | None:
    """The episodes of the run's ``demos.h5`` (``None`` while it has none). A collection only ever adds
    episodes to a set, so the count tells whether it changed."""
    from eva_lab.data.demos import DemoFile

    if not run_dir.demos.is_file():
        return None
    with DemoFile(run_dir.demos) as demos:
        return len(demos)


def grown_demonstrations(run_dir: RunDir, sidecar: dict[str, Any]) -> str:
    """Why the run's demonstrations are no longer those checkpoint ``sidecar`` trained on ('' while they are):
    ``eva-lab collect`` added episodes since (its recorded ``metadata.episodes`` against ``demos.h5``)."""
    trained, now = sidecar.get("metadata", {}).get("episodes"), stored_demonstrations(run_dir)
    if trained is None or now is None or trained == now:
        return ""
    return f"it was trained on {trained} demonstrations, and {run_dir.demos} now holds {now}"


def stale_inputs(run_dir: RunDir, variant: Variant, sidecar: dict[str, Any]) -> str:
    """Why finished checkpoint ``sidecar`` of ``variant`` no longer fits what it was trained on ('' when it does).

    The run's demonstrations are compared with those it trained on (:func:`grown_demonstrations`), and every
    input :func:`inputs` names with the one the sidecar recorded (``metadata.inputs``). Old runs: a sidecar
    written before inputs were recorded is checked on its demonstrations and its start point only
    (:func:`stale_start`), so a run trained before is not retrained wholesale.
    """
    grown = grown_demonstrations(run_dir, sidecar)
    recorded = sidecar.get("metadata", {}).get("inputs")
    if recorded is None:
        return "; ".join(reason for reason in (grown, stale_start(run_dir, variant, sidecar)) if reason)
    current = inputs(run_dir, variant)
    changed = [
        f"it was trained with {name} {recorded.get(name)}, which is now {now}"
        if name == NORMALIZATION
        else f"it read save {recorded.get(name)} of {name}, which is now save {now}"
        for name, now in current.items()
        if recorded.get(name) != now
    ]
    return "; ".join([grown, *changed] if grown else changed)


def _hints(run_dir: str | Path, name: str) -> tuple[str, str]:
    """What to run for a missing and for a damaged checkpoint ``name``."""
    return f"train it with {train_command(run_dir, name)}", f"retrain it with {train_command(run_dir, name, True)}"


def _training_metadata(path: Path, sidecar: dict[str, Any]) -> dict[str, Any]:
    """The sidecar's training metadata; ``ValueError`` if ``path`` is not a training checkpoint."""
    meta = sidecar.get("metadata", {})
    if not _TRAINING_KEYS <= set(meta):
        raise ValueError(
            f"{path} is not a training checkpoint: its sidecar metadata lacks stage/variant/step/steps "
            f"(has {sorted(meta)})"
        )
    return meta


def complete_checkpoint(run_dir: str | Path, name: str, steps: int | None = None) -> dict[str, Any] | None:
    """The verified sidecar of training checkpoint ``name`` if it is finished, else ``None``.

    Finished means trained to the end: ``step == steps`` of its own run, and, when ``steps`` is
    given, that number of steps. ``None`` also for no checkpoint, the remains of an interrupted
    save, or a checkpoint not written by training. A damaged checkpoint (unreadable, or tensors
    that do not match their hash) and a finished one that contradicts the run's ``config.json``
    are a ``ValueError`` naming the file and how to retrain it.
    """
    run = RunDir(run_dir)
    path = run.checkpoint(name)
    sidecar = find_checkpoint(path, _hints(run_dir, name)[1])
    if sidecar is None or not _TRAINING_KEYS <= set(sidecar.get("metadata", {})):
        return None
    meta = sidecar["metadata"]
    if not (meta["step"] == meta["steps"] and (steps is None or meta["steps"] == steps)):
        return None
    config = run_config(run)
    if config is not None:
        check_against_run(path, sidecar, config)
    return sidecar


def saved_config(path: Path, sidecar: dict[str, Any]) -> EvaConfig:
    """The configuration checkpoint ``path`` was saved with; a ``ValueError`` naming the file if it is not valid."""
    try:
        return EvaConfig.from_dict(sidecar["config"])
    except (KeyError, ValueError, TypeError) as err:
        raise ValueError(f"the sidecar of checkpoint {path} holds no valid configuration ({err})") from None


def check_against_run(path: Path, sidecar: dict[str, Any], run_config: EvaConfig) -> None:
    """``ValueError`` naming every field where checkpoint ``path`` disagrees with the run's ``config.json``.

    The checkpoint's configuration must be the run's with its variant's switches applied
    (:meth:`Variant.apply`); the training recipe (``train.*``: steps, batch size, ...) may differ,
    since a command-line flag can change it for one stage.
    """
    meta = _training_metadata(path, sidecar)
    expected = parse_variant(int(meta["stage"]), str(meta["variant"])).apply(run_config).to_dict()
    saved = saved_config(path, sidecar).to_dict()
    differing = differences(saved, expected, skip=("train.",))
    if differing:
        shown = "; ".join(f"{k}: checkpoint {a!r}, config.json {b!r}" for k, a, b in differing)
        raise ValueError(
            f"checkpoint {path} does not match the run's config.json ({shown}); "
            "restore config.json, or retrain the checkpoint (--restart) under the new configuration"
        )


def _modules(config: EvaConfig, stage: int, variant_name: str) -> Eva:
    """Freshly initialised modules with the layout checkpoint ``stage``/``variant`` was saved with."""
    variant = parse_variant(stage, variant_name)
    if stage == 1:
        return Eva.from_modules(config, WorldModel(config), FlowPolicy(config))
    if stage == 2:
        if variant.raw_features:
            return Eva.from_modules(
                config, RawFeatureEncoder(config), FlowPolicy(config), imagine_world_model=WorldModel(config)
            )
        return Eva.from_modules(config, WorldModel(config), FlowPolicy(config))
    imagine = WorldModel(config) if variant.imagination_checkpoint is not None else None
    return Eva.from_modules(
        config, WorldModel(config), FlowPolicy(config), Refiner(config), imagine_world_model=imagine
    )


def load_eva(run_dir: str | Path, name: str = "stage3", imagine_with: str = "") -> tuple[Eva, dict[str, Any]]:
    """The Eva saved as checkpoint ``name`` of ``run_dir`` (CPU, eval mode) and its full sidecar.

    ``imagine_with`` names another checkpoint (e.g. ``stage1``, or ``stage1-onpolicy``) whose world
    model imagines the proposal's future at inference instead of the saved one, under the same
    refiner -- the world-model-source diagnostic of paper App. A. ``c_t`` still comes from the saved model.

    The sidecar holds ``config`` (the effective configuration, variant switches applied) and
    ``metadata`` (stage, variant, proposal_steps, step, steps, final_loss, wall_time_s, ...).
    ``ValueError`` if the checkpoint is missing, incomplete on disk, or does not fit.
    """
    run = RunDir(run_dir)
    path = run.checkpoint(name)
    sidecar = require_checkpoint(path, *_hints(run_dir, name))
    meta = _training_metadata(path, sidecar)
    config = run_config(run)
    if config is not None:
        check_against_run(path, sidecar, config)
    config = saved_config(path, sidecar)
    eva = _modules(config, int(meta["stage"]), str(meta["variant"]))
    saved = nn.ModuleDict({"world_model": eva.world_model}) if meta["stage"] == 1 else eva  # Stage 1 saves the WM alone
    load_checkpoint(path, saved, strict=True)
    if imagine_with:
        source, _ = load_eva(run_dir, imagine_with)
        eva = Eva.from_modules(
            eva.config, eva.world_model, eva.policy, eva.refiner, imagine_world_model=source.world_model
        )
    return eva.eval(), sidecar
