"""Training stages, loop and checkpoints on tiny synthetic runs (paper Sec. 3, Alg. 1).

Synthetic data (all features live in a low-dimensional subspace so the tiny preset's width-32
modules can represent them):

* dynamics: o_{t+1} = o_t + a_t M for every token, so the Stage 1 target o_{t+n} is the current
  features shifted by a linear function of the kept actions' sum;
* two modes: episodes of group +1 show features +p and always act +1 on the first action
  dimension, group -1 shows -p and acts -1; the instruction is the same for both, so only the
  visual condition tells the policy which mode to produce.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import eva_lab.train.loop as loop_module
import eva_lab.train.pipeline as pipeline_module
from eva_lab.config import EvaConfig, TrainConfig, preset
from eva_lab.data.episodes import Episode
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.data.samplers import make_sampler
from eva_lab.run import RunDir
from eva_lab.train.cli import describe, train
from eva_lab.train.distributed import DistContext
from eva_lab.train.load import complete_checkpoint, load_eva
from eva_lab.train.loop import learning_rate, parameter_groups
from eva_lab.train.pipeline import TrainResult, train_checkpoint, train_stage
from eva_lab.train.raw_features import RawFeatureEncoder
from eva_lab.train.recipe import recipe_for
from eva_lab.train.variants import parse_variant

SUBSPACE = 6
SINGLE = DistContext()


# -- synthetic runs ------------------------------------------------------------------------
def tiny_config(**train_changes) -> EvaConfig:
    config = preset("tiny")
    return config.replace(train=dataclasses.replace(config.train, **train_changes)) if train_changes else config


def make_run(root: Path, config: EvaConfig) -> RunDir:
    run = RunDir(root)
    run.ensure_config(config=config)
    return run


def instruction_tokens(dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The one instruction of every synthetic run: 3 fixed tokens of width ``dim``."""
    return torch.linspace(-1, 1, 3 * dim).reshape(3, dim), torch.ones(3, dtype=torch.bool)


def dynamics_episodes(
    config: EvaConfig, count: int = 8, length: int = 24, seed: int = 0, episode_seed: int = 0
) -> list[Episode]:
    """o_{t+1} = o_t + a_t M for every token; o_0 = P (per token, shared) + s (per episode).

    ``seed`` fixes the world (P, M); ``episode_seed`` draws the episodes (s and the actions).
    """
    world = torch.Generator().manual_seed(seed)
    n, dv, da = config.vision.num_tokens, config.vision.feature_dim, config.action.dim
    basis = torch.randn(SUBSPACE, dv, generator=world) / math.sqrt(SUBSPACE)
    layout = torch.randn(n, SUBSPACE, generator=world) @ basis
    effect = torch.randn(da, dv, generator=world) * 0.5
    g = torch.Generator().manual_seed(1000 + episode_seed)
    text, mask = instruction_tokens(config.text.dim)
    episodes = []
    for i in range(count):
        actions = torch.randn(length, da, generator=g) * 0.5
        start = layout + torch.randn(SUBSPACE, generator=g) @ basis
        moved = torch.cat([torch.zeros(1, da), actions.cumsum(0)[:-1]]) @ effect  # sum of a_0..a_{t-1}
        features = start[None] + moved[:, None, :]
        episodes.append(Episode(f"demo_{i}", "dynamics", "move", features, actions, text, mask))
    return episodes


def two_mode_episodes(config: EvaConfig, count: int = 8, length: int = 40, seed: int = 1) -> list[Episode]:
    """Group s = +1 / -1 alternates; features s * p (+ small noise); actions (s, 0, 0, 0)."""
    g = torch.Generator().manual_seed(seed)
    n, dv, da = config.vision.num_tokens, config.vision.feature_dim, config.action.dim
    pattern = torch.randn(n, SUBSPACE, generator=g) @ (torch.randn(SUBSPACE, dv, generator=g) / math.sqrt(SUBSPACE))
    text, mask = instruction_tokens(config.text.dim)
    episodes = []
    for i in range(count):
        sign = 1.0 if i % 2 == 0 else -1.0
        features = sign * pattern[None].repeat(length, 1, 1) + 0.05 * torch.randn(length, n, dv, generator=g)
        actions = torch.zeros(length, da)
        actions[:, 0] = sign
        episodes.append(Episode(f"demo_{i}", "two-mode", "act", features, actions, text, mask))
    return episodes


def read_log(run: RunDir, name: str) -> list[dict]:
    return [json.loads(line) for line in run.train_log(name).read_text().splitlines()]


def weights(run: RunDir, name: str, prefix: str) -> dict[str, torch.Tensor]:
    tensors = load_file(str(run.checkpoint(name)))
    return {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}


