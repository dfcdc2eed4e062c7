"""The report's latent-future-fidelity section: ``probes/fidelity.json`` and ``probes/fidelity.png`` as blocks.

:func:`fidelity_section` appends to a :class:`reports.build.Report` the way the sections of
:mod:`reports.build` do: a heading, the tables (each with its reading computed from its own
numbers), the decoded-future figure, and the provenance under each. A result that is not on disk
is listed as missing with the command that makes it; a malformed one stops the report with one
line naming the file.
"""

from __future__ import annotations

from typing import Any

from reports.build import (
    Heading,
    Missing,
    Report,
    TableBlock,
    _probe_command,
    figure,
    load_probe,
    made_by,
    number,
    probe_figure,
    reading,
)


def _fidelity_table(data: dict[str, Any]) -> TableBlock:
    """Each condition's decoded future against the raw future image."""
    metrics, frames = data["metrics"], data["frames"]
    has_inception = any(c["inception_fid"] is not None for c in data["conditions"])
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
        for c in data["conditions"]
    ]
    caption = (
        f"Decoded predictions of o_t+{data['horizon']} against the raw future image. {metrics['fd']}; "
        f"KID: {metrics['kid']}; Inception FID: {metrics['inception_fid']}. Frames: {frames['source']}. "
        f"Checkpoint {data['settings']['checkpoint']}, {data['settings']['proposal_steps']} proposal steps. "
        + made_by(data["provenance"], f"n = {frames['frames']} frames")
    )
    return TableBlock(headers, rows, caption)


def _fidelity_change_table(data: dict[str, Any]) -> TableBlock:
    """The paired per-frame change from the Stage 2 proposal's imagined future to the Stage 3 one's."""
    rows = [
        [name, f"{c['mean']:+.5f}", f"[{c['low']:+.5f}, {c['high']:+.5f}]", str(c["n"])]
        for name, c in data["stage2_to_stage3"].items()
    ]
    caption = (
        "Paired bootstrap of the per-frame change from the Stage 2 proposal's imagined future to the "
        "Stage 3 refined action's "
        f"(SSIM: higher is closer; latent L1: lower is closer; {data['metrics']['change']}). "
        + made_by(data["provenance"], f"n = {data['frames']['frames']} frames")
    )
    return TableBlock(["per-frame metric", "Stage 3 - Stage 2", "95% interval", "n"], rows, caption)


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
        report.add(_fidelity_table(data), _fidelity_change_table(data))
        figure(
            report,
            probe_figure(report.run, data, "fidelity"),
            "Decoded futures (paper Figure 4): current, raw future, decoded future, GT-action imagination, "
            "Stage 2 proposal, Stage 3 refinement; all through the same diagnostic decoder. "
            + made_by(data["provenance"], f"{data['frames']['frames']} frames measured"),
            command,
        )
