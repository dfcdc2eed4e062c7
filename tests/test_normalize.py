"""Action normalisation: fit, exact inverse in numpy and torch, stationary image, save/load."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from eva_lab.data.normalize import ActionNormalizer, load_or_fit
from eva_lab.run import RunDir


@pytest.fixture
def actions() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    scale = np.array([0.5, 3.0, 0.01, 1.0])
    # Last dimension is a constant gripper command: zero spread.
    return [
        np.concatenate([rng.normal(1.0, scale[:3], size=(T, 3)), np.full((T, 1), -1.0)], axis=1).astype(np.float32)
        for T in (30, 45, 7)
    ]


def test_fit_gives_mean_and_std_and_centres_constant_dimensions(actions):
    norm = ActionNormalizer.fit(actions)
    rows = np.concatenate(actions).astype(np.float64)
    assert norm.frames == 82
    np.testing.assert_allclose(norm.mean, rows.mean(0))
    np.testing.assert_allclose(norm.std[:3], rows.std(0)[:3])
    assert norm.scale[3] == 1.0  # std 0 < min_std: centred only, not blown up
    z = norm.normalize(rows)
    np.testing.assert_allclose(z[:, :3].mean(0), 0, atol=1e-9)
    np.testing.assert_allclose(z[:, :3].std(0), 1, atol=1e-9)
    np.testing.assert_allclose(z[:, 3], 0)


def test_round_trip_numpy_and_torch(actions):
    norm = ActionNormalizer.fit(actions)
    x = np.concatenate(actions)
    back = norm.unnormalize(norm.normalize(x))
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, x, atol=1e-6)
    xt = torch.from_numpy(x)
    zt = norm.normalize(xt)
    assert isinstance(zt, torch.Tensor) and zt.dtype == torch.float32
    np.testing.assert_allclose(zt.numpy(), norm.normalize(x), atol=1e-6)
    torch.testing.assert_close(norm.unnormalize(zt), xt, atol=1e-6, rtol=0)
    chunk = torch.randn(2, 16, 4, dtype=torch.float64)  # (B, H, d_a), any leading shape
    torch.testing.assert_close(norm.normalize(norm.unnormalize(chunk)), chunk, atol=1e-12, rtol=0)


def test_stationary_is_the_normalised_raw_stationary_action():
    norm = ActionNormalizer(mean=np.array([0.5, -1.0]), std=np.array([2.0, 0.5]))
    last = np.array([[3.0, 1.0]])
    np.testing.assert_allclose(norm.stationary("delta", last), [[-0.25, 2.0]])  # raw zero, not a normalised zero
    np.testing.assert_allclose(norm.stationary("absolute", last), [[1.25, 4.0]])
    t = norm.stationary("delta", torch.tensor([[3.0, 1.0]]))
    assert isinstance(t, torch.Tensor)
    torch.testing.assert_close(norm.unnormalize(t), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="action kind must be 'delta' or 'absolute', got 'joint'"):
        norm.stationary("joint", last)


def test_save_load_round_trip_and_atomic_write(tmp_path, actions):
    norm = ActionNormalizer.fit(actions)
    path = norm.save(RunDir(tmp_path / "run").normalization)
    assert sorted(p.name for p in path.parent.iterdir()) == ["normalization.json"]  # no temp file left
    # The established layout (indent 2, to_dict's key order, final newline), byte for byte.
    assert path.read_text() == json.dumps(norm.to_dict(), indent=2) + "\n"
    assert list(json.loads(path.read_text())) == ["format", "mean", "std", "min_std", "frames"]
    loaded = ActionNormalizer.load(path)
    np.testing.assert_array_equal(loaded.mean, norm.mean)
    np.testing.assert_array_equal(loaded.std, norm.std)
    assert (loaded.min_std, loaded.frames) == (norm.min_std, norm.frames)
    x = np.concatenate(actions)
    np.testing.assert_array_equal(loaded.normalize(x), norm.normalize(x))
    data = json.loads(path.read_text())
    data["format"] = "something-else"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="format 'something-else'"):
        ActionNormalizer.load(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match=r"normalization.json is not valid JSON .*action normalisation statistics"):
        ActionNormalizer.load(path)


def test_load_or_fit_fits_then_reuses_the_file_while_the_actions_are_the_same(tmp_path, actions):
    path = RunDir(tmp_path).normalization
    first = load_or_fit(tmp_path, actions)
    stored, stamp = path.read_bytes(), path.stat().st_mtime_ns
    again = load_or_fit(tmp_path, [a.copy() for a in actions])
    assert path.read_bytes() == stored and path.stat().st_mtime_ns == stamp  # not rewritten: its id stays
    np.testing.assert_array_equal(again.mean, first.mean)
    with pytest.raises(ValueError, match="d_a=4, but the actions have d_a=\\[2\\]"):
        load_or_fit(tmp_path, [np.zeros((3, 2))])
    assert path.read_bytes() == stored


def test_load_or_fit_refits_when_the_demonstrations_changed(tmp_path, actions):
    path = RunDir(tmp_path).normalization
    load_or_fit(tmp_path, actions)
    before = path.read_bytes()
    grown = [*actions, actions[0] + 3.0]  # more episodes collected into the run
    refitted = load_or_fit(tmp_path, grown)
    fresh = ActionNormalizer.fit(grown)
    np.testing.assert_array_equal(refitted.mean, fresh.mean)
    assert refitted.frames == fresh.frames and path.read_bytes() != before
    np.testing.assert_array_equal(ActionNormalizer.load(path).std, fresh.std)
    assert load_or_fit(tmp_path, [a + 100 for a in grown]).mean[0] == pytest.approx(fresh.mean[0] + 100)


def test_invalid_inputs_name_the_problem():
    with pytest.raises(ValueError, match="empty list"):
        ActionNormalizer.fit([])
    with pytest.raises(ValueError, match="one d_a"):
        ActionNormalizer.fit([np.zeros((3, 2)), np.zeros((3, 4))])
    with pytest.raises(ValueError, match="NaN/inf"):
        ActionNormalizer.fit([np.array([[np.nan]])])
    norm = ActionNormalizer(mean=np.zeros(2), std=np.ones(2))
    with pytest.raises(ValueError, match=r"shape \(3, 4\); expected \(..., 2\)"):
        norm.normalize(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="no action normalisation statistics at"):
        ActionNormalizer.load("/nonexistent/normalization.json")


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ("{", "is not valid JSON"),
        ("[1, 2]", r"holds no valid action normalisation statistics \("),
        ('{"format": "eva-lab/action-normalization/mean-std/v1", "mean": [0.0]}', r"\(missing field 'std'\)"),
        ('{"format": "other"}', "have format 'other'"),
    ],
)
def test_a_damaged_statistics_file_is_named_with_how_to_refit_it(tmp_path, content, problem):
    path = RunDir(tmp_path / "run").normalization
    path.parent.mkdir()
    path.write_text(content)
    with pytest.raises(ValueError, match=rf"{path} .*{problem}.*(delete it|rerun)"):
        ActionNormalizer.load(path)
