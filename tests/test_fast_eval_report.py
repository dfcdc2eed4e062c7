"""The evaluation and the report end to end in seconds: the real ``run_evaluation`` and ``write_report``
on a synthetic run (tiny preset, random weights), with a stand-in environment and agent whose
successes are known start by start, so the counts in the eval file and the report's success table
can be checked against a reference computed here (paper Sec. 3.6)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from eva_lab.envs import Observation, Step, eval_seed
from tests.test_evaluate import make_run

EPISODES = 6
ACTION_DIM = 4


def solved(seed: int, refined: bool) -> bool:
    """Which starts each mode solves: the proposal the even seeds, the refinement those not divisible by 3."""
    return seed % 3 != 0 if refined else seed % 2 == 0


class SeedEnv:
    """Ends after the first step: a success exactly when :func:`solved` says so for the mode the action shows."""

    def __init__(self, task: str, **_settings) -> None:
        self.task, self.instruction, self.max_steps, self.seed = task, "reach", 8, 0
        self.action_bounds = (-np.ones(ACTION_DIM, np.float32), np.ones(ACTION_DIM, np.float32))

    def observation(self) -> Observation:
        return Observation(images={}, ee_pos=np.zeros(3), state=np.zeros(1))

    def reset(self, seed: int) -> Observation:
        self.seed = seed
        return self.observation()

    def step(self, action: np.ndarray, observe: bool = True) -> Step:
        return Step(self.observation() if observe else None, solved(self.seed, refined=action[0] > 0), True)

    def close(self) -> None:
        pass


class ModeAgent:
    """Acts +1 in refined mode and -1 in proposal mode (what :class:`SeedEnv` reads)."""

    horizon, action_dim = 8, ACTION_DIM

    def decide(self, observation, instruction, mode, steps, rounds, noise, refine=False, encoded=None, future=None):
        sign = 1.0 if mode == "refined" else -1.0
        return SimpleNamespace(actions=np.full((self.horizon, ACTION_DIM), sign, np.float32), timings_ms={"total": 1.0})


@pytest.fixture
def evaluated(tmp_path, monkeypatch):
    """A synthetic run with both modes evaluated on the stand-ins: (run, {mode: result})."""
    import eva_lab.eval.evaluate as evaluate
    from eva_lab.agent import EvaAgent
    from eva_lab.eval.evaluate import EvalRequest, run_evaluation

    monkeypatch.setattr(evaluate, "make_env", SeedEnv)
    monkeypatch.setattr(EvaAgent, "from_run", lambda *args, **kwargs: ModeAgent())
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
