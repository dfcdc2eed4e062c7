"""A tiny *trained* run directory shared by the probe and report tests (built once per session).

Two real Meta-World ``reach-v3`` expert episodes at 64 px (the real ``collect``) and a held-out
set of one more (``collect --held-out``, in ``heldout/``, which no model trains on and the probes
measure on), both encoded with EfficientNet-Lite0 and MiniLM at the tiny preset's resolution
(the real ``encode``), stages 1-3 trained for a few steps with the tiny preset (the real
``train``) and the diagnostic decoder fitted for a few steps. ``tests/conftest.py`` registers
the ``tiny_run`` fixture for every test module (``tests.`` resolves through ``pythonpath =
["."]`` in pyproject's pytest settings). The run is built once per session under the session's
base temporary folder and marked complete on disk. Tests that change a run (or need one without some results) work on
:func:`private_copy`.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

STAGE_STEPS = 3
HELDOUT_EPISODES = 1
DECODER_STEPS = 5
COMPLETE = ".tiny-run-complete"


def build_tiny_run(root: Path) -> Path:
    """Collect, encode and train a tiny run at ``root`` (one torch thread: the machine is shared)."""
    from decoders import train_decoder
    from eva_lab.data.collect import collect
    from eva_lab.encoders.cache import encode
    from eva_lab.run import RunDir
    from eva_lab.train.cli import train

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        RunDir(root).ensure_config("tiny")
        assert collect(root, tasks=("reach-v3",), episodes_per_task=2, resolution=64) == 0
        assert collect(root, tasks=("reach-v3",), episodes_per_task=HELDOUT_EPISODES, resolution=64, held_out=True) == 0
        encode(root)
        for stage in (1, 2, 3):
            train(root, stage=stage, train_steps=STAGE_STEPS, batch_size=8, bf16=False)
        train_decoder(root, steps=DECODER_STEPS, batch_size=8, width=16, bf16=False)
    finally:
        torch.set_num_threads(before)
    (root / COMPLETE).touch()
    return root


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Path of the shared tiny trained run (tiny preset, reach-v3, a held-out set, stages 1-3 and the decoder)."""
    root = tmp_path_factory.getbasetemp() / "tiny-run"
    return root if (root / COMPLETE).is_file() else build_tiny_run(root)


def private_copy(run: Path, destination: Path) -> Path:
    """A copy of ``run`` at ``destination`` that a test may change freely."""
    return Path(shutil.copytree(run, destination, ignore=shutil.ignore_patterns(COMPLETE)))
