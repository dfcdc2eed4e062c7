"""The ablation tables of paper Sec. 4.3 and App. A, trained (or reused) and evaluated on one run.

Four tables, each a list of cells (a checkpoint, an execution mode and a proposal budget):

* ``branches`` -- Stage 3 input branches (Table "Stage 3 input-branch ablation"): Stage 2 as the
  unrefined reference, full Stage 3, without the imagined future, without the action proposal.
* ``steps`` -- proposal denoising steps 0 / 1 / 3 / 5 (Table "Proposal denoising steps"): Stage 3
  trained and evaluated with the same step count, imagining with the Stage 1 world model, with
  the measured time per decision.
* ``wm_source`` -- world-model source and proposal-budget mismatch (App. A): the main Stage 3
  refiner evaluated with its own budget and with one step, imagining with the co-trained
  world model and, swapped in at inference under the same refiner as in the paper, with the
  Stage 1 world model (``eva-lab eval --imagine-with stage1``).
* ``representation`` -- current-representation variants (Table "Stage 2 ... variants"): raw
  encoder features, the frozen Stage 1 c_t (``stage2-wm-frozen``), the co-trained c_t.

Variant checkpoints are trained with ``eva-lab train`` (a finished checkpoint is reused) for
``steps`` steps -- by default as many as the main checkpoint of the same stage had, so the
comparison is like for like. Every cell is evaluated with ``eva-lab eval`` on the same seeded
starts; its result file in ``runs/NAME/eval/`` is reused when present, so an interrupted run
resumes. Each cell records n, its rate and Wilson interval, and the paired comparison (same
starts, same flow noise) with the table's reference row. ``probes/ablate.json`` is rewritten
after every table.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from eva_lab.config import EvaConfig
from eva_lab.run import RunDir
from probes.common import evaluation_episodes, hardware, open_run, provenance, result_path, write_result

TICK, DASH = "yes", "-"


@dataclass(frozen=True)
class Cell:
    """One row: ``checkpoint`` (e.g. ``stage3-no-future``) in ``mode`` with ``steps`` Euler steps (None: its own)."""

    label: str
    checkpoint: str
    mode: str
    steps: int | None = None
    columns: dict[str, str] = field(default_factory=dict)
    imagine_with: str = ""

    @property
    def stage(self) -> int:
        return int(self.checkpoint[len("stage")])

    @property
    def variant(self) -> str:
        return self.checkpoint.split("-", 1)[1] if "-" in self.checkpoint else ""


@dataclass(frozen=True)
class TableSpec:
    title: str
    columns: tuple[str, ...]
    cells: tuple[Cell, ...]
    reference: str
    timing: bool = False
    note: str = ""


def table_specs(config: EvaConfig) -> dict[str, TableSpec]:
    """The four tables for a run whose main proposal budget is ``config.policy.euler_steps``."""
    s = config.policy.euler_steps
    step_counts = (0, 1, 3, 5)
    return {
        "branches": TableSpec(
            title="Stage 3 input-branch ablation",
            columns=("Current", "Future", "Proposal"),
            cells=(
                Cell(
                    "Stage 2 (no refiner)",
                    "stage2",
                    "proposal",
                    columns={"Current": TICK, "Future": DASH, "Proposal": DASH},
                ),
                Cell("Stage 3", "stage3", "refined", columns={"Current": TICK, "Future": TICK, "Proposal": TICK}),
                Cell(
                    "w/o imagined future",
                    "stage3-no-future",
                    "refined",
                    columns={"Current": TICK, "Future": DASH, "Proposal": TICK},
                ),
                Cell(
                    "w/o action proposal",
                    "stage3-no-proposal",
                    "refined",
                    columns={"Current": TICK, "Future": TICK, "Proposal": DASH},
                ),
            ),
            reference="Stage 3",
            note="w/o action proposal still imagines the future of the frozen Stage 2 proposal, but withholds the proposal from the refiner",
        ),
        "steps": TableSpec(
            title="Proposal denoising steps (Stage 3 trained and evaluated with S steps, Stage 1 WM imagination)",
            columns=("Steps",),
            cells=tuple(
                Cell(f"S = {n}", f"stage3-steps-{n}+wm-stage1", "refined", n, {"Steps": str(n)}) for n in step_counts
            ),
            reference=f"S = {s}" if s in step_counts else f"S = {step_counts[-1]}",
            timing=True,
            note="S = 0 executes a refinement of the initial noise (the random-proposal control)",
        ),
        "wm_source": TableSpec(
            title=f"World-model source and proposal-budget mismatch (refiner trained with S = {s})",
            columns=("Imagination WM", "Inference steps"),
            cells=(
                Cell(
                    f"Original {s}-step proposal",
                    "stage3",
                    "refined",
                    s,
                    {"Imagination WM": "Stage 2 co-trained", "Inference steps": str(s)},
                ),
                Cell(
                    "One-step proposal mismatch",
                    "stage3",
                    "refined",
                    1,
                    {"Imagination WM": "Stage 2 co-trained", "Inference steps": "1"},
                ),
                Cell(
                    f"{s}-step proposal with Stage 1 WM",
                    "stage3",
                    "refined",
                    s,
                    {"Imagination WM": "Stage 1", "Inference steps": str(s)},
                    "stage1",
                ),
                Cell(
                    "One-step proposal with Stage 1 WM",
                    "stage3",
                    "refined",
                    1,
                    {"Imagination WM": "Stage 1", "Inference steps": "1"},
                    "stage1",
                ),
            ),
            reference=f"Original {s}-step proposal",
            note="the same Stage 3 refiner throughout; the Stage 1 WM rows swap the imagination world model at inference, as the paper does",
        ),
        "representation": TableSpec(
            title="Stage 2 policy with current-representation variants",
            columns=("Current representation",),
            cells=(
                Cell(
                    "Raw frozen encoder features",
                    "stage2-raw-features",
                    "proposal",
                    columns={"Current representation": f"{config.vision.encoder} features"},
                ),
                Cell(
                    "Stage 1 c_t (frozen)",
                    "stage2-wm-frozen",
                    "proposal",
                    columns={"Current representation": "Stage 1 c_t, WM frozen"},
                ),
                Cell(
                    "Stage 2 co-trained c_t", "stage2", "proposal", columns={"Current representation": "co-trained c_t"}
                ),
            ),
            reference="Stage 2 co-trained c_t",
        ),
    }


TABLES: tuple[str, ...] = ("branches", "steps", "wm_source", "representation")


@dataclass(frozen=True)
class EvalSettings:
    """What every cell's evaluation shares (the ``eva-lab eval`` flags)."""

    episodes_per_task: int = 20
    execute: int = 8
    max_steps: int | None = None
    workers: int = 1
    device: str = "cpu"


