"""Cascading parameter randomisation (probes/sanity.py): a map that ignores the model is flagged."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from eva_lab.config import preset
from eva_lab.model.eva import Eva
from probes.sanity import cascade, check_map, rank_correlations, top_down

FRAMES, EPISODES, SIDE, DIM = 12, 4, 8, 6


def _images() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.normal(size=(FRAMES, SIDE, SIDE, DIM))


def _model() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(DIM, 4), nn.Tanh(), nn.Linear(4, 1))


EPISODE_OF = np.repeat(np.arange(EPISODES), FRAMES // EPISODES)


def _through_model(model: nn.Module) -> np.ndarray:
    with torch.no_grad():
        out = model(torch.from_numpy(_images()).float())
    return out.reshape(FRAMES, -1).double().numpy()


def _edges(_model: nn.Module) -> np.ndarray:
    grey = _images().mean(axis=-1)
    gy, gx = np.gradient(grey, axis=(1, 2))
    return np.hypot(gx, gy).reshape(FRAMES, -1)


def test_an_edge_detector_fails_and_a_map_through_the_model_passes():
    modules = ["2", "0"]
    edges = check_map("edges", _edges, _model(), modules, EPISODE_OF)
    assert edges.verdict == "fails"
    assert all(s.correlation["mean"] == pytest.approx(1.0) for s in edges.stages)
    through = check_map("linear", _through_model, _model(), modules, EPISODE_OF)
    assert through.verdict == "passes"
    assert [s.module for s in through.stages] == modules
    assert through.stages[-1].correlation["clusters"] == EPISODES


def test_cascade_randomises_the_top_modules_cumulatively_and_leaves_the_model_alone():
    torch.manual_seed(0)
    eva = Eva(preset("tiny")).eval()
    before = {k: v.clone() for k, v in eva.state_dict().items()}
    order = top_down(eva, "refiner", ["proj_current"])
    depth = preset("tiny").refiner.depth
    assert order == [f"refiner.blocks.{i}" for i in reversed(range(depth))] + ["refiner.proj_current"]
    for k, (name, model) in enumerate(cascade(eva, order)):
        changed = {n for n, v in model.state_dict().items() if not torch.equal(v, before[n])}
        expected_prefixes = tuple(f"{m}." for m in order[: k + 1])
        assert all(n.startswith(expected_prefixes) for n in changed), name
        assert all(any(n.startswith(f"{m}.") for n in changed) for m in order[: k + 1]), name
    assert all(torch.equal(v, before[k]) for k, v in eva.state_dict().items())


def test_rank_correlation_and_bad_names():
    a = np.array([[1.0, 2.0, 3.0], [1.0, 1.0, 1.0]])
    assert rank_correlations(a, np.array([[3.0, 2.0, 1.0], [1.0, 2.0, 3.0]])).tolist() == [-1.0, 0.0]
    with pytest.raises(ValueError, match="no module named 'nope'"):
        list(cascade(_model(), ["nope"]))
    with pytest.raises(ValueError, match="frames=12"):
        check_map("bad", lambda m: np.zeros((3, 2)), _model(), ["0"], EPISODE_OF)
