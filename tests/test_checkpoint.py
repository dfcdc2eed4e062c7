"""Checkpoints (eva_lab.model.checkpoint): safetensors + JSON sidecar, atomic, no pickle, clear mismatches."""

from __future__ import annotations

import json
import os
import pickle
import re
import struct

import pytest
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from eva_lab.config import EvaConfig, WorldModelConfig, preset
from eva_lab.model import checkpoint as ckpt
from eva_lab.model.checkpoint import (
    find_checkpoint,
    flatten_optimizer_state,
    is_valid_checkpoint,
    load_checkpoint,
    load_state_dict,
    read_config,
    read_sidecar,
    remove_checkpoint,
    require_checkpoint,
    restore_optimizer_state,
    save_checkpoint,
    save_state_dict,
)
from eva_lab.model.world_model import WorldModel

CONFIG = preset("tiny")


def _wm(config: EvaConfig = CONFIG, seed: int = 0) -> WorldModel:
    torch.manual_seed(seed)
    return WorldModel(config)


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_round_trip_restores_equal_tensors_and_the_sidecar(tmp_path):
    path = tmp_path / "checkpoints" / "stage1.safetensors"
    source = _wm(seed=0)
    assert save_checkpoint(path, source, CONFIG, {"stage": 1, "variant": "cotrain", "step": 60}) == path
    target = _wm(seed=1)
    assert not torch.equal(target.head.weight, source.head.weight)
    sidecar = load_checkpoint(path, target)
    for name, tensor in source.state_dict().items():
        assert torch.equal(target.state_dict()[name], tensor), name
    assert sidecar == read_sidecar(path)
    assert sidecar["metadata"] == {"stage": 1, "variant": "cotrain", "step": 60}
    assert sidecar["parameters"] == sum(p.numel() for p in source.parameters())
    assert sidecar["module"] == "WorldModel"
    assert EvaConfig.from_dict(sidecar["config"]) == CONFIG == read_config(path)
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?|unknown", sidecar["git_commit"])
    assert sorted(p.name for p in path.parent.iterdir()) == ["stage1.json", "stage1.safetensors"]
    assert is_valid_checkpoint(path)


class Tied(nn.Module):
    def __init__(self):
        super().__init__()
        self.embed = nn.Linear(4, 6, bias=False)
        self.unembed = nn.Linear(6, 4, bias=False)
        self.decoder = nn.Linear(4, 6, bias=False)
        self.decoder.weight = self.embed.weight


def test_tied_tensors_are_saved_and_stay_usable(tmp_path):
    path = tmp_path / "tied.safetensors"
    source = Tied()
    save_checkpoint(path, source, CONFIG)
    target = Tied()
    load_checkpoint(path, target)
    assert torch.equal(target.embed.weight, source.embed.weight)
    assert target.decoder.weight is target.embed.weight
    assert read_sidecar(path)["parameters"] == 48


def test_dtype_is_preserved(tmp_path):
    path = tmp_path / "bf16.safetensors"
    source = _wm().to(torch.bfloat16)
    save_checkpoint(path, source, CONFIG)
    target = _wm(seed=3).to(torch.bfloat16)
    load_checkpoint(path, target)
    assert target.head.weight.dtype == torch.bfloat16
    assert torch.equal(target.head.weight, source.head.weight)


def test_files_are_safetensors_and_json_and_loading_never_unpickles(tmp_path, monkeypatch):
    path = tmp_path / "stage2.safetensors"
    save_checkpoint(path, _wm(), CONFIG, {"stage": 2})
    raw = path.read_bytes()
    (header_len,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + header_len])
    assert set(header) - {"__metadata__"} == set(_wm().state_dict())
    assert header["__metadata__"]["format"] == "eva-lab.checkpoint"
    json.loads(path.with_suffix(".json").read_text())

    def forbidden(*args, **kwargs):
        raise AssertionError("pickle-based loading was used")

    monkeypatch.setattr(torch, "load", forbidden)
    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(pickle, "loads", forbidden)
    load_checkpoint(path, _wm(seed=5))
    load_state_dict(save_state_dict(tmp_path / "x.safetensors", {"a": torch.ones(2)}))


def _fail(*args, **kwargs):
    raise OSError("disk full")


