"""``eva-lab report --run R``: the batch report of one run (the ``report`` entry point).

The command over :func:`reports.build.write_report`, which builds and writes the report and
returns a :class:`reports.build.ReportFiles`, and with ``--results PATH`` over
:func:`reports.results.write_results`; the command prints what was written and missing.
"""

from __future__ import annotations

from pathlib import Path


def report(run: Path, results: Path | None = None) -> int:
    """Write runs/NAME/report/report.md and a self-contained report.html from the run's results.

    Reads only what earlier steps wrote (eval/*.json, probes/*.json and their figures) and
    reproduces the paper's Sec. 4.3 / App. A tables and figures for this run; results that are
    not there are listed as missing, with the command that makes them.

    Args:
        run: The run directory (runs/NAME).
        results: Also write the results document here (e.g. docs/results.md): the same sections,
            the step times of demo.json and the machines and commits the results record.
    """
    from reports.build import write_report
    from reports.results import check_results_path, write_results

    if results is not None:
        check_results_path(results)
    written = write_report(run)
    print(f"report: wrote {written.markdown} and {written.html}")
    if results is not None:
        print(f"report: wrote {write_results(written.report, results)}")
    if written.missing:
        print(f"report: {len(written.missing)} result(s) missing: " + "; ".join(m.what for m in written.missing))
    return 0
