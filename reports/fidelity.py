"""The report's latent-future-fidelity section: ``probes/fidelity.json`` and ``probes/fidelity.png`` as blocks.

:func:`fidelity_section` appends to a :class:`reports.blocks.Report` the way the sections of
:mod:`reports.build` do: a heading, three tables -- every condition against the raw future (the
decoder ceiling, the copy-current and mean-future references, the GT-action, Stage 2 and Stage 3
imaginations), the paired Stage 2 -> Stage 3 change, and the latent error by horizon n against
copy-current -- each with its reading computed from its own numbers by a pure ``*_reading``
function (a paired difference is "not distinguishable at n = ..." exactly when its interval
contains 0), the decoded-future figure, and the provenance under each. A result that is not on
disk is listed as missing with the command that makes it; a malformed one (or one written before
the reference rows existed) stops the report with one line naming the file.
"""

from __future__ import annotations

from typing import Any

from eva_lab.stats.formatting import significant_text
from probes.fidelity_plan import CONDITIONS
from reports.blocks import Heading, Missing, Report, TableBlock, excludes_zero, made_by, number
from reports.inputs import _probe_command, figure, load_probe, probe_figure, reading


def verdict(paired: dict[str, Any], lower_is_closer: bool, closer: str, farther: str) -> str:
    """``closer`` or ``farther`` when the interval excludes 0 (by its sign), else "not distinguishable at n = ..."."""
    if not excludes_zero(paired):
        return f"not distinguishable at n = {paired['n']}"
    return closer if (paired["high"] < 0) == lower_is_closer else farther


def _conditions(data: dict[str, Any]) -> list[dict[str, Any]]:
    """The result's conditions in the table's order (ceiling, copy-current, mean future, the imaginations)."""
    by = {c["condition"]: c for c in data["conditions"]}
    return [by[c] for c in CONDITIONS]


# -- every condition against the raw future ------------------------------------------------------
REFERENCE_NAMES = {"copy_current": "copy-current", "mean_future": "mean future"}


def fidelity_reading(data: dict[str, Any]) -> str:
    """GT-action imagination against both references (latent L1, paired) and in decoded SSIM, with the ceiling."""
    by = {c["condition"]: c for c in data["conditions"]}
    versus = data["gt_action_vs_references"]
    l1 = [
        f"{name} {by[ref]['latent_l1']:.3g} ({significant_text(versus[ref]['latent_l1'])}, "
        f"{verdict(versus[ref]['latent_l1'], True, 'imagination closer', 'imagination farther')})"
        for ref, name in REFERENCE_NAMES.items()
    ]
    copy_ssim = versus["copy_current"]["ssim"]
    return (
        f"GT-action imagination of o_t+{data['horizon']}: latent L1 {by['gt_action']['latent_l1']:.3g} against "
        + " and ".join(l1)
        + f"; decoded SSIM {by['gt_action']['ssim']:.3g} against copy-current {by['copy_current']['ssim']:.3g} "
        f"({significant_text(copy_ssim)}, {verdict(copy_ssim, False, 'imagination closer', 'imagination farther')}), "
        f"decoder ceiling {by['ceiling']['ssim']:.3g}."
    )


def _fidelity_table(data: dict[str, Any]) -> TableBlock:
    """Each condition's decoded future against the raw future image, and its latent distance to E(o_t+H)."""
    metrics, frames, conditions = data["metrics"], data["frames"], _conditions(data)
    has_inception = any(c["inception_fid"] is not None for c in conditions)
    inception = ["Inception FID"] if has_inception else []
    headers = ["condition", "SSIM vs raw GT", f"{metrics['fd_label']} vs raw GT", "KID", *inception]
    headers += ["latent cosine", "latent L1"]
    rows = [
        [
            c["label"],
            number(c["ssim"]),
            f"{c['fd']:.2f}",
            f"{c['kid']:.4g}",
            *([number(c["inception_fid"], 2)] if has_inception else []),
            number(c["latent_cosine"]),
            number(c["latent_l1"]),
        ]
        for c in conditions
    ]
    training = data["training"]
    caption = (
        f"Predictions of o_t+{data['horizon']} decoded against the raw future image, and in latent space against "
        f"E(o_t+{data['horizon']}). References: {metrics['references']}; the mean is over the "
        f"futures of the {training['demos']} training demonstrations ({training['frames']} frames in all), never the "
        "evaluation frames. "
        f"{metrics['fd']}; KID: {metrics['kid']}; Inception FID: {metrics['inception_fid']}. "
        f"Frames: {frames['source']}. Checkpoint {data['settings']['checkpoint']}, "
        f"{data['settings']['proposal_steps']} proposal steps; reading intervals: {metrics['vs_references']}. "
        + made_by(data["provenance"], f"n = {frames['frames']} frames")
    )
    return TableBlock(headers, rows, caption, fidelity_reading(data))


# -- the Stage 2 -> Stage 3 change ---------------------------------------------------------------
CHANGE_METRICS = (("ssim", "SSIM", False), ("latent_l1", "latent L1", True), ("latent_cosine", "latent cosine", False))
"""(result key, name, whether lower is closer to the observed future)."""


