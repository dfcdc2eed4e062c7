"""The diagnostic decoder: the library result, reuse of a trained checkpoint, the command, loading, the loss.

The run's own decoder (``train_decoder``, ``eva-lab decoder train --own``); the cached decoder is in
tests/test_decoder_cache.py. Every test points the decoder cache at its own temporary folder.
"""

from __future__ import annotations

import json
import math
import shutil

import pytest
import torch

from decoders import DecoderTraining, FeatureDecoder, load_decoder, reconstruction_loss, ssim, train_decoder
from decoders import cli as decoder_cli
from decoders.cache import CACHE_ENV
from decoders.fit import lr_factor
from decoders.measure import load_frames
from eva_lab.model.checkpoint import read_sidecar, sidecar_path
from eva_lab.run import RunDir
from tests.fixtures_tiny_run import DECODER_STEPS, private_copy

SETTINGS = {"batch_size": 8, "width": 16, "bf16": False}
"""The tiny run's decoder settings (tests/fixtures_tiny_run.py)."""


@pytest.fixture(autouse=True)
def private_decoder_cache(tmp_path, monkeypatch):
    """The decoder cache of every test here is its own empty folder (never the user's)."""
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "decoder-cache"))


def test_train_decoder_returns_its_result_and_prints_nothing(tiny_run, tmp_path, capsys):
    run = private_copy(tiny_run, tmp_path / "run")
    decoder_path = RunDir(run).decoder
    reused = train_decoder(run, steps=DECODER_STEPS, **SETTINGS)
    assert isinstance(reused, DecoderTraining) and not reused.trained
    assert reused.path == decoder_path and reused.metadata == read_sidecar(decoder_path)["metadata"]

    retrained = train_decoder(run, steps=2, **SETTINGS)
    assert retrained.trained and retrained.metadata["steps"] == 2
    assert retrained.metadata == read_sidecar(decoder_path)["metadata"]
    assert set(retrained.held_out) == {"l1", "ssim", "ssim_per_view", "frames"} and retrained.held_out["frames"] > 0
    assert set(retrained.held_out["ssim_per_view"]) == set(RunDir(run).config().vision.views)
    assert capsys.readouterr().out == "", "the library function prints nothing"
    assert sorted(p.name for p in decoder_path.parent.glob("decoder*")) == ["decoder.json", "decoder.safetensors"]
    assert isinstance(load_decoder(run), FeatureDecoder)


def test_decoder_command_prints_the_checkpoint_and_held_out_scores(tiny_run, tmp_path, capsys):
    run = private_copy(tiny_run, tmp_path / "run")
    assert decoder_cli.train(run, train_steps=DECODER_STEPS, own=True, **SETTINGS) == 0
    decoder_path = RunDir(run).decoder
    held_out = read_sidecar(decoder_path)["metadata"]["held_out"]
    printed = json.loads(capsys.readouterr().out)
    assert printed == {
        "decoder": str(decoder_path),
        "source": "run",
        "trained": False,
        "steps": DECODER_STEPS,
        "held_out": held_out,
    }


def test_load_decoder_is_none_without_a_complete_checkpoint(tiny_run, tmp_path):
    run = private_copy(tiny_run, tmp_path / "run")
    assert load_decoder(run).resolution == RunDir(run).config().vision.resolution
    sidecar_path(RunDir(run).decoder).unlink()
    assert load_decoder(run) is None


def test_bad_arguments_name_the_field(tmp_path):
    for kwargs, message in [
        ({"steps": 0}, "steps must be a positive integer, got 0"),
        ({"lr": 0.0}, "lr must be a finite number > 0, got 0.0"),
        ({"lr": float("nan")}, "lr must be a finite number > 0, got nan"),
        ({"batch_size": -1}, "batch_size must be a positive integer, got -1"),
        ({"seed": -1}, "seed must be an integer >= 0, got -1"),
        ({"bf16": "yes"}, "bf16 must be true or false, got 'yes'"),
    ]:
        with pytest.raises(ValueError, match=message):
            train_decoder(tmp_path / "run", **kwargs)
    assert not (tmp_path / "run").exists()


