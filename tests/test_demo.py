"""`eva-lab demo --quick`: the whole pipeline end to end, then again with every step skipped."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from eva_lab.demo import QUICK, demo  # noqa: E402
from eva_lab.run import RunDir  # noqa: E402


def test_quick_demo_runs_end_to_end_and_resumes_by_skipping(tmp_path):
    run = RunDir(tmp_path / "quick")
    assert demo(run=run.root, quick=True, workers=1) == 0
    summary = json.loads(run.demo_summary.read_text())
    statuses = {step["name"]: step["status"] for step in summary["steps"]}
    assert all(status == "ok" for status in statuses.values()), statuses
    assert {"collect", "encode", "train stage 1", "train stage 2", "train stage 3", "report"} <= set(statuses)
    for stage in ("stage1", "stage2", "stage3", "decoder"):
        assert run.checkpoint(stage).is_file(), stage
    evals = sorted(p.name for p in run.eval.glob("stage3_*.json"))
    assert any("_proposal_" in name for name in evals) and any("_refined_" in name for name in evals), evals
    result = json.loads(next(run.eval.glob("stage3_refined_*.json")).read_text())
    assert result["overall"]["success"]["n"] == QUICK.eval_episodes_per_task * len(QUICK.tasks)
    assert (run.probes / "invariance.json").is_file()
    assert (run.report / "report.md").is_file() and (run.report / "report.html").is_file()

    stamps = {p: p.stat().st_mtime_ns for p in run.checkpoints.glob("*.safetensors")}
    assert demo(run=run.root, quick=True, workers=1) == 0
    assert {p: p.stat().st_mtime_ns for p in run.checkpoints.glob("*.safetensors")} == stamps
