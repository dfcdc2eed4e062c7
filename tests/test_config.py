"""Configs and presets (eva_lab.config): validation on creation, JSON round trip, the paper preset."""

from __future__ import annotations

import json

import pytest

from eva_lab.config import (
    PRESETS,
    ActionConfig,
    EvaConfig,
    PolicyConfig,
    RefinerConfig,
    TextConfig,
    TrainConfig,
    VisionConfig,
    WorldModelConfig,
    differences,
    preset,
)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_validate_and_round_trip_through_json(name):
    config = preset(name)
    assert config.name == name
    again = EvaConfig.from_json(config.to_json())
    assert again == config
    assert isinstance(again.vision.views, tuple) and isinstance(again.train.betas, tuple)
    assert EvaConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_paper_preset_matches_the_paper():
    config = preset("paper")
    assert config.vision.num_tokens == 512 and config.vision.feature_dim == 384
    assert config.vision.encoder == "dinov3" and config.vision.resolution == 256 and len(config.vision.views) == 2
    assert config.vision.patches_per_view == (256 // 16) ** 2
    assert config.action.horizon == 16 and config.action.dim == 7
    assert config.policy.euler_steps == 5
    for module in (config.world_model, config.policy, config.refiner):
        assert (module.dim, module.heads, module.depth) == (1024, 8, 12)
    assert config.train.lambda_wm == 0.1 and config.train.betas == (0.9, 0.95)
    assert (config.train.lr, config.train.min_lr, config.train.weight_decay) == (1e-4, 1e-6, 1e-6)
    assert config.train.warmup_steps == 500 and config.train.bf16  # Sec. 4.1 "Implementation"
    assert config.text.encoder == "t5"


def test_missing_json_fields_take_their_defaults():
    config = EvaConfig.from_dict({"name": "mine", "action": {"horizon": 4}})
    assert config.action == ActionConfig(horizon=4)
    assert config.world_model == WorldModelConfig()


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: WorldModelConfig(dim=30, heads=4), r"world_model\.dim=30 must be divisible by world_model\.heads=4"),
        (lambda: PolicyConfig(dim=64, heads=5), r"policy\.dim=64 must be divisible by policy\.heads=5"),
        (lambda: RefinerConfig(depth=0), r"refiner\.depth must be a positive integer, got 0"),
        (lambda: WorldModelConfig(mlp_ratio="4"), r"world_model\.mlp_ratio must be a finite number > 0, got '4'"),
        (lambda: ActionConfig(horizon=-16), r"action\.horizon must be a positive integer, got -16"),
        (lambda: ActionConfig(dim=True), r"action\.dim must be a positive integer, got True"),
        (lambda: ActionConfig(kind="joint"), r"action\.kind must be one of .*delta.*absolute.*, got 'joint'"),
        (lambda: VisionConfig(views=()), r"vision\.views must be a non-empty tuple"),
        (lambda: VisionConfig(views=("a", "a")), r"vision\.views has duplicates"),
        (lambda: VisionConfig(encoder=""), r"vision\.encoder must be a non-empty registry name"),
        (lambda: VisionConfig(patches_per_view=0), r"vision\.patches_per_view must be a positive integer"),
        (lambda: TextConfig(dim=0), r"text\.dim must be a positive integer"),
        (lambda: PolicyConfig(euler_steps=-1), r"policy\.euler_steps must be an integer >= 0, got -1"),
        (lambda: RefinerConfig(use_future="false"), r"refiner\.use_future must be true or false, got 'false'"),
        (lambda: TrainConfig(lr=float("nan")), r"train\.lr must be a finite number > 0, got nan"),
        (lambda: TrainConfig(lr=1e-4, min_lr=1e-3), r"train\.min_lr=0\.001 must be <= train\.lr=0\.0001"),
        (lambda: TrainConfig(betas=(0.9, 0.95, 0.99)), r"train\.betas must be two values in \[0, 1\)"),
        (lambda: TrainConfig(betas=(0.9, 1.0)), r"train\.betas must be two values in \[0, 1\)"),
        (lambda: TrainConfig(weight_decay=-1e-6), r"train\.weight_decay must be a finite number >= 0"),
        (lambda: TrainConfig(bf16="yes"), r"train\.bf16 must be true or false, got 'yes'"),
        (lambda: TrainConfig(warmup_steps=-5), r"train\.warmup_steps must be an integer >= 0, got -5"),
        (lambda: TrainConfig(batch_size=0), r"train\.batch_size must be a positive integer, got 0"),
        (lambda: TrainConfig(checkpoint_every=0), r"train\.checkpoint_every must be a positive integer, got 0"),
        (lambda: TrainConfig(seed=-1), r"train\.seed must be an integer from 0 to 9223372036854775807 .*, got -1"),
        (lambda: TrainConfig(seed=2**63), r"train\.seed must be an integer from 0 to 9223372036854775807"),
        (
            lambda: EvaConfig(world_model=PolicyConfig()),
            r"config\.world_model must be a WorldModelConfig, got PolicyConfig",
        ),
        (lambda: preset("huge"), r"unknown preset 'huge'; expected one of \['paper', 'small', 'tiny'\]"),
    ],
)
def test_bad_values_raise_naming_the_field(build, match):
    with pytest.raises(ValueError, match=match):
        build()