def change_reading(data: dict[str, Any]) -> str:
    """Stage 3 minus Stage 2 for each per-frame metric, with its interval and which imagination is closer."""
    change = data["stage2_to_stage3"]
    parts = [
        f"{name} {significant_text(change[key])} "
        f"({verdict(change[key], lower, 'Stage 3 closer to o_t+H', 'Stage 2 closer to o_t+H')})"
        for key, name, lower in CHANGE_METRICS
    ]
    return "Stage 3 - Stage 2 per frame: " + "; ".join(parts) + "."


def _fidelity_change_table(data: dict[str, Any]) -> TableBlock:
    """The paired per-frame change from the Stage 2 proposal's imagined future to the Stage 3 one's."""
    change = data["stage2_to_stage3"]
    rows = [
        [name, f"{change[key]['mean']:+.5f}", f"[{change[key]['low']:+.5f}, {change[key]['high']:+.5f}]"]
        + [str(change[key]["n"])]
        for key, name, _ in CHANGE_METRICS
    ]
    caption = (
        "Paired bootstrap of the per-frame change from the Stage 2 proposal's imagined future to the "
        "Stage 3 refined action's "
        f"(SSIM and cosine: higher is closer; latent L1: lower is closer; {data['metrics']['change']}). "
        + made_by(data["provenance"], f"n = {data['frames']['frames']} frames")
    )
    return TableBlock(
        ["per-frame metric", "Stage 3 - Stage 2", "95% interval", "n"], rows, caption, change_reading(data)
    )


# -- the latent error by horizon -----------------------------------------------------------------
HORIZON_HEADERS = [
    "n",
    "GT-action L1",
    "copy-current L1",
    "mean future L1",
    "GT - copy L1 [95%]",
    "GT-action cosine",
    "copy-current cosine",
    "mean future cosine",
]


def horizon_reading(data: dict[str, Any]) -> str:
    """GT-action minus copy-current latent L1 at every n, then at which n imagination beats copying (by interval)."""
    rows = data["by_horizon"]["rows"]
    diffs = [(str(r["n"]), r["gt_minus_copy"]["latent_l1"]) for r in rows]
    each = "; ".join(
        f"n = {r['n']}: {r['latent_l1']['gt_action']:.3g} against {r['latent_l1']['copy_current']:.3g} "
        f"({significant_text(r['gt_minus_copy']['latent_l1'])})"
        for r in rows
    )
    beats = [n for n, d in diffs if excludes_zero(d) and d["high"] < 0]
    loses = [n for n, d in diffs if excludes_zero(d) and d["low"] > 0]
    unclear = [n for n, d in diffs if not excludes_zero(d)]
    verdicts = [
        f"{text} at n = {', '.join(ns)}"
        for text, ns in (
            ("imagination beats copying", beats),
            ("copying is closer", loses),
            ("not distinguishable", unclear),
        )
        if ns
    ]
    frames = " / ".join(str(c) for c in sorted({d["n"] for _, d in diffs}))
    return (
        f"latent L1, GT-action imagination against copy-current (GT - copy [95%]): {each}; "
        + "; ".join(verdicts)
        + f" ({frames} frames at every n)."
    )


def _horizon_table(data: dict[str, Any]) -> TableBlock:
    """Latent L1 and cosine of the n-action imagination, copy-current and the mean future against E(o_t+n)."""
    table = data["by_horizon"]
    rows = [
        [
            str(r["n"]),
            *(number(r["latent_l1"][c]) for c in ("gt_action", "copy_current", "mean_future")),
            significant_text(r["gt_minus_copy"]["latent_l1"]),
            *(number(r["latent_cosine"][c]) for c in ("gt_action", "copy_current", "mean_future")),
        ]
        for r in table["rows"]
    ]
    counts = sorted({r["frames"] for r in table["rows"]})
    caption = (
        "Latent error by horizon: the GT-action chunk truncated to its first n actions (the rest padded with the "
        "stationary action, as Stage 1 trains it; paper Sec. 3.3) imagines o_t+n, against E(o_t+n); copy-current "
        f"is I_c against E(o_t+n); mean future is {table['mean_future']}. Frames: {table['frames']}; "
        f"{data['frames']['source']}. GT - copy: paired per-frame difference, bootstrap 95% interval. "
        + made_by(data["provenance"], f"n = {' / '.join(map(str, counts))} frames")
    )
    return TableBlock(HORIZON_HEADERS, rows, caption, horizon_reading(data))


def fidelity_section(report: Report) -> None:
    report.add(Heading("Action-conditioned latent future fidelity"))
    data = load_probe(report.run, "fidelity")
    if data is None:
        root = report.run.root
        report.add(
            Missing(
                "fidelity probe (and the decoded-future grid)",
                f"eva-lab decoder train --run {root}; eva-lab probe fidelity --run {root}",
            )
        )
        return
    command = _probe_command(report.run, "fidelity")
    with reading([report.run.probe_result("fidelity")], "fidelity probe result", command):
        report.add(_fidelity_table(data), _fidelity_change_table(data), _horizon_table(data))
        figure(
            report,
            probe_figure(report.run, data, "fidelity"),
            "Decoded futures (paper Figure 4): current, raw future, decoded future, GT-action imagination, "
            "Stage 2 proposal, Stage 3 refinement; all through the same diagnostic decoder. "
            + made_by(data["provenance"], f"{data['frames']['frames']} frames measured"),
            command,
        )
