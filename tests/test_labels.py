"""Expert labels of on-policy episodes: validation, the HDF5 round trip, and Episode checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from eva_lab.config import preset
from eva_lab.data.demos import DemoFile, DemoWriter
from eva_lab.data.episodes import Episode
from eva_lab.data.labels import DecisionLabels
from tests.test_demos import make_demo


def labels(steps=(0, 2), horizon: int = 3, dim: int = 4) -> DecisionLabels:
    rng = np.random.default_rng(len(steps))
    return DecisionLabels(
        steps=np.asarray(steps),
        expert_actions=rng.uniform(-1, 1, (len(steps), horizon, dim)),
        executed_expert=np.arange(len(steps)) % 2 == 0,
    )


def test_labels_round_trip_through_the_demo_file(tmp_path):
    written = dataclasses.replace(make_demo(3, length=5), labels=labels())
    plain = make_demo(4, length=5)
    with DemoWriter(tmp_path / "demos.h5") as writer:
        writer.add(written)
        writer.add(plain)
    with DemoFile(tmp_path / "demos.h5") as f:
        first, second = (f.read(key) for key in f.keys())
    assert second.labels is None
    np.testing.assert_array_equal(first.labels.steps, [0, 2])
    np.testing.assert_array_equal(first.labels.expert_actions, written.labels.expert_actions)
    np.testing.assert_array_equal(first.labels.executed_expert, [True, False])
    assert first.labels.expert_actions.dtype == np.float32 and first.labels.horizon == 3


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"steps": np.array([2, 2])}, "strictly increasing"),
        ({"steps": np.array([-1, 2])}, "non-negative"),
        ({"steps": np.array([], dtype=np.int64)}, "non-empty"),
        ({"steps": np.array([0.0, 1.0])}, "integer"),
        ({"expert_actions": np.zeros((3, 3, 4))}, "one chunk per decision"),
        ({"expert_actions": np.full((2, 3, 4), np.nan)}, "finite"),
        ({"executed_expert": np.zeros(3, bool)}, "like steps"),
    ],
)
def test_inconsistent_labels_are_refused(fields, message):
    base = {"steps": np.array([0, 2]), "expert_actions": np.zeros((2, 3, 4)), "executed_expert": np.zeros(2, bool)}
    with pytest.raises(ValueError, match=message):
        DecisionLabels(**{**base, **fields})


def test_a_demo_whose_labels_leave_the_episode_is_not_written(tmp_path):
    demo = dataclasses.replace(make_demo(3, length=2), labels=labels(steps=(0, 2)))
    with DemoWriter(tmp_path / "demos.h5") as writer, pytest.raises(ValueError, match="outside the episode"):
        writer.add(demo)
    assert not list((tmp_path / "demos.h5.parts").glob("*.h5"))


def episode(config, steps=(0, 2), horizon=None) -> Episode:
    vision, text = config.vision, config.text
    return Episode(
        key="demo_0",
        task="reach-v3",
        instruction="reach",
        features=torch.zeros(4, vision.num_tokens, vision.feature_dim),
        actions=torch.zeros(4, config.action.dim),
        text_tokens=torch.zeros(2, text.dim),
        text_mask=torch.tensor([True, False]),
        labels=labels(steps, horizon or config.action.horizon, config.action.dim),
    )


def test_episode_checks_its_labels_against_the_config():
    config = preset("tiny")
    episode(config).check(config)
    with pytest.raises(ValueError, match="expert chunk horizon H"):
        episode(config, horizon=config.action.horizon + 1).check(config)
    with pytest.raises(ValueError, match="outside the episode"):
        episode(config, steps=(0, 4))
