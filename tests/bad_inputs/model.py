"""Bad inputs to training, bench, info, the demo and the model API: numbers, names, devices, damaged checkpoints.

Damaged-checkpoint cases work on a private copy of the shared tiny run (``paths.copy()``): a
truncated or random-bytes weights file, tensors overwritten with finite random numbers (the
header and its ids kept, so only the hash can tell), a garbage sidecar, and a ``config.json``
edited to another width, seen by train, eval, a probe and ``load_eva``.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from eva_lab.config import preset
from tests.bad_inputs import Case, Paths

TINY = preset("tiny")


# -- helpers -------------------------------------------------------------------------------
def _new(paths: Paths) -> str:
    return str(paths.tmp / "new-run")


def _train_new(*flags: str):
    return lambda p: ["train", "--run", _new(p), "--stage", "1", *flags]


def _file(paths: Paths) -> str:
    target = paths.tmp / "a-file"
    target.write_text("not a run")
    return str(target)


def _copy_with(change) -> callable:
    """A private copy of the tiny run after ``change(run)``; returns the copy's path as a string."""

    def make(paths: Paths) -> str:
        run = paths.copy()
        change(run)
        return str(run)

    return make


def _unnamed_config(run: Path) -> None:
    """``config.json`` without ``train.stage3_steps`` and under a name that is no preset."""
    data = json.loads((run / "config.json").read_text())
    del data["train"]["stage3_steps"]
    (run / "config.json").write_text(json.dumps({**data, "name": "custom"}))


def _truncate(name: str):
    def change(run: Path) -> None:
        path = run / "checkpoints" / f"{name}.safetensors"
        path.write_bytes(path.read_bytes()[:200])

    return change


def _random_bytes(name: str):
    def change(run: Path) -> None:
        path = run / "checkpoints" / f"{name}.safetensors"
        path.write_bytes(os.urandom(path.stat().st_size))

    return change


def _random_tensors(name: str):
    """Finite random numbers in place of every float tensor; the header (and so its ids) unchanged."""

    def change(run: Path) -> None:
        path = run / "checkpoints" / f"{name}.safetensors"
        raw = path.read_bytes()
        (length,) = struct.unpack("<Q", raw[:8])
        metadata = json.loads(raw[8 : 8 + length])["__metadata__"]
        tensors = {k: torch.randn_like(v) if v.is_floating_point() else v for k, v in load_file(str(path)).items()}
        save_file(tensors, str(path), metadata=metadata)

    return change


def _garbage_sidecar(name: str):
    def change(run: Path) -> None:
        (run / "checkpoints" / f"{name}.json").write_bytes(b"\xff\xfe" + os.urandom(60))

    return change


def _wider_config(run: Path) -> None:
    path = run / "config.json"
    data = json.loads(path.read_text())
    data["world_model"]["dim"] = 48
    path.write_text(json.dumps(data))


def _garbage_config(run: Path) -> None:
    (run / "config.json").write_text("{this is not json")


_WIDER = _copy_with(_wider_config)


def _train_copy(change, stage: int, *flags: str):
    return lambda p: ["train", "--run", _copy_with(change)(p), "--stage", str(stage), "--train-steps", "3", *flags]


# -- the model API -------------------------------------------------------------------------
def _inputs(batch: int = 2):
    g = torch.Generator().manual_seed(0)
    features = torch.randn(batch, TINY.vision.num_tokens, TINY.vision.feature_dim, generator=g)
    text = torch.randn(batch, 3, TINY.text.dim, generator=g)
    return features, text, torch.ones(batch, 3, dtype=torch.bool)


def _act(**changes):
    def call(paths: Paths):
        from eva_lab.model.eva import Eva

        torch.manual_seed(0)
        features, text, mask = _inputs()
        kwargs = dict(features=features, text=text, text_mask=mask) | {k: f(features, text) for k, f in changes.items()}
        return Eva(TINY).act(**kwargs)

    return call


def _world_model_float64_actions(paths: Paths):
    from eva_lab.model.world_model import WorldModel

    features, _, _ = _inputs()
    actions = torch.zeros(2, TINY.action.horizon, TINY.action.dim, dtype=torch.float64)
    return WorldModel(TINY)(features, actions)


def _policy_float64_noise(paths: Paths):
    from eva_lab.model.policy import FlowPolicy

    _, text, mask = _inputs()
    policy = FlowPolicy(TINY)
    c_t = torch.zeros(2, TINY.vision.num_tokens, TINY.world_model.dim)
    noise = torch.zeros(2, TINY.action.horizon, TINY.action.dim, dtype=torch.float64)
    return policy.sample(policy.condition(c_t, text, mask), 2, noise)


