"""Attention attribution of the refiner and the world model."""

from __future__ import annotations

import json

import pytest
import torch

from eva_lab.model.hooks import capture
from probes.attribution import (
    attribution_reading,
    attribution_rows,
    draw_attribution,
    group_shares,
    measure_attribution,
)


@pytest.fixture(scope="module")
def measured(tiny_run):
    return measure_attribution(tiny_run, max_frames=12, seed=3, progress=False).to_dict()


def test_the_shares_of_every_layer_sum_to_one_and_the_uniform_share_counts_tokens(measured, tiny_run):
    from eva_lab.train.load import load_eva

    config = load_eva(tiny_run)[0].config
    n, h = config.vision.num_tokens, config.action.horizon
    refiner, world = measured["modules"]["refiner"], measured["modules"]["world_model"]
    assert refiner["groups"] == ["current", "future", "proposal"] and refiner["queries"] == "proposal"
    assert world["groups"] == ["current", "action", "future"] and world["queries"] == "future"
    assert refiner["tokens"] == {"current": n, "future": n, "proposal": h}
    assert refiner["uniform"]["proposal"] == pytest.approx(h / (2 * n + h))
    assert len(refiner["layers"]) == config.refiner.depth and len(world["layers"]) == config.world_model.depth
    for part in (refiner, world):
        assert sum(part["uniform"].values()) == pytest.approx(1.0)
        for layer in part["layers"]:
            assert sum(s["mean"] for s in layer.values()) == pytest.approx(1.0, abs=1e-6)
            assert all(s["low"] <= s["mean"] <= s["high"] and s["n"] == 12 for s in layer.values())
    assert measured["checks"]["max_share_sum_error"] < 1e-6
    assert measured["frames"]["frames"] == 12 and "held-out" in measured["frames"]["source"]
    json.dumps(measured)


def test_the_token_order_matches_the_world_models_mask(tiny_run):
    """Action queries see no future key and current queries only current keys: the order is (C, A, Q)."""
    from eva_lab.train.load import load_eva

    model = load_eva(tiny_run)[0]
    n, h = model.config.vision.num_tokens, model.config.action.horizon
    features = torch.randn(2, n, model.config.vision.feature_dim)
    with capture(model, ["world_model.blocks.0.attn_weights"]) as cache:
        model.world_model(features, torch.randn(2, h, model.config.action.dim))
    weights = cache["world_model.blocks.0.attn_weights"][0]
    assert weights.shape[-2:] == (2 * n + h, 2 * n + h)
    assert torch.all(weights[:, :, :n, n:] == 0) and torch.all(weights[:, :, n : n + h, n + h :] == 0)
    shares = group_shares(weights, n, [n, h, n])
    assert torch.allclose(shares.sum(dim=1), torch.ones(2, dtype=torch.float64))


def test_group_shares_read_the_last_query_rows_and_split_keys_in_order():
    weights = torch.zeros(1, 2, 5, 6)
    weights[:, :, :3, 0] = 1.0  # earlier query rows: ignored
    weights[:, 0, 3:, 5] = 1.0  # head 0: all on the last group
    weights[:, 1, 3:, 1] = 1.0  # head 1: all on the first group
    shares = group_shares(weights, 2, [2, 3, 1])
    assert torch.equal(shares, torch.tensor([[0.5, 0.0, 0.5]], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\[2, 3\]"):
        group_shares(weights, 2, [2, 3])


def _with_future_share(data: dict, mean: float, low: float, high: float) -> dict:
    copy = json.loads(json.dumps(data))
    copy["modules"]["refiner"]["layers"][-1]["future"].update(mean=mean, low=low, high=high)
    return copy


def test_the_reading_calls_a_share_different_from_uniform_only_when_its_interval_excludes_it(measured):
    uniform = measured["modules"]["refiner"]["uniform"]["future"]
    inside = attribution_reading(_with_future_share(measured, uniform + 0.01, uniform - 0.01, uniform + 0.03))
    assert "not distinguishable from the uniform share" in inside.split(". In the last world-model")[0]
    assert "n = 12 frames" in inside
    above = attribution_reading(_with_future_share(measured, uniform + 0.05, uniform + 0.02, uniform + 0.08))
    first = above.split(". In the last world-model")[0]
    assert "5.0 points above the uniform share" in first and f"{100 * (uniform + 0.05):.1f}%" in first
    below = attribution_reading(_with_future_share(measured, uniform - 0.05, uniform - 0.08, uniform - 0.02))
    assert "5.0 points below" in below
    tokens = measured["modules"]["refiner"]["tokens"]
    assert f"{tokens['future']} future tokens of {sum(tokens.values())}" in above


def test_rows_and_figure_cover_every_layer_and_the_uniform_reference(measured):
    headers, rows = attribution_rows(measured)
    depth = len(measured["modules"]["refiner"]["layers"]) + len(measured["modules"]["world_model"]["layers"])
    assert len(rows) == depth + 2 and all(len(row) == len(headers) for row in rows)
    assert [row[1] for row in rows].count("uniform") == 2
    refiner_row = rows[0]
    assert refiner_row[headers.index("action")] == "-" and refiner_row[headers.index("future")].endswith("]")
    figure = draw_attribution(measured)
    assert len(figure.axes) == 2
    assert len(figure.axes[0].patches) == 3 * (len(measured["modules"]["refiner"]["layers"]) + 1)
