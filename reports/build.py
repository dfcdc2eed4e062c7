"""The batch report: a run's probe and evaluation results -> ``report/report.md`` and ``report.html``.

The report only reads what the pipeline wrote (``runs/NAME/eval/*.json``, ``runs/NAME/probes/*.json``
and their PNGs) and reproduces the paper's Sec. 4.3 / App. A tables and figures for this run:
Stage 2 vs Stage 3 success (paired), action invariance, latent future fidelity, the Stage 3
branch ablation, proposal denoising steps with decision time, world-model source, current
representation, the heatmap grid, the decoded-future grid and the robustness table (Stage 2 vs
Stage 3 under each perturbation, paired with the clean evaluation) and the representation drift
under the same perturbations (``reports.drift``), chained imagination (``reports.dream``), the linear
probes of c_t (``reports.linear``), the Verify step's causal diagnostics (``reports.verify``), the
exposure gap (``reports.exposure``) and the on-policy study of the refiner's training distribution
(``reports.onpolicy``).
Every table and figure says which run, config preset, encoder, seeds, sample counts and git commit
made it, and every table ends with a one-line reading computed from its own numbers by a pure
``*_reading`` function next to the code that builds the table (a paired difference is called "not
distinguishable at n = ..." exactly when its interval contains 0; a result stored without an
interval is read as values, never as a verdict). The header names where the frame probes measured,
as their results record it (``frames.source``). A result that is not on disk is listed as missing
with the command that makes it -- never filled in.

The report reads only the run's own files: every probe JSON, evaluation and figure must resolve
(links followed) inside the run (figures inside its ``probes/``), and a probe's ``figure`` must
be a plain PNG file name there. A file that is not what it should be -- not JSON, another kind
of result, a field missing, a figure named outside ``probes/`` or not a PNG -- stops the report
with one line naming the file and the command that remakes it, instead of a traceback or a
silently wrong table.

The document is a list of blocks (headings, paragraphs, tables, figures) rendered twice: as
Markdown (figures linked relative to ``report/``) and as a self-contained HTML page (figures
embedded as base64 PNG, no external resource). :func:`build` returns the blocks and
:func:`write_report` writes both files (``RunDir.report_markdown`` / ``report_html``) and returns
a :class:`ReportFiles`; neither prints (``reports.cli`` does).
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from eva_lab.eval.compare import compare
from eva_lab.eval.evaluate import load_result
from eva_lab.model.checkpoint import valid_sidecar
from eva_lab.provenance import git_commit
from eva_lab.run import RunDir, atomic_write_text
from eva_lab.stats import PAIRED, holm_family
from probes.common import open_run, short_commit
from reports.ablation import (
    ABLATIONS,
    ablation_reading,
    ablation_sections,
    ablation_table,
    main_training_steps,
)
from reports.blocks import (
    Block,
    FigureBlock,
    Heading,
    Missing,
    Paragraph,
    Report,
    TableBlock,
    VideoBlock,
    excludes_zero,
    found,
    made_by,
    mde_text,
    n_text,
    number,
    paired_cell,
    pct,
    points_text,
    rate_cell,
    versus_text,
)
from reports.inputs import (
    FIGURE_PROBES,
    PNG_SIGNATURE,
    ReportInputError,
    _eval_results,
    _inside,
    _probe_command,
    figure,
    load_probe,
    probe_figure,
    reading,
)

PROBE_SECTIONS = ("invariance", "fidelity", "heatmap")

__all__ = [  # the report's names that other modules import from here, where they lived before
    "ABLATIONS",
    "FIGURE_PROBES",
    "PNG_SIGNATURE",
    "FigureBlock",
    "ReportInputError",
    "_inside",
    "ablation_reading",
    "ablation_table",
    "excludes_zero",
    "main_training_steps",
    "number",
    "versus_text",
]


# -- sections ----------------------------------------------------------------------------------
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


INVARIANCE_HEADERS = [
    "checkpoint",
    "action comparison",
    "mean abs diff",
    "max abs diff",
    "cosine (mean)",
    "cosine (min)",
    "frames differing",
]


def invariance_section(report: Report) -> None:
    report.add(Heading("Action invariance of c_t"))
    data, command = load_probe(report.run, "invariance"), _probe_command(report.run, "invariance")
    if data is None:
        report.add(Missing("invariance probe", command))
        return
    with reading([report.run.probe_result("invariance")], "invariance probe result", command):
        _invariance_blocks(report, data)


def _invariance_blocks(report: Report, data: dict[str, Any]) -> None:
    rows = [
        [
            ck["checkpoint"],
            f"expert vs {c['comparison']}",
            f"{c['mean_abs_diff']:.3g}",
            f"{c['max_abs_diff']:.3g}",
            f"{c['cosine_mean']:.6f}",
            f"{c['cosine_min']:.6f}",
            f"{c['differing_frames']}/{c['frames']}",
        ]
        for ck in data["checkpoints"]
        for c in ck["comparisons"]
    ]
    frames = data["frames"]
    caption = (
        "Element-wise differences of c_t from identical images under different action inputs "
        f"(joint forward pass). Frames: {frames['source']}. "
        + made_by(data["provenance"], f"n = {frames['frames']} frames")
    )
    report.add(TableBlock(INVARIANCE_HEADERS, rows, caption, invariance_reading(data)))
    if data["missing_checkpoints"]:
        report.add(Paragraph(f"Not measured (checkpoint missing): {', '.join(data['missing_checkpoints'])}."))


def invariance_reading(data: dict[str, Any]) -> str:
    """Which checkpoints' c_t is bitwise action-invariant, and for the others the largest max-abs-diff."""
    invariant, varying = [], []
    for ck in data["checkpoints"]:
        worst = max(ck["comparisons"], key=lambda c: c["max_abs_diff"])
        if all(c["differing_frames"] == 0 for c in ck["comparisons"]):
            invariant.append(ck["checkpoint"])
        else:
            varying.append(
                f"{ck['checkpoint']} (max abs diff {worst['max_abs_diff']:.3g} under {worst['comparison']} chunks, "
                f"{worst['differing_frames']}/{worst['frames']} frames differ)"
            )
    compared = ", ".join(dict.fromkeys(c["comparison"] for ck in data["checkpoints"] for c in ck["comparisons"]))
    parts = []
    if invariant:
        parts.append(
            f"c_t is bitwise action-invariant in {', '.join(invariant)}: no frame of {data['frames']['frames']} "
            f"changes under expert vs {compared} chunks"
        )
    if varying:
        parts.append(f"c_t changes with the action input in {', '.join(varying)}")
    return "; ".join(parts) + "." if parts else "no checkpoint was measured."