def _refiner_float64_future(paths: Paths):
    from eva_lab.model.refiner import Refiner

    features, _, _ = _inputs()
    c_t = torch.zeros(2, TINY.vision.num_tokens, TINY.world_model.dim)
    proposal = torch.zeros(2, TINY.action.horizon, TINY.action.dim)
    return Refiner(TINY)(c_t, features.double(), proposal)


def _load_eva(change, name: str = "stage3"):
    def call(paths: Paths):
        from eva_lab.train.load import load_eva

        return load_eva(_copy_with(change)(paths), name)

    return call


def _train_api(**kwargs):
    def call(paths: Paths):
        from eva_lab.train.pipeline import train_checkpoint

        return train_checkpoint(**({"run": _new(paths), "stage": 1} | kwargs))

    return call


def _unchanged(run: Path) -> None:
    return None


CASES = [
    # -- eva-lab train: flags ----------------------------------------------------------------
    Case("train-preset-bogus", ("unknown preset 'bogus'",), argv=_train_new("--preset", "bogus")),
    Case(
        "train-stage-4",
        ("stage must be one of (1, 2, 3), got 4",),
        argv=lambda p: ["train", "--run", _new(p), "--stage", "4"],
    ),
    Case("train-steps-zero", ("steps must be an integer from 1 to", "got 0"), argv=_train_new("--train-steps", "0")),
    Case("train-steps-negative", ("steps must be an integer from 1 to", "got -1"), argv=_train_new("--train-steps=-1")),
    Case(
        "train-steps-huge",
        ("steps must be an integer from 1 to 10000000 (MAX_TRAIN_STEPS)", "got 99999999999"),
        argv=_train_new("--train-steps", "99999999999"),
    ),
    Case(
        "train-variant-steps-huge",
        ("'steps-99999999999'", "from 0 to 1000 (MAX_EULER_STEPS)"),
        argv=lambda p: ["train", "--run", _new(p), "--stage", "3", "--variant", "steps-99999999999"],
    ),
    Case(
        "train-finished-other-steps",
        ("stage3.safetensors is finished with another recipe", "train.stage3_steps: finished 3, asked 7", "--restart"),
        argv=lambda p: ["train", "--run", str(p.copy()), "--stage", "3", "--train-steps", "7", "--batch-size", "8"],
    ),
    Case(
        "train-config-lacks-a-field-and-names-no-preset",
        ("lacks train.stage3_steps", "'custom' is no preset"),
        argv=lambda p: ["train", "--run", _copy_with(_unnamed_config)(p), "--stage", "3"],
    ),
    Case(
        "train-batch-size-zero", ("batch_size must be a positive integer, got 0",), argv=_train_new("--batch-size", "0")
    ),
    Case("train-seed-negative", ("seed must be an integer from 0 to", "got -1"), argv=_train_new("--seed=-1")),
    Case("train-seed-too-large", ("seed", str(2**64)), argv=_train_new("--seed", str(2**64))),
    Case("train-device-bogus", ("'bogus'", "torch device"), argv=_train_new("--device", "bogus")),
    Case(
        "train-variant-bogus",
        ("unknown Stage 3 variant token 'bogus'",),
        argv=lambda p: ["train", "--run", _new(p), "--stage", "3", "--variant", "bogus"],
    ),
    Case("train-run-is-a-file", ("is a file",), argv=lambda p: ["train", "--run", _file(p), "--stage", "1"]),
    Case(
        "train-new-run-nothing-collected",
        ("vision.h5", "eva-lab encode"),
        argv=lambda p: ["train", "--run", _new(p), "--stage", "1", "--preset", "tiny"],
    ),
    Case(
        "train-batch-larger-than-data",
        ("batch size 9999 is larger than the", "frames"),
        argv=lambda p: ["train", "--run", _copy_with(_unchanged)(p), "--stage", "1", "--restart", "--batch-size=9999"],
    ),
    # -- eva-lab train: damaged checkpoints and config.json ---------------------------------------
    Case(
        "train-truncated-previous-stage",
        ("stage1.safetensors", "not a readable safetensors file", "--restart"),
        argv=_train_copy(_truncate("stage1"), 2, "--restart"),
    ),
    Case(
        "train-random-bytes-checkpoint",
        ("stage2.safetensors", "not a readable safetensors file", "--restart"),
        argv=_train_copy(_random_bytes("stage2"), 2),
    ),
    Case(
        "train-random-tensors-checkpoint",
        ("stage1.safetensors", "tensors do not match the hash in its sidecar", "--stage 1 --restart"),
        argv=_train_copy(_random_tensors("stage1"), 1),
    ),
    Case(
        "train-garbage-sidecar",
        ("stage2.json", "is not a text file", "--restart"),
        argv=_train_copy(_garbage_sidecar("stage2"), 2),
    ),
    Case(
        "train-config-other-width",
        ("stage1.safetensors", "world_model.dim: checkpoint 32, config.json 48"),
        argv=_train_copy(_wider_config, 1),
    ),
    Case(
        "train-config-other-width-next-stage",
        ("stage1.safetensors", "world_model.dim: checkpoint 32, config.json 48"),
        argv=_train_copy(lambda run: (_truncate("stage2")(run), _wider_config(run)), 2, "--restart"),
    ),
    Case("train-config-garbage", ("config.json", "is not valid JSON"), argv=_train_copy(_garbage_config, 1)),
    # -- other consumers of an edited config.json -------------------------------------------------
    Case(
        "model-config-other-width-eval",
        ("stage3.safetensors", "world_model.dim: checkpoint 32, config.json 48"),
        argv=lambda p: ["eval", "--run", _WIDER(p), "--episodes-per-task", "1", "--tasks", "reach-v3"],
    ),
    Case(
        "model-config-other-width-probe",
        ("stage1.safetensors", "world_model.dim: checkpoint 32, config.json 48"),
        argv=lambda p: ["probe", "invariance", "--run", _WIDER(p)],
    ),
    Case(
        "model-config-other-width-load-eva",
        ("stage2.safetensors", "world_model.dim: checkpoint 32, config.json 48"),
        call=_load_eva(_wider_config, "stage2"),
    ),
    Case(
        "model-load-eva-random-tensors",
        ("stage3.safetensors", "tensors do not match the hash", "--stage 3 --restart"),
        call=_load_eva(_random_tensors("stage3")),
    ),
    Case(
        "model-load-eva-truncated",
        ("stage3.safetensors", "not a readable safetensors file", "--restart"),
        call=_load_eva(_truncate("stage3")),
    ),
    Case(
        "model-load-eva-garbage-sidecar",
        ("stage3.json", "is not a text file"),
        call=_load_eva(_garbage_sidecar("stage3")),
    ),
    # -- bench, info, demo ---------------------------------------------------------------------------
    Case("model-bench-device-bogus", ("'bogus'", "torch device"), argv=lambda p: ["bench", "--device", "bogus"]),
    Case(
        "model-bench-steps-negative",
        ("steps must be an integer >= 0, got -1",),
        argv=lambda p: ["bench", "--preset", "tiny", "--euler-steps=-1"],
    ),
    Case(
        "model-bench-batch-zero",
        ("batch must be a positive integer, got 0",),
        argv=lambda p: ["bench", "--preset", "tiny", "--batch", "0"],
    ),
    Case("model-bench-preset-bogus", ("bogus",), argv=lambda p: ["bench", "--preset", "bogus"], one_line=False),
    Case("model-info-preset-bogus", ("unknown preset 'bogus'",), argv=lambda p: ["info", "--preset", "bogus"]),
    Case(
        "model-demo-workers-zero",
        ("workers must be a positive integer, got 0",),
        argv=lambda p: ["demo", "--run", _new(p), "--quick", "--workers", "0"],
    ),
    Case(
        "model-demo-config-garbage",
        ("config.json", "is not valid JSON"),
        argv=lambda p: ["demo", "--run", _copy_with(_garbage_config)(p), "--quick"],
    ),
    # -- the model API ---------------------------------------------------------------------------
    Case(
        "model-act-float64-features",
        ("features", "torch.float64", "expected torch.float32"),
        call=_act(features=lambda f, t: f.double()),
    ),
    Case(
        "model-act-int-features",
        ("features", "torch.int64", "torch.float32"),
        call=_act(features=lambda f, t: f.long()),
    ),
    Case("model-act-float64-text", ("text", "torch.float64", "torch.float32"), call=_act(text=lambda f, t: t.double())),
    Case(
        "model-act-feature-width",
        ("features has shape", "dimension 2 should be 112"),
        call=_act(features=lambda f, t: f[..., :-1]),
    ),
    Case(
        "model-world-model-float64-actions",
        ("actions", "torch.float64", "torch.float32"),
        call=_world_model_float64_actions,
    ),
    Case("model-policy-float64-noise", ("noise", "torch.float64", "torch.float32"), call=_policy_float64_noise),
    Case("model-refiner-float64-future", ("future", "torch.float64", "torch.float32"), call=_refiner_float64_future),
    Case(
        "model-train-api-restart-not-a-flag", ("restart must be true or false", "'yes'"), call=_train_api(restart="yes")
    ),
    Case("model-train-api-steps-bool", ("steps must be an integer from 1", "True"), call=_train_api(steps=True)),
]
