"""Multi-process training's setup in a single process (the two-rank gloo run is in the slow tier):
where a process sits from torchrun's variables, and the rank-offset seeds its data shard and flow
noise are drawn from."""

from __future__ import annotations

import pytest
import torch

from eva_lab.train.distributed import ENV_VARS, context_from_env, derive_seed, distributed


def launched(monkeypatch, **variables: str) -> None:
    for name in ENV_VARS:
        monkeypatch.delenv(name, raising=False)
    for name, value in variables.items():
        monkeypatch.setenv(name, value)


def test_a_torchrun_rank_reads_its_place_and_a_plain_process_is_rank_zero_of_one(monkeypatch):
    launched(monkeypatch, RANK="1", WORLD_SIZE="2", LOCAL_RANK="1")
    ctx = context_from_env("cpu")
    assert (ctx.rank, ctx.world_size, ctx.local_rank, ctx.enabled, ctx.is_main) == (1, 2, 1, True, False)
    launched(monkeypatch)
    with distributed("cpu") as ctx:
        assert (ctx.rank, ctx.world_size, ctx.enabled, ctx.is_main) == (0, 1, False, True)
        values = torch.tensor([1.0, 3.0])
        assert torch.equal(ctx.all_mean(values), values) and ctx.all_mean(values) is not values
        assert [t.tolist() for t in ctx.all_gather(values)] == [[1.0, 3.0]]


@pytest.mark.parametrize(
    ("variables", "message"),
    [
        ({"RANK": "0"}, "found \\['RANK'\\]"),
        ({"RANK": "2", "WORLD_SIZE": "2", "LOCAL_RANK": "0"}, "RANK=2 must be < WORLD_SIZE=2"),
        ({"RANK": "x", "WORLD_SIZE": "2", "LOCAL_RANK": "0"}, "RANK='x' must be a non-negative integer"),
    ],
)
def test_an_incomplete_or_inconsistent_launch_is_refused_naming_the_variable(monkeypatch, variables, message):
    launched(monkeypatch, **variables)
    with pytest.raises(ValueError, match=message):
        context_from_env("cpu")


def test_each_rank_and_stream_draws_from_its_own_seed():
    keys = [(seed, stream, rank) for seed in (0, 1) for stream in ("sampler", "noise") for rank in (0, 1)]
    seeds = {key: derive_seed(*key) for key in keys}
    assert len(set(seeds.values())) == len(seeds)  # seed + rank would give rank 1 of seed 0 the stream of seed 1
    assert all(0 <= s < 2**63 for s in seeds.values()) and derive_seed(0, "noise", 1) == seeds[(0, "noise", 1)]