HEATMAP_HEADERS = [
    "representation",
    "robot+objects mass",
    "area (chance)",
    "lift",
    "robot mass / area",
    "objects mass / area",
    "top-10% precision",
]


def _lift(overall: dict[str, float]) -> float:
    """Robot+objects activation mass over the area they cover (1 = a uniform map, i.e. chance)."""
    area = overall["interaction_area"]
    return overall["interaction_mass"] / area if area > 0 else float("nan")


def _heatmap_row(rep: dict[str, Any]) -> list[str]:
    o = rep["overall"]
    return [
        rep["label"],
        pct(o["interaction_mass"]),
        pct(o["interaction_area"]),
        f"{_lift(o):.2f}",
        f"{pct(o['robot_mass'])} / {pct(o['robot_area'])}",
        f"{pct(o['objects_mass'])} / {pct(o['objects_area'])}",
        pct(o["interaction_top10_precision"]),
    ]


def _heatmap_caption(data: dict[str, Any]) -> str:
    frames, pixel_diff = data["frames"], data["render_check"]["mean_abs_pixel_diff_max"]
    return (
        "Share of activation mass s_p = ||z_p|| on the robot and task objects (MuJoCo segmentation of the "
        "same frame) in percent, against the share of image area they cover (a uniform map's score); "
        "lift = mass / area. Top-10%: mean robot+object coverage of the 10% most active patches. "
        f"Re-render check: mean |pixel difference| to the stored frames <= {pixel_diff:.2f}/255. "
        f"Frames: {frames['source']}. "
        + made_by(data["provenance"], f"n = {data['settings']['images']} images ({frames['frames']} frames)")
    )


