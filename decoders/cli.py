"""``eva-lab decoder ...`` subcommands (contributed through the eva_lab.commands entry point)."""

from __future__ import annotations

import json
from pathlib import Path

from decoders.train import train_decoder


def train(
    run: Path,
    steps: int = 1500,
    batch_size: int = 32,
    lr: float = 1e-3,
    width: int = 64,
    bf16: bool | None = None,
    force: bool = False,
) -> int:
    """Train the diagnostic decoder D (features -> images) on the run's demonstration frames.

    Skips when ``checkpoints/decoder.safetensors`` already exists for the same number of steps.
    Prints the held-out L1 and SSIM (data_range=1.0) of the reconstruction. ``bf16``
    (autocast) defaults to the run's ``train.bf16``.
    """
    result = train_decoder(run, steps=steps, batch_size=batch_size, lr=lr, width=width, bf16=bf16, force=force)
    print(json.dumps({"decoder": str(result.path), "held_out": result.held_out}))
    return 0


COMMANDS = {"train": train}
