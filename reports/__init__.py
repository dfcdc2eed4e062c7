"""The batch report: a run's evaluation and probe results -> report.md and report.html.

docs/architecture.md, "The house": the report only reads what earlier steps wrote.
"""
