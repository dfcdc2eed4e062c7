"""What every probe shares: its frames, its provenance, and how its results are stored.

Evaluation frames. Training uses every demonstration of ``RUN/demos.h5``, so the probes measure
on the run's held-out set ``RUN/heldout/`` (:attr:`eva_lab.run.RunDir.heldout`, collected with
``eva-lab collect --held-out`` from seeds ``HELDOUT_SEED_OFFSET + k`` and encoded by ``eva-lab
encode`` into ``RUN/heldout/features/``): frames from starts that neither a training
demonstration nor an evaluation uses, which no model (world model, policy, refiner, decoder)
trained on. :func:`evaluation_episodes` returns its episodes and
:func:`evaluation_demos` the file their images and MuJoCo states are read from, so a probe that
decodes, re-renders or segments a frame reads the very frame it measured. A run without a
held-out set falls back to the training demonstrations the diagnostic decoder holds out (every
tenth, ``i % 10 == 9``, the split of ``decoders.train.load_frames``; all of them when there are
fewer than ten), and the source string says plainly that the world model, policy and refiner
trained on those frames and how to collect a held-out set. Every result records which
(``frames.source``, the demo keys and the frame count), as docs/architecture.md's "Measurement
rules" ask.

Provenance. Every result says which run, config preset, encoders, seed and git commit made it
(docs/architecture.md, "Measurement rules": every figure and table in a report says which run,
config, encoder, seed and commit made it). Results are JSON at ``RunDir.probe_result(probe)``
and figures PNGs at ``RunDir.probe_figure(name)`` (docs/architecture.md, "The run directory"),
both written through ``eva_lab.run``'s atomic writers; figures are drawn with matplotlib's object
API (no pyplot, no display).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from decoders.train import HOLDOUT_EVERY
from eva_lab.config import EvaConfig
from eva_lab.data.episodes import Episode, load_episodes
from eva_lab.envs.base import EVAL_SEED_OFFSET, HELDOUT_SEED_OFFSET
from eva_lab.model.checkpoint import IncompleteCheckpoint
from eva_lab.model.world_model import WorldModel
from eva_lab.provenance import git_commit, hardware
from eva_lab.run import RunDir, atomic_path, atomic_write_json, json_text, read_json
from eva_lab.validate import path_component
from probes.requests import FORMAT, ProbeRequest, active_plan, keyed_figures, replaced_path


@dataclass(frozen=True)
class FrameSource:
    """Which demonstrations a probe measured: ``source`` in words, their keys, and the frame count."""

    source: str
    demo_keys: tuple[str, ...]
    frames: int

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "demo_keys": list(self.demo_keys), "frames": self.frames}


def open_run(run_dir: str | Path) -> tuple[RunDir, EvaConfig]:
    """The run directory and its configuration; ``ValueError`` (the CLI's bad-input error) if it has none.

    A missing folder, a missing ``config.json`` and one that is not a configuration are each
    named as such, with the file. The folders probes and the report read and write (``eval/``,
    ``probes/``, ``report/``) must resolve inside the run, so no result is read from or written to
    another place through a link (file names in them are checked by :class:`RunDir`, and the atomic
    write replaces a link rather than writing through it).
    """
    run = RunDir(run_dir)
    if not run.root.is_dir():
        raise ValueError(f"run directory {run.root} does not exist; pass the --run folder that collect and train wrote")
    for folder in (run.eval, run.probes, run.report):
        if not run.inside(folder):
            raise ValueError(
                f"{folder} resolves to {folder.resolve()}, outside the run; "
                "a run's results stay inside it -- replace the link with a folder"
            )
    try:
        return run, run.config()
    except FileNotFoundError as err:
        raise ValueError(str(err)) from None
    except ValueError as err:
        if str(run.config_path) in str(err):
            raise
        raise ValueError(
            f"{run.config_path} is not a valid run configuration ({err}); restore it (every checkpoint's sidecar "
            "holds the configuration it was trained with)"
        ) from None


def checkpoint_names(name: str, values: Sequence[str]) -> list[str]:
    """Checkpoint names from a flag, each a plain file name (no path separators), checked before any work."""
    if isinstance(values, str) or not values:
        raise ValueError(f"{name} must be a non-empty sequence of checkpoint names, got {values!r}")
    return [path_component(name, value, "a checkpoint name") for value in values]


def evaluation_keys(keys: Sequence[str], run_root: Path | str = "RUN") -> tuple[list[str], str]:
    """The fallback evaluation keys of a run without a held-out set (module docstring) and how they were chosen."""
    collect = (
        f"collect a held-out set with `eva-lab collect --run {run_root} --held-out ...` "
        f"then `eva-lab encode --run {run_root}`"
    )
    held_out = [key for i, key in enumerate(keys) if i % HOLDOUT_EVERY == HOLDOUT_EVERY - 1]
    if held_out:
        return (
            held_out,
            f"training demonstrations (every {HOLDOUT_EVERY}th, held out from the diagnostic decoder only; "
            f"the world model, policy and refiner trained on these frames; {collect})",
        )
    return (
        list(keys),
        f"all training demonstrations (fewer than {HOLDOUT_EVERY}, so none is held out; the world model, "
        f"policy, refiner and decoder trained on these frames; {collect})",
    )


def heldout_source() -> str:
    """How a result names the held-out set (its seed range from ``HELDOUT_SEED_OFFSET``)."""
    return f"held-out demonstrations (heldout/, seeds {HELDOUT_SEED_OFFSET}+; no model trained on them)"


def frames_word(source: str) -> str:
    """How a console title or caption names frames of ``source`` (a result's ``frames.source``): ``held-out`` only
    for the held-out set, else ``training`` (the fallback of :func:`evaluation_keys`, named as such)."""
    return "held-out" if source == heldout_source() else "training (no held-out set)"


def evaluation_demos(run: RunDir | str | Path) -> Path:
    """The ``demos.h5`` whose episodes :func:`evaluation_episodes` returns: ``heldout/demos.h5`` when the
    run has a held-out set, else the training ``demos.h5`` (images, MuJoCo states and seeds come from it)."""
    run = run if isinstance(run, RunDir) else RunDir(run)
    return run.heldout.demos if run.heldout.demos.is_file() else run.demos


def evaluation_episodes(run: RunDir, config: EvaConfig) -> tuple[list[Episode], str]:
    """The run's evaluation episodes (features from the cache, raw actions) and their description.

    The held-out set's episodes, all of them, when the run has one (module docstring), each
    checked to come from a held-out seed; else the fallback of :func:`evaluation_keys`.
    """
    from eva_lab.data.demos import DemoFile

    path = evaluation_demos(run)
    if not path.is_file():
        raise ValueError(
            f"{path} does not exist; collect and encode demonstrations first (`eva-lab collect --run {run.root}`)"
        )
    heldout = path == run.heldout.demos
    with DemoFile(path) as demos:
        keys = demos.keys()
        if heldout:
            _check_heldout_seeds(run, demos, keys)
    if not keys:
        raise ValueError(f"{path} holds no demonstrations")
    chosen, source = (keys, heldout_source()) if heldout else evaluation_keys(keys, run.root)
    try:
        return load_episodes(run.heldout.root if heldout else run.root, config, chosen), source
    except FileNotFoundError as err:
        if not heldout:
            raise ValueError(str(err)) from None
        vision, text = f"{config.vision.encoder} at {config.vision.resolution} px", config.text.encoder
        raise ValueError(
            f"the held-out demonstrations {path} have no features for the run's encoders ({vision}, {text}); "
            f"run `eva-lab encode --run {run.root}`, which encodes them too"
        ) from None


def _check_heldout_seeds(run: RunDir, demos: Any, keys: Sequence[str]) -> None:
    """``ValueError`` unless every held-out demonstration started from a held-out seed."""
    for key in keys:
        seed = demos.read(key, images=False).seed
        if seed is None or not HELDOUT_SEED_OFFSET <= seed < EVAL_SEED_OFFSET:
            raise ValueError(
                f"demo {key!r} of {demos.path} started from seed {seed}, outside the held-out range "
                f"[{HELDOUT_SEED_OFFSET}, {EVAL_SEED_OFFSET}); delete {run.heldout.root} and collect the held-out "
                f"set with `eva-lab collect --run {run.root} --held-out ...`"
            )


def provenance(
    run: RunDir, config: EvaConfig, checkpoints: dict[str, dict[str, Any]], seed: int | None
) -> dict[str, Any]:
    """Run, preset, encoders, seed, commit and the checkpoints (name -> step, steps, commit) of a result."""
    return {
        "run": run.name,
        "run_path": str(run.root),
        "config": config.name,
        "vision_encoder": config.vision.encoder,
        "text_encoder": config.text.encoder,
        "resolution": config.vision.resolution,
        "seed": seed,
        "commit": git_commit(),
        "checkpoints": {
            name: {
                "step": sidecar.get("metadata", {}).get("step"),
                "steps": sidecar.get("metadata", {}).get("steps"),
                "variant": sidecar.get("metadata", {}).get("variant"),
                "commit": sidecar.get("git_commit"),
                "checkpoint_id": sidecar.get("checkpoint_id"),
            }
            for name, sidecar in checkpoints.items()
        },
        "hardware": hardware(),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def load_world_models(
    run: RunDir, names: Sequence[str]
) -> tuple[dict[str, WorldModel], dict[str, dict[str, Any]], list[str]]:
    """The world models of the named checkpoints that exist, their sidecars, and the missing names.

    A checkpoint is missing when it is not there or only the remains of an interrupted save are
    (:class:`eva_lab.model.checkpoint.IncompleteCheckpoint`); one that is there but damaged
    (unreadable, tensors that do not match their hash) or contradicts the run's ``config.json``
    is an error naming the file, never quietly counted as missing.
    """
    from eva_lab.train.load import load_eva
    from eva_lab.train.raw_features import RawFeatureEncoder

    models, sidecars, missing = {}, {}, []
    for name in names:
        try:
            eva, sidecar = load_eva(run.root, name)
        except IncompleteCheckpoint:
            missing.append(name)
            continue
        if isinstance(eva.world_model, RawFeatureEncoder):
            raise ValueError(
                f"checkpoint {name!r} has no world model (its c_t is the raw-features interface); "
                "choose checkpoints like stage1, stage2"
            )
        models[name], sidecars[name] = eva.world_model, sidecar
    return models, sidecars, missing


def short_commit(commit: str | None) -> str:
    """A commit hash cut to 12 characters, keeping a ``+dirty`` mark; ``unknown`` when there is none."""
    if not commit:
        return "unknown"
    head, _, mark = commit.partition("+")
    return head[:12] + (f"+{mark}" if mark else "")


def stored_record(run: RunDir, probe: str, field: str, what: str, rerun: str) -> dict[str, Any]:
    """``probes/<probe>.json`` of an earlier call (``{}`` if absent), checked to hold the object ``field``.

    A file that is not such a record (``what``, e.g. "an ablation result") is refused with a
    ``ValueError`` naming it and ``rerun``
    (rather than replaced, so no finished work is lost unasked).
    """
    path = run.probe_result(probe)
    if not path.is_file():
        return {}
    data = read_json(path, what)
    if not (isinstance(data, dict) and data.get("format") == FORMAT and isinstance(data.get(field), dict)):
        raise ValueError(
            f"{path} is not {what} (expected a JSON object with format {FORMAT!r} and a {field!r} "
            f"object); delete it and rerun {rerun}"
        )
    return data


def write_result(run: RunDir, probe: str, result: Any) -> Path:
    """Write a probe's result (a dataclass or a dict) atomically at ``run.probe_result(probe)``; returns the path.

    Under a probe command (:func:`probes.requests.requested`) the file is the one its request chose and the record
    holds the request under ``request``; whatever the plan moves out of the way is moved at the first
    write, so a command that fails before measuring leaves the stored results where they were.
    A library call (no request) writes ``probes/<probe>.json``, and nothing finished is replaced
    silently: a stored result of other ``settings`` (compared as an evaluation's are,
    :func:`eva_lab.eval.evaluate.setting_differences`) is first kept beside it as
    ``<probe>.json.replaced-<UTC time>``, the name an evaluation's replaced result takes, and the new
    result names it and the differing settings under ``replaces``; a rerun of the same settings
    replaces the file (it is the same request, measured again).
    """
    data = dataclasses.asdict(result) if dataclasses.is_dataclass(result) else dict(result)
    path = run.probe_result(probe)
    record = {"format": FORMAT, "probe": probe, **json.loads(json_text(data))}
    plan = active_plan(probe)
    if plan is not None:
        plan.make_deferred_moves()
        atomic_write_json(path, {**keyed_figures(record, probe, plan.key), "request": plan.request.to_dict()})
        return path
    kept = _keep_other_settings(path, record.get("settings"))
    if kept is not None:
        record["replaces"] = kept
    atomic_write_json(path, record)
    return path


def _keep_other_settings(path: Path, settings: Any) -> dict[str, Any] | None:
    """Move a stored result at ``path`` whose settings differ from ``settings`` aside; what was kept where.

    A file that is not a readable probe result is left for the writer to replace (the readers refuse it
    as damaged, so nothing finished is lost with it)."""
    from eva_lab.eval.evaluate import setting_differences

    try:
        stored = read_json(path, "probe result")
    except (OSError, ValueError):
        return None
    if not (isinstance(stored, dict) and stored.get("format") == FORMAT):
        return None
    old = stored.get("settings")
    both = isinstance(old, dict) and isinstance(settings, dict)
    differing = setting_differences(old, settings) if both else ([] if old == settings else ["settings"])
    if not differing:
        return None
    aside = replaced_path(path)
    os.replace(path, aside)
    return {"file": aside.name, "settings": differing}


NOT_SETTINGS = frozenset({"run", "overwrite", "workers", "ray", "decoder_cache"})
"""Flags of a probe command that are not part of its result's identity: where the run is, whether to recompute,
how the work is spread (workers, a Ray cluster), and where the decoder cache is (the decoder read is an input,
:func:`decoder_identity`)."""

MAIN_CHECKPOINTS = ("stage1", "stage2", "stage3")
"""The checkpoints of the main recipe: inputs of every probe request (each stage builds on the ones before)."""


def probe_request(run: RunDir, probe: str, flags: dict[str, Any], defaults: dict[str, Any]) -> ProbeRequest:
    """The request of probe command ``probe`` called with ``flags`` (``defaults``: the command's own), read before
    any work: nothing but the checkpoints' sidecars and the small files of :func:`request_inputs`. A command with a
    ``decoder_cache`` flag decodes, so the decoder it reads is one of its inputs."""

    def settings_of(values: dict[str, Any]) -> dict[str, Any]:
        return json.loads(json_text({name: value for name, value in values.items() if name not in NOT_SETTINGS}))

    settings = settings_of(flags)
    inputs = request_inputs(run, settings)
    if "decoder_cache" in flags:
        inputs["decoder"] = decoder_identity(run, flags["decoder_cache"])
    return ProbeRequest(probe, settings, inputs, settings == settings_of(defaults))


def request_inputs(run: RunDir, settings: dict[str, Any]) -> dict[str, Any]:
    """The identities of what a probe reads: every checkpoint of :data:`MAIN_CHECKPOINTS` and every one a setting
    names (its ``checkpoint_id``, ``None`` while absent), ``config.json`` and ``normalization.json`` (content
    ids, as a checkpoint's inputs are, :func:`eva_lab.train.load.inputs`), the evaluation demonstrations
    (:func:`evaluation_demos`) and the feature caches of the run's encoders (:func:`feature_identity`); a file
    by its size and modification time, as collecting or encoding into it changes both."""
    from eva_lab.model.checkpoint import valid_sidecar
    from eva_lab.train.load import file_id

    named = [value for value in _strings(settings.values()) if _is_checkpoint(run, value)]
    ids = {
        f"checkpoint {name}": (valid_sidecar(run.checkpoint(name)) or {}).get("checkpoint_id")
        for name in dict.fromkeys([*MAIN_CHECKPOINTS, *named])
    }
    return ids | {
        "config.json": file_id(run.config_path),
        "normalization.json": file_id(run.normalization),
        "demos": _file_stamp(run, evaluation_demos(run)),
        "features": feature_identity(run),
    }


def _file_stamp(run: RunDir, path: Path) -> str | None:
    """``<path in the run> <size> <modification time in ns>``, ``None`` while ``path`` is not a file."""
    stat = path.stat() if path.is_file() else None
    return None if stat is None else f"{path.relative_to(run.root)} {stat.st_size} {stat.st_mtime_ns}"


def feature_identity(run: RunDir) -> str | None:
    """The feature caches a probe reads (``features/`` and ``heldout/features/`` of the run's vision and text
    encoders, :class:`eva_lab.encoders.feature_cache.FeatureCache`), each by :func:`_file_stamp` -- an encode writes a
    new file, so no feature is rehashed; ``None`` while ``config.json`` cannot name the encoders."""
    try:
        vision, text = (config := run.config()).vision, config.text
    except (OSError, ValueError):
        return None
    files = [
        (folder.vision_features(vision.encoder, vision.resolution), folder.text_features(text.encoder))
        for folder in (run, run.heldout)
    ]
    stamps = [_file_stamp(run, path) for pair in files for path in pair]
    return "; ".join(stamp for stamp in stamps if stamp) or None


def decoder_identity(run: RunDir, cache_dir: Path | str | None) -> str | None:
    """The decoder a decoding probe reads (:func:`decoders.cache.find_decoder`'s choice: the run's own, else the
    cached one of its encoder in ``cache_dir``) by the tensor hash its sidecar records (read, not recomputed);
    ``None`` while there is neither (the probe then says so itself)."""
    from decoders.cache import CacheEntry, DecoderKey, cache_root
    from eva_lab.model.checkpoint import HASH_KEY, valid_sidecar

    own = valid_sidecar(run.decoder)
    if own is not None:
        return f"run {str(own.get(HASH_KEY))[:16]}"
    try:
        root, key = cache_root(None if cache_dir is None else Path(cache_dir)), DecoderKey.of(run.config())
    except (OSError, ValueError):
        return None
    cached = None if root is None else valid_sidecar(CacheEntry(root, key).decoder)
    return None if cached is None else f"cache {str(cached.get(HASH_KEY))[:16]}"


def _strings(values: Any) -> Iterator[str]:
    for value in values:
        if isinstance(value, str):
            yield value
        elif isinstance(value, list):
            yield from _strings(value)


def _is_checkpoint(run: RunDir, name: str) -> bool:
    try:
        return run.checkpoint(name).is_file()
    except ValueError:
        return False


def save_figure(figure: Any, path: Path, dpi: int = 110) -> Path:
    """Save a matplotlib ``Figure`` as PNG at ``path`` atomically (:func:`eva_lab.run.atomic_path`)."""
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight")
    return Path(path)


def print_result(title: str, headers: Sequence[str], rows: Sequence[Sequence[str]], reading: str, line: str) -> None:
    """A probe command's console output: its table under ``title``, its reading, then ``line`` (what it wrote)."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    for header in headers:
        table.add_column(header)
    for row in rows:
        table.add_row(*row)
    console = Console()
    console.print(table)
    console.print(reading)
    console.print(line)
