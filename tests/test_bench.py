"""``eva-lab bench``: both paths timed per phase, same actions, JSON and table output."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from eva_lab.model import bench as bench_module
from eva_lab.model.bench import BenchResult, NotEnoughMemory, bench, benchmark_decision
from eva_lab.model.eva import PHASES


def test_bench_tiny_json_reports_both_paths_with_equal_actions(capsys):
    threads = torch.get_num_threads()
    assert bench(preset="tiny", euler_steps=2, repeats=2, warmup=1, json=True) == 0
    assert torch.get_num_threads() == threads  # restored afterwards
    result = json.loads(capsys.readouterr().out)
    assert result["preset"] == "tiny" and result["steps"] == 2 and result["threads"] == 1
    for path in ("naive_ms", "fast_ms"):
        assert set(result[path]) == set(PHASES) and all(v > 0 for v in result[path].values())
    assert result["speedup"] == pytest.approx(result["naive_ms"]["total"] / result["fast_ms"]["total"])
    assert result["same_actions"] is True and result["max_abs_diff"] <= 1e-5
    assert result["parameters"] > 0


def test_bench_table_output(capsys):
    assert bench(preset="tiny", euler_steps=1, repeats=1, warmup=0) == 0
    out = capsys.readouterr().out
    assert "naive ms" in out and "fast ms" in out and "same actions" in out
    for phase in PHASES:
        assert phase in out


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(euler_steps=-1), "steps"),
        (dict(repeats=0), "repeats"),
        (dict(threads=0), "threads"),
        (dict(preset="huge"), "preset"),
        (dict(batch=0), "batch must be a positive integer, got 0"),
        (dict(device="bogus"), "device must be a torch device such as 'cpu' or 'cuda', got 'bogus'"),
        (dict(device="cuda:64"), "'cuda:64'"),
    ],
)
def test_bench_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        bench(**({"preset": "tiny"} | kwargs))


def test_benchmark_decision_returns_the_result_and_prints_nothing(capsys):
    result = benchmark_decision(preset="tiny", steps=1, repeats=1, warmup=0)
    assert isinstance(result, BenchResult) and capsys.readouterr().out == ""
    assert result.preset == "tiny" and result.steps == 1 and result.same_actions
    assert set(result.naive_ms) == set(PHASES) == set(result.fast_ms)
    assert list(result.to_dict()) == [f.name for f in dataclasses.fields(BenchResult)]


def test_bench_prints_the_library_result_as_json(capsys, monkeypatch):
    measured = benchmark_decision(preset="tiny", steps=1, repeats=1, warmup=0)
    monkeypatch.setattr(bench_module, "benchmark_decision", lambda *args: measured)
    assert bench(preset="tiny", json=True) == 0
    assert json.loads(capsys.readouterr().out) == measured.to_dict()


def test_not_enough_memory_is_an_error_in_the_library_and_exit_status_2_in_the_command(capsys, monkeypatch):
    monkeypatch.setattr(bench_module, "_available_bytes", lambda device: 1)
    with pytest.raises(NotEnoughMemory, match="preset 'tiny' needs about"):
        benchmark_decision(preset="tiny")
    assert capsys.readouterr().out == ""
    assert bench(preset="tiny", json=True) == 2
    assert json.loads(capsys.readouterr().out)["error"].startswith("preset 'tiny' needs about")
    assert bench(preset="tiny") == 2
    assert capsys.readouterr().out.startswith("eva-lab bench: preset 'tiny' needs about")
