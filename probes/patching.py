"""Activation patching: which (module, layer, branch) carries what a decision's output depends on.

For a pair of decisions -- clean A and corrupted B, from the same flow noise -- each hook point's
activation (a whole token group of one block: ``{module}.blocks.{l}.out.{branch}``,
``eva_lab/model/hooks.py``) is copied from A's run into B's (:func:`eva_lab.model.hooks.run_with_patches`)
and the fraction of the A-vs-B difference of an output that this restores is measured:

    restored = < y_patched - y_B, y_A - y_B > / ||y_A - y_B||^2

1 when the patched output is A's, 0 when it stays B's (the projection on the line from B to A).
Outputs: the refined chunk (paper Sec. 3.5) and, for pairs whose world-model input differs, the
imagined future I_f_hat (Sec. 3.3). Pairs (:data:`PAIRS`), all on held-out frames
(probes/decisions.py):

* ``start``: A at a held-out frame, B at the frame of the same index of the next held-out episode
  (another start: object and goal elsewhere; with one episode, the frame half an episode later).
  Every module is swept: world model, flow policy and refiner.
* ``future``: the same state and proposal; B's refiner reads the current features I_c as its
  future instead of the imagination (eva_lab/futures.py's ``current`` future). Only the refiner
  differs, so only its hook points are swept: how much of the refinement flows through each layer
  of the future branch.
* ``object``: the same start with the task object moved (the first frame of each held-out episode,
  re-rendered with the object 5 cm away; probes/patching_pairs.py). Every module is swept: which
  branch and layer carries the object's position into the action.
* ``task``: the same frame with the instruction of a held-out episode of another task (the model
  reads the instruction; probes/patching_pairs.py says why the scene is held fixed). Every module is
  swept: which layer carries the task into the action.

``pairs`` picks the kinds; by default every kind that applies is measured and the others are named
with the reason in the result's ``skipped`` (``future`` needs a refiner that reads the future,
``object`` stored MuJoCo states and a free task object, ``task`` held-out episodes of two tasks);
a kind asked for by name that does not apply is refused with that reason. The ``object`` pair leaves
out the episodes of a task without a free object (named in the result's ``left_out``).

Per pair kind, hook point and output the mean fraction carries a 95% interval that resamples the
episodes of A (``eva_lab.stats.resampling.cluster_bootstrap``). Pairs whose outputs A and B coincide (a
difference below :data:`TINY`) are left out of that output's mean.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eva_lab.model.eva import Eva
from eva_lab.model.hooks import hook_point_names, run_with_cache, run_with_patches
from eva_lab.run import RunDir
from eva_lab.stats.formatting import interval_text
from eva_lab.stats.resampling import cluster_bootstrap
from probes.common import print_result, save_figure, write_result
from probes.patching_pairs import PairNotApplicable, object_pairs, task_partner

PAIRS = ("start", "future", "object", "task")
MODULES = ("world_model", "policy", "refiner")
TINY = 1e-9
N_BOOT = 10_000
BLOCK_OUTPUT = re.compile(r"^(world_model|policy|refiner)\.blocks\.(\d+)\.out(?:\.(\w+))?$")


def restored_fraction(patched: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """Per decision, the share of ``a - b`` that ``patched - b`` restores (module docstring); NaN where a = b."""
    gap = (a - b).flatten(1).double()
    moved = (patched - b).flatten(1).double()
    size = (gap * gap).sum(dim=1)
    fraction = (moved * gap).sum(dim=1) / size.clamp_min(TINY)
    return torch.where(size > TINY, fraction, torch.nan).numpy()


def block_outputs(model: Eva, modules: tuple[str, ...]) -> list[str]:
    """The block-output hook points of ``modules``, in module order (each a (module, layer, branch))."""
    return [n for n in hook_point_names(model) if (m := BLOCK_OUTPUT.match(n)) and m.group(1) in modules]


Run = Callable[[], dict[str, torch.Tensor]]
"""A decision as a function: its outputs by name (``refined``, ``imagined``)."""


def sweep(model: Eva, run_a: Run, run_b: Run, names: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """``{name: {output: (B,) restored fraction}}`` of patching each of ``names`` from A's run into B's."""
    clean_a, cache_a = run_with_cache(model, run_a, names)
    clean_b = run_b()
    found = {}
    for name in names:
        patched = run_with_patches(model, run_b, {name: cache_a[name]})
        found[name] = {k: restored_fraction(patched[k], clean_a[k], clean_b[k]) for k in clean_a}
    return found


def _start_runs(model: Eva, a, b) -> tuple[Run, Run]:
    def run(batch) -> Run:
        def decide() -> dict[str, torch.Tensor]:
            d = model.act(batch.features, batch.text, batch.mask, noise=batch.noise, imagine=True)
            return {"refined": d.refined, "imagined": d.proposal_future}

        return decide

    return run(a), run(b)


def _future_runs(model: Eva, a) -> tuple[Run, Run]:
    def run(future: torch.Tensor) -> Run:
        return lambda: {"refined": model.refiner(a.c_t, future, a.proposal)}

    return run(a.future), run(a.features)


def partner(batches: list, index: int):
    """The B of ``start`` pairs for batch ``index`` (module docstring): the next episode's batch, same frames."""
    from probes.decisions import DecisionBatch

    a = batches[index]
    others = [b for b in batches if b.episodes[0] != a.episodes[0]]
    if others:
        b = others[index % len(others)]
        rows = np.arange(len(a.episodes)) % len(b.episodes)
    else:
        b, rows = a, (np.arange(len(a.episodes)) + max(1, len(a.episodes) // 2)) % len(a.episodes)
    fields = ("features", "text", "mask", "noise", "c_t", "future", "proposal")
    picked = {f: getattr(b, f)[rows] if getattr(b, f) is not None else None for f in fields}
    picked["text"], picked["mask"], picked["noise"] = a.text, a.mask, a.noise
    return DecisionBatch(**picked, episodes=a.episodes)


@dataclass
class PatchingResult:
    """``pairs[kind][name][output]`` = {mean, low, high, n, clusters} of the restored fraction; ``skipped[kind]``:
    why a kind that was not asked for by name does not apply; ``left_out[kind][task]``: why a measured kind left
    out that task's episodes (an ``object`` pair needs a free task object)."""

    frames: dict[str, Any]
    episodes: int
    pairs: dict[str, dict[str, dict[str, dict[str, float]]]]
    skipped: dict[str, str] = field(default_factory=dict)
    left_out: dict[str, dict[str, str]] = field(default_factory=dict)
    figure: str = "patching.png"
    settings: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)


def _summarise(parts: list[dict[str, dict[str, np.ndarray]]], owners: np.ndarray, seed: int) -> dict:
    summary: dict[str, dict[str, dict[str, float]]] = {}
    for name in parts[0]:
        summary[name] = {}
        for output in parts[0][name]:
            values = np.concatenate([p[name][output] for p in parts])
            kept = np.isfinite(values)
            if kept.any():
                summary[name][output] = cluster_bootstrap(values[kept], owners[kept], N_BOOT, seed).to_dict()
    return summary


def check_pairs(pairs: str | Sequence[str]) -> tuple[str, ...]:
    """``"start,object"`` (or a sequence of kinds) -> those kinds in :data:`PAIRS` order; empty: none named."""
    names = [n.strip() for n in pairs.split(",")] if isinstance(pairs, str) else [str(n) for n in pairs]
    for name in (n for n in names if n):
        if name not in PAIRS:
            raise ValueError(f"pair kind {name!r} is not one of {', '.join(PAIRS)} (pairs: a comma-separated list)")
    return tuple(p for p in PAIRS if p in names)


def _sweep_kind(
    kind: str, held: Any, run_dir: Path, seed: int, left_out: dict[str, dict[str, str]]
) -> tuple[list[dict], np.ndarray]:
    """The sweeps of every pair of ``kind`` (module docstring) and each decision's episode, in order; the tasks
    that ``kind`` leaves out go to ``left_out[kind]`` (task -> why)."""
    model, batches = held.model, held.batches
    everything = block_outputs(model, MODULES)
    if kind == "future":
        if not model.refiner.use_future:
            raise PairNotApplicable("the checkpoint's refiner reads no future")
        refiner = block_outputs(model, ("refiner",))
        return [sweep(model, *_future_runs(model, a), refiner) for a in batches], held.episodes
    if kind == "object":
        used = sorted(set(held.episodes.tolist()))
        pairs, left_out[kind] = object_pairs(run_dir, model.config, held.sources, used, seed)
        owners = np.concatenate([a.episodes for a, _ in pairs])
        return [sweep(model, *_start_runs(model, a, b), everything) for a, b in pairs], owners
    if kind == "task":
        tasks = [held.sources[b.episodes[0]].task for b in batches]
        partners = [task_partner(batches, tasks, i) for i in range(len(batches))]
    else:
        partners = [partner(batches, i) for i in range(len(batches))]
    return [sweep(model, *_start_runs(model, a, b), everything) for a, b in zip(batches, partners)], held.episodes


def measure_patching(
    run_dir: str | Path, checkpoint: str = "stage3", max_frames: int = 32, seed: int = 0, pairs: str = ""
) -> PatchingResult:
    """The restored fractions of every swept block output for each pair kind of ``pairs`` (module docstring)."""
    from probes.decisions import held_out_decisions

    asked = check_pairs(pairs)
    held = held_out_decisions(run_dir, checkpoint, max_frames, seed)
    measured, skipped, left_out = {}, {}, {}
    with torch.no_grad():
        for kind in asked or PAIRS:
            try:
                parts, owners = _sweep_kind(kind, held, Path(run_dir), seed, left_out)
            except PairNotApplicable as why:
                if asked:
                    raise ValueError(f"pair kind {kind!r} does not apply: {why}") from None
                skipped[kind] = str(why)
                continue
            measured[kind] = _summarise(parts, owners, seed)
    return PatchingResult(
        frames=held.frames,
        episodes=len(set(held.episodes.tolist())),
        pairs=measured,
        skipped=skipped,
        left_out={kind: tasks for kind, tasks in left_out.items() if tasks},
        settings={
            "checkpoint": checkpoint,
            "max_frames": max_frames,
            "seed": seed,
            "n_boot": N_BOOT,
            "pairs": ",".join(asked),
        },
        provenance=held.provenance,
    )


def run_probe(run_dir: str | Path, **settings: Any) -> tuple[PatchingResult, Path]:
    """:func:`measure_patching`, written to ``probes/patching.json``."""
    result = measure_patching(run_dir, **settings)
    run = RunDir(run_dir)
    save_figure(draw_patching(asdict(result)), run.probe_figure("patching"))
    return result, write_result(run, "patching", result)


# -- table and reading --------------------------------------------------------------------------
def _kinds(data: dict[str, Any]) -> list[str]:
    """The measured pair kinds in :data:`PAIRS` order (a stored result's keys are sorted)."""
    return sorted(data["pairs"], key=lambda kind: PAIRS.index(kind) if kind in PAIRS else len(PAIRS))


def _position(name: str) -> tuple[int, int, str]:
    """Where hook point ``name`` comes in a decision: its module, its layer, then its branch."""
    module, layer, branch = BLOCK_OUTPUT.match(name).groups()
    return MODULES.index(module), int(layer), branch or ""


def patching_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table: one row per pair kind and hook point (in :data:`PAIRS` and module, layer order), the restored
    fraction of each output."""
    headers = ["pair", "module", "layer", "branch", "refined chunk restored", "imagined future restored", "n"]
    rows = []
    for kind in _kinds(data):
        for name, outputs in sorted(data["pairs"][kind].items(), key=lambda item: _position(item[0])):
            module, layer, branch = BLOCK_OUTPUT.match(name).groups()
            cells = [interval_text(outputs.get(o), digits=2) for o in ("refined", "imagined")]
            n = next(iter(outputs.values()), {}).get("n", 0)
            rows.append([kind, module, layer, branch or "action queries", *cells, str(n)])
    return headers, rows


def _best(by_name: dict[str, Any], output: str, prefix: str = "") -> tuple[str, dict] | None:
    scored = [(n, o[output]) for n, o in by_name.items() if output in o and n.startswith(prefix)]
    return max(scored, key=lambda item: item[1]["mean"]) if scored else None


WHAT_DIFFERS = {
    "start": "for another start",
    "object": "with the task object moved",
    "task": "with another task's instruction",
}
"""How the reading names the difference of each pair kind that sweeps every module."""


def _carriers(kind: str, by_name: dict[str, Any]) -> str | None:
    """Which world-model and which policy output restore most of the refined chunk's difference for ``kind``."""
    found = [best for module in ("world_model", "policy") if (best := _best(by_name, "refined", module))]
    if not found:
        return None
    named = " and ".join(f"{name} ({interval_text(share, digits=2)})" for name, share in found)
    return (
        f"{WHAT_DIFFERS[kind]}, the outputs upstream of the refiner that restore most of the refined chunk's "
        f"difference are {named}"
    )


def patching_reading(data: dict[str, Any]) -> str:
    """Per pair kind, the world-model and policy outputs that restore most of the refined chunk (the branch and
    layer carrying the difference); the future branch's share; the kinds left out and why."""
    parts = [c for kind in WHAT_DIFFERS if (c := _carriers(kind, data["pairs"].get(kind, {})))]
    future = data["pairs"].get("future", {})
    branch = [(n, o["refined"]) for n, o in future.items() if n.endswith(".out.future") and "refined" in o]
    if branch:
        name, share = branch[0]
        parts.append(
            f"with the current features read as the future, patching the first refiner layer's future branch "
            f"({name}) restores {interval_text(share, digits=2)} of the refined chunk's difference"
        )
    parts += [f"no {kind} pairs ({why})" for kind, why in data.get("skipped", {}).items()]
    parts += [
        f"the {kind} pairs leave out {task} ({why})"
        for kind, tasks in data.get("left_out", {}).items()
        for task, why in tasks.items()
    ]
    text = "; ".join(parts) or "no pair had outputs that differ"
    return text[0].upper() + text[1:] + "."


def _grid(by_name: dict[str, Any], module: str) -> tuple[np.ndarray, list[str]]:
    """``(layers, branches)`` mean restored fraction of the refined chunk (NaN: no hook point), and the branches."""
    cells = {}
    for name, outputs in by_name.items():
        found, layer, branch = BLOCK_OUTPUT.match(name).groups()
        if found == module and "refined" in outputs:
            cells[(int(layer), branch or "action queries")] = outputs["refined"]["mean"]
    branches = sorted({b for _, b in cells})
    grid = np.full((max((lay for lay, _ in cells), default=-1) + 1, len(branches)), np.nan)
    for (layer, branch), value in cells.items():
        grid[layer, branches.index(branch)] = value
    return grid, branches


def draw_patching(data: dict[str, Any]) -> Any:
    """Layer x branch heatmaps of the refined chunk's restored fraction: a row per pair kind, a panel per module."""
    from matplotlib.figure import Figure

    kinds = [k for k in _kinds(data) if any(_grid(data["pairs"][k], m)[1] for m in MODULES)] or [None]
    figure = Figure(figsize=(3.2 * len(MODULES), 3.0 * len(kinds)), layout="constrained")
    axes = np.atleast_2d(figure.subplots(len(kinds), len(MODULES), squeeze=False))
    image = None
    for row, kind in zip(axes, kinds):
        for ax, module in zip(row, MODULES):
            grid, branches = _grid(data["pairs"][kind], module) if kind else (np.empty((0, 0)), [])
            if not branches:
                ax.set_axis_off()
                continue
            image = ax.imshow(grid, vmin=-0.2, vmax=1.0, cmap="viridis", aspect="auto")
            ax.set_xticks(range(len(branches)), branches, rotation=30, fontsize="small")
            ax.set_yticks(range(grid.shape[0]))
            ax.set_ylabel("layer")
            ax.set_title(f"{kind}: {module}", fontsize="medium")
            for (layer, col), value in np.ndenumerate(grid):
                if np.isfinite(value):
                    ax.text(col, layer, f"{value:.2f}", ha="center", va="center", color="white", fontsize="small")
    if image is not None:
        figure.colorbar(image, ax=axes.ravel().tolist(), label="refined chunk's difference restored")
    return figure


def command(run: Path, checkpoint: str = "stage3", frames: int = 32, seed: int = 0, pairs: str = "") -> int:
    """Activation patching: the share of an output's difference each (module, layer, branch) restores.

    Pairs of held-out decisions (another start; the current features read as the refiner's future
    instead of the imagination; the same start with the task object moved; another task's
    instruction); each block output is copied from the clean decision into the corrupted one and the
    restored fraction of the refined chunk's (and the imagined future's) difference is measured,
    with 95% intervals over episodes. Writes probes/patching.json.

    Args:
        run: The run directory (runs/NAME).
        checkpoint: A Stage 3 checkpoint (with a refiner).
        frames: Held-out frames measured (>= 1).
        seed: Seed of the flow noise and the bootstrap (>= 0).
        pairs: Pair kinds, comma-separated, of start, future, object and task (default: every kind that applies).
    """
    result, path = run_probe(run, checkpoint=checkpoint, max_frames=frames, seed=seed, pairs=pairs)
    data = asdict(result)
    headers, rows = patching_rows(data)
    print_result(
        f"activation patching ({result.frames['frames']} held-out frames)",
        headers,
        rows,
        patching_reading(data),
        f"probe patching: wrote {path}",
    )
    return 0