def heatmap_reading(data: dict[str, Any]) -> str:
    """The representations ranked by robot+objects lift against chance (1.00), as values: the probe stores
    means only (no interval), so the line states no verdict on their differences."""
    ranked = sorted(data["representations"], key=lambda rep: -_lift(rep["overall"]))
    first, o = ranked[0], ranked[0]["overall"]
    others = ", ".join(f"{rep['label']} {_lift(rep['overall']):.2f}" for rep in ranked[1:])
    return (
        f"highest robot+objects lift: {first['label']} {_lift(o):.2f} ({pct(o['interaction_mass'])}% of the "
        f"activation mass on {pct(o['interaction_area'])}% of the area)"
        + (f", then {others}" if others else "")
        + f"; chance (a uniform map) is 1.00; means over {data['settings']['images']} images with no interval "
        "stored, so these are values, not a verdict on the differences."
    )


def heatmap_section(report: Report) -> None:
    report.add(Heading("Spatial activation of the current representation"))
    data = load_probe(report.run, "heatmap")
    command = _probe_command(report.run, "heatmap")
    if data is None:
        report.add(Missing("heatmap probe (and the heatmap grid)", command))
        return
    with reading([report.run.probe_result("heatmap")], "heatmap probe result", command):
        rows = [_heatmap_row(rep) for rep in data["representations"]]
        report.add(TableBlock(HEATMAP_HEADERS, rows, _heatmap_caption(data), heatmap_reading(data)))
        if data["missing_checkpoints"]:
            report.add(Paragraph(f"Not shown (checkpoint missing): {', '.join(data['missing_checkpoints'])}."))
        figure(
            report,
            probe_figure(report.run, data, "heatmap"),
            "Patch-norm heatmaps (paper Figure 3), each map normalised on its own; the second column marks robot "
            "(red) and task objects (blue). "
            + made_by(data["provenance"], f"{data['frames']['frames']} frames measured"),
            command,
        )


ROBUSTNESS_HEADERS = [
    "condition",
    "Stage 2 (%)",
    "Stage 3 (%)",
    "Stage 2 vs clean (points)",
    "Stage 3 vs clean (points)",
    "Stage 3 - Stage 2 (points)",
]
STAGE_KEYS = ("stage2", "stage3")
"""The two stages of a robustness row (``probes/robustness.json``)."""


def _robustness_families(data: dict[str, Any]) -> dict[str, list[float | None]]:
    """Holm-adjusted p of each family of the table: per stage, the perturbations against clean (``stage2``,
    ``stage3``); and Stage 3 - Stage 2 over the clean and every perturbed condition (``difference``)."""
    conditions = [data["clean"], *data["perturbed"]]
    families = {stage: holm_family([r["change"][stage]["overall"] for r in data["perturbed"]]) for stage in STAGE_KEYS}
    return families | {"difference": holm_family([r["difference"]["overall"] for r in conditions])}


def _robustness_rows(data: dict[str, Any]) -> list[list[str]]:
    """The clean row, then one per perturbation (Holm-adjusted p beside each raw one)."""
    rows, families = [], _robustness_families(data)
    for i, row in enumerate([data["clean"], *data["perturbed"]]):
        change = [
            paired_cell(row["change"][stage]["overall"], families[stage][i - 1]) if row["change"] else "-"
            for stage in STAGE_KEYS
        ]
        rows.append(
            [
                row["label"],
                rate_cell(row["stage2"]["overall"]),
                rate_cell(row["stage3"]["overall"]),
                *change,
                paired_cell(row["difference"]["overall"], families["difference"][i]),
            ]
        )
    return rows


def _stage3_minus_stage2(rows: list[dict[str, Any]], adjusted: list[float | None]) -> list[str]:
    """Each perturbation's Stage 3 - Stage 2 (up to two), else its range and where it is distinguishable
    (``adjusted``: each row's Holm-adjusted p over the table's conditions)."""
    family = f"Holm-adjusted over {len(adjusted) + 1} conditions"
    if len(rows) <= 2:
        return [
            f"under {r['label']} Stage 3 - Stage 2 = {points_text(r['difference']['overall'], p_holm=q)}"
            for r, q in zip(rows, adjusted)
        ]
    ordered = sorted(rows, key=lambda r: r["difference"]["overall"]["difference"])
    low, high = ordered[0], ordered[-1]
    clear = [r["label"] for r, q in zip(rows, adjusted) if found(r["difference"]["overall"], q)]
    return [
        f"under perturbation Stage 3 - Stage 2 ranges from {points_text(low['difference']['overall'])} "
        f"({low['label']}) to {points_text(high['difference']['overall'])} ({high['label']})",
        f"it is distinguishable ({family}) under {', '.join(clear) or 'none'}",
    ]


