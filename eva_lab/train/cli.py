"""``eva-lab train``: one stage of the three-stage recipe on a run directory (paper Alg. 1).

A thin wrapper: its flags are the fields of :class:`TrainSettings`
(:func:`eva_lab.vocabulary.settings_command`), which :func:`eva_lab.train.pipeline.train_checkpoint`
takes as they are; it trains and returns a :class:`~eva_lab.train.pipeline.TrainResult`, which this
command prints (rank 0 only). The run's
``config.json`` is authoritative (written from ``--preset`` on first use, once every flag is
checked); command-line overrides (``--train-steps``, ``--batch-size``, ``--no-bf16``, ``--seed``) change
only this invocation's training recipe and are recorded in the checkpoint sidecar. Rerunning an
interrupted command resumes it (same final weights as an uninterrupted run); ``--restart``
starts the stage over. The same command runs under
``torchrun --nproc-per-node K -m eva_lab.cli -- train ...`` (see :mod:`eva_lab.train.distributed`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro
from tqdm.auto import tqdm

from eva_lab.train.pipeline import TrainResult, train_checkpoint
from eva_lab.vocabulary import settings_command


def describe(result: TrainResult) -> str:
    """The one line ``eva-lab train`` prints for ``result``."""
    if result.summary is None:
        return f"train: {result.checkpoint} is already trained to {result.steps} steps; skipping"
    summary = result.summary
    return (
        f"train: {result.checkpoint} at step {summary.step}, loss {summary.loss:.4f}, "
        f"{summary.samples_per_s:.0f} samples/s, {summary.elapsed_s:.0f} s"
    )


@dataclass(frozen=True)
class TrainSettings:
    """What one ``eva-lab train`` trains and how: :func:`~eva_lab.train.pipeline.train_checkpoint`'s arguments
    after the run, by the same names (``steps`` is spelled ``--train-steps`` on the command line)."""

    stage: int
    variant: str = ""
    preset: str | None = None
    restart: bool = False
    steps: int | None = None
    batch_size: int | None = None
    bf16: Annotated[bool | None, tyro.conf.DisallowNone] = None
    seed: int | None = None
    device: str = "cpu"


@settings_command(TrainSettings, renamed={"steps": "train_steps"})
def train(run: Path, settings: TrainSettings) -> int:
    """Train one ω-EVA stage on a run's feature cache and write checkpoints/<stage[-variant]>.safetensors.

    Stage 1: world model, variable-horizon L1 (L_wm). Stage 2: flow policy on c_t and text, the
    world model (from stage1) co-trained with lambda_wm * L_wm. Stage 3: refiner with masked L1
    on proposals imagined by the frozen stage2 world model and policy. A checkpoint already
    trained to the configured steps is kept and the command returns at once; an interrupted
    training (killed, Ctrl-C) continues from its last saved state when the same command is rerun.

    Variants ('+'-joined): stage 2 'wm-frozen' (only the policy trains) or 'raw-features' (the
    policy reads the frozen encoder features); stage 3 'no-future', 'no-proposal', 'steps-N'
    (train with N-step proposals), 'wm-stage1' (imagine with the Stage 1 world model), e.g.
    'steps-1+wm-stage1'. Beyond the paper: stage 3 'onpolicy' (also learn from the expert-labelled
    decisions of runs/NAME/onpolicy, from `eva-lab collect --on-policy stage3` and `eva-lab
    encode`), 'future-true' / 'future-mix' (read the simulated true future of a cached proposal,
    always / half of the time), 'wm-onpolicy' (imagine with stage1-onpolicy), 'finetune' (start
    the refiner from stage3's, e.g. 'onpolicy+finetune' with --train-steps 250; alone, the control);
    stage 1 'onpolicy' (fine-tune the stage2 world model on the demos plus the on-policy
    transitions; usable as imagine_with). Metrics go to runs/NAME/train_<checkpoint>.jsonl. Multi-process:
    torchrun --nproc-per-node K -m eva_lab.cli -- train --run ... (the '--' keeps torchrun from
    reading --run as its own --run-path; --batch-size is per process).

    Args:
        run: The run directory (runs/NAME) holding demos.h5 and the feature cache.
        stage: Training stage: 1, 2 or 3.
        variant: Ablation variant tokens joined by '+' (empty: the main model).
        preset: Config preset for a new run (tiny, small, paper); default: the run's, or small for a new run.
        restart: Start this stage over: discard its saved training state and retrain a finished checkpoint.
        train_steps: Training steps for this stage (default: the config's stageN_steps).
        batch_size: Samples per step and process (default: the config's).
        bf16: bfloat16 autocast on or off (default: the config's).
        seed: Seed of initialisation, sampling and flow noise (default: the config's).
        device: torch device to train on (cpu, cuda, cuda:1); under torchrun, cuda trains rank r on cuda:r.
    """
    result = train_checkpoint(run, **dataclasses.asdict(settings))
    if result.rank == 0:
        tqdm.write(describe(result))
    return 0