def test_widths_the_decoder_cannot_build_and_batches_larger_than_the_data_are_refused(tiny_run, tmp_path):
    run = private_copy(tiny_run, tmp_path / "run")
    before = read_sidecar(RunDir(run).decoder)
    config = RunDir(run).config()  # tiny: 64 px over a 4 x 4 grid, four upsampling blocks
    with pytest.raises(ValueError, match=r"width=24 gives channels \[24, 12, 8, 8, 8\] .* a power of two"):
        train_decoder(run, steps=2, **{**SETTINGS, "width": 24})
    with pytest.raises(ValueError, match=r"decoder width must be at most 1024 \(MAX_WIDTH\), got 4096"):
        FeatureDecoder(config, width=4096)
    with pytest.raises(ValueError, match=r"batch_size must be at most the \d+ training frames of .*, got 100000"):
        train_decoder(run, steps=2, **{**SETTINGS, "batch_size": 100_000})
    assert read_sidecar(RunDir(run).decoder) == before, "a refused training leaves the checkpoint as it was"


def test_loss_is_pixel_l1_plus_gradient_l1_plus_ssim_and_the_schedule_warms_up_then_decays():
    generator = torch.Generator().manual_seed(0)
    pred, target = torch.rand(2, 1, 3, 12, 13, generator=generator), torch.rand(2, 1, 3, 12, 13, generator=generator)
    l1 = (pred - target).abs().mean()
    dx = ((pred[..., :, 1:] - pred[..., :, :-1]) - (target[..., :, 1:] - target[..., :, :-1])).abs().mean()
    dy = ((pred[..., 1:, :] - pred[..., :-1, :]) - (target[..., 1:, :] - target[..., :-1, :])).abs().mean()
    torch.testing.assert_close(reconstruction_loss(pred, target), l1 + dx + dy)
    torch.testing.assert_close(reconstruction_loss(pred, target, gradient_weight=0.0), l1)
    with_ssim = reconstruction_loss(pred, target, gradient_weight=0.0, ssim_weight=2.0)
    torch.testing.assert_close(with_ssim, l1 + 2.0 * (1 - ssim(pred, target).mean()))
    assert [lr_factor(p, warmup=0.05) for p in (0.0, 0.049)] == [0.02, 0.5 * (1 + math.cos(math.pi * 0.049))]
    assert lr_factor(1.0) == 0.0 and lr_factor(2.0) == 0.0


def test_ssim_is_torchmetrics_ssim_and_differentiable():
    from torchmetrics.functional.image import structural_similarity_index_measure

    generator = torch.Generator().manual_seed(1)
    pred = torch.rand(3, 2, 3, 24, 20, generator=generator, requires_grad=True)
    target = (pred.detach() + 0.2 * torch.rand(3, 2, 3, 24, 20, generator=generator)).clamp(0, 1)
    ours = ssim(pred, target)
    reference = structural_similarity_index_measure(
        pred.detach().flatten(0, 1), target.flatten(0, 1), data_range=1.0, reduction="none"
    )
    assert ours.shape == (3, 2)
    torch.testing.assert_close(ours.detach().flatten(), reference, atol=1e-5, rtol=0)
    torch.testing.assert_close(ssim(target, target), torch.ones(3, 2))
    ours.sum().backward()
    assert pred.grad is not None and pred.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="SSIM needs images larger than 5 px"):
        ssim(torch.rand(1, 3, 5, 5), torch.rand(1, 3, 5, 5))


def test_with_no_demo_held_out_the_score_is_on_the_held_out_set_or_labelled_training_frames(tiny_run, tmp_path):
    run = private_copy(tiny_run, tmp_path / "run")
    rundir = RunDir(run)
    heldout_frames = len(load_frames(rundir.heldout, rundir.config(), holdout_every=0)[0])
    scored = train_decoder(run, steps=1, force=True, **SETTINGS)
    assert scored.metadata["held_out_frames"] == 0  # two demonstrations: neither is a tenth one
    assert scored.held_out["frames"] == heldout_frames > 0 and "training_frames" not in scored.metadata
    shutil.rmtree(rundir.heldout.root)
    labelled = train_decoder(run, steps=1, force=True, **SETTINGS)
    assert labelled.held_out is None and "held_out" not in labelled.metadata
    assert labelled.metadata["training_frames"]["frames"] == labelled.metadata["train_frames"]
    record = json.loads(decoder_cli._summary(labelled))
    assert "held_out" not in record and record["training_frames"] == labelled.metadata["training_frames"]