def test_a_failing_write_leaves_the_previous_checkpoint_intact(tmp_path, monkeypatch):
    path = tmp_path / "stage2.safetensors"
    save_checkpoint(path, _wm(seed=0), CONFIG, {"step": 1})
    before = _snapshot(tmp_path)

    def partial_write(tensors, filename, metadata=None):
        with open(filename, "wb") as handle:
            handle.write(b"\x00" * 100)
        raise OSError("disk full")

    monkeypatch.setattr(ckpt, "save_file", partial_write)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, _wm(seed=1), CONFIG, {"step": 2})
    assert _snapshot(tmp_path) == before  # same two files, same bytes, no temporary left behind
    assert is_valid_checkpoint(path)
    assert read_sidecar(path)["metadata"] == {"step": 1}


def test_a_failing_rename_leaves_the_previous_checkpoint_intact(tmp_path, monkeypatch):
    path = tmp_path / "stage2.safetensors"
    save_checkpoint(path, _wm(seed=0), CONFIG, {"step": 1})
    before = _snapshot(tmp_path)
    monkeypatch.setattr(os, "replace", _fail)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, _wm(seed=1), CONFIG, {"step": 2})
    assert _snapshot(tmp_path) == before
    restored = _wm(seed=2)
    load_checkpoint(path, restored)
    assert torch.equal(restored.head.weight, _wm(seed=0).head.weight)


def test_a_crash_between_the_two_renames_is_detected(tmp_path, monkeypatch):
    path = tmp_path / "stage2.safetensors"
    save_checkpoint(path, _wm(seed=0), CONFIG, {"step": 1})
    real_replace, calls = os.replace, []

    def replace_weights_only(src, dst):
        calls.append(dst)
        if len(calls) > 1:
            raise OSError("power cut")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace_weights_only)
    with pytest.raises(OSError, match="power cut"):
        save_checkpoint(path, _wm(seed=1), CONFIG, {"step": 2})
    monkeypatch.setattr(os, "replace", real_replace)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stage2.json", "stage2.safetensors"]
    assert not is_valid_checkpoint(path)  # new weights next to the old sidecar
    with pytest.raises(ValueError, match="do not belong together"):
        load_checkpoint(path, _wm())


def test_a_first_save_that_fails_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(ckpt, "save_file", _fail)
    with pytest.raises(OSError):
        save_checkpoint(tmp_path / "stage1.safetensors", _wm(), CONFIG)
    assert list(tmp_path.iterdir()) == []


def test_mismatched_config_names_the_first_mismatched_tensor_and_loads_nothing(tmp_path):
    path = tmp_path / "stage1.safetensors"
    save_checkpoint(path, _wm(), CONFIG)
    wider = _wm(CONFIG.replace(world_model=WorldModelConfig(dim=48, depth=2, heads=2, mlp_ratio=2.0)))
    before = {k: v.clone() for k, v in wider.state_dict().items()}
    with pytest.raises(
        ValueError, match=r"tensor 'future_queries' has shape \(32, 32\) in the checkpoint but \(32, 48\) in the module"
    ) as err:
        load_checkpoint(path, wider)
    assert "more mismatch" in str(err.value)
    assert all(torch.equal(v, before[k]) for k, v in wider.state_dict().items())

    deeper = _wm(CONFIG.replace(world_model=WorldModelConfig(dim=32, depth=3, heads=2, mlp_ratio=2.0)))
    # Block 1 is the last (context-only action branch) in the checkpoint but not in the module.
    with pytest.raises(ValueError, match=r"missing tensor 'blocks\.1\.branches\.current\.qkv\.weight'"):
        load_checkpoint(path, deeper)


class Small(nn.Module):
    def __init__(self, extra: bool = False, width: int = 3):
        super().__init__()
        self.a = nn.Linear(2, width)
        if extra:
            self.b = nn.Linear(width, 2)