def robustness_reading(data: dict[str, Any]) -> str:
    """One line computed from the table: Stage 3 - Stage 2 clean and under perturbation, and the largest drop."""
    rows = data["perturbed"]
    drops = [(r["change"][stage]["overall"], r["category"], stage) for r in rows for stage in STAGE_KEYS]
    drop, category, stage = min(drops, key=lambda d: d[0]["difference"])
    largest = (
        f"largest drop: {category} ({'Stage 2' if stage == 'stage2' else 'Stage 3'} {points_text(drop)} against clean)"
        if drop["difference"] < 0
        else "no perturbation lowers either stage's success against clean"
    )
    adjusted = _robustness_families(data)["difference"]
    clean = f"clean Stage 3 - Stage 2 = {points_text(data['clean']['difference']['overall'], p_holm=adjusted[0])}"
    return "; ".join([clean, *_stage3_minus_stage2(rows, adjusted[1:]), largest]) + "."


def _robustness_caption(data: dict[str, Any]) -> str:
    s, p = data["settings"], data["provenance"]
    n = data["clean"]["stage3"]["overall"]["n"]
    machines = ", ".join(p.get("eval_hardware") or [p.get("hardware", "?")])
    return (
        f"Checkpoint {s['checkpoint']}: Stage 2 = its proposal, Stage 3 = its refinement, every perturbation at "
        f"level {s['level']}. Success in percent (successes/n) [95% Wilson interval]; vs clean = perturbed - clean "
        f"on the same starts, Stage 3 - Stage 2 under the same perturbation, both in points [paired 95% interval: "
        f"{PAIRED}], exact McNemar p and Holm-adjusted p (families: each stage's perturbations against clean; "
        f"Stage 3 - Stage 2 over the conditions). {s['episodes_per_task']} starts per task x {len(s['tasks'])} task(s) "
        f"({', '.join(s['tasks'])}), K={s['execute']}, S={s['steps']}"
        + (f", time limit {s['max_steps']}" if s["max_steps"] else "")
        + f"; scale: {s['chosen']}. Evaluated on {machines}. "
        + mde_text([data["clean"]["difference"]["overall"]])
        + " "
        + made_by(p, f"n = {n} paired episodes per cell", p.get("seeds"))
        + ". Perturbations: "
        + "; ".join(row["description"] for row in data["perturbed"])
        + "."
    )


def _robustness_tasks(data: dict[str, Any]) -> TableBlock:
    """Per task and condition: Stage 2 -> Stage 3 success, and the paired difference."""
    tasks = data["settings"]["tasks"]
    rows = [
        [row["label"]]
        + [
            f"{pct(row['stage2']['per_task'][task]['rate'])} -> {pct(row['stage3']['per_task'][task]['rate'])} "
            f"({100 * row['difference']['per_task'][task]['difference']:+.1f})"
            for task in tasks
        ]
        for row in [data["clean"], *data["perturbed"]]
    ]
    n = data["settings"]["episodes_per_task"]
    caption = f"Per task: Stage 2 -> Stage 3 success in percent (Stage 3 - Stage 2 in points), n = {n} starts each."
    return TableBlock(["condition", *tasks], rows, caption, robustness_tasks_reading(data))


def robustness_tasks_reading(data: dict[str, Any]) -> str:
    """The task x condition cells whose Stage 3 - Stage 2 is distinguishable (exact p Holm-adjusted over every
    cell), the count of the others at their n, and the largest per-task change."""
    cells = [
        (f"{task} under {row['label']}", row["difference"]["per_task"][task])
        for row in [data["clean"], *data["perturbed"]]
        for task in data["settings"]["tasks"]
    ]
    adjusted = holm_family([c for _, c in cells])
    family = f"Holm-adjusted over {len(cells)} cells"
    clear = [f"{name} {points_text(c, p_holm=q)}" for (name, c), q in zip(cells, adjusted) if found(c, q)]
    rest = [c["n"] for (_, c), q in zip(cells, adjusted) if not found(c, q)]
    parts = [f"per task, Stage 3 - Stage 2 is distinguishable ({family}) in {', '.join(clear)}"] if clear else []
    if rest:
        others = "the other" if clear else "all"
        parts.append(
            f"{others} {len(rest)} task x condition cells are not distinguishable at {n_text(rest)}"
            + ("" if clear else f" ({family})")
        )
    name, largest = max(cells, key=lambda cell: abs(cell[1]["difference"]))
    parts.append(f"largest per-task change: {name} {points_text(largest)}")
    return "; ".join(parts) + "."