@pytest.mark.parametrize(
    "data, match",
    [
        ({"bogus": 1}, r"config has unknown field\(s\) \['bogus'\] for EvaConfig"),
        ({"policy": {"steps": 5}}, r"config\.policy has unknown field\(s\) \['steps'\] for PolicyConfig"),
        ({"action": {"horizon": -1}}, r"action\.horizon must be a positive integer, got -1"),
        ({"vision": {"views": "agentview"}}, r"config\.vision\.views must be a JSON array, got 'agentview'"),
        ({"vision": 3}, r"config\.vision must be a JSON object for VisionConfig, got int"),
        ({"train": {"betas": [0.9, 0.95], "bf16": "false"}}, r"train\.bf16 must be true or false"),
    ],
)
def test_bad_json_raises_naming_the_field(data, match):
    with pytest.raises(ValueError, match=match):
        EvaConfig.from_dict(data)


def test_steps_for_names_the_stage():
    train = TrainConfig(stage1_steps=10, stage2_steps=20, stage3_steps=30)
    assert [train.steps_for(stage) for stage in (1, 2, 3)] == [10, 20, 30]
    with pytest.raises(ValueError, match=r"stage must be one of \(1, 2, 3\), got 4"):
        train.steps_for(4)


def test_replace_revalidates():
    config = preset("tiny")
    assert config.replace(action=ActionConfig(dim=7)).action.dim == 7
    with pytest.raises(ValueError, match=r"config\.refiner must be a RefinerConfig"):
        config.replace(refiner={"depth": 2})


def test_numpy_scalars_are_stored_as_python_values():
    import numpy as np

    action = ActionConfig(dim=np.int64(7), horizon=np.int32(8))
    refiner = RefinerConfig(use_future=np.bool_(False))
    assert type(action.dim) is int and type(action.horizon) is int and type(refiner.use_future) is bool
    assert EvaConfig.from_json(EvaConfig(action=action, refiner=refiner).to_json()).action == ActionConfig(7, 8)


def test_from_file_names_the_file_for_garbage_and_for_bad_fields(tmp_path):
    path = tmp_path / "config.json"
    path.write_text(preset("tiny").to_json())
    assert EvaConfig.from_file(path) == preset("tiny")
    path.write_text("{not json")
    with pytest.raises(ValueError, match=r"config\.json is not valid JSON \(Expecting .*expected a run configuration"):
        EvaConfig.from_file(path)
    path.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match=r"config\.json is not a text file; expected a run configuration"):
        EvaConfig.from_file(path)
    path.write_text(json.dumps({"world_model": {"dim": 0}}))
    with pytest.raises(ValueError, match=r"config\.json: world_model\.dim must be a positive integer, got 0"):
        EvaConfig.from_file(path)


def test_differences_name_each_dotted_field():
    tiny, wider = preset("tiny").to_dict(), preset("tiny").to_dict()
    wider["world_model"]["dim"] = 64
    wider["train"]["lr"] = 1.0
    assert differences(tiny, tiny) == []
    assert differences(tiny, wider) == [("train.lr", 1e-4, 1.0), ("world_model.dim", 32, 64)]
    assert differences(tiny, wider, skip=("train.",)) == [("world_model.dim", 32, 64)]
    assert differences({"a": {"b": 1}}, {}) == [("a.b", 1, None)]
