"""Bad inputs of the data side: collect, encode, decoder train, the data files and the environment API."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from tests.bad_inputs import Case, Paths

CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _collect(p: Paths, *flags: str) -> list[str]:
    """``eva-lab collect`` into a new run with ``flags`` (one reach-v3 episode unless overridden)."""
    return ["collect", "--run", str(p.tmp / "new"), "--tasks", "reach-v3", "--episodes-per-task", "1", *flags]


def _damage(path: Path, how: str) -> Path:
    """Truncate ``path`` to half its size or overwrite it with as many random bytes."""
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if how == "truncated" else np.random.default_rng(0).bytes(len(data)))
    return path


def _damaged_run(p: Paths, name: str, how: str) -> Path:
    """A private copy of the tiny run whose file ``name`` (relative to the run) is damaged."""
    run = p.copy()
    _damage(run / name, how)
    return run


def _copy_with_encoder(p: Paths, encoder: str) -> Path:
    """A private copy of the tiny run whose config.json names vision encoder ``encoder``."""
    run = p.copy()
    config = json.loads((run / "config.json").read_text())
    config["vision"]["encoder"] = encoder
    (run / "config.json").write_text(json.dumps(config))
    return run


def _episodes(run: Path):
    from eva_lab.data.episodes import load_episodes
    from eva_lab.run import RunDir

    return load_episodes(run, RunDir(run).config())


def _normalizer(p: Paths, content: str):
    from eva_lab.data.normalize import ActionNormalizer

    run = p.copy()
    (run / "normalization.json").write_text(content)
    return ActionNormalizer.load(run / "normalization.json")


def _demo_file(run: Path):
    from eva_lab.data.demos import DemoFile

    return DemoFile(run / "demos.h5")


def _step(action) -> None:
    from eva_lab.envs import make_env

    with make_env("reach-v3", resolution=16) as env:
        env.reset(0)
        env.step(action)


def _eval_seed(*args):
    from eva_lab.envs import eval_seed

    return eval_seed(*args)


def _make_env(*args, **kwargs):
    from eva_lab.envs import make_env

    make_env(*args, **kwargs).close()


def _decoder(run: Path, *flags: str) -> list[str]:
    return ["decoder", "train", "--run", str(run), *flags]


def _in(p: Paths, *names: str) -> tuple[str, ...]:
    """Names of files of the private copy (``p.tmp / "run"``)."""
    return tuple(str(p.tmp / "run" / name) for name in names)


VISION_CACHE = "features/efficientnet-lite0-64px/vision.h5"
TEXT_CACHE = "features/text-minilm.h5"

CASES = [
    # -- collect: names and numbers, checked before anything is created
    Case("collect-unknown-task", names=("'fly-v3'", "v3 tasks"), argv=lambda p: _collect(p, "--tasks", "fly-v3")),
    Case(
        "collect-task-twice",
        names=("['reach-v3'] more than once",),
        argv=lambda p: _collect(p, "--tasks", "reach", "reach-v3"),
    ),
    Case("collect-unknown-suite", names=("'mt11'", "mt10"), argv=lambda p: [*_collect(p)[:3], "--suite", "mt11"]),
    Case(
        "collect-episodes-zero",
        names=("episodes_per_task", "got 0"),
        argv=lambda p: _collect(p, "--episodes-per-task", "0"),
    ),
    Case("collect-resolution-zero", names=("2048", "got 0"), argv=lambda p: _collect(p, "--resolution", "0")),
    Case(
        "collect-resolution-huge",
        names=("MAX_RESOLUTION", "2048", "got 100000"),
        argv=lambda p: _collect(p, "--resolution", "100000"),
    ),
    Case("collect-workers-zero", names=("workers", "got 0"), argv=lambda p: _collect(p, "--workers", "0")),
    Case(
        "collect-workers-beyond-cores",
        names=(f"{CORES} CPU core", f"got {CORES + 1}"),
        argv=lambda p: _collect(p, "--workers", str(CORES + 1)),
    ),
    Case(
        "collect-action-noise-nan",
        names=("action_noise", "got nan"),
        argv=lambda p: _collect(p, "--action-noise", "nan"),
    ),
    Case("collect-seed-negative", names=("seed", "got -1"), argv=lambda p: _collect(p, "--seed=-1")),
    Case(
        "collect-seeds-reach-the-evaluation-range",
        names=("episodes_per_task=400000", "EVAL_SEED_OFFSET=1000000"),
        argv=lambda p: _collect(p, "--episodes-per-task", "400000"),
    ),
    # -- collect and encode on a damaged demos.h5
    Case(
        "collect-truncated-demos",
        names=lambda p: (*_in(p, "demos.h5"), "truncated", f"eva-lab collect --run {p.tmp / 'run'}"),
        argv=lambda p: ["collect", "--run", str(_damaged_run(p, "demos.h5", "truncated")), "--tasks", "reach-v3"],
    ),
    Case(
        "collect-random-bytes-demos",
        names=lambda p: (*_in(p, "demos.h5"), "corrupt or not HDF5", "eva-lab collect --run"),
        argv=lambda p: ["collect", "--run", str(_damaged_run(p, "demos.h5", "random")), "--tasks", "reach-v3"],
    ),
    Case(
        "encode-truncated-demos",
        names=lambda p: (*_in(p, "demos.h5"), "truncated", "eva-lab collect --run"),
        argv=lambda p: ["encode", "--run", str(_damaged_run(p, "demos.h5", "truncated"))],
    ),
    # -- encode: a run without demonstrations, encoder names from flags and from config.json, settings
    Case(
        "encode-without-demos",
        names=("demos.h5 does not exist", "eva-lab collect --run"),
        argv=lambda p: ["encode", "--run", str(p.tmp / "empty")],
    ),
    Case(
        "encode-unknown-encoder-in-config",
        names=lambda p: ("unknown vision encoder 'bogus'", "efficientnet-lite0", *_in(p, "config.json")),
        argv=lambda p: ["encode", "--run", str(_copy_with_encoder(p, "bogus"))],
    ),
    Case(
        "encode-encoder-name-with-path-separators",
        names=("'../../../x'",),
        argv=lambda p: ["encode", "--run", str(_copy_with_encoder(p, "../../../x"))],
    ),
    Case(
        "encode-unknown-encoder-flag",
        names=("unknown vision encoder 'bogus'", "dinov3"),
        argv=lambda p: ["encode", "--run", str(p.copy()), "--encoder", "bogus"],
    ),
    Case(
        "encode-batch-size-zero",
        names=("batch_size", "got 0"),
        argv=lambda p: ["encode", "--run", str(p.copy()), "--batch-size", "0"],
    ),
    Case(
        "encode-device-bogus",
        names=("'bogus'", "torch device"),
        argv=lambda p: ["encode", "--run", str(p.copy()), "--device", "bogus"],
    ),
    # -- the data API on damaged files: the file, what is wrong and which step to rerun
    Case(
        "data-truncated-vision-cache",
        names=lambda p: (*_in(p, VISION_CACHE), "truncated", "eva-lab encode --run"),
        call=lambda p: _episodes(_damaged_run(p, VISION_CACHE, "truncated")),
    ),
    Case(
        "data-random-bytes-text-cache",
        names=lambda p: (*_in(p, TEXT_CACHE), "corrupt or not HDF5", "eva-lab encode --run"),
        call=lambda p: _episodes(_damaged_run(p, TEXT_CACHE, "random")),
    ),
    Case(
        "data-random-bytes-demos",
        names=lambda p: (*_in(p, "demos.h5"), "not a readable HDF5 file", "eva-lab collect --run"),
        call=lambda p: _demo_file(_damaged_run(p, "demos.h5", "random")),
    ),
    Case(
        "data-garbage-normalization",
        names=lambda p: (*_in(p, "normalization.json"), "not valid JSON"),
        call=lambda p: _normalizer(p, "{"),
    ),
    Case(
        "data-normalization-without-statistics",
        names=lambda p: (*_in(p, "normalization.json"), "missing field 'mean'", "eva-lab train --run"),
        call=lambda p: _normalizer(p, '{"format": "eva-lab/action-normalization/mean-std/v1"}'),
    ),
    # -- the environment API
    Case("env-eval-seed-negative", names=("evaluation seed index", "got -1"), call=lambda p: _eval_seed(-1)),
    Case("env-eval-seed-unknown-split", names=("'train'", "validation"), call=lambda p: _eval_seed(0, "train")),
    Case("env-unknown-task", names=("'fly'", "v3 tasks"), call=lambda p: _make_env("fly")),
    Case("env-resolution-huge", names=("2048", "got 100000"), call=lambda p: _make_env("reach-v3", resolution=100_000)),
    Case("env-step-wrong-shape", names=("shape (4,)", "got shape (3,)"), call=lambda p: _step(np.zeros(3))),
    Case("env-step-non-finite", names=("non-finite", "nan"), call=lambda p: _step([0.0, float("nan"), 0.0, 0.0])),
    Case("env-step-not-numbers", names=("(4,)", "'left'"), call=lambda p: _step("left")),
    # -- decoder train
    Case("decoder-steps-zero", names=("steps", "got 0"), argv=lambda p: _decoder(p.copy(), "--train-steps", "0")),
    Case("decoder-lr-negative", names=("lr", "got -1.0"), argv=lambda p: _decoder(p.copy(), "--lr=-1")),
    Case(
        "decoder-width-unbuildable",
        names=("width=24", "multiple of 8"),
        argv=lambda p: _decoder(p.copy(), "--train-steps", "2", "--width", "24"),
    ),
    Case(
        "decoder-batch-beyond-the-frames",
        names=("training frames", "got 100000"),
        argv=lambda p: _decoder(p.copy(), "--train-steps", "2", "--batch-size", "100000"),
    ),
    Case(
        "decoder-run-without-config",
        names=lambda p: (str(p.tmp / "none" / "config.json"),),
        argv=lambda p: _decoder(p.tmp / "none"),
    ),
]
