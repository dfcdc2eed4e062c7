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

The tables are data (:func:`table_specs`: rows of label, checkpoint, mode, steps, imagination
world model and column values). Variant checkpoints are trained through the training library
(``eva_lab.train.pipeline.train_checkpoint``, as ``eva-lab train`` does; a finished checkpoint
is reused) for ``steps`` steps -- by default as many as the main checkpoint of the same stage
had, so the comparison is like for like. Every cell is evaluated through the evaluation library
(``eva_lab.eval.evaluate.run_evaluation``) on the same seeded starts of the chosen split; its
result file in ``runs/NAME/eval/`` is reused when present, so an interrupted run resumes. Each
cell records n, its rate and Wilson interval, and the paired comparison (same starts, same flow
noise; ``eva_lab.eval.compare``) with the table's reference row. ``probes/ablate.json`` is
rewritten after every table (docs/architecture.md, "Measurement rules").

Each step has one implementation here -- :func:`ensure_trained` (with :func:`variant_steps`),
:func:`evaluate_cell`, :func:`decision_timing`, :func:`build_table` and :func:`write_tables` --
which :func:`run_table` (``eva-lab probe ablate``) chains cell by cell and ``probes.study``
(``eva-lab study``) schedules as resumable units of work with a budget and an ETA.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from eva_lab.config import EvaConfig
from eva_lab.envs import SPLITS
from eva_lab.eval.compare import compare
from eva_lab.eval.evaluate import EvalRequest, EvalResult, check_request, run_evaluation
from eva_lab.model.checkpoint import require_checkpoint, valid_sidecar
from eva_lab.run import RunDir
from eva_lab.validate import choice, device, optional_positive_int, positive_int
from probes.common import evaluation_episodes, hardware, open_run, provenance, stored_record, write_result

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


Row = tuple[Any, ...]
"""A table row as data: ``(label, checkpoint, mode, steps, imagine_with, *column values)``."""

STEP_COUNTS = (0, 1, 3, 5)
"""Proposal denoising steps of the ``steps`` table."""

BRANCH_ROWS: tuple[Row, ...] = (
    ("Stage 2 (no refiner)", "stage2", "proposal", None, "", TICK, DASH, DASH),
    ("Stage 3", "stage3", "refined", None, "", TICK, TICK, TICK),
    ("w/o imagined future", "stage3-no-future", "refined", None, "", TICK, DASH, TICK),
    ("w/o action proposal", "stage3-no-proposal", "refined", None, "", TICK, TICK, DASH),
)


def _cells(columns: tuple[str, ...], rows: Sequence[Row]) -> tuple[Cell, ...]:
    return tuple(
        Cell(label, checkpoint, mode, steps, dict(zip(columns, values, strict=True)), imagine_with)
        for label, checkpoint, mode, steps, imagine_with, *values in rows
    )


def _table(title: str, columns: tuple[str, ...], rows: Sequence[Row], reference: str, **options: Any) -> TableSpec:
    return TableSpec(title, columns, _cells(columns, rows), reference, **options)


def _wm_source_rows(s: int) -> list[Row]:
    """The main refiner with its own budget ``s`` and with one step, imagining with each world model."""
    co_trained, stage1 = "Stage 2 co-trained", "Stage 1"
    return [
        (f"Original {s}-step proposal", "stage3", "refined", s, "", co_trained, str(s)),
        ("One-step proposal mismatch", "stage3", "refined", 1, "", co_trained, "1"),
        (f"{s}-step proposal with Stage 1 WM", "stage3", "refined", s, "stage1", stage1, str(s)),
        ("One-step proposal with Stage 1 WM", "stage3", "refined", 1, "stage1", stage1, "1"),
    ]