def assert_equal_tensors(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys() and a
    for key in a:
        assert torch.equal(a[key], b[key]), key


def run_stage(
    run: RunDir, stage: int, episodes: list[Episode], variant: str = "", steps: int | None = None, bf16: bool = False
):
    """``train_stage`` in this process with the run's recipe (fp32 unless ``bf16``)."""
    recipe = recipe_for(run.config(), stage, steps, None, bf16, None)
    return train_stage(run, parse_variant(stage, variant), recipe, episodes, SINGLE)


# -- variants ------------------------------------------------------------------------------
def test_variants_parse_canonicalise_and_configure():
    config = preset("tiny")
    v = parse_variant(3, "wm-stage1+steps-1")
    assert v.name == "steps-1+wm-stage1" and v.checkpoint_name == "stage3-steps-1+wm-stage1"
    assert v.proposal_budget(config) == 1 and v.wm_stage1
    assert v.apply(config).policy.euler_steps == 1
    assert parse_variant(3, "").proposal_budget(config) == config.policy.euler_steps
    assert parse_variant(3, "steps-0").proposal_budget(config) == 0
    no_future = parse_variant(3, "no-future").apply(config).refiner
    assert (no_future.use_future, no_future.use_proposal) == (False, True)
    assert parse_variant(3, "no-proposal").apply(config).refiner.use_proposal is False
    assert parse_variant(2, "wm-frozen").checkpoint_name == "stage2-wm-frozen"
    assert parse_variant(2, "").checkpoint_name == "stage2" and parse_variant(1, "").checkpoint_name == "stage1"
    assert parse_variant(2, "raw-features").apply(config) == config


@pytest.mark.parametrize(
    ("stage", "text", "message"),
    [
        (3, "steps-1+bogus", "unknown Stage 3 variant token 'bogus'"),
        (2, "no-future", "unknown Stage 2 variant token 'no-future'"),
        (1, "wm-frozen", "Stage 1 has no variants"),
        (3, "steps-x", "unknown Stage 3 variant token 'steps-x'"),
        (3, "steps-1+steps-3", "twice"),
        (2, "wm-frozen+raw-features", "raw-features bypasses"),
        (3, "no-future+wm-stage1", "no-future removes"),
        (4, "", r"stage must be one of \(1, 2, 3\), got 4"),
    ],
)
def test_bad_variants_are_rejected(stage, text, message):
    with pytest.raises(ValueError, match=message):
        parse_variant(stage, text)


# -- schedule and parameter groups ---------------------------------------------------------
def test_learning_rate_warms_up_linearly_then_decays_by_cosine_to_min_lr():
    recipe = TrainConfig(lr=1e-3, min_lr=1e-5, warmup_steps=10)
    lrs = [learning_rate(step, 111, recipe) for step in range(111)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert lrs[10] == pytest.approx(1e-3)
    assert lrs[60] == pytest.approx(1e-5 + 0.5 * (1e-3 - 1e-5))
    assert all(a > b for a, b in zip(lrs[10:], lrs[11:]))
    assert lrs[-1] == pytest.approx(1e-5)


def test_weight_decay_applies_to_linear_weights_only():
    model = RawFeatureEncoder(preset("tiny"))
    decay, no_decay = parameter_groups(model, 0.1)
    assert decay["params"] == [model.proj_vision.weight] and decay["weight_decay"] == 0.1
    assert {id(p) for p in no_decay["params"]} == {id(model.proj_vision.bias), id(model.pos_current)} and no_decay[
        "weight_decay"
    ] == 0.0


# -- Stage 1 -------------------------------------------------------------------------------
def _wm_error(world_model, batch) -> tuple[float, float]:
    with torch.no_grad():
        predicted, _ = world_model(batch["current"], batch["actions"])
    return (predicted - batch["future"]).abs().mean().item(), (batch["current"] - batch["future"]).abs().mean().item()


def test_stage1_learns_action_conditioned_dynamics(tmp_path):
    config = tiny_config(
        lr=4e-3, min_lr=1e-4, warmup_steps=10, batch_size=32, stage1_steps=250, log_every=25, checkpoint_every=250
    )
    run = make_run(tmp_path / "run", config)
    episodes = dynamics_episodes(config, count=32)
    summary = run_stage(run, 1, episodes)
    assert summary.complete and summary.step == 250

    log = read_log(run, "stage1")
    assert [r["step"] for r in log] == list(range(25, 251, 25))
    assert {"loss", "loss_wm", "lr", "grad_norm", "samples_per_s", "elapsed_s"} <= log[0].keys()
    assert log[-1]["loss"] < 0.3 * log[0]["loss"]

    # Copying o_t is the best guess without the actions; the world model must beat it clearly
    # on fresh draws of (t, n), and still beat it on unseen episodes of the same world.
    eva, sidecar = load_eva(run.root, "stage1")
    normalizer = ActionNormalizer.load(run.normalization)
    seen = make_sampler(1, episodes, config, normalizer, seed=3).sample(256)
    unseen = make_sampler(1, dynamics_episodes(config, count=32, episode_seed=7), config, normalizer, seed=3).sample(
        256
    )
    model_error, copy_error = _wm_error(eva.world_model, seen)
    assert model_error < 0.6 * copy_error
    model_error, copy_error = _wm_error(eva.world_model, unseen)
    assert model_error < 0.9 * copy_error
    meta = sidecar["metadata"]
    assert meta["stage"] == 1 and meta["variant"] == "" and meta["step"] == meta["steps"] == 250
    assert meta["modules"] == ["world_model"] and meta["final_loss"] == pytest.approx(log[-1]["loss"])
    assert meta["wall_time_s"] > 0 and EvaConfig.from_dict(sidecar["config"]) == config.replace(
        train=dataclasses.replace(config.train, bf16=False)
    )


# -- Stages 2 and 3 ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def two_mode_run(tmp_path_factory):
    """Stage 1 (short), Stage 2 co-trained, Stage 3 on the two-mode data set."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        config = tiny_config(
            lr=2e-3,
            min_lr=1e-4,
            warmup_steps=10,
            batch_size=32,
            stage1_steps=30,
            stage2_steps=200,
            stage3_steps=100,
            log_every=10,
            checkpoint_every=1000,
        )
        run = make_run(tmp_path_factory.mktemp("two-mode"), config)
        episodes = two_mode_episodes(config)
        for stage in (1, 2, 3):
            run_stage(run, stage, episodes)
    finally:
        torch.set_num_threads(before)
    return run, episodes


def test_stage2_policy_generates_the_mode_its_visual_condition_shows(two_mode_run):
    run, episodes = two_mode_run
    eva, sidecar = load_eva(run.root, "stage2")
    assert eva.refiner is None and sidecar["metadata"]["modules"] == ["policy", "world_model"]
    assert set(sidecar["metadata"]["loss_components"]) == {"fm", "wm"}
    normalizer = ActionNormalizer.load(run.normalization)
    g = torch.Generator().manual_seed(0)
    for episode in episodes[:2]:
        sign = float(episode.actions[0, 0])
        features = episode.features[:16].float()
        text = episode.text_tokens.float()[None].expand(16, -1, -1)
        mask = episode.text_mask[None].expand(16, -1)
        decision = eva.act(features, text, mask, mode="proposal", generator=g)
        raw = normalizer.unnormalize(decision.executed)
        per_sample = raw[:, : raw.shape[1] // 2, 0].mean(dim=1)  # the chunk's first half (no episode-end padding)
        assert torch.all(per_sample * sign > 0.5), (sign, per_sample)
        assert (per_sample.mean() - sign).abs() < 0.2


def test_stage2_co_trains_the_world_model_from_stage1(two_mode_run):
    run, _ = two_mode_run
    stage1, stage2 = weights(run, "stage1", "world_model."), weights(run, "stage2", "world_model.")
    assert stage1.keys() == stage2.keys()
    assert any(not torch.equal(stage1[k], stage2[k]) for k in stage1)


def test_stage3_trains_the_refiner_and_leaves_world_model_and_policy_bitwise_unchanged(two_mode_run):
    run, _ = two_mode_run
    log = read_log(run, "stage3")
    assert log[-1]["loss_refine"] < 0.5 * log[0]["loss_refine"]
    for prefix in ("world_model.", "policy."):
        assert_equal_tensors(weights(run, "stage2", prefix), weights(run, "stage3", prefix))
    eva, sidecar = load_eva(run.root, "stage3")
    assert sidecar["metadata"]["proposal_steps"] == run.config().policy.euler_steps
    assert sidecar["metadata"]["modules"] == ["policy", "refiner", "world_model"]
    assert eva.refiner is not None and eva.imagine_world_model is None


def test_stage2_wm_frozen_trains_only_the_policy(two_mode_run):
    run, episodes = two_mode_run
    run_stage(run, 2, episodes, "wm-frozen", steps=10)
    assert_equal_tensors(weights(run, "stage1", "world_model."), weights(run, "stage2-wm-frozen", "world_model."))
    assert not torch.equal(
        weights(run, "stage2", "policy.")["head.weight"], weights(run, "stage2-wm-frozen", "policy.")["head.weight"]
    )
    assert (
        set(read_log(run, "stage2-wm-frozen")[0]) >= {"loss_fm"}
        and "loss_wm" not in read_log(run, "stage2-wm-frozen")[0]
    )


def test_stage2_raw_features_policy_reads_projected_encoder_features(two_mode_run):
    run, episodes = two_mode_run
    run_stage(run, 2, episodes, "raw-features", steps=10)
    eva, sidecar = load_eva(run.root, "stage2-raw-features")
    assert isinstance(eva.world_model, RawFeatureEncoder)
    assert sidecar["metadata"]["modules"] == ["imagine_world_model", "policy", "world_model"]
    assert_equal_tensors(
        weights(run, "stage1", "world_model."), weights(run, "stage2-raw-features", "imagine_world_model.")
    )
    features = episodes[0].features[:4].float()
    text, mask = episodes[0].text_tokens.float()[None].expand(4, -1, -1), episodes[0].text_mask[None].expand(4, -1)
    decision = eva.act(features, text, mask, mode="proposal", generator=torch.Generator().manual_seed(0), imagine=True)
    with torch.no_grad():
        expected = (
            eva.world_model.proj_vision(eva.world_model.feature_norm.normalize(features)) + eva.world_model.pos_current
        )
    assert torch.equal(decision.c_t, expected)
    assert decision.proposal_future.shape == features.shape
    stage1 = load_eva(run.root, "stage1")[0].world_model
    assert torch.equal(eva.world_model.feature_norm.mean, stage1.feature_norm.mean)  # statistics inherited from Stage 1


def test_stage3_variants_keep_their_switches_budget_and_imagination_model(two_mode_run):
    run, episodes = two_mode_run
    run_stage(run, 3, episodes, "wm-stage1+steps-1", steps=6)
    eva, sidecar = load_eva(run.root, "stage3-steps-1+wm-stage1")
    assert sidecar["metadata"]["proposal_steps"] == 1 and sidecar["config"]["policy"]["euler_steps"] == 1
    assert_equal_tensors(
        weights(run, "stage1", "world_model."), weights(run, "stage3-steps-1+wm-stage1", "imagine_world_model.")
    )
    assert_equal_tensors(
        weights(run, "stage2", "world_model."), weights(run, "stage3-steps-1+wm-stage1", "world_model.")
    )
    assert (
        eva.imagine_world_model is not None
        and eva.act(
            episodes[0].features[:2].float(),
            episodes[0].text_tokens.float()[None].expand(2, -1, -1),
            episodes[0].text_mask[None].expand(2, -1),
        ).steps
        == 1
    )

    run_stage(run, 3, episodes, "no-future", steps=6)
    eva, sidecar = load_eva(run.root, "stage3-no-future")
    assert sidecar["config"]["refiner"]["use_future"] is False and not eva.refiner.use_future
    assert not any(k.startswith("refiner.proj_future") for k in load_file(str(run.checkpoint("stage3-no-future"))))


def test_bf16_autocast_trains_with_finite_losses(tmp_path):
    config = tiny_config(stage1_steps=4, log_every=2, checkpoint_every=4)
    run = make_run(tmp_path / "run", config)
    summary = run_stage(run, 1, dynamics_episodes(config, count=2), bf16=True)
    assert math.isfinite(summary.loss) and complete_checkpoint(run.root, "stage1") is not None
    assert complete_checkpoint(run.root, "stage1")["metadata"]["bf16"] is True


def test_later_stages_need_their_finished_predecessor(tmp_path):
    config = tiny_config()
    run = make_run(tmp_path / "run", config)
    with pytest.raises(ValueError, match="starts from checkpoint 'stage1'"):
        run_stage(run, 2, dynamics_episodes(config, count=2))
    with pytest.raises(ValueError, match="starts from checkpoint 'stage2'"):
        run_stage(run, 3, dynamics_episodes(config, count=2))


# -- the `eva-lab train` command on a run directory ----------------------------------------
class _FakeVision:
    """Stands in for the frozen vision encoder: N tokens of width d_v per frame."""

    def __init__(self, config: EvaConfig):
        self.feature_dim, self.patches = config.vision.feature_dim, config.vision.patches_per_view

    def to(self, device):
        return self

    def patches_per_view(self, resolution: int) -> int:
        return self.patches


class _FakeText:
    def __init__(self, config: EvaConfig):
        self.dim = config.text.dim

    def to(self, device):
        return self

    def encode(self, texts, max_tokens):
        tokens, mask = instruction_tokens(self.dim)
        return tokens[None].expand(len(texts), -1, -1), mask[None].expand(len(texts), -1)


def encode_two_mode_run(
    run: RunDir, config: EvaConfig, monkeypatch, count: int = 4, length: int = 12, first: int = 0
) -> None:
    """demos.h5 through DemoWriter (the episodes of seeds ``first`` to ``count - 1``, added to those it holds),
    encoded by ``encode_run`` with stand-in encoders.

    A frame's pixels hold its episode's sign (255 for +1, 0 for -1); the stand-in vision encoder
    turns that into features sign * p, and the actions are (sign, 0, 0, 0) as in ``two_mode_episodes``.
    """
    from eva_lab.data.demos import Demo, DemoWriter
    from eva_lab.encoders import registry, vision
    from eva_lab.encoders.cache import encode_run

    pattern = torch.randn(
        config.vision.num_tokens, config.vision.feature_dim, generator=torch.Generator().manual_seed(5)
    )

    def encode_views(encoder, images, views, batch_size, resolution):
        sign = torch.from_numpy(images[views[0]][:, 0, 0, 0].astype(np.float32)) / 127.5 - 1
        return sign[:, None, None] * pattern

    monkeypatch.setattr(registry, "vision_encoder", lambda name, **kw: _FakeVision(config))
    monkeypatch.setattr(registry, "text_encoder", lambda name, **kw: _FakeText(config))
    monkeypatch.setattr(vision, "encode_views", encode_views)
    with DemoWriter(run.demos) as writer:
        for seed in range(first, count):
            sign = 1 if seed % 2 == 0 else -1
            actions = np.zeros((length, config.action.dim), np.float32)
            actions[:, 0] = sign
            images = {
                view: np.full((length, 4, 4, 3), 255 if sign > 0 else 0, np.uint8) for view in config.vision.views
            }
            writer.add(
                Demo(
                    f"demo_{seed}",
                    actions,
                    images,
                    None,
                    None,
                    np.arange(length) == length - 1,
                    "two-mode",
                    "act",
                    seed,
                    True,
                )
            )
    encode_run(
        run.root,
        config.vision.encoder,
        config.text.encoder,
        resolution=config.vision.resolution,
        views=config.vision.views,
        max_tokens=config.text.max_tokens,
        progress=False,
    )


def _checkpoint_id(run: RunDir, name: str) -> str:
    return json.loads(run.checkpoint(name).with_suffix(".json").read_text())["checkpoint_id"]


def test_train_command_trains_each_stage_from_the_cache_and_skips_finished_checkpoints(tmp_path, capsys, monkeypatch):
    from eva_lab.cli import run as run_command

    config = tiny_config(batch_size=8, stage1_steps=4, stage2_steps=4, stage3_steps=4, checkpoint_every=2, log_every=2)
    run = make_run(tmp_path / "run", config)
    encode_two_mode_run(run, config, monkeypatch)

    assert run_command("train", ["--run", str(run.root), "--stage", "1", "--no-bf16"]) == 0
    assert complete_checkpoint(run.root, "stage1", steps=4)["metadata"]["bf16"] is False
    stats = run.normalization.read_text()
    assert len(read_log(run, "stage1")) == 2
    first = _checkpoint_id(run, "stage1")
    assert f"train: {run.checkpoint('stage1')} at step 4, loss " in capsys.readouterr().out

    assert train(run.root, stage=1) == 0  # finished: kept as it is
    assert "already trained to 4 steps; skipping" in capsys.readouterr().out
    assert _checkpoint_id(run, "stage1") == first
    kept = train_checkpoint(run.root, stage=1)  # the library reports the same and prints nothing
    assert kept == TrainResult(checkpoint=run.checkpoint("stage1"), steps=4, summary=None) and kept.skipped
    assert capsys.readouterr().out == "" and describe(kept).endswith("already trained to 4 steps; skipping")
    refusal = r"stage1\.safetensors is finished with another recipe \(train\.stage1_steps: finished 4, asked 6\)"
    with pytest.raises(ValueError, match=refusal + r".*new variant name .*--restart to move"):
        train(run.root, stage=1, train_steps=6, bf16=False)  # another step count: the finished checkpoint survives
    assert _checkpoint_id(run, "stage1") == first and not run.resume_state("stage1").exists()
    # --restart: moved aside, trained again
    assert train(run.root, stage=1, train_steps=6, bf16=False, restart=True) == 0
    (aside,) = run.checkpoints.glob("stage1.replaced-*")
    assert json.loads((aside / "stage1.json").read_text())["checkpoint_id"] == first
    assert _checkpoint_id(run, "stage1") != first and complete_checkpoint(run.root, "stage1", steps=6) is not None
    assert [r["step"] for r in read_log(run, "stage1")] == [2, 4, 6]
    assert "at step 6, loss" in capsys.readouterr().out

    trained = train_checkpoint(run.root, stage=2, bf16=False)
    assert not trained.skipped and trained.summary.complete and trained.summary.steps == 4
    assert capsys.readouterr().out == "" and complete_checkpoint(run.root, "stage2", steps=4) is not None
    assert train(run.root, stage=3, variant="wm-stage1+steps-1", bf16=False, seed=3) == 0
    sidecar = complete_checkpoint(run.root, "stage3-steps-1+wm-stage1", steps=4)
    assert sidecar["metadata"]["proposal_steps"] == 1 and sidecar["config"]["train"]["seed"] == 3
    assert run.normalization.read_text() == stats  # fitted once, reused by every stage
    with pytest.raises(ValueError, match="created with preset 'tiny', not 'small'"):
        train(run.root, stage=1, preset="small")
    with pytest.raises(ValueError, match="unknown Stage 3 variant token"):
        train(run.root, stage=3, variant="no-world")


def test_load_eva_and_complete_checkpoint_say_why_a_checkpoint_is_unusable(tmp_path):
    from eva_lab.model.checkpoint import save_checkpoint
    from eva_lab.model.world_model import WorldModel

    config = tiny_config()
    run = make_run(tmp_path / "run", config)
    with pytest.raises(
        ValueError, match=r"no checkpoint at .*stage3\.safetensors; train it with `eva-lab train --run .* --stage 3`"
    ):
        load_eva(run.root, "stage3")
    save_checkpoint(run.checkpoint("stage1"), WorldModel(config), config, {"note": "not from eva-lab train"})
    with pytest.raises(ValueError, match="is not a training checkpoint"):
        load_eva(run.root, "stage1")
    assert complete_checkpoint(run.root, "stage1") is None
    run.checkpoint("stage1").write_bytes(b"truncated")
    damaged = r"not a readable safetensors file.*; retrain it with `eva-lab train --run .* --stage 1 --restart`"
    with pytest.raises(ValueError, match=damaged):
        load_eva(run.root, "stage1")
    with pytest.raises(ValueError, match=damaged):  # damaged is never taken for "not trained yet"
        complete_checkpoint(run.root, "stage1")
    with pytest.raises(ValueError, match=damaged):
        run_stage(run, 2, dynamics_episodes(config, count=2))


def _tiny_trained_run(tmp_path, monkeypatch, stages=(1,)) -> tuple[RunDir, EvaConfig]:
    config = tiny_config(batch_size=8, stage1_steps=4, stage2_steps=4, stage3_steps=4, checkpoint_every=2, log_every=2)
    run = make_run(tmp_path / "run", config)
    encode_two_mode_run(run, config, monkeypatch)
    for stage in stages:
        train_checkpoint(run.root, stage=stage)
    return run, config


def _randomise_tensors(path: Path) -> None:
    """Overwrite every float tensor of safetensors file ``path`` with finite random numbers, header ids kept."""
    from safetensors.torch import save_file

    raw = path.read_bytes()
    header = json.loads(raw[8 : 8 + int.from_bytes(raw[:8], "little")])
    tensors = {k: torch.randn_like(v) if v.is_floating_point() else v for k, v in load_file(str(path)).items()}
    save_file(tensors, str(path), metadata=header["__metadata__"])


def test_a_finished_checkpoint_with_changed_tensors_is_refused_and_restart_retrains_it(tmp_path, monkeypatch):
    run, _ = _tiny_trained_run(tmp_path, monkeypatch)
    _randomise_tensors(run.checkpoint("stage1"))
    message = r"stage1\.safetensors: tensors do not match the hash in its sidecar.*--stage 1 --restart`"
    with pytest.raises(ValueError, match=message):
        load_eva(run.root, "stage1")
    with pytest.raises(ValueError, match=message):
        train_checkpoint(run.root, stage=1)  # not "already trained; skipping"
    with pytest.raises(ValueError, match=message):
        train_checkpoint(run.root, stage=2)  # nor a base to build on
    retrained = train_checkpoint(run.root, stage=1, restart=True)
    assert not retrained.skipped and load_eva(run.root, "stage1")[1]["metadata"]["step"] == 4
    assert train_checkpoint(run.root, stage=1, restart=True).summary is not None  # restart: trained again


def test_training_checks_its_checkpoints_against_an_edited_config_json(tmp_path, monkeypatch):
    run, config = _tiny_trained_run(tmp_path, monkeypatch)
    wider = config.replace(world_model=dataclasses.replace(config.world_model, dim=48))
    run.config_path.write_text(wider.to_json())
    field = r"world_model\.dim: checkpoint 32, config\.json 48"
    with pytest.raises(ValueError, match=field):
        train_checkpoint(run.root, stage=1)  # the finished stage 1 contradicts config.json
    with pytest.raises(ValueError, match=field):
        train_checkpoint(run.root, stage=2)  # building on it
    with pytest.raises(ValueError, match=field):
        load_eva(run.root, "stage1")


def test_a_resumed_training_checks_config_json_too(tmp_path, monkeypatch):
    config = tiny_config(batch_size=8, stage1_steps=6, checkpoint_every=2, log_every=2)
    run = make_run(tmp_path / "run", config)
    encode_two_mode_run(run, config, monkeypatch)
    real = pipeline_module.train_stage

    def killed(*args, **kwargs):
        monkeypatch.setattr(loop_module._Trainer, "update", _interrupt_at_step_3)
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline_module, "train_stage", killed)
    with pytest.raises(KeyboardInterrupt):
        train_checkpoint(run.root, stage=1)
    monkeypatch.undo()
    assert run.resume_state("stage1").exists()
    run.config_path.write_text(config.replace(world_model=dataclasses.replace(config.world_model, depth=3)).to_json())
    with pytest.raises(ValueError, match=r"saved under other settings \(config\.world_model\.depth: saved 2, now 3\)"):
        train_checkpoint(run.root, stage=1)


_REAL_UPDATE = loop_module._Trainer.update


def _interrupt_at_step_3(trainer, metrics):
    if trainer.step == 2:
        raise KeyboardInterrupt
    _REAL_UPDATE(trainer, metrics)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (dict(stage=4), r"stage must be one of \(1, 2, 3\), got 4"),
        (dict(steps=0), "steps must be an integer from 1 to 10000000 .MAX_TRAIN_STEPS., got 0"),
        (dict(steps=-1), "steps must be an integer from 1 to 10000000 .MAX_TRAIN_STEPS., got -1"),
        (dict(batch_size=0), "batch_size must be a positive integer, got 0"),
        (dict(seed=-1), "seed must be an integer from 0 to 9223372036854775807"),
        (dict(seed=2**64), "seed must be an integer from 0 to"),
        (dict(bf16="yes"), "bf16 must be true or false"),
        (dict(device="bogus"), "device must be a torch device such as 'cpu' or 'cuda', got 'bogus'"),
        (dict(preset="huge"), "unknown preset 'huge'"),
        (dict(variant="no-world", stage=3), "unknown Stage 3 variant token 'no-world'"),
    ],
)
def test_bad_training_arguments_are_refused_before_anything_is_written(tmp_path, changes, message):
    root = tmp_path / "new"
    with pytest.raises(ValueError, match=message):
        train_checkpoint(**({"run": root, "stage": 1} | changes))
    assert not root.exists()


def test_a_failed_train_on_a_new_run_writes_no_config_so_the_intended_preset_is_accepted(tmp_path, monkeypatch):
    root = tmp_path / "new"
    with pytest.raises((ValueError, OSError)):
        train_checkpoint(root, stage=1)  # no --preset and nothing collected yet
    assert not RunDir(root).config_path.exists()
    config = tiny_config(batch_size=8, stage1_steps=2, checkpoint_every=2, log_every=2)
    encode_two_mode_run(RunDir(root), config, monkeypatch)
    assert train_checkpoint(root, stage=1, preset="tiny", steps=2).summary.complete
    assert RunDir(root).config().name == "tiny"


def test_a_batch_larger_than_the_episodes_is_refused_naming_the_limit(tmp_path, monkeypatch):
    run, _ = _tiny_trained_run(tmp_path, monkeypatch, stages=())
    with pytest.raises(ValueError, match=r"batch size 1000 is larger than the 48 frames .*--batch-size 48 or less"):
        train_checkpoint(run.root, stage=1, batch_size=1000)
    assert not run.checkpoint("stage1").exists()


def test_a_config_json_missing_a_field_takes_it_from_the_runs_preset_never_a_default(tmp_path, monkeypatch):
    """A ``config.json`` without ``train.stage3_steps`` is the preset's 60 steps, not the dataclass's 2000."""
    run = make_run(tmp_path / "run", tiny_config())
    data = json.loads(run.config_path.read_text())
    del data["train"]["stage3_steps"]
    run.config_path.write_text(json.dumps(data))
    assert run.config().train.stage3_steps == 60 != TrainConfig().stage3_steps
    data["name"] = "custom"
    run.config_path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"lacks train\.stage3_steps and its name 'custom' is no preset"):
        run.config()
    run.config_path.write_text(run.config_path.read_text().replace('"name": "custom"', '"name": "tiny", "name": "x"'))
    with pytest.raises(ValueError, match="names the key 'name' twice"):
        run.config()


def test_a_checkpoint_built_on_a_retrained_one_is_stale_and_retrained_with_the_old_kept(tmp_path, monkeypatch):
    """Stage 2 records the Stage 1 save and normalization.json it read; a change of either retrains it."""
    from eva_lab.train.load import stale_inputs
    from eva_lab.train.variants import parse_variant

    run, _ = _tiny_trained_run(tmp_path, monkeypatch, stages=(1, 2))
    variant = parse_variant(2, "")
    sidecar = complete_checkpoint(run.root, "stage2")
    assert set(sidecar["metadata"]["inputs"]) == {"stage1", "normalization.json"}
    assert stale_inputs(run, variant, sidecar) == "" and train_checkpoint(run.root, stage=2).skipped
    first = _checkpoint_id(run, "stage2")
    train_checkpoint(run.root, stage=1, restart=True)
    was = sidecar["metadata"]["inputs"]["stage1"]
    assert stale_inputs(run, variant, sidecar).startswith(f"it read save {was} of stage1, which is now save")
    assert not train_checkpoint(run.root, stage=2).skipped and _checkpoint_id(run, "stage2") != first
    (aside,) = run.checkpoints.glob("stage2.replaced-*")
    assert json.loads((aside / "stage2.json").read_text())["checkpoint_id"] == first
    run.normalization.write_text(run.normalization.read_text() + "\n")  # other statistics file
    reason = stale_inputs(run, variant, complete_checkpoint(run.root, "stage2"))
    assert reason.startswith("it was trained with normalization.json ")
    legacy = {**sidecar, "metadata": {k: v for k, v in sidecar["metadata"].items() if k != "inputs"}}
    assert stale_inputs(run, variant, legacy) == ""  # trained before inputs were recorded: its start point only


def test_more_demonstrations_make_the_checkpoints_trained_on_fewer_stale_and_refit_the_statistics(
    tmp_path, monkeypatch
):
    """``eva-lab collect`` adding episodes to a trained run: Stage 1 and Stage 2 retrain on all of them, with
    action statistics fitted on all of them, as a run collected with all of them from the start would."""
    from eva_lab.train.load import stale_inputs
    from eva_lab.train.variants import parse_variant

    run, config = _tiny_trained_run(tmp_path, monkeypatch, stages=(1, 2))
    stats = run.normalization.read_text()
    encode_two_mode_run(run, config, monkeypatch, count=6, first=4)
    grown = f"it was trained on 4 demonstrations, and {run.demos} now holds 6"
    assert stale_inputs(run, parse_variant(1, ""), complete_checkpoint(run.root, "stage1")) == grown
    assert not train_checkpoint(run.root, stage=1).skipped
    assert run.normalization.read_text() != stats and ActionNormalizer.load(run.normalization).frames == 6 * 12
    reason = stale_inputs(run, parse_variant(2, ""), complete_checkpoint(run.root, "stage2"))
    assert reason.startswith(grown + "; it read save ") and "it was trained with normalization.json " in reason
    assert not train_checkpoint(run.root, stage=2).skipped and train_checkpoint(run.root, stage=2).skipped
    assert complete_checkpoint(run.root, "stage2")["metadata"]["episodes"] == 6


@pytest.mark.parametrize("width", [4, 7])
def test_a_new_runs_configuration_takes_the_action_dimension_of_its_demonstrations(tmp_path, width):
    """A preset names the model's shape; LIBERO's 7-d (or Meta-World's 4-d) actions come from the run's data."""
    from eva_lab.data.demos import Demo, DemoWriter

    run = RunDir(tmp_path / "run")
    run.root.mkdir()
    rng = np.random.default_rng(0)
    demo = Demo(
        key="",
        actions=rng.uniform(-1, 1, (3, width)).astype(np.float32),
        images={v: np.zeros((3, 8, 8, 3), np.uint8) for v in ("agentview", "eye_in_hand")},
        ee_pos=None,
        states=None,
        dones=np.array([False, False, True]),
        task="t",
        instruction="do t",
        seed=0,
        success=True,
    )
    with DemoWriter(run.demos, attrs={"resolution": 8}) as writer:
        writer.add(demo)
    config = pipeline_module._planned_config(run, "tiny")
    assert config.action.dim == width
    assert config.replace(action=preset("tiny").action) == preset("tiny")  # nothing else differs from the preset
    assert pipeline_module._planned_config(RunDir(tmp_path / "empty"), "tiny") == preset("tiny")
