"""The report's last section: the run's other stored probe results, so nothing finished is invisible.

Each section reads a probe's ``probes/<probe>.json``; a request of other settings keeps its result in
its own ``probes/<probe>-<key>.json`` (docs/architecture.md, "Probe results";
:meth:`eva_lab.run.RunDir.probe_results`). :func:`stored_section` lists those: per file its probe,
name, whether it is complete, when and at which commit it was made, and the settings in which its
request differs from the one the report shows (all of them where the report shows none of that
probe). A file there that is not a probe result is listed as such. With no such file the section is
left out.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eva_lab.run import PROBE_KEY_LENGTH, RunDir, read_json
from probes.common import FORMAT, short_commit
from reports.blocks import Heading, Report, TableBlock

_KEYED = re.compile(rf"(?P<probe>[A-Za-z0-9_-]+)-[0-9a-f]{{{PROBE_KEY_LENGTH}}}\.json")
"""A keyed result's file name, ``<probe>-<key>.json``."""


@dataclass(frozen=True)
class OtherResult:
    """A stored result the report does not show: its probe, file and record (``None``: not a probe result)."""

    probe: str
    path: Path
    record: dict[str, Any] | None


def other_results(run: RunDir) -> list[OtherResult]:
    """Every ``probes/<probe>-<key>.json`` of the run, by probe, in :meth:`RunDir.probe_results` order."""
    if not run.probes.is_dir():
        return []
    probes = sorted({match["probe"] for path in run.probes.iterdir() if (match := _KEYED.fullmatch(path.name))})
    return [
        OtherResult(probe, path, _record(path, probe))
        for probe in probes
        for path in run.probe_results(probe)
        if path.name != f"{probe}.json"
    ]


def _record(path: Path, probe: str) -> dict[str, Any] | None:
    try:
        record = read_json(path, "probe result")
    except (OSError, ValueError):
        return None
    ours = isinstance(record, dict) and record.get("format") == FORMAT and record.get("probe") == probe
    return record if ours else None


def _settings(record: dict[str, Any] | None) -> dict[str, Any] | None:
    """The settings of the request a stored result records (``None``: none recorded)."""
    request = (record or {}).get("request")
    settings = request.get("settings") if isinstance(request, dict) else None
    return settings if isinstance(settings, dict) else None


def setting_differences(settings: dict[str, Any], shown: dict[str, Any] | None) -> str:
    """``name=value (report: value)`` for each setting that differs from ``shown`` (the report's result's request;
    ``None``: the report shows none, so every setting is named)."""

    def text(value: Any) -> str:
        return json.dumps(value, separators=(",", ":"))

    if shown is None:
        return ", ".join(f"{name}={text(value)}" for name, value in settings.items()) + " (the report shows none)"
    names = [name for name in dict.fromkeys([*settings, *shown]) if settings.get(name) != shown.get(name)]
    return ", ".join(
        f"{name}={text(settings[name]) if name in settings else 'unset'} "
        f"(report: {text(shown[name]) if name in shown else 'unset'})"
        for name in names
    )


def _row(run: RunDir, other: OtherResult) -> list[str]:
    name = str(other.path.relative_to(run.root))
    settings = _settings(other.record)
    if other.record is None or settings is None:
        what = "not a probe result" if other.record is None else "a result that records no request"
        return [other.probe, name, what, "", ""]
    shown = _settings(_record(run.probe_result(other.probe), other.probe))
    provenance = other.record.get("provenance") if isinstance(other.record.get("provenance"), dict) else {}
    made = f"{provenance.get('created', 'unknown')} at {short_commit(provenance.get('commit'))}"
    state = "partial" if other.record.get("complete") is False else "complete"
    return [other.probe, name, state, made, setting_differences(settings, shown)]


def stored_section(report: Report) -> None:
    """Append the table of the run's other stored probe results (none: nothing)."""
    others = other_results(report.run)
    if not others:
        return
    report.add(Heading("Other stored probe results"))
    rows = [_row(report.run, other) for other in others]
    probes = sorted({other.probe for other in others})
    unreadable = sum(row[2] == "not a probe result" for row in rows)
    reading = (
        f"{len(rows)} stored result(s) of {len(probes)} probe(s) ({', '.join(probes)}) are not in the tables above, "
        "which show each probe's probes/<probe>.json; each is reused by a request of its settings"
        + (f"; {unreadable} file(s) named like a result hold none" if unreadable else "")
    )
    caption = (
        "Probe results of other settings in probes/ (a request of other settings keeps its own "
        "<probe>-<key>.json and its figures <figure>-<key>.png): each with the settings in which it differs from "
        "the result the report shows, when and at which commit it was made."
    )
    report.add(TableBlock(["probe", "file", "state", "made", "settings that differ"], rows, caption, reading))
