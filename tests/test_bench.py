"""``eva-lab bench``: both paths timed per phase, same actions, JSON and table output."""

from __future__ import annotations

import json

import pytest
import torch

from eva_lab.model.bench import bench
from eva_lab.model.eva import PHASES


def test_bench_tiny_json_reports_both_paths_with_equal_actions(capsys):
    threads = torch.get_num_threads()
    assert bench(preset="tiny", steps=2, repeats=2, warmup=1, json=True) == 0
    assert torch.get_num_threads() == threads  # restored afterwards
    result = json.loads(capsys.readouterr().out)
    assert result["preset"] == "tiny" and result["steps"] == 2 and result["threads"] == 1
    for path in ("naive_ms", "fast_ms"):
        assert set(result[path]) == set(PHASES) and all(v > 0 for v in result[path].values())
    assert result["speedup"] == pytest.approx(result["naive_ms"]["total"] / result["fast_ms"]["total"])
    assert result["same_actions"] is True and result["max_abs_diff"] <= 1e-5
    assert result["parameters"] > 0


def test_bench_table_output(capsys):
    assert bench(preset="tiny", steps=1, repeats=1, warmup=0) == 0
    out = capsys.readouterr().out
    assert "naive ms" in out and "fast ms" in out and "same actions" in out
    for phase in PHASES:
        assert phase in out


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(steps=-1), "steps"),
        (dict(repeats=0), "repeats"),
        (dict(threads=0), "threads"),
        (dict(preset="huge"), "preset"),
    ],
)
def test_bench_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        bench(**({"preset": "tiny"} | kwargs))
