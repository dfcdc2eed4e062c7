"""The report's inputs: a run's probe results, evaluations and figures, each checked before it is read.

The report reads only the run's own files: every probe JSON, evaluation and figure must resolve
(links followed) inside the run (figures inside its ``probes/``), and a probe's ``figure`` must
be a plain PNG file name there. A file that is not what it should be stops the report with one
:class:`ReportInputError` line naming the file and the command that remakes it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from eva_lab.eval.results import stored_results
from eva_lab.run import RunDir, read_json
from eva_lab.validate import path_component
from probes.common import FORMAT as PROBE_FORMAT
from reports.blocks import FigureBlock, Missing, Report

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class ReportInputError(ValueError):
    """A file the report reads that is not what it should be; the message names it and how to remake it."""


def _probe_command(run: RunDir, name: str) -> str:
    return f"eva-lab probe {name} --run {run.root}"


def _inside(run: RunDir, path: Path, folder: Path) -> Path:
    """``path`` if it resolves (links followed) inside ``folder`` of the run; a ``ValueError`` otherwise."""
    if not path.resolve().is_relative_to(folder.resolve()):
        raise ReportInputError(
            f"{path} resolves to {path.resolve()}, outside {folder}; the report reads only the run's own files "
            "-- replace the link with the file itself"
        )
    return path


@contextmanager
def reading(paths: Sequence[Path], what: str, command: str) -> Iterator[None]:
    """Turn a missing or malformed field of ``paths`` (a ``what``) into one ``ValueError`` naming the file(s).

    Errors that already name a file (:class:`ReportInputError`, or one naming one of ``paths``) pass unchanged.
    """
    try:
        yield
    except (KeyError, TypeError, IndexError, AttributeError, ValueError) as err:
        names = [str(p) for p in paths]
        if isinstance(err, ReportInputError) or (isinstance(err, ValueError) and any(n in str(err) for n in names)):
            raise
        raise ValueError(
            f"{' and '.join(names)} is not a complete {what} (missing or malformed field: {err!r}); rerun `{command}`"
        ) from None


FIGURE_PROBES = ("fidelity", "heatmap", "drift", "dream", "linear", "patching")
"""The probes whose result names a figure (``figure``: its PNG's file name in ``probes/``)."""


def load_probe(run: RunDir, name: str) -> dict[str, Any] | None:
    """``probes/<name>.json``, checked to be that probe's result (and its figure name checked); ``None`` if absent."""
    path = run.probe_result(name)
    if not path.is_file():
        return None
    data = read_json(_inside(run, path, run.probes), f"result of `eva-lab probe {name}`")
    if not (isinstance(data, dict) and data.get("format") == PROBE_FORMAT and data.get("probe") == name):
        raise ReportInputError(
            f"{path} is not a result of the {name} probe (expected a JSON object with format {PROBE_FORMAT!r} "
            f"and probe {name!r}); rerun `{_probe_command(run, name)}`"
        )
    if name in FIGURE_PROBES:
        probe_figure(run, data, name)
    return data


def probe_figure(run: RunDir, data: dict[str, Any], probe: str) -> Path:
    """The figure a probe result names: ``figure`` must be a PNG's plain file name in the run's ``probes/``.

    Anything else (a path, ``..``, an absolute name, a link that leaves ``probes/``) is refused
    with a ``ValueError`` naming the probe's JSON, so no file from elsewhere is ever embedded.
    """
    name, source = data.get("figure"), run.probe_result(probe)
    stem = name[: -len(".png")] if isinstance(name, str) and name.endswith(".png") else ""
    try:
        path = run.probe_figure(path_component("figure", stem))
    except ValueError:
        raise ReportInputError(
            f"{source} names figure {name!r}; expected the file name of a PNG in {run.probes} "
            f"-- rerun `{_probe_command(run, probe)}`"
        ) from None
    return _inside(run, path, run.probes) if path.exists() else path


def _eval_results(run: RunDir) -> list[tuple[Path, dict[str, Any]]]:
    """Every result in ``eval/``, each checked (:func:`eva_lab.eval.results.stored_results`, strict)."""
    return stored_results(run, strict=True)


def figure(report: Report, path: Path, caption: str, command: str) -> None:
    """A figure block, or a missing entry when its PNG is not on disk; a file that is not a PNG is refused."""
    if not path.is_file():
        report.add(Missing(f"figure {path.name}", command))
        return
    with open(path, "rb") as handle:
        if handle.read(len(PNG_SIGNATURE)) != PNG_SIGNATURE:
            raise ReportInputError(f"{path} is not a PNG image; rerun `{command}` to draw it again")
    report.add(FigureBlock(path, caption))
