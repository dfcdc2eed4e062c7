"""The exposure probe's states, measured once.

A measurement of :mod:`probes.exposure` writes its states, with what a re-decision needs (instructions, noise,
Euler steps, batch), to ``probes/exposure_states/<checkpoint>.safetensors`` (:func:`states_path`,
atomically) under an identity -- the evaluation's settings and checkpoint save, ``frames``,
``visited``, ``seed``, the demonstrations, the machine and torch's version -- and a later
measurement with the same identity (with or without ``imagine_with``) reads them instead of rolling
out, labelling and simulating again; a missing, broken or other-identity file is measured anew.
Every decision runs on one torch thread, as the rollouts' do (:func:`eva_lab.eval.rollout.single_thread`),
in the batch it was first made in: the CPU kernels round differently at other thread counts and batch
sizes, so only then does a re-decision reproduce the proposal bit for bit.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from eva_lab.config import EvaConfig
from eva_lab.provenance import hardware
from eva_lab.run import RunDir, atomic_path, json_text
from eva_lab.validate import path_component
from probes.common import evaluation_episodes
from probes.exposure_states import (
    SOURCES,
    TENSORS,
    Decided,
    MeasuredStates,
    SourceStates,
    demonstration_states,
    evenly,
    rollout_plan,
    visit,
    visited_decided,
    visited_states,
)

STATES_FORMAT = 1
"""Layout version of the states cache (:func:`write_states`); part of its identity."""


def states_path(run: RunDir, checkpoint: str) -> Path:
    """``probes/exposure_states/<checkpoint>.safetensors``: the cached states of a checkpoint (module docstring)."""
    name = path_component("checkpoint", checkpoint, "a checkpoint name")
    return run.probes / "exposure_states" / f"{name}.safetensors"


def states_identity(
    evaluation: dict[str, Any], frames: int, visited: int, seed: int, demonstrations: str
) -> dict[str, Any]:
    """What the cached states depend on (module docstring), as JSON reads it back."""
    identity = {
        "format": STATES_FORMAT,
        "evaluation": evaluation,
        "frames": frames,
        "visited": visited,
        "seed": seed,
        "demonstrations": demonstrations,
        "hardware": hardware(),
        "torch": torch.__version__,
    }
    return json.loads(json_text(identity))


def write_states(path: Path, measured: MeasuredStates) -> None:
    """The states and how they were decided, atomically: tensors ``<source>.<field>``, the rest in the metadata."""
    tensors: dict[str, torch.Tensor] = {}
    sources: dict[str, dict[str, Any]] = {}
    for source, states in measured.sources.items():
        decided = measured.decided[source]
        tensors |= {f"{source}.{name}": getattr(states, name).contiguous() for name in TENSORS}
        tensors[f"{source}.displacement"] = torch.from_numpy(np.ascontiguousarray(states.displacement))
        tensors[f"{source}.noise"] = decided.noise.contiguous()
        sources[source] = {"tasks": states.tasks, "keys": states.keys, "instructions": decided.instructions,
                           "steps": decided.steps, "batch": decided.batch}  # fmt: skip
    meta = {"identity": measured.identity, "episodes": measured.episodes, "settings": measured.settings,
            "seconds": measured.seconds, "sources": sources}  # fmt: skip
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"exposure_states": json_text(meta)})


def read_states(path: Path, identity: dict[str, Any]) -> MeasuredStates | None:
    """The cached states at ``path`` if they were measured under ``identity``; None if absent, broken or other."""
    if not path.is_file():
        return None
    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = json.loads((handle.metadata() or {})["exposure_states"])
            if meta["identity"] != identity:
                return None
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}
        states, decided = {}, {}
        for source in SOURCES:
            part = meta["sources"][source]
            fields = {name: tensors[f"{source}.{name}"] for name in TENSORS}
            displacement = tensors[f"{source}.displacement"].numpy()
            states[source] = SourceStates(source, part["tasks"], part["keys"], **fields, displacement=displacement)
            decided[source] = Decided(part["instructions"], tensors[f"{source}.noise"], part["steps"], part["batch"])
    except (OSError, SafetensorError, KeyError, TypeError, ValueError):
        return None
    return MeasuredStates(
        states["demonstration"], states["visited"], decided, meta["episodes"], meta["settings"], identity,
        meta["seconds"], reused=True,
    )  # fmt: skip


def measure_states(
    run: RunDir,
    config: EvaConfig,
    checkpoint: str,
    frames: int,
    visited: int,
    episodes_per_task: int | None,
    max_steps: int | None,
    seed: int,
    progress: bool,
) -> MeasuredStates:
    """Both sources' states as the checkpoint decides them, read from the cache when it holds them, else rolled
    out, labelled and simulated and then cached (module docstring)."""
    plan, _ = rollout_plan(run, checkpoint, episodes_per_task, max_steps)
    episodes, source = evaluation_episodes(run, config)
    identity = states_identity(plan.identity, frames, visited, seed, source)
    path = states_path(run, checkpoint)
    cached = read_states(path, identity)
    if cached is not None:
        return cached
    start = time.perf_counter()
    visits = visit(run, checkpoint, episodes_per_task, max_steps, progress)
    rollout_s = time.perf_counter() - start
    demo, demo_decided = demonstration_states(visits.agent, run, episodes, frames, seed, progress)
    chosen = evenly(visits.decisions, visited)
    states = visited_states(visits.agent, chosen, visits.resolution, progress)
    settings = visits.settings | {"demonstrations": source, "decisions": len(visits.decisions)}
    measured = MeasuredStates(
        demonstration=demo,
        visited=states,
        decided={"demonstration": demo_decided, "visited": visited_decided(chosen, visits.settings["steps"])},
        episodes=visits.episodes,
        settings=settings,
        identity=identity,
        seconds={"rollout_s": rollout_s, "states_s": time.perf_counter() - start},
    )
    write_states(path, measured)
    return measured