def table_specs(config: EvaConfig) -> dict[str, TableSpec]:
    """The four tables for a run whose main proposal budget is ``config.policy.euler_steps``."""
    s = config.policy.euler_steps
    steps_rows = [(f"S = {n}", f"stage3-steps-{n}+wm-stage1", "refined", n, "", str(n)) for n in STEP_COUNTS]
    representation_rows = [
        (
            "Raw frozen encoder features",
            "stage2-raw-features",
            "proposal",
            None,
            "",
            f"{config.vision.encoder} features",
        ),
        ("Stage 1 c_t (frozen)", "stage2-wm-frozen", "proposal", None, "", "Stage 1 c_t, WM frozen"),
        ("Stage 2 co-trained c_t", "stage2", "proposal", None, "", "co-trained c_t"),
    ]
    return {
        "branches": _table(
            "Stage 3 input-branch ablation",
            ("Current", "Future", "Proposal"),
            BRANCH_ROWS,
            "Stage 3",
            note="w/o action proposal still imagines the future of the frozen Stage 2 proposal, "
            "but withholds the proposal from the refiner",
        ),
        "steps": _table(
            "Proposal denoising steps (Stage 3 trained and evaluated with S steps, Stage 1 WM imagination)",
            ("Steps",),
            steps_rows,
            f"S = {s}" if s in STEP_COUNTS else f"S = {STEP_COUNTS[-1]}",
            timing=True,
            note="S = 0 executes a refinement of the initial noise (the random-proposal control)",
        ),
        "wm_source": _table(
            f"World-model source and proposal-budget mismatch (refiner trained with S = {s})",
            ("Imagination WM", "Inference steps"),
            _wm_source_rows(s),
            f"Original {s}-step proposal",
            note="the same Stage 3 refiner throughout; the Stage 1 WM rows swap the imagination world model "
            "at inference, as the paper does",
        ),
        "representation": _table(
            "Stage 2 policy with current-representation variants",
            ("Current representation",),
            representation_rows,
            "Stage 2 co-trained c_t",
        ),
    }


TABLES: tuple[str, ...] = ("branches", "steps", "wm_source", "representation")


@dataclass(frozen=True)
class EvalSettings:
    """What every cell's evaluation shares (the ``eva-lab eval`` flags).

    ``split`` picks the seeded starts (``test``, or ``validation`` for choosing settings without
    looking at the test starts); a validation table's cells land in ``*_validation.json``.
    """

    episodes_per_task: int = 20
    execute: int = 8
    max_steps: int | None = None
    workers: int = 1
    device: str = "cpu"
    split: str = "test"

    def __post_init__(self) -> None:
        for name in ("episodes_per_task", "execute", "workers"):
            positive_int(name, getattr(self, name))
        optional_positive_int("max_steps", self.max_steps, "the environment's limit")
        choice("split", self.split, SPLITS)
        device("device", self.device)

    def to_dict(self) -> dict[str, Any]:
        """The settings as recorded in ``ablate.json``; ``split`` only when it is not the default ``test``."""
        data = asdict(self)
        if self.split == "test":
            del data["split"]
        return data

    def request(self, cell: Cell, steps: int) -> EvalRequest:
        """The evaluation of ``cell`` with ``steps`` Euler steps under these settings."""
        return EvalRequest(
            checkpoint=cell.checkpoint,
            mode=cell.mode,
            episodes_per_task=self.episodes_per_task,
            execute=self.execute,
            steps=steps,
            max_steps=self.max_steps,
            workers=self.workers,
            device=self.device,
            imagine_with=cell.imagine_with,
            split=self.split,
        )


def checkpoint_sidecar(run: RunDir, name: str) -> dict[str, Any]:
    """The verified sidecar of checkpoint ``name``; a ``ValueError`` saying which ``eva-lab train`` makes it."""
    stage = name[len("stage")]
    hint = (
        f"the ablations start from checkpoint {name!r}; train it first "
        f"(`eva-lab train --run {run.root} --stage {stage}`)"
    )
    return require_checkpoint(run.checkpoint(name), hint)


def scaled_steps(main_steps: int, fraction: float) -> int:
    """``fraction`` of a main checkpoint's training steps, rounded, at least one."""
    return max(1, round(fraction * main_steps))


def variant_steps(run: RunDir, cell: Cell, steps: int | None = None, fraction: float = 1.0) -> int | None:
    """Training steps of the cell's variant: ``steps``, else ``fraction`` x its stage's main checkpoint (>= 1).

    ``None`` for a main checkpoint (``stage2``, ``stage3``), which the ablations use as trained and
    never retrain. The same factor for every variant keeps a shortened study like for like.
    """
    if not cell.variant:
        return None
    if steps is not None:
        return steps
    return scaled_steps(int(checkpoint_sidecar(run, f"stage{cell.stage}")["metadata"]["steps"]), fraction)