def robustness_section(report: Report) -> None:
    report.add(Heading("Robustness under perturbations: Stage 2 vs Stage 3"))
    data, command = load_probe(report.run, "robustness"), _probe_command(report.run, "robustness")
    if data is None:
        report.add(Missing("robustness table", command))
        return
    with reading([report.run.probe_result("robustness")], "robustness probe result", command):
        report.add(
            TableBlock(ROBUSTNESS_HEADERS, _robustness_rows(data), _robustness_caption(data), robustness_reading(data)),
            _robustness_tasks(data),
        )


def measured_on(run: RunDir) -> str:
    """Where the frame probes (invariance, fidelity, heatmap) measured, as each result records it (``frames.source``).

    Probes that share a source are named together (sources are separated by `` | ``, since a source
    may itself contain ``;``); a probe that is not on disk is left out, and with none on disk the
    text is empty, so the header never claims what no result says.
    """
    sources: dict[str, list[str]] = {}
    for name in PROBE_SECTIONS:
        data = load_probe(run, name)
        if data is not None:
            with reading([run.probe_result(name)], f"{name} probe result", _probe_command(run, name)):
                sources.setdefault(str(data["frames"]["source"]), []).append(name)
    if not sources:
        return ""
    return " Frames: " + " | ".join(f"{', '.join(names)} on {source}" for source, names in sources.items()) + "."


def build(run_dir: Path) -> Report:
    """Every section of the report of ``run_dir``, with missing results recorded as such."""
    run, config = open_run(run_dir)
    report = Report(run)
    report.add(Heading(f"eva-lab report: {run.name}", level=1))
    vision, built = config.vision, datetime.now(timezone.utc).isoformat(timespec="seconds")
    report.add(
        Paragraph(
            f"Run {run.root} | preset {config.name} | vision encoder {vision.encoder} "
            f"({vision.resolution} px, views {', '.join(vision.views)}) | "
            f"text encoder {config.text.encoder} | H={config.action.horizon}, S={config.policy.euler_steps} | "
            f"training seed {config.train.seed} | report built {built} at commit {short_commit(git_commit())}."
            + measured_on(run)
        )
    )
    success_section(report)
    invariance_section(report)
    from reports.fidelity import fidelity_section  # here: reports.fidelity builds on this module's blocks

    fidelity_section(report)
    from reports.dream import dream_section  # here, like reports.fidelity

    dream_section(report)
    from reports.linear import linear_section  # here, like reports.fidelity

    linear_section(report)
    ablation_sections(report)
    heatmap_section(report)
    robustness_section(report)
    from reports.drift import drift_section  # here: reports.drift builds on this module's blocks

    drift_section(report)
    from reports.verify import verify_section  # here, like reports.drift

    verify_section(report)
    from reports.exposure import exposure_section  # here, like reports.drift

    exposure_section(report)
    from reports.onpolicy import onpolicy_section  # here, like reports.drift

    onpolicy_section(report)
    from reports.replicate import replicate_section  # here, like reports.drift

    replicate_section(report)
    from reports.causal import causal_sections  # here, like reports.drift

    causal_sections(report)
    from reports.watch import watch_section  # here, like reports.drift

    watch_section(report)
    return report


# -- rendering -----------------------------------------------------------------------------
def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def to_markdown(report: Report) -> str:
    out: list[str] = []
    for block in report.blocks[:2]:
        out += _md_block(block, report)
    out.append("## Missing results\n")
    out.append(
        "\n".join(f"- {m.what}: run `{m.command}`" for m in report.missing) + "\n"
        if report.missing
        else "None: every section below has its results.\n"
    )
    for block in report.blocks[2:]:
        out += _md_block(block, report)
    return "\n".join(out)


