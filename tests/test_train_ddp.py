"""Multi-process training under torchrun: 2 CPU processes (gloo) stay in lockstep.

The test launches this file with ``python -m torch.distributed.run --standalone
--nproc-per-node 2``; each rank runs Stage 1 and Stage 2 through ``train_stage`` on the same
tiny synthetic run and saves its objective's initial and final state dicts. Gradients are
averaged across ranks, so although each rank samples its own shard (different sampler seeds),
both ranks must end with bitwise identical weights that differ from the initial ones, and only
rank 0 writes the checkpoint and the metrics log.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

STAGES = (1, 2)


def _worker(out: Path) -> None:
    from test_train import dynamics_episodes, tiny_config

    import eva_lab.train.pipeline as pipeline
    from eva_lab.run import RunDir
    from eva_lab.train.distributed import distributed
    from eva_lab.train.variants import parse_variant

    torch.set_num_threads(1)
    config = tiny_config(
        bf16=False, batch_size=4, warmup_steps=2, stage1_steps=6, stage2_steps=6, checkpoint_every=3, log_every=2
    )
    episodes = dynamics_episodes(config, count=4, length=12)
    real_fit = pipeline.fit

    def recording_fit(stage: int, rank: int):
        """``fit`` that also saves the objective's initial and final weights and the sampler's first state."""

        def record(objective, sampler, *args, **kwargs):
            initial = {k: v.clone() for k, v in objective.state_dict().items()}
            sampler_state = sampler.generator.get_state().clone()
            summary = real_fit(objective, sampler, *args, **kwargs)
            tensors = {
                **{f"initial.{k}": v for k, v in initial.items()},
                **{f"final.{k}": v for k, v in objective.state_dict().items()},
            }
            save_file({**tensors, "sampler_state": sampler_state}, str(out / f"stage{stage}-rank{rank}.safetensors"))
            return summary

        return record

    with distributed() as ctx:
        assert ctx.world_size == 2 and ctx.device.type == "cpu"
        run = RunDir(out / "run")
        if ctx.is_main:
            run.ensure_config(config=config)
        ctx.barrier()
        for stage in STAGES:
            pipeline.fit = recording_fit(stage, ctx.rank)
            pipeline.train_stage(run, parse_variant(stage, ""), config.train, episodes, ctx)


def test_two_gloo_ranks_end_with_identical_trained_weights(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        __file__,
        str(tmp_path),
    ]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]

    from test_train import read_log

    from eva_lab.run import RunDir

    run = RunDir(tmp_path / "run")
    for stage in STAGES:
        rank0, rank1 = (load_file(str(tmp_path / f"stage{stage}-rank{r}.safetensors")) for r in (0, 1))
        assert not torch.equal(rank0["sampler_state"], rank1["sampler_state"])  # different shards
        finals = [k for k in rank0 if k.startswith("final.")]
        assert finals and all(torch.equal(rank0[k], rank1[k]) for k in finals)
        changed = [k for k in finals if not torch.equal(rank0[k], rank0["initial." + k[len("final.") :]])]
        assert changed, f"stage {stage}: no weight moved"
        checkpoint = load_file(str(run.checkpoint(f"stage{stage}")))
        name = "world_model.head.weight" if stage == 1 else "policy.head.weight"
        key = "final.world_model.head.weight" if stage == 1 else "final.policy.head.weight"
        assert torch.equal(checkpoint[name], rank0[key])
        assert [r["step"] for r in read_log(run, f"stage{stage}")] == [2, 4, 6]  # one writer, not two


if __name__ == "__main__":
    _worker(Path(sys.argv[1]))