def ensure_trained(run: RunDir, cell: Cell, steps: int | None) -> dict[str, Any]:
    """The sidecar of the cell's checkpoint, training the variant first when it is missing or unfinished.

    ``steps`` as for :func:`variant_steps` (``None``: as many as the main checkpoint of its stage).
    """
    from eva_lab.train.pipeline import train_checkpoint

    budget = variant_steps(run, cell, steps)
    if budget is not None:
        train_checkpoint(run.root, stage=cell.stage, variant=cell.variant, steps=budget, replace=True)
    return checkpoint_sidecar(run, cell.checkpoint)


def evaluate_cell(run: RunDir, cell: Cell, sidecar: dict[str, Any], settings: EvalSettings) -> EvalResult:
    """Evaluate a cell through the evaluation library (an up-to-date result on disk is reused)."""
    steps = cell.steps if cell.steps is not None else EvaConfig.from_dict(sidecar["config"]).policy.euler_steps
    return run_evaluation(run, settings.request(cell, steps))


@torch.no_grad()
def decision_timing(run: RunDir, cell: Cell, repeats: int = 30, warmup: int = 5) -> dict[str, Any]:
    """Median wall time per phase of ``Eva.act`` on one evaluation frame, batch 1, one torch thread.

    The result names the timed checkpoint's ``checkpoint_id``, so a stored timing is known to be of this save.
    """
    from eva_lab.eval.rollout import single_thread
    from eva_lab.model.eva import PHASES
    from eva_lab.train.load import load_eva

    eva, sidecar = load_eva(run.root, cell.checkpoint, imagine_with=cell.imagine_with)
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
        "checkpoint_id": sidecar.get("checkpoint_id"),
        "what": "Eva.act (model only: current, proposal, imagination, refinement; no image encoding), eager float32",
    }


def _success(result: dict[str, Any]) -> dict[str, Any]:
    return {
        "overall": result["overall"]["success"],
        "per_task": {task: row["success"] for task, row in result["per_task"].items()},
        "median_latency_ms": result["overall"]["median_latency_ms"],
    }


@dataclass(frozen=True)
class CellResult:
    """What one cell contributes to its table: its checkpoint's sidecar, its evaluation, its timing (or None)."""

    cell: Cell
    sidecar: dict[str, Any]
    evaluation: EvalResult
    timing: dict[str, Any] | None = None


def _row(run: RunDir, result: CellResult) -> dict[str, Any]:
    cell, evaluation = result.cell, result.evaluation
    row = {
        "label": cell.label,
        "checkpoint": cell.checkpoint,
        "mode": cell.mode,
        "steps": evaluation.settings["steps"],
        "columns": cell.columns,
        "eval_file": str(evaluation.path.relative_to(run.root)),
        "training_steps": result.sidecar["metadata"]["steps"],
        "success": _success(evaluation.data),
    }
    if result.timing is not None:
        row["timing"] = result.timing
    return row


def _seeds(split: str) -> str:
    offset = "EVAL_SEED_OFFSET" if split == "test" else "VALIDATION_SEED_OFFSET"
    return f"episode i of every task starts from {offset} + i; same flow noise per decision in every cell"


def build_table(
    run: RunDir, spec: TableSpec, settings: EvalSettings, results: Sequence[CellResult], training: dict[str, Any]
) -> dict[str, Any]:
    """The table of ``spec`` from its cells' results, each row compared (paired) with the reference row.

    ``training`` says how the variants were trained (recorded in the table's settings).
    """
    rows = [_row(run, result) for result in results]
    files = {result.cell.label: result.evaluation.path for result in results}
    reference = files[spec.reference]
    for row in rows:
        if row["label"] != spec.reference:
            paired = compare(reference, files[row["label"]]).to_dict()
            row["vs_reference"] = {"overall": paired["overall"], "per_task": paired["per_task"]}
    return {
        "title": spec.title,
        "columns": list(spec.columns),
        "reference": spec.reference,
        "note": spec.note,
        "rows": rows,
        "settings": {**settings.to_dict(), **training, "seeds": _seeds(settings.split)},
    }


