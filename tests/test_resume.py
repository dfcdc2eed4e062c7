"""Interrupted-and-resumed training ends bit for bit where uninterrupted training ends (fp32).

Each stage is trained twice on the same tiny synthetic run: once straight through, and once
with the sampler raising after a few batches (a crash between two checkpoints) followed by a
fresh ``train_stage(..., resume=True)``. Model weights, optimizer moments, schedule step and the
sampler and flow-noise generators all have to come back for the final checkpoints to match.
"""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file
from test_train import dynamics_episodes, make_run, read_log, tiny_config

import eva_lab.train.pipeline as pipeline
from eva_lab.train.distributed import DistContext
from eva_lab.train.stages import parse_variant

CRASH_AFTER = 7  # batches drawn before the crash; the last checkpoint is at step 4


class Crash(RuntimeError):
    pass


class CrashingSampler:
    """Delegates to a real sampler and raises on batch ``CRASH_AFTER + 1``."""

    def __init__(self, sampler):
        self.sampler = sampler
        self.generator = sampler.generator
        self.drawn = 0

    def sample(self, batch_size):
        if self.drawn == CRASH_AFTER:
            raise Crash("simulated crash")
        self.drawn += 1
        return self.sampler.sample(batch_size)


def _train(run, stage, episodes, variant="", resume=False):
    recipe = run.config().train
    return pipeline.train_stage(run, parse_variant(stage, variant), recipe, episodes, DistContext(), resume=resume)


@pytest.mark.parametrize(("stage", "variant"), [(1, ""), (2, ""), (3, "")])
def test_resumed_run_matches_uninterrupted_run_exactly(tmp_path, monkeypatch, stage, variant):
    config = tiny_config(
        bf16=False,
        batch_size=8,
        warmup_steps=3,
        stage1_steps=12,
        stage2_steps=12,
        stage3_steps=12,
        checkpoint_every=4,
        log_every=2,
    )
    episodes = dynamics_episodes(config, count=3, length=12)
    straight, interrupted = make_run(tmp_path / "straight", config), make_run(tmp_path / "interrupted", config)
    for earlier in range(1, stage):  # identical predecessors in both runs
        _train(straight, earlier, episodes)
        _train(interrupted, earlier, episodes)
    _train(straight, stage, episodes, variant)

    real = pipeline.make_sampler
    monkeypatch.setattr(pipeline, "make_sampler", lambda *a, **k: CrashingSampler(real(*a, **k)))
    with pytest.raises(Crash):
        _train(interrupted, stage, episodes, variant)
    name = parse_variant(stage, variant).checkpoint_name
    state = interrupted.checkpoints / f"{name}.resume.safetensors"
    assert state.exists() and load_file(str(state))  # the step-4 training state
    assert [r["step"] for r in read_log(interrupted, name)] == [2, 4, 6]
    monkeypatch.setattr(pipeline, "make_sampler", real)

    summary = _train(interrupted, stage, episodes, variant, resume=True)
    assert summary.step == 12 and not state.exists()
    expected, got = load_file(str(straight.checkpoint(name))), load_file(str(interrupted.checkpoint(name)))
    assert expected.keys() == got.keys()
    for key in expected:
        assert torch.equal(expected[key], got[key]), key
    # Steps logged after the checkpoint and before the crash are replaced, not duplicated.
    assert [r["step"] for r in read_log(interrupted, name)] == [2, 4, 6, 8, 10, 12]
    assert [r["loss"] for r in read_log(interrupted, name)] == pytest.approx(
        [r["loss"] for r in read_log(straight, name)], rel=0, abs=0
    )


def test_resume_without_saved_state_starts_afresh_and_a_fresh_start_discards_old_state(tmp_path, monkeypatch):
    config = tiny_config(bf16=False, batch_size=8, warmup_steps=3, stage1_steps=12, checkpoint_every=4, log_every=2)
    episodes = dynamics_episodes(config, count=3, length=12)
    run = make_run(tmp_path / "run", config)
    real = pipeline.make_sampler
    monkeypatch.setattr(pipeline, "make_sampler", lambda *a, **k: CrashingSampler(real(*a, **k)))
    with pytest.raises(Crash):
        _train(run, 1, episodes)
    state = run.checkpoints / "stage1.resume.safetensors"
    assert state.exists()
    with pytest.raises(Crash):  # no --resume: starts at step 0 and removes the stale state first
        _train(run, 1, episodes)
    assert [r["step"] for r in read_log(run, "stage1")] == [2, 4, 6]
    monkeypatch.setattr(pipeline, "make_sampler", real)
    other = tiny_config(
        bf16=False, batch_size=4, warmup_steps=3, stage1_steps=12, checkpoint_every=4, log_every=2
    ).train
    with pytest.raises(ValueError, match="batch_size=8 but this run has batch_size=4"):
        pipeline.train_stage(run, parse_variant(1, ""), other, episodes, DistContext(), resume=True)
    assert _train(run, 1, episodes, resume=True).step == 12
