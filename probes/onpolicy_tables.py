"""The on-policy study's tables, as numbers, from its units' results.

(a) success and refinement size of the on-policy fine-tune (:func:`success_table`), (b) the exposure
gap of the offline and the on-policy refiner (:func:`exposure_table`), (c) training future x
test-time future (:func:`grid_table`) and (d) the world model on visited states
(:func:`world_model_table`); :func:`build_tables` makes every table whose units have all finished.
``reports.onpolicy`` formats them with their readings.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from eva_lab.run import RunDir
from probes.onpolicy_plan import (
    CONTROL,
    FUTURE_MIX,
    FUTURE_TRUE,
    GROUND,
    OFFLINE,
    ONPOLICY,
    WM_REFINER,
    WORLD_MODEL,
    eval_id,
    exposure_id,
)

SUCCESS_ROWS = (("Stage 2 proposal", OFFLINE, "proposal"), ("Stage 3 (offline refiner)", OFFLINE, "refined"),
                ("Stage 3 fine-tuned on its own data (control)", CONTROL, "refined"),
                ("Stage 3 fine-tuned with on-policy data", ONPOLICY, "refined"))  # fmt: skip
"""Table (a): label, checkpoint, mode."""

EXPOSURE_ROWS = (("Stage 3 (offline refiner)", OFFLINE), ("Stage 3 fine-tuned with on-policy data", ONPOLICY))
"""Table (b): label, checkpoint."""

GRID_ROWS = (("imagined (the control)", CONTROL), ("true", FUTURE_TRUE), ("mix", FUTURE_MIX))
"""Table (c): the future the fine-tune trained on and its checkpoint; the columns are the test-time futures."""

TEST_FUTURES = ("imagined", "oracle")
"""Table (c)'s columns: the future the refiner reads at test time."""

WM_ROWS = (
    ("before", "Stage 2 co-trained WM (Stage 3's own)", OFFLINE, ""),
    ("after", "stage1-onpolicy WM swapped in, same states", OFFLINE, WORLD_MODEL),
    ("difference", "paired difference (swapped - own)", OFFLINE, WORLD_MODEL),
    ("retrained", "stage1-onpolicy WM, refiner fine-tuned with it (its own visited states)", WM_REFINER, ""),
)
"""Table (d): each row's kind, label, checkpoint and the world model it imagines with (empty: its own)."""


def eval_cell(run: RunDir, file: str, against: dict[str, str]) -> dict[str, Any]:
    """One evaluation as a table cell: its file, success (Wilson), mean refinement size with a bootstrap interval
    over episodes, and the paired difference (McNemar, bootstrap; :func:`eva_lab.eval.compare.compare`) against
    each of ``against`` (name -> file; the file itself is left out)."""
    from eva_lab.eval.compare import compare
    from eva_lab.eval.evaluate import load_result
    from probes.verify import episode_bootstrap

    data = load_result(run.root / file)
    cell = {
        "file": file,
        "success": data["overall"]["success"],
        "refinement": episode_bootstrap([e.get("refinement", []) for e in data["episodes"]]),
        "vs": {},
    }
    for name, other in against.items():
        if other != file:
            cell["vs"][name] = compare(run.root / other, run.root / file).to_dict()["overall"]
    return cell


def _files(results: dict[str, dict[str, Any] | None], ids: Sequence[str]) -> list[str] | None:
    """The eval files of ``ids``, or None while any of them has no result."""
    files = [(results.get(uid) or {}).get("file") for uid in ids]
    return None if any(f is None for f in files) else files


def success_table(run: RunDir, results: dict[str, dict[str, Any] | None]) -> dict[str, Any] | None:
    """Table (a): per row and split, success and refinement size, paired against Stage 3, the proposal and the
    control."""
    splits = {}
    for split in ("test", "validation"):
        files = _files(results, [eval_id(c, m, split) for _, c, m in SUCCESS_ROWS])
        if files is not None:
            against = {"stage3": files[1], "proposal": files[0], "control": files[2]}
            splits[split] = [eval_cell(run, f, against) for f in files]
    if "test" not in splits:
        return None
    rows = [{"label": label, "checkpoint": c, "mode": m} for label, c, m in SUCCESS_ROWS]
    for split, cells in splits.items():
        for row, cell in zip(rows, cells):
            row[split] = cell
    return {"rows": rows, "splits": list(splits)}


def _exposure_all(result: dict[str, Any]) -> dict[str, Any]:
    """The ``all`` row of an exposure result, with its settings' scale."""
    row = result["rows"][-1]
    settings = result["settings"]
    scale = {k: settings.get(k) for k in ("decisions", "visited", "frames", "moved_threshold_m", "imagine_with")}
    return {k: row[k] for k in ("demonstration", "visited", "gap")} | {"scale": scale}


