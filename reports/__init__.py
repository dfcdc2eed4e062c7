"""The batch report: a run's evaluation and probe results -> report.md / report.html (docs/architecture.md, "The house")."""