def run_table(
    run: RunDir, spec: TableSpec, settings: EvalSettings, steps: int | None, timing_repeats: int
) -> dict[str, Any]:
    """Train what is missing, evaluate every cell (and time it, for a timed table), compare each with the reference."""
    results = []
    for cell in spec.cells:
        sidecar = ensure_trained(run, cell, steps)
        evaluation = evaluate_cell(run, cell, sidecar, settings)
        timing = decision_timing(run, cell, repeats=timing_repeats) if spec.timing else None
        results.append(CellResult(cell, sidecar, evaluation, timing))
    return build_table(run, spec, settings, results, {"training_steps": steps})


@dataclass
class AblationResult:
    tables: dict[str, Any]
    settings: dict[str, Any]
    provenance: dict[str, Any]


def stored_tables(run: RunDir) -> dict[str, Any]:
    """The tables already in ``probes/ablate.json`` (none if it is absent); a ``ValueError`` naming it if it is broken.

    The file is refused rather than replaced, so no finished table is lost unasked; deleting it
    costs little, since every cell's evaluation in ``eval/`` and every trained variant is reused.
    """
    rerun = f"`eva-lab probe ablate --run {run.root}` (evaluations in eval/ are reused)"
    return stored_record(run, "ablate", "tables", "an ablation result", rerun).get("tables", {})


def check_arguments(
    run: RunDir, tables: Sequence[str], settings: EvalSettings, steps: int | None, timing_repeats: int
) -> None:
    """Every argument and what the cells' evaluations ask of the run, before anything is trained."""
    unknown = [t for t in tables if t not in TABLES]
    if isinstance(tables, str) or unknown or not tables:
        raise ValueError(f"unknown or no ablation table(s) {unknown or list(tables)}; expected some of {list(TABLES)}")
    if not isinstance(settings, EvalSettings):
        raise ValueError(f"settings must be an EvalSettings, got {type(settings).__name__}")
    optional_positive_int("steps", steps, "as many as the main checkpoint of its stage")
    positive_int("timing_repeats", timing_repeats)
    check_request(run, settings.request(Cell("check", "stage3", "proposal"), steps=None))


MAIN_CHECKPOINTS = ("stage1", "stage2", "stage3")


def write_tables(
    run: RunDir, config: EvaConfig, tables: dict[str, Any], settings: dict[str, Any]
) -> tuple[AblationResult, Path]:
    """Write ``tables`` into ``probes/ablate.json`` atomically, over the tables already there (kept otherwise).

    ``settings`` are those the new tables share; the provenance names the main checkpoints.
    """
    result = AblationResult(tables={**stored_tables(run), **tables}, settings={}, provenance={})
    sidecars = {name: valid_sidecar(run.checkpoint(name)) for name in MAIN_CHECKPOINTS}
    sidecars = {name: sidecar for name, sidecar in sidecars.items() if sidecar is not None}
    result.settings = {**settings, "tables": sorted(result.tables)}
    result.provenance = provenance(run, config, sidecars, config.train.seed)
    return result, write_result(run, "ablate", result)


def run_probe(
    run_dir: Path,
    tables: Sequence[str] = TABLES,
    settings: EvalSettings = EvalSettings(),
    steps: int | None = None,
    timing_repeats: int = 30,
) -> tuple[AblationResult, Path]:
    """Build the requested tables of ``run_dir`` into ``probes/ablate.json`` (other tables already there are kept).

    ``probes/ablate.json`` is rewritten after every table, so an interruption loses at most the table in progress.
    """
    run, config = open_run(run_dir)
    check_arguments(run, tables, settings, steps, timing_repeats)
    specs = table_specs(config)
    stored_tables(run)  # a broken result is refused before anything is trained
    for name in tables:
        table = run_table(run, specs[name], settings, steps, timing_repeats)
        result, path = write_tables(run, config, {name: table}, {**settings.to_dict(), "training_steps": steps})
    return result, path