def test_missing_and_unexpected_tensors_and_strict_false(tmp_path):
    small, big = tmp_path / "small.safetensors", tmp_path / "big.safetensors"
    save_checkpoint(small, Small(), CONFIG)
    save_checkpoint(big, Small(extra=True), CONFIG)
    with pytest.raises(ValueError, match=r"missing tensor 'b\.weight' \(the module expects shape \(2, 3\)\)"):
        load_checkpoint(small, Small(extra=True))
    with pytest.raises(ValueError, match=r"unexpected tensor 'b\.bias' of shape \(2,\)"):
        load_checkpoint(big, Small())
    source = Small(extra=True)
    save_checkpoint(big, source, CONFIG)
    partial = Small()
    load_checkpoint(big, partial, strict=False)
    assert torch.equal(partial.a.weight, source.a.weight)
    load_checkpoint(small, Small(extra=True), strict=False)
    with pytest.raises(ValueError, match=r"tensor 'a\.weight' has shape \(3, 2\) in the checkpoint but \(5, 2\)"):
        load_checkpoint(small, Small(width=5), strict=False)


def test_validity_checks(tmp_path):
    path = tmp_path / "stage3.safetensors"
    assert not is_valid_checkpoint(path)
    save_checkpoint(path, _wm(), CONFIG)
    assert is_valid_checkpoint(path)
    raw = path.read_bytes()
    path.write_bytes(raw[:20])
    assert not is_valid_checkpoint(path)
    path.write_bytes(raw)
    assert is_valid_checkpoint(path)
    path.with_suffix(".json").write_text("{not json")
    assert not is_valid_checkpoint(path)
    with pytest.raises(ValueError, match="not valid JSON"):
        read_sidecar(path)
    path.with_suffix(".json").unlink()
    assert not is_valid_checkpoint(path)
    with pytest.raises(ValueError, match="has no sidecar"):
        load_checkpoint(path, _wm())


def test_bad_arguments_raise_before_writing(tmp_path):
    with pytest.raises(ValueError, match=r"must end in '\.safetensors'"):
        save_checkpoint(tmp_path / "stage1.pt", _wm(), CONFIG)
    with pytest.raises(ValueError, match="JSON-serialisable"):
        save_checkpoint(tmp_path / "stage1.safetensors", _wm(), CONFIG, {"when": object()})
    with pytest.raises(ValueError, match="config must be an EvaConfig"):
        save_checkpoint(tmp_path / "stage1.safetensors", _wm(), CONFIG.to_dict())
    assert list(tmp_path.iterdir()) == []


def test_state_dict_files_round_trip_and_are_not_module_checkpoints(tmp_path):
    path = tmp_path / "train_state.safetensors"
    tensors = {"rng": torch.get_rng_state(), "x": torch.arange(6.0).view(2, 3)}
    save_state_dict(path, tensors, {"step": 7, "scheduler": {"last_epoch": 7}})
    assert is_valid_checkpoint(path)
    loaded, meta = load_state_dict(path)
    assert meta == {"step": 7, "scheduler": {"last_epoch": 7}}
    assert set(loaded) == set(tensors) and all(torch.equal(loaded[k], v) for k, v in tensors.items())
    with pytest.raises(ValueError, match="not a module checkpoint"):
        load_checkpoint(path, _wm())


def _train_steps(model: nn.Module, optimizer: torch.optim.Optimizer, seeds) -> None:
    for seed in seeds:
        g = torch.Generator().manual_seed(seed)
        x, y = torch.randn(8, 5, generator=g), torch.randn(8, 3, generator=g)
        optimizer.zero_grad()
        nn.functional.mse_loss(model(x), y).backward()
        optimizer.step()


def _adamw(model: nn.Module) -> torch.optim.AdamW:
    return torch.optim.AdamW(
        [
            {"params": [model[0].weight, model[0].bias], "lr": 3e-3},
            {"params": model[2].parameters(), "lr": 1e-3, "weight_decay": 0.0},
        ],
        betas=(0.9, 0.95),
        weight_decay=0.05,
    )


