"""``eva-lab report --run R``: the batch report of one run (the ``report`` entry point).

The command over :func:`reports.build.write_report`, which builds and writes the report and
returns a :class:`reports.build.ReportFiles`; the command prints what was written and missing.
"""

from __future__ import annotations

from pathlib import Path


def report(run: Path) -> int:
    """Write runs/NAME/report/report.md and a self-contained report.html from the run's results.

    Reads only what earlier steps wrote (eval/*.json, probes/*.json and their figures) and
    reproduces the paper's Sec. 4.3 / App. A tables and figures for this run; results that are
    not there are listed as missing, with the command that makes them.

    Args:
        run: The run directory (runs/NAME).
    """
    from reports.build import write_report

    written = write_report(run)
    print(f"report: wrote {written.markdown} and {written.html}")
    if written.missing:
        print(f"report: {len(written.missing)} result(s) missing: " + "; ".join(m.what for m in written.missing))
    return 0