def exposure_table(results: dict[str, dict[str, Any] | None]) -> dict[str, Any] | None:
    """Table (b): the exposure gap (``all`` row) of the offline and the on-policy refiner."""
    found = [results.get(exposure_id(c)) for _, c in EXPOSURE_ROWS]
    if any(r is None for r in found):
        return None
    return {
        "rows": [{"label": label, "checkpoint": c} | _exposure_all(r) for (label, c), r in zip(EXPOSURE_ROWS, found)]
    }


def grid_table(
    run: RunDir, results: dict[str, dict[str, Any] | None], grounded: dict[str, Any] | None
) -> dict[str, Any] | None:
    """Table (c): train future x test future, each cell paired with Stage 3 imagining (the paper), the control
    imagining and the proposal, an oracle cell also with the same refiner imagining (``imagined``); ``cost`` is the
    grounded futures' record."""
    ids = [eval_id(c, "refined", "test", future=f) for _, c in GRID_ROWS for f in TEST_FUTURES]
    files = _files(results, [eval_id(OFFLINE, "proposal", "test"), eval_id(OFFLINE, "refined", "test"), *ids])
    if files is None:
        return None
    against = {"stage3": files[1], "proposal": files[0], "control": files[2]}
    rows = []
    for i, (label, checkpoint) in enumerate(GRID_ROWS):
        imagined, oracle = files[2 + 2 * i : 4 + 2 * i]
        cells = {
            "imagined": eval_cell(run, imagined, against),
            "oracle": eval_cell(run, oracle, against | {"imagined": imagined}),
        }
        rows.append({"label": label, "checkpoint": checkpoint, "cells": cells})
    return {"rows": rows, "cost": grounded}


def world_model_table(run: RunDir, results: dict[str, dict[str, Any] | None]) -> dict[str, Any] | None:
    """Table (d): the world model on visited states, rows of :data:`WM_ROWS`.

    ``before``, ``after`` and ``difference`` come from the paired exposure unit (the offline Stage 3's
    visited states decided with its own world model, then again with ``stage1-onpolicy`` imagining;
    :mod:`probes.exposure`): imagination error, copy-current and refinement gain, all / moved / still, on
    exactly the same states; ``retrained`` is ``stage3-wm-onpolicy``'s exposure on the states it visits.
    ``success``: the closed-loop evaluation of each configuration (the swap's is Stage 3 imagining with
    the on-policy world model), paired with the proposal, Stage 3 and the control; the difference row's
    ``paired_success`` is the swap against Stage 3.
    """
    paired, retrained = results.get(exposure_id(OFFLINE, WORLD_MODEL)), results.get(exposure_id(WM_REFINER))
    ids = [eval_id(OFFLINE, "refined", "test", imagine_with=wm) for wm in ("", WORLD_MODEL)]
    ids += [eval_id(c, "refined", "test") for c in (CONTROL, WM_REFINER)]
    files = _files(results, [eval_id(OFFLINE, "proposal", "test"), *ids])
    if files is None or retrained is None or (paired or {}).get("paired") is None:
        return None
    against = {"stage3": files[1], "proposal": files[0], "control": files[3]}
    own, swapped, wm = (eval_cell(run, file, against) for file in (files[1], files[2], files[4]))
    comparison = paired["paired"]["rows"][-1]["visited"]
    visited = {"before": _exposure_all(paired)["visited"], "after": comparison["after"],
               "difference": comparison["difference"], "retrained": _exposure_all(retrained)["visited"]}  # fmt: skip
    success = {"before": own, "after": swapped, "difference": None, "retrained": wm}
    rows = [
        {"kind": kind, "label": label, "checkpoint": checkpoint, "imagine_with": imagine_with,
         "visited": visited[kind], "success": success[kind]}
        for kind, label, checkpoint, imagine_with in WM_ROWS
    ]  # fmt: skip
    rows[2]["paired_success"] = swapped["vs"]["stage3"]
    return {"rows": rows, "scale": _exposure_all(paired)["scale"], "retrained_scale": _exposure_all(retrained)["scale"]}


PART_OF_TABLE = {"success": "onpolicy", "exposure": "onpolicy", "grid": "grounded", "world_model": "world_model"}
"""The part whose units each table needs (the last of them, for a table that reads several)."""


def build_tables(run: RunDir, results: dict[str, dict[str, Any] | None]) -> dict[str, Any]:
    """Every table whose units have all finished (``results``: unit id -> result), by name."""
    tables = {
        "success": success_table(run, results),
        "exposure": exposure_table(results),
        "grid": grid_table(run, results, results.get(GROUND)),
        "world_model": world_model_table(run, results),
    }
    return {name: table for name, table in tables.items() if table is not None}
