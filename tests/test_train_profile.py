"""``eva-lab bench --train``: a training update profiled per phase, and the fused optimizer's equality."""

from __future__ import annotations

import json

import pytest
import torch

from eva_lab.config import preset
from eva_lab.model.bench import bench
from eva_lab.train import loop
from eva_lab.train.profile import TRAIN_PHASES, _trainer, profile_training


@pytest.mark.parametrize("stage", [1, 2, 3])
def test_profile_reports_every_phase_and_the_losses_repeat_for_a_seed(stage):
    first = profile_training(stage, "tiny", steps=2, warmup=1)
    again = profile_training(stage, "tiny", steps=2, warmup=1)
    assert tuple(first.phase_ms) == TRAIN_PHASES
    assert all(ms >= 0 for ms in first.phase_ms.values())
    assert first.phase_ms["forward"] > 0 and first.phase_ms["backward"] > 0 and first.phase_ms["optimizer"] > 0
    assert first.samples_per_s == pytest.approx(first.batch / (first.update_ms / 1e3))
    assert len(first.losses) == 1 + 2 * 2 and first.losses == again.losses
    assert (first.trainable < first.parameters) == (stage == 3)  # Stage 3 trains the refiner only


def _losses_and_weights(tmp_path, stage: int, steps: int) -> tuple[list[float], list[torch.Tensor]]:
    trainer = _trainer(preset("tiny"), stage, steps, tmp_path, seed=0)
    metrics = loop._Metrics(trainer.ctx.device)
    losses = []
    for _ in range(steps):
        metrics.reset()
        trainer.update(metrics)
        losses.append(float(metrics.sums["loss"]))
    return losses, [p.detach().clone() for p in trainer.trainable.values()]


@pytest.mark.parametrize("stage", [1, 2])
def test_fused_adamw_trains_as_the_per_parameter_loop_does(tmp_path, monkeypatch, stage):
    fused, fused_weights = _losses_and_weights(tmp_path / "fused", stage, 6)
    monkeypatch.setattr(loop, "FUSED_ADAMW_DEVICES", ())
    reference, reference_weights = _losses_and_weights(tmp_path / "loop", stage, 6)
    assert fused == pytest.approx(reference, rel=1e-5, abs=1e-6)
    assert fused[0] == reference[0]  # the first loss is before any update
    for a, b in zip(fused_weights, reference_weights):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_the_fused_optimizer_is_the_one_fit_builds_on_a_cpu(tmp_path):
    trainer = _trainer(preset("tiny"), 1, 1, tmp_path, seed=0)
    assert trainer.optimizer.defaults["fused"] is True


def test_bench_train_prints_the_profile_as_json(capsys):
    assert bench(preset="tiny", train=True, stage=2, repeats=1, warmup=0, json=True) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["stage"] == 2 and result["preset"] == "tiny" and set(result["phase_ms"]) == set(TRAIN_PHASES)
    assert result["batch"] == preset("tiny").train.batch_size and result["device"].startswith("cpu")


def test_bench_train_table(capsys):
    assert bench(preset="tiny", train=True, stage=1, repeats=1, warmup=0) == 0
    out = capsys.readouterr().out
    assert "samples/s" in out and all(phase in out for phase in TRAIN_PHASES)


def test_profile_refuses_a_stage_that_does_not_exist():
    with pytest.raises(ValueError, match="stage must be 1, 2 or 3, got 4"):
        profile_training(4, "tiny")