def _sidecar(run: RunDir, name: str) -> dict[str, Any]:
    from eva_lab.model.checkpoint import is_valid_checkpoint, read_sidecar

    path = run.checkpoint(name)
    if not is_valid_checkpoint(path):
        raise ValueError(
            f"the ablations start from checkpoint {name!r}, but {path} is missing; train it first (`eva-lab train --run {run.root} --stage {name[len('stage')]}`)"
        )
    return read_sidecar(path)


def ensure_trained(run: RunDir, cell: Cell, steps: int | None) -> dict[str, Any]:
    """The sidecar of the cell's checkpoint, training the variant first when it is missing or unfinished."""
    from eva_lab.train.cli import train

    if cell.variant:
        main = _sidecar(run, f"stage{cell.stage}")
        budget = steps if steps is not None else int(main["metadata"]["steps"])
        train(run.root, stage=cell.stage, variant=cell.variant, steps=budget)
    return _sidecar(run, cell.checkpoint)


def evaluate_cell(
    run: RunDir, cell: Cell, sidecar: dict[str, Any], settings: EvalSettings
) -> tuple[Path, dict[str, Any]]:
    """Evaluate a cell (reusing an up-to-date result) and return its eval JSON path and content."""
    from eva_lab.eval.cli import evaluate, result_name

    steps = cell.steps if cell.steps is not None else EvaConfig.from_dict(sidecar["config"]).policy.euler_steps
    evaluate(
        run.root,
        checkpoint=cell.checkpoint,
        mode=cell.mode,
        episodes_per_task=settings.episodes_per_task,
        execute=settings.execute,
        steps=steps,
        max_steps=settings.max_steps,
        workers=settings.workers,
        device=settings.device,
        imagine_with=cell.imagine_with,
    )
    path = run.eval / result_name(
        cell.checkpoint, cell.mode, steps, settings.execute, 1, settings.max_steps, cell.imagine_with
    )
    return path, json.loads(path.read_text())