def test_restored_adamw_continues_bitwise_like_the_original(tmp_path):
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(5, 7), nn.Tanh(), nn.Linear(7, 3))
    optimizer = _adamw(model)
    _train_steps(model, optimizer, [1, 2, 3])

    tensors, meta = flatten_optimizer_state(optimizer)
    assert {"optimizer.state.0.exp_avg", "optimizer.state.0.exp_avg_sq", "optimizer.state.0.step"} <= set(tensors)
    path = tmp_path / "train_state.safetensors"
    save_state_dict(
        path, {**{f"model.{k}": v for k, v in model.state_dict().items()}, **tensors}, {"optimizer": meta, "step": 3}
    )

    loaded, saved = load_state_dict(path)
    torch.manual_seed(123)
    resumed = nn.Sequential(nn.Linear(5, 7), nn.Tanh(), nn.Linear(7, 3))
    resumed.load_state_dict({k[len("model.") :]: v for k, v in loaded.items() if k.startswith("model.")})
    resumed_optimizer = _adamw(resumed)
    restore_optimizer_state(
        resumed_optimizer, {k: v for k, v in loaded.items() if k.startswith("optimizer.")}, saved["optimizer"]
    )
    assert resumed_optimizer.param_groups[0]["betas"] == (0.9, 0.95)

    _train_steps(model, optimizer, [4, 5, 6])
    _train_steps(resumed, resumed_optimizer, [4, 5, 6])
    for (name, a), b in zip(model.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name


def test_restore_rejects_foreign_or_incomplete_state():
    model = nn.Sequential(nn.Linear(5, 7), nn.Tanh(), nn.Linear(7, 3))
    optimizer = _adamw(model)
    _train_steps(model, optimizer, [1])
    tensors, meta = flatten_optimizer_state(optimizer)
    with pytest.raises(ValueError, match="saved from 'AdamW'; expected state of a SGD"):
        restore_optimizer_state(torch.optim.SGD(model.parameters(), lr=0.1), tensors, meta)
    with pytest.raises(ValueError, match="refers to tensor 'optimizer.state.0.exp_avg'"):
        restore_optimizer_state(
            _adamw(model), {k: v for k, v in tensors.items() if k != "optimizer.state.0.exp_avg"}, meta
        )


def test_remove_checkpoint_deletes_both_files_and_accepts_missing_ones(tmp_path):
    path = tmp_path / "stage1.resume.safetensors"
    save_state_dict(path, {"x": torch.zeros(2)})
    (tmp_path / "stage1.safetensors").write_bytes(b"other checkpoint")
    remove_checkpoint(path)
    assert [p.name for p in tmp_path.iterdir()] == ["stage1.safetensors"]
    remove_checkpoint(path)  # nothing left to delete: no error
    save_state_dict(path, {"x": torch.zeros(2)})
    path.unlink()  # a crash left the sidecar alone
    remove_checkpoint(path)
    assert not ckpt.sidecar_path(path).exists()
    with pytest.raises(ValueError, match=r"must end in '\.safetensors'"):
        remove_checkpoint(tmp_path / "stage1.json")


# -- integrity: the tensor hash in the sidecar --------------------------------------------
def _header(path) -> dict:
    raw = path.read_bytes()
    (header_len,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8 : 8 + header_len])


def _data_bytes(module: nn.Module) -> int:
    return sum(t.numel() * t.element_size() for t in module.state_dict().values())


def _randomise(path) -> None:
    """Overwrite the tensors with finite random numbers of the same shapes, keeping the header's ids."""
    tensors = {k: torch.randn_like(v) for k, v in load_file(str(path)).items()}
    save_file(tensors, str(path), metadata=_header(path)["__metadata__"])


def test_the_sidecar_holds_the_tensor_hash_and_the_weights_file_is_what_safetensors_writes(tmp_path):
    path = tmp_path / "stage1.safetensors"
    module = _wm()
    save_checkpoint(path, module, CONFIG)
    sidecar = read_sidecar(path)
    assert sidecar["version"] == 2 and sidecar["tensors_sha256"] == ckpt.tensors_sha256(module.state_dict())
    plain = tmp_path / "plain.safetensors"  # the same tensors and header written without eva-lab
    save_file({k: v.contiguous() for k, v in module.state_dict().items()}, str(plain), _header(path)["__metadata__"])
    assert _header(path) == _header(plain)  # metadata key order is safetensors' own (a hash map)
    assert path.read_bytes()[-_data_bytes(module) :] == plain.read_bytes()[-_data_bytes(module) :]
    assert ckpt.tensors_sha256({"a": torch.zeros(2)}) != ckpt.tensors_sha256({"a": torch.zeros(2, 1)})
    assert ckpt.tensors_sha256({"a": torch.zeros(2)}) != ckpt.tensors_sha256({"b": torch.zeros(2)})


