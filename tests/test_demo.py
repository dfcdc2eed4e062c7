"""`eva-lab demo --quick`: the whole pipeline end to end, again with every step skipped, and killed and rerun.

One uninterrupted quick demo (built once for the module) is the reference: a second demo that
is killed in the middle of training (after a training state was saved, and again before one
was) and rerun each time must end with the same checkpoints, tensor for tensor, and the same
evaluation episodes.
"""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

import eva_lab.train.loop as loop  # noqa: E402
from eva_lab.demo import QUICK, demo  # noqa: E402
from eva_lab.envs import EVAL_SEED_OFFSET, HELDOUT_SEED_OFFSET  # noqa: E402
from eva_lab.run import RunDir  # noqa: E402

CHECKPOINTS = ("stage1", "stage2", "stage3", "decoder")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> RunDir:
    """An uninterrupted quick demo (one torch thread, as every test here runs)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run = RunDir(tmp_path_factory.mktemp("demo") / "quick")
        assert demo(run=run.root, quick=True, workers=1) == 0
    finally:
        torch.set_num_threads(before)
    return run


def test_quick_demo_runs_end_to_end_and_resumes_by_skipping(quick_run):
    run = quick_run
    summary = json.loads(run.demo_summary.read_text())
    statuses = {step["name"]: step["status"] for step in summary["steps"]}
    assert all(status == "ok" for status in statuses.values()), statuses
    assert {"collect", "encode", "train stage 1", "train stage 2", "train stage 3", "report"} <= set(statuses)
    names = list(statuses)
    assert names.index("collect") + 1 == names.index("collect held-out") == names.index("encode") - 1
    for stage in CHECKPOINTS:
        assert run.checkpoint(stage).is_file(), stage
    evals = sorted(p.name for p in run.eval.glob("stage3_*.json"))
    assert any("_proposal_" in name for name in evals) and any("_refined_" in name for name in evals), evals
    result = json.loads(next(run.eval.glob("stage3_refined_*.json")).read_text())
    assert result["overall"]["success"]["n"] == QUICK.eval_episodes_per_task * len(QUICK.tasks)
    invariance = json.loads((run.probes / "invariance.json").read_text())
    assert invariance["frames"]["source"].startswith("held-out demonstrations (heldout/")
    _assert_held_out_set(run)
    assert (run.report / "report.md").is_file() and (run.report / "report.html").is_file()

    stamps = {p: p.stat().st_mtime_ns for p in run.checkpoints.glob("*.safetensors")}
    assert demo(run=run.root, quick=True, workers=1) == 0
    assert {p: p.stat().st_mtime_ns for p in run.checkpoints.glob("*.safetensors")} == stamps


def _assert_held_out_set(run: RunDir) -> None:
    """The demo's held-out set: its size, its own seeds, encoded, and apart from the training demonstrations."""
    from eva_lab.data.demos import DemoFile

    with DemoFile(run.heldout.demos) as heldout, DemoFile(run.demos) as training:
        seeds = [d.seed for d in heldout]
        training_seeds = [d.seed for d in training]
    assert len(seeds) == QUICK.heldout_episodes_per_task * len(QUICK.tasks)
    assert len(training_seeds) == QUICK.episodes_per_task * len(QUICK.tasks)
    assert all(HELDOUT_SEED_OFFSET <= seed < EVAL_SEED_OFFSET for seed in seeds)
    assert set(training_seeds).isdisjoint(seeds)
    config = run.config()
    assert run.heldout.vision_features(config.vision.encoder, config.vision.resolution).is_file()


def _kill_training(monkeypatch, checkpoint: str, step: int) -> None:
    """The training step of ``checkpoint`` that would reach ``step`` raises ``KeyboardInterrupt`` (once)."""
    real = loop._Trainer.update

    def update(self, metrics):
        if self.state_path.name == f"{checkpoint}.resume.safetensors" and self.step + 1 == step:
            monkeypatch.setattr(loop._Trainer, "update", real)
            raise KeyboardInterrupt
        real(self, metrics)

    monkeypatch.setattr(loop._Trainer, "update", update)


def _episodes(run: RunDir) -> dict[str, list[tuple]]:
    """Each evaluation's episodes: task, index, seed, success, steps and decisions (no timings)."""
    keys = ("task", "episode", "seed", "success", "steps", "decisions")
    return {
        path.name: [tuple(e[k] for k in keys) for e in json.loads(path.read_text())["episodes"]]
        for path in sorted(run.eval.glob("*.json"))
    }


def test_a_demo_killed_mid_training_and_rerun_finishes_like_an_uninterrupted_one(
    quick_run, tmp_path, monkeypatch, capsys
):
    run = RunDir(tmp_path / "killed")
    every = run.ensure_config(QUICK.preset).train.checkpoint_every
    assert QUICK.stage_steps[1] > every > QUICK.stage_steps[2]
    _kill_training(monkeypatch, "stage2", every + 5)  # after the step-`every` training state
    with pytest.raises(KeyboardInterrupt):
        demo(run=run.root, quick=True, workers=1)
    assert run.resume_state("stage2").exists() and not run.checkpoint("stage3").exists()
    capsys.readouterr()
    _kill_training(monkeypatch, "stage3", 10)  # before any training state of stage 3
    with pytest.raises(KeyboardInterrupt):
        demo(run=run.root, quick=True, workers=1)
    assert f"stage2: resuming from step {every}" in capsys.readouterr().out
    assert not run.resume_state("stage2").exists()
    assert demo(run=run.root, quick=True, workers=1) == 0

    for name in CHECKPOINTS:
        expected, got = load_file(str(quick_run.checkpoint(name))), load_file(str(run.checkpoint(name)))
        assert expected.keys() == got.keys(), name
        assert all(torch.equal(expected[k], got[k]) for k in expected), name
    assert _episodes(run) == _episodes(quick_run) and _episodes(run)