@torch.no_grad()
def decision_timing(run: RunDir, cell: Cell, repeats: int = 30, warmup: int = 5) -> dict[str, Any]:
    """Median wall time per phase of ``Eva.act`` on one evaluation frame, batch 1, one torch thread."""
    from eva_lab.eval.rollout import single_thread
    from eva_lab.model.eva import PHASES
    from eva_lab.train.load import load_eva

    eva, _ = load_eva(run.root, cell.checkpoint, imagine_with=cell.imagine_with)
    episode = evaluation_episodes(run, run.config())[0][0]
    features = episode.features[:1].float()
    text, mask = episode.text_tokens[None].float(), episode.text_mask[None]
    generator = torch.Generator().manual_seed(0)
    timings = []
    with single_thread():
        for i in range(warmup + repeats):
            decision = eva.act(features, text, mask, steps=cell.steps, mode=cell.mode, generator=generator)
            if i >= warmup:
                timings.append(decision.timings_ms)
    return {
        "median_ms": {phase: statistics.median(t[phase] for t in timings) for phase in PHASES},
        "repeats": repeats,
        "warmup": warmup,
        "batch": 1,
        "threads": 1,
        "hardware": hardware(),
        "what": "Eva.act (model only: current, proposal, imagination, refinement; no image encoding), eager float32",
    }


def _success(result: dict[str, Any]) -> dict[str, Any]:
    return {
        "overall": result["overall"]["success"],
        "per_task": {task: row["success"] for task, row in result["per_task"].items()},
        "median_latency_ms": result["overall"]["median_latency_ms"],
    }


def run_table(
    run: RunDir, spec: TableSpec, settings: EvalSettings, steps: int | None, timing_repeats: int
) -> dict[str, Any]:
    """Train what is missing, evaluate every cell, compare each with the reference row."""
    from eva_lab.eval.cli import compare

    rows, files = [], {}
    for cell in spec.cells:
        sidecar = ensure_trained(run, cell, steps)
        path, result = evaluate_cell(run, cell, sidecar, settings)
        files[cell.label] = path
        row = {
            "label": cell.label,
            "checkpoint": cell.checkpoint,
            "mode": cell.mode,
            "steps": result["settings"]["steps"],
            "columns": cell.columns,
            "eval_file": str(path.relative_to(run.root)),
            "training_steps": sidecar["metadata"]["steps"],
            "success": _success(result),
        }
        if spec.timing:
            row["timing"] = decision_timing(run, cell, repeats=timing_repeats)
        rows.append(row)
    reference = files[spec.reference]
    for row in rows:
        if row["label"] != spec.reference:
            paired = compare(reference, files[row["label"]])
            row["vs_reference"] = {"overall": paired["overall"], "per_task": paired["per_task"]}
    return {
        "title": spec.title,
        "columns": list(spec.columns),
        "reference": spec.reference,
        "note": spec.note,
        "rows": rows,
        "settings": {
            **asdict(settings),
            "training_steps": steps,
            "seeds": "episode i of every task starts from EVAL_SEED_OFFSET + i; same flow noise per decision in every cell",
        },
    }


@dataclass
class AblationResult:
    tables: dict[str, Any]
    settings: dict[str, Any]
    provenance: dict[str, Any]


def run_probe(
    run_dir: Path,
    tables: Sequence[str] = TABLES,
    settings: EvalSettings = EvalSettings(),
    steps: int | None = None,
    timing_repeats: int = 30,
) -> tuple[AblationResult, Path]:
    """Build the requested tables of ``run_dir`` into ``probes/ablate.json`` (other tables already there are kept)."""
    unknown = [t for t in tables if t not in TABLES]
    if unknown or not tables:
        raise ValueError(f"unknown or no ablation table(s) {unknown or list(tables)}; expected some of {list(TABLES)}")
    run, config = open_run(run_dir)
    specs = table_specs(config)
    existing = result_path(run, "ablate")
    done = json.loads(existing.read_text()).get("tables", {}) if existing.is_file() else {}
    from eva_lab.model.checkpoint import is_valid_checkpoint, read_sidecar

    sidecars = {
        name: read_sidecar(run.checkpoint(name))
        for name in ("stage1", "stage2", "stage3")
        if is_valid_checkpoint(run.checkpoint(name))
    }
    result = AblationResult(tables=dict(done), settings={}, provenance={})
    path = existing
    for name in tables:
        result.tables[name] = run_table(run, specs[name], settings, steps, timing_repeats)
        result.settings = {**asdict(settings), "training_steps": steps, "tables": sorted(result.tables)}
        result.provenance = provenance(run, config, sidecars, config.train.seed)
        path = write_result(run, "ablate", result)
    return result, path