def test_tensors_overwritten_with_finite_random_numbers_are_refused_naming_the_file(tmp_path):
    path = tmp_path / "stage2.safetensors"
    save_checkpoint(path, _wm(), CONFIG)
    _randomise(path)
    assert is_valid_checkpoint(path)  # the cheap check sees a consistent pair ...
    message = r"checkpoint .*stage2\.safetensors: tensors do not match the hash in its sidecar"
    target = _wm(seed=4)
    before = {k: v.clone() for k, v in target.state_dict().items()}
    with pytest.raises(ValueError, match=message):  # ... loading verifies the tensors
        load_checkpoint(path, target)
    assert all(torch.equal(v, before[k]) for k, v in target.state_dict().items())
    with pytest.raises(ValueError, match=message + ".*; retrain it"):
        require_checkpoint(path, "train it", "retrain it")
    with pytest.raises(ValueError, match=message):
        find_checkpoint(path, "retrain it")
    state = save_state_dict(tmp_path / "state.safetensors", {"x": torch.ones(3)})
    _randomise(state)
    with pytest.raises(ValueError, match=r"state\.safetensors: tensors do not match the hash"):
        load_state_dict(state)


def test_an_older_sidecar_without_a_hash_loads_unverified_but_a_current_one_without_it_is_refused(tmp_path):
    path = tmp_path / "stage1.safetensors"
    source = _wm()
    save_checkpoint(path, source, CONFIG)
    side = path.with_suffix(".json")
    legacy = {k: v for k, v in json.loads(side.read_text()).items() if k != "tensors_sha256"} | {"version": 1}
    side.write_text(json.dumps(legacy))
    target = _wm(seed=2)
    load_checkpoint(path, target)
    assert torch.equal(target.head.weight, source.head.weight)
    assert require_checkpoint(path, "train it")["version"] == 1
    side.write_text(json.dumps(legacy | {"version": 2}))
    with pytest.raises(ValueError, match="the sidecar has no tensor hash"):
        load_checkpoint(path, target)


def test_damaged_files_are_named_and_never_reported_as_missing(tmp_path):
    path = tmp_path / "stage3.safetensors"
    with pytest.raises(ckpt.IncompleteCheckpoint, match=r"no checkpoint at .*; train it first"):
        require_checkpoint(path, "train it first")
    assert find_checkpoint(path, "retrain it") is None
    save_checkpoint(path, _wm(), CONFIG)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])  # truncated
    with pytest.raises(
        ValueError, match=r"stage3\.safetensors are not a readable safetensors file.*; retrain it"
    ) as err:
        require_checkpoint(path, "train it first", "retrain it")
    assert not isinstance(err.value, ckpt.IncompleteCheckpoint) and "no checkpoint" not in str(err.value)
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        find_checkpoint(path, "retrain it")
    path.write_bytes(os.urandom(len(raw)))  # random bytes
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_checkpoint(path, _wm())
    path.write_bytes(raw)
    path.with_suffix(".json").write_bytes(os.urandom(64) + b"\xff")  # garbage sidecar
    with pytest.raises(ValueError, match=r"stage3\.json is not a text file; expected a checkpoint sidecar"):
        require_checkpoint(path, "train it first")
    path.with_suffix(".json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"stage3\.json is not an eva-lab sidecar"):
        find_checkpoint(path, "retrain it")


def test_an_interrupted_save_is_incomplete_not_damaged(tmp_path, monkeypatch):
    path = tmp_path / "stage2.safetensors"
    save_checkpoint(path, _wm(seed=0), CONFIG)
    real_replace, calls = os.replace, []

    def replace_weights_only(src, dst):
        calls.append(dst)
        if len(calls) > 1:
            raise OSError("killed")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace_weights_only)
    with pytest.raises(OSError):
        save_checkpoint(path, _wm(seed=1), CONFIG)
    monkeypatch.setattr(os, "replace", real_replace)
    with pytest.raises(ckpt.IncompleteCheckpoint, match="do not belong together"):
        require_checkpoint(path, "train it")
    assert find_checkpoint(path, "retrain it") is None
    path.with_suffix(".json").unlink()
    assert find_checkpoint(path, "retrain it") is None
