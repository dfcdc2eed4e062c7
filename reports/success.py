"""The report's closed-loop success section: Stage 2 proposal vs Stage 3 refinement, paired (paper Sec. 4.3).

:func:`success_pair` picks the largest pair of evaluations of the same seeded starts in ``eval/``
(the Stage 3 checkpoint refined against its own proposal, or the Stage 2 checkpoint); the table has a
row per task and overall with both success rates [95% Wilson interval], the paired difference
(exact McNemar p) and the discordant pairs, and its reading names the tasks where the difference is
distinguishable with the exact p Holm-adjusted over the tasks.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from eva_lab.eval.compare import compare
from eva_lab.eval.evaluate import load_result
from eva_lab.model.checkpoint import valid_sidecar
from eva_lab.run import RunDir
from eva_lab.stats.multiplicity import holm_family
from eva_lab.stats.paired import PAIRED
from reports.blocks import (
    Heading,
    Missing,
    Paragraph,
    Report,
    TableBlock,
    found,
    made_by,
    mde_text,
    n_text,
    paired_cell,
    points_text,
    rate_cell,
)
from reports.inputs import _eval_results, reading


def success_pair(run: RunDir) -> tuple[Path, Path] | None:
    """(Stage 2 proposal, Stage 3 refined) evaluations with the same settings, the largest first.

    The proposal side is the ``stage3`` checkpoint in proposal mode (its policy is the frozen
    Stage 2 policy) or the ``stage2`` checkpoint; both are paired start by start with Stage 3,
    so both sides must come from the same split of seeded starts. Perturbed evaluations
    (``eva-lab eval --perturb``) belong to the robustness section and those with a substituted future
    (``--future``) to the Verify-step section, never to this one.
    """
    results = _eval_results(run)
    same = ("steps", "execute", "rounds", "max_steps", "tasks", "episodes_per_task", "env_resolution")
    pairs = []
    for ref_path, ref in results:
        s = ref["settings"]
        intervened = "perturbation" in s or "future" in s
        if s["checkpoint"] != "stage3" or s["mode"] != "refined" or s["rounds"] != 1 or intervened:
            continue
        for prop_path, prop in results:
            p = prop["settings"]
            if not (p["mode"] == "proposal" and p["checkpoint"] in ("stage3", "stage2")) or "perturbation" in p:
                continue
            if all(p[k] == s[k] for k in same) and p.get("split", "test") == s.get("split", "test"):
                pairs.append(
                    (s["episodes_per_task"] * len(s["tasks"]), p["checkpoint"] == "stage3", prop_path, ref_path)
                )
    if not pairs:
        return None
    _, _, proposal, refined = max(pairs, key=lambda x: (x[0], x[1]))
    return proposal, refined


def _checkpoint_id(run: RunDir, name: str) -> str | None:
    sidecar = valid_sidecar(run.checkpoint(name))
    return None if sidecar is None else sidecar.get("checkpoint_id")


SUCCESS_HEADERS = ["task", "Stage 2 proposal", "Stage 3 refined", "change (points)", "both/only 2/only 3/neither"]


def _success_rows(proposal: dict[str, Any], refined: dict[str, Any], paired: dict[str, Any]) -> list[list[str]]:
    rows = []
    for task in [*refined["per_task"], "overall"]:
        a = proposal["overall"] if task == "overall" else proposal["per_task"][task]
        b = refined["overall"] if task == "overall" else refined["per_task"][task]
        c = paired["overall"] if task == "overall" else paired["per_task"][task]
        counts = f"{c['both']}/{c['only_a']}/{c['only_b']}/{c['neither']}"
        rows.append([task, rate_cell(a["success"]), rate_cell(b["success"]), paired_cell(c), counts])
    return rows


def _success_caption(files: tuple[Path, Path], refined: dict[str, Any], paired: dict[str, Any]) -> str:
    s, prov = refined["settings"], refined["provenance"]
    provenance = {
        "run": refined["run"],
        "config": prov["config"],
        "vision_encoder": prov["vision_encoder"],
        "commit": prov.get("model_commit"),
    }
    return (
        "Success in percent (successes/n) [95% Wilson interval]; change = Stage 3 - Stage 2 in points "
        f"[paired 95% interval: {PAIRED}], exact McNemar p; pairs solved by both / only Stage 2 / only Stage 3 / "
        "neither. "
        f"S={s['steps']} Euler steps, K={s['execute']} executed actions"
        + (f", time limit {s['max_steps']}" if s["max_steps"] else "")
        + f". Files: eval/{files[0].name}, eval/{files[1].name}. "
        + mde_text([paired["overall"]])
        + " "
        + made_by(provenance, f"n = {paired['overall']['n']} paired episodes", prov["seeds"])
    )


def success_reading(paired: dict[str, Any]) -> str:
    """Stage 3 - Stage 2 overall (points, interval, McNemar p, discordant pairs) and the tasks it is clear in.

    ``paired`` is ``compare(stage 2 proposal, stage 3 refined).to_dict()``; the tasks are a family: a task is
    named only where its exact p, Holm-adjusted over the tasks, is below 0.05; the others are counted as not
    distinguishable at their n.
    """
    overall = paired["overall"]
    line = (
        f"Stage 3 - Stage 2 overall {points_text(overall, 'McNemar p')} "
        f"({overall['only_a']} pairs solved only by Stage 2, {overall['only_b']} only by Stage 3), "
        + ("distinguishable" if found(overall, None) else f"not distinguishable at n = {overall['n']}")
    )
    tasks = list(paired["per_task"].items())
    adjusted = holm_family([c for _, c in tasks])
    clear = [f"{task} {points_text(c, p_holm=q)}" for (task, c), q in zip(tasks, adjusted) if found(c, q)]
    rest = [c["n"] for (_, c), q in zip(tasks, adjusted) if not found(c, q)]
    family = f" (exact p Holm-adjusted over {len(tasks)} tasks)" if len(tasks) > 1 else ""
    if clear:
        line += f"; per task{family}, distinguishable for " + ", ".join(clear)
    if rest:
        others = "the other" if clear else "every one of the"
        line += f"; {others} {len(rest)} task(s) not distinguishable at {n_text(rest)}" + ("" if clear else family)
    return line + "."


def _stale_note(report: Report, results: dict[Path, dict[str, Any]]) -> None:
    """Say which evaluations were made with an earlier save of their checkpoint."""
    stale = [
        f"eval/{path.name}"
        for path, data in results.items()
        if data["settings"].get("checkpoint_id") != _checkpoint_id(report.run, data["settings"]["checkpoint"])
    ]
    if stale:
        report.add(
            Paragraph(
                f"Stale: {', '.join(stale)} evaluated an earlier save of the checkpoint (it was retrained since); "
                "rerun `eva-lab eval` to refresh."
            )
        )


def success_section(report: Report) -> None:
    report.add(Heading("Closed-loop success: Stage 2 proposal vs Stage 3 refinement"))
    pair = success_pair(report.run)
    if pair is None:
        root = report.run.root
        report.add(
            Missing(
                "success (Stage 2 vs Stage 3)",
                f"eva-lab eval --run {root} --checkpoint stage3 --mode proposal; "
                f"eva-lab eval --run {root} --checkpoint stage3 --mode refined",
            )
        )
        return
    proposal_path, refined_path = pair
    with reading(pair, "evaluation result", f"eva-lab eval --run {report.run.root} ..."):
        refined, proposal = load_result(refined_path), load_result(proposal_path)
        paired = compare(proposal_path, refined_path).to_dict()
        rows = _success_rows(proposal, refined, paired)
        caption = _success_caption(pair, refined, paired)
        report.add(TableBlock(SUCCESS_HEADERS, rows, caption, success_reading(paired)))
        _stale_note(report, {proposal_path: proposal, refined_path: refined})