def _md_block(block: Block, report: Report) -> list[str]:
    if isinstance(block, Heading):
        return [f"{'#' * block.level} {block.text}\n"]
    if isinstance(block, Paragraph):
        return [block.text + "\n"]
    if isinstance(block, Missing):
        return [f"**Missing:** {block.what}. Run `{block.command}`.\n"]
    if isinstance(block, TableBlock):
        lines = ["| " + " | ".join(_md_cell(h) for h in block.headers) + " |", "|" + "---|" * len(block.headers)]
        lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in block.rows]
        return ["\n".join(lines), f"\n*{block.caption}*\n", *([f"Reading: {block.reading}\n"] if block.reading else [])]
    link = Path("..") / block.path.relative_to(report.run.root)
    if isinstance(block, VideoBlock):
        poster = Path("..") / block.poster.relative_to(report.run.root)
        return [f"[![{block.path.stem}]({poster})]({link})\n", f"*{block.caption}*\n"]
    return [f"![{block.path.stem}]({link})\n", f"*{block.caption}*\n"]


STYLE = (
    "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}\n"
    "table{border-collapse:collapse;margin:.5em 0;font-size:.9em}"
    "th,td{border:1px solid #ccc;padding:.25em .5em;text-align:right}\n"
    "th:first-child,td:first-child{text-align:left}th{background:#f3f3f3}"
    ".caption{font-size:.85em;color:#555;margin-bottom:1.5em}\n"
    ".missing{color:#a00}img,video{max-width:100%}"
)
"""The report page's style sheet (inlined: the page has no external resource)."""


def to_html(report: Report) -> str:
    title = f"{html.escape(report.run.name)} report"
    parts = [
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{title}</title><style>{STYLE}</style></head><body>"
    ]
    for i, block in enumerate(report.blocks):
        if i == 2:
            parts.append("<h2>Missing results</h2>")
            items = "".join(
                f"<li>{html.escape(m.what)}: run <code>{html.escape(m.command)}</code></li>" for m in report.missing
            )
            parts.append(
                f"<ul class='missing'>{items}</ul>"
                if report.missing
                else "<p>None: every section below has its results.</p>"
            )
        parts.append(_html_block(block, report))
    parts.append("</body></html>")
    return "\n".join(parts)


def _html_block(block: Block, report: Report) -> str:
    if isinstance(block, VideoBlock):
        src, poster = (html.escape(str(Path("..") / p.relative_to(report.run.root))) for p in block.files)
        video = f"<video controls preload='none' poster='{poster}' src='{src}'></video>"
        return f"<figure>{video}<figcaption class='caption'>{html.escape(block.caption)}</figcaption></figure>"
    if isinstance(block, Heading):
        return f"<h{block.level}>{html.escape(block.text)}</h{block.level}>"
    if isinstance(block, Paragraph):
        return f"<p>{html.escape(block.text)}</p>"
    if isinstance(block, Missing):
        command = f"<code>{html.escape(block.command)}</code>"
        return f"<p class='missing'><b>Missing:</b> {html.escape(block.what)}. Run {command}.</p>"
    if isinstance(block, TableBlock):
        head = "".join(f"<th>{html.escape(h)}</th>" for h in block.headers)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in block.rows)
        reading = f"<p class='reading'>Reading: {html.escape(block.reading)}</p>" if block.reading else ""
        return f"<table><tr>{head}</tr>{body}</table><div class='caption'>{html.escape(block.caption)}</div>{reading}"
    data = base64.b64encode(block.path.read_bytes()).decode("ascii")
    image = f"<img alt='{html.escape(block.path.stem)}' src='data:image/png;base64,{data}'>"
    return f"<figure>{image}<figcaption class='caption'>{html.escape(block.caption)}</figcaption></figure>"


@dataclass(frozen=True)
class ReportFiles:
    """A written report: its Markdown and HTML files and the blocks they render."""

    markdown: Path
    html: Path
    report: Report

    @property
    def missing(self) -> list[Missing]:
        return self.report.missing


def write_report(run_dir: Path) -> ReportFiles:
    """Build the report of ``run_dir`` and write ``report/report.md`` and ``report/report.html`` atomically."""
    report = build(run_dir)
    markdown, page = report.run.report_markdown, report.run.report_html
    atomic_write_text(markdown, to_markdown(report))
    atomic_write_text(page, to_html(report))
    return ReportFiles(markdown, page, report)
