"""Paired comparison of two evaluation results, start by start (docs/architecture.md, "Measurement rules").

Two evaluations of the same tasks on the same seeded starts (e.g. the Stage 2 proposal and the
Stage 3 refinement) are matched episode by episode on ``(task, seed)``; :func:`compare` returns
the paired counts, both Wilson rates, the interval of the paired difference and the
exact McNemar p-value per task and overall (``eva_lab.stats.paired.paired_comparison``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eva_lab.eval.results import RESULT_SETTINGS, load_result
from eva_lab.stats.paired import PairedComparison, paired_comparison

SIDE_SETTINGS = RESULT_SETTINGS
"""The settings of each side that a comparison records next to its file."""


def load_evaluation(path: str | Path) -> dict[str, Any]:
    """An evaluation result file; a ``ValueError`` naming the file if it is missing, not JSON or not a result."""
    return load_result(Path(path))


@dataclass(frozen=True)
class EvalComparison:
    """A against B on their shared starts: per task (in A's order) and overall.

    ``a`` and ``b`` name each side (``file`` and :data:`SIDE_SETTINGS`); ``unpaired`` counts the
    episodes present in only one of the two files (they are left out).
    """

    a: dict[str, Any]
    b: dict[str, Any]
    unpaired: int
    per_task: dict[str, PairedComparison]
    overall: PairedComparison

    def to_dict(self) -> dict[str, Any]:
        return {
            "a": self.a,
            "b": self.b,
            "unpaired": self.unpaired,
            "per_task": {task: paired.to_dict() for task, paired in self.per_task.items()},
            "overall": self.overall.to_dict(),
        }


def _side(path: str | Path, data: dict[str, Any]) -> dict[str, Any]:
    """The file and its settings; ``perturbation`` / ``future`` too for an intervened one (plain: as before)."""
    side = {"file": str(path), **{key: data["settings"][key] for key in SIDE_SETTINGS}}
    for option in ("perturbation", "future"):
        if data["settings"].get(option):
            side[option] = data["settings"][option]
    return side


def paired_outcomes(
    a: dict[str, Any], b: dict[str, Any], a_name: str | Path = "A", b_name: str | Path = "B"
) -> tuple[dict[tuple[str, int], int], dict[tuple[str, int], int], list[tuple[str, int]]]:
    """Both results' outcomes by (task, seed) and their shared starts in A's order; ``ValueError`` if none."""
    outcomes_a = {(e["task"], e["seed"]): int(e["success"]) for e in a["episodes"]}
    outcomes_b = {(e["task"], e["seed"]): int(e["success"]) for e in b["episodes"]}
    shared = [key for key in outcomes_a if key in outcomes_b]
    if not shared:
        raise ValueError(
            f"{a_name} and {b_name} share no (task, seed) episode; evaluate both on the same tasks and seeds"
        )
    return outcomes_a, outcomes_b, shared


def compare(a_json: str | Path, b_json: str | Path) -> EvalComparison:
    """Paired comparison of two evaluations (A = e.g. Stage 2 proposal, B = Stage 3 refined).

    Episodes are matched by (task, seed); per task and overall the result holds both-solved,
    only-A, only-B and neither counts, both Wilson rates, the paired difference B - A with a
    interval (:func:`eva_lab.stats.paired.paired_difference_bounds`), and the exact McNemar p-value.
    """
    a, b = load_evaluation(a_json), load_evaluation(b_json)
    outcomes_a, outcomes_b, shared = paired_outcomes(a, b, a_json, b_json)
    tasks = list(dict.fromkeys(task for task, _ in shared))

    def paired(keys: list[tuple[str, int]]) -> PairedComparison:
        return paired_comparison([outcomes_a[k] for k in keys], [outcomes_b[k] for k in keys])

    return EvalComparison(
        a=_side(a_json, a),
        b=_side(b_json, b),
        unpaired=len(outcomes_a) + len(outcomes_b) - 2 * len(shared),
        per_task={task: paired([k for k in shared if k[0] == task]) for task in tasks},
        overall=paired(shared),
    )
