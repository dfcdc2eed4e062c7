"""The evaluation and the report end to end in seconds: the real ``run_evaluation`` and ``write_report``
on a synthetic run (tiny preset, random weights), with a stand-in environment and agent whose
successes are known start by start, so the counts in the eval file and the report's success table
can be checked against a reference computed here (paper Sec. 3.6)."""

from __future__ import annotations

import pytest
import torch

from eva_lab.envs import eval_seed
from tests.stand_ins import SignAgent, StandInEnv
from tests.test_evaluate import make_run

EPISODES = 6


def solved(seed: int, refined: bool) -> bool:
    """Which starts each mode solves: the proposal the even seeds, the refinement those not divisible by 3."""
    return seed % 3 != 0 if refined else seed % 2 == 0


def stand_in_env(task: str, **settings) -> StandInEnv:
    """Solves a start at the first step exactly when :func:`solved` says so for the mode the action shows."""
    return StandInEnv(task, lambda seed, t, action: solved(seed, refined=action[0] > 0))


@pytest.fixture
def evaluated(tmp_path, monkeypatch):
    """A synthetic run with both modes evaluated on the stand-ins: (run, {mode: result})."""
    import eva_lab.eval.evaluate as evaluate
    from eva_lab.agent import EvaAgent
    from eva_lab.eval.evaluate import EvalRequest, run_evaluation

    monkeypatch.setattr(evaluate, "make_env", stand_in_env)
    monkeypatch.setattr(EvaAgent, "from_run", lambda *args, **kwargs: SignAgent())
    torch.manual_seed(0)
    run = make_run(tmp_path / "run")
    results = {
        mode: run_evaluation(run, EvalRequest(mode=mode, episodes_per_task=EPISODES, execute=4, max_steps=8))
        for mode in ("proposal", "refined")
    }
    return run, results


def test_the_eval_file_counts_the_successes_of_every_start(evaluated):
    _, results = evaluated
    for mode, result in results.items():
        expected = [solved(eval_seed(i, "test"), refined=mode == "refined") for i in range(EPISODES)]
        assert [e["success"] for e in result.data["episodes"]] == expected
        for summary in (result.overall, result.per_task["reach-v3"]):
            assert (summary["success"]["successes"], summary["success"]["n"]) == (sum(expected), EPISODES)
            assert summary["success"]["rate"] == pytest.approx(sum(expected) / EPISODES)


def test_the_report_tables_the_paired_successes_of_the_evaluations(evaluated):
    from reports.build import write_report

    run, results = evaluated
    written = write_report(run.root)
    section = written.markdown.read_text().split("## Closed-loop success", 1)[1].split("\n## ", 1)[0]
    seeds = [eval_seed(i, "test") for i in range(EPISODES)]
    pairs = [(solved(s, refined=False), solved(s, refined=True)) for s in seeds]
    counts = [pairs.count(pair) for pair in ((True, True), (True, False), (False, True), (False, False))]
    for task in ("reach-v3", "overall"):
        row = next(line for line in section.splitlines() if line.startswith(f"| {task} |"))
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        assert cells[-1] == "/".join(map(str, counts))
        for cell, mode in zip(cells[1:3], ("proposal", "refined")):
            success = results[mode].overall["success"]
            assert f"({success['successes']}/{success['n']})" in cell
    assert f"n = {EPISODES} paired episodes" in section
    assert "success (Stage 2 vs Stage 3)" not in [m.what for m in written.missing]
