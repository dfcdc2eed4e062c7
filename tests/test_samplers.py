"""Stage samplers and episodes against hand-computed cases at episode boundaries.

Toy data: one token of width 2 whose value encodes (frame, episode), so every gathered
observation names itself; 1-D actions whose raw values are listed in the tables below; H = 4.
The normaliser is fixed (mean 2, std 4) so normalised values are hand-checkable and a raw zero
(-0.5 normalised) differs from a normalised zero.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from eva_lab.config import ActionConfig, EvaConfig, TextConfig, VisionConfig
from eva_lab.data.episodes import Episode, episode_from
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.data.samplers import future_pairs, make_sampler

H = 4
NORM = ActionNormalizer(mean=np.array([2.0]), std=np.array([4.0]))


def config(kind: str = "delta", horizon: int = H) -> EvaConfig:
    return EvaConfig(
        name="toy",
        vision=VisionConfig(views=("v",), patches_per_view=1, feature_dim=2),
        text=TextConfig(dim=3, max_tokens=8),
        action=ActionConfig(dim=1, horizon=horizon, kind=kind),
    )


def episode(index: int, actions: list[float], text_length: int = 2, stored_length: int | None = None) -> Episode:
    """Frame t's single token is [t, index]; the instruction has ``text_length`` real tokens."""
    T = len(actions)
    features = torch.stack([torch.arange(T, dtype=torch.float32), torch.full((T,), float(index))], dim=1)[:, None, :]
    stored = stored_length or text_length
    tokens = torch.full((stored, 3), float(index + 1))
    mask = torch.arange(stored) < text_length
    return Episode(
        f"demo_{index}", "toy", f"instruction {index}", features, torch.tensor(actions)[:, None], tokens, mask
    )


E0 = [1.0, 2.0, 3.0, 4.0, 5.0]  # T = 5 <= H + 1: the episode end binds everywhere
E1 = [11.0, 12.0, 13.0, 14.0, 15.0, 16.0, 17.0]  # T = 7: H binds at t = 0..2

# Stage 1, delta: (episode, t, n) -> raw chunk; the target is o_{t+n}.
STAGE1_DELTA = {
    (0, 0, 1): [1, 0, 0, 0],
    (0, 0, 2): [1, 2, 0, 0],
    (0, 0, 3): [1, 2, 3, 0],
    (0, 0, 4): [1, 2, 3, 4],
    (0, 1, 1): [2, 0, 0, 0],
    (0, 1, 2): [2, 3, 0, 0],
    (0, 1, 3): [2, 3, 4, 0],
    (0, 2, 1): [3, 0, 0, 0],
    (0, 2, 2): [3, 4, 0, 0],
    (0, 3, 1): [4, 0, 0, 0],
    (1, 0, 1): [11, 0, 0, 0],
    (1, 0, 2): [11, 12, 0, 0],
    (1, 0, 3): [11, 12, 13, 0],
    (1, 0, 4): [11, 12, 13, 14],
    (1, 1, 1): [12, 0, 0, 0],
    (1, 1, 2): [12, 13, 0, 0],
    (1, 1, 3): [12, 13, 14, 0],
    (1, 1, 4): [12, 13, 14, 15],
    (1, 2, 1): [13, 0, 0, 0],
    (1, 2, 2): [13, 14, 0, 0],
    (1, 2, 3): [13, 14, 15, 0],
    (1, 2, 4): [13, 14, 15, 16],
    (1, 3, 1): [14, 0, 0, 0],
    (1, 3, 2): [14, 15, 0, 0],
    (1, 3, 3): [14, 15, 16, 0],
    (1, 4, 1): [15, 0, 0, 0],
    (1, 4, 2): [15, 16, 0, 0],
    (1, 5, 1): [16, 0, 0, 0],
}
# Stage 1, absolute, a few entries: the last kept action is held.
STAGE1_ABSOLUTE = {
    (0, 3, 1): [4, 4, 4, 4],
    (0, 2, 1): [3, 3, 3, 3],
    (0, 2, 2): [3, 4, 4, 4],
    (0, 0, 3): [1, 2, 3, 3],
    (1, 0, 4): [11, 12, 13, 14],
    (1, 3, 2): [14, 15, 15, 15],
    (1, 5, 1): [16, 16, 16, 16],
}
# Stages 2/3, delta: (episode, t) -> (full chunk, valid, wm chunk, wm n); the wm target is o_{t+n}.
FULL_DELTA = {
    (0, 0): ([1, 2, 3, 4], [1, 1, 1, 1], [1, 2, 3, 4], 4),
    (0, 1): ([2, 3, 4, 5], [1, 1, 1, 1], [2, 3, 4, 0], 3),
    (0, 2): ([3, 4, 5, 0], [1, 1, 1, 0], [3, 4, 0, 0], 2),
    (0, 3): ([4, 5, 0, 0], [1, 1, 0, 0], [4, 0, 0, 0], 1),
    (1, 0): ([11, 12, 13, 14], [1, 1, 1, 1], [11, 12, 13, 14], 4),
    (1, 2): ([13, 14, 15, 16], [1, 1, 1, 1], [13, 14, 15, 16], 4),
    (1, 3): ([14, 15, 16, 17], [1, 1, 1, 1], [14, 15, 16, 0], 3),
    (1, 5): ([16, 17, 0, 0], [1, 1, 0, 0], [16, 0, 0, 0], 1),
}
FULL_ABSOLUTE = {
    (0, 2): ([3, 4, 5, 5], [1, 1, 1, 0], [3, 4, 4, 4], 2),
    (0, 3): ([4, 5, 5, 5], [1, 1, 0, 0], [4, 4, 4, 4], 1),
    (1, 3): ([14, 15, 16, 17], [1, 1, 1, 1], [14, 15, 16, 16], 3),
    (1, 5): ([16, 17, 17, 17], [1, 1, 0, 0], [16, 16, 16, 16], 1),
}


def normalized(raw: list[float]) -> torch.Tensor:
    return (torch.tensor(raw, dtype=torch.float32)[:, None] - 2.0) / 4.0


def rows(batch: dict[str, torch.Tensor]):
    for i in range(len(batch["t"])):
        yield i, int(batch["episode"][i]), int(batch["t"][i])


def test_normalised_delta_pad_is_not_a_normalised_zero():
    batch = make_sampler(1, [episode(0, E0)], config("delta"), NORM, seed=0).sample(512)
    i = int(torch.nonzero(batch["t"] == 3)[0])
    assert torch.allclose(batch["actions"][i, :, 0], torch.tensor([0.5, -0.5, -0.5, -0.5]))


@pytest.mark.parametrize("kind, table", [("delta", STAGE1_DELTA), ("absolute", STAGE1_ABSOLUTE)])
def test_stage1_chunks_and_targets_match_hand_computed_cases(kind, table):
    sampler = make_sampler(1, [episode(0, E0), episode(1, E1)], config(kind), NORM, seed=1)
    batch = sampler.sample(6000)
    assert batch["actions"].shape == (6000, H, 1) and batch["actions"].dtype == torch.float32
    assert batch["current"].shape == (6000, 1, 2) and batch["current"].dtype == torch.float32
    seen = set()
    for i, e, t in rows(batch):
        n = int(batch["horizon"][i])
        seen.add((e, t, n))
        assert batch["current"][i, 0].tolist() == [t, e]
        assert batch["future"][i, 0].tolist() == [t + n, e]
        assert batch["valid"][i].tolist() == [h < n for h in range(H)]
        if (e, t, n) in table:
            assert torch.allclose(batch["actions"][i], normalized(table[(e, t, n)])), (e, t, n)
    # Exactly the allowed (t, n): n in 1..min(H, L_t), t in 0..T-2, and every one occurs.
    assert seen == set(STAGE1_DELTA)
    assert table.keys() <= seen


def test_stage1_horizon_is_uniform_over_the_allowed_range():
    sampler = make_sampler(1, [episode(0, [0.0] * 40)], config("delta"), NORM, seed=2)
    batch = sampler.sample(40000)
    t, n = batch["t"], batch["horizon"]
    L = 39 - t
    assert bool((n >= 1).all()) and bool((n <= torch.clamp(L, max=H)).all())
    for mask, bound in ((L >= H, H), (L == 2, 2)):
        counts = torch.bincount(n[mask] - 1, minlength=bound).double()
        assert len(counts) == bound
        expected = counts.sum() / bound
        chi2 = float(((counts - expected) ** 2 / expected).sum())
        assert chi2 < 16.3, (bound, counts.tolist())  # chi-square p = 0.001 for 3 degrees of freedom


@pytest.mark.parametrize("kind, table", [("delta", FULL_DELTA), ("absolute", FULL_ABSOLUTE)])
def test_stage2_full_chunk_validity_and_world_model_target(kind, table):
    batch = make_sampler(2, [episode(0, E0), episode(1, E1)], config(kind), NORM, seed=3).sample(3000)
    seen = set()
    for i, e, t in rows(batch):
        seen.add((e, t))
        remaining = len((E0, E1)[e]) - 1 - t
        n = int(batch["horizon"][i])
        assert n == min(H, remaining)
        assert batch["future"][i, 0].tolist() == [t + n, e]
        assert batch["valid"][i].tolist() == [t + h <= remaining + t for h in range(H)]
        if (e, t) in table:
            chunk, valid, wm_chunk, wm_n = table[(e, t)]
            assert torch.allclose(batch["actions"][i], normalized(chunk)), (e, t)
            assert batch["valid"][i].tolist() == [bool(v) for v in valid]
            assert torch.allclose(batch["wm_actions"][i], normalized(wm_chunk)), (e, t)
            assert n == wm_n
    assert seen == {(0, t) for t in range(4)} | {(1, t) for t in range(6)}


def test_stage3_has_the_full_chunk_and_no_world_model_target():
    batch = make_sampler(3, [episode(0, E0)], config("delta"), NORM, seed=4).sample(200)
    assert {"future", "wm_actions", "horizon"}.isdisjoint(batch)
    for i, e, t in rows(batch):
        chunk, valid, _, _ = FULL_DELTA[(e, t)]
        assert torch.allclose(batch["actions"][i], normalized(chunk))
        assert batch["valid"][i].tolist() == [bool(v) for v in valid]


def test_future_pairs_truncate_to_k_and_target_o_t_plus_k():
    pairs = list(future_pairs([episode(0, E0), episode(1, [7.0, 8.0])], 2, config("delta"), NORM, batch_size=2))
    assert [len(p["t"]) for p in pairs] == [2, 1]  # t = 0, 1, 2 of episode 0; episode 1 (T=2) has none
    batch = {k: torch.cat([p[k] for p in pairs]) for k in ("episode", "t", "actions", "valid", "future", "horizon")}
    assert batch["episode"].tolist() == [0, 0, 0] and batch["t"].tolist() == [0, 1, 2]
    assert torch.allclose(
        batch["actions"][:, :, 0],
        torch.stack([normalized(c)[:, 0] for c in ([1, 2, 0, 0], [2, 3, 0, 0], [3, 4, 0, 0])]),
    )
    assert batch["future"][:, 0, 0].tolist() == [2, 3, 4]
    assert batch["horizon"].tolist() == [2, 2, 2]
    assert batch["valid"].tolist() == [[True, True, False, False]] * 3
    with pytest.raises(ValueError, match="k must be an integer in 1..H=4, got 5"):
        future_pairs([episode(0, E0)], 5, config(), NORM)


def test_text_is_padded_to_the_longest_instruction_in_the_batch():
    # Episode 1 stores 6 token slots of which 3 are real: its effective length is 3.
    episodes = [
        episode(0, E0, text_length=2),
        episode(1, E1, text_length=3, stored_length=6),
        episode(2, E0, text_length=5),
    ]
    batch = next(future_pairs(episodes, 1, config(), NORM, batch_size=100))
    assert batch["text"].shape == (len(batch["t"]), 5, 3) and batch["text"].dtype == torch.float32
    lengths = {0: 2, 1: 3, 2: 5}
    for i, e, _ in rows(batch):
        assert batch["text_mask"][i].tolist() == [j < lengths[e] for j in range(5)]
        assert batch["text"][i, : lengths[e]].eq(e + 1).all() and batch["text"][i, lengths[e] :].eq(0).all()
    only_first = next(future_pairs(episodes, 1, config(), NORM, batch_size=4))  # t = 0..3 of episode 0
    assert only_first["episode"].tolist() == [0] * 4
    assert only_first["text"].shape == (4, 2, 3) and only_first["text_mask"].all()
    sampled = make_sampler(2, episodes[:2], config(), NORM, seed=0).sample(64)
    assert sampled["text"].shape == (64, 3, 3) and sampled["text_mask"].shape == (64, 3)


def test_same_seed_same_batches_different_seed_different_batches():
    episodes = [episode(0, E0), episode(1, E1)]
    a, b, c = (make_sampler(1, episodes, config(), NORM, seed=s) for s in (7, 7, 8))
    for _ in range(3):
        x, y = a.sample(32), b.sample(32)
        assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)
    assert not torch.equal(a.sample(32)["t"], c.sample(32)["t"])


def test_sampler_rejects_bad_inputs():
    with pytest.raises(ValueError, match="stage must be 1, 2 or 3, got 4"):
        make_sampler(4, [episode(0, E0)], config(), NORM, seed=0)
    with pytest.raises(ValueError, match="fewer than 2 frames"):
        make_sampler(1, [episode(0, [1.0])], config(), NORM, seed=0)
    with pytest.raises(ValueError, match="action dimension d_a is 1; config 'toy' expects 2"):
        make_sampler(
            1,
            [episode(0, E0)],
            EvaConfig(name="toy", vision=config().vision, text=config().text, action=ActionConfig(dim=2, horizon=H)),
            NORM,
            seed=0,
        )
    with pytest.raises(ValueError, match="batch_size must be a positive integer, got 0"):
        make_sampler(1, [episode(0, E0)], config(), NORM, seed=0).sample(0)


def test_episode_from_joins_demo_and_features_and_checks_lengths():
    demo = SimpleNamespace(
        key="demo_0", task="reach-v3", instruction="reach", actions=np.ones((5, 1), dtype=np.float64)
    )
    features = np.zeros((5, 1, 2), dtype=np.float16)
    tokens, mask = np.zeros((2, 3), dtype=np.float16), np.array([True, False])
    ep = episode_from(demo, features, tokens, mask, config())
    assert ep.length == 5 and ep.features.dtype == torch.float16 and ep.actions.dtype == torch.float32
    with pytest.raises(ValueError, match="episode 'demo_0': 4 feature frames but 5 actions"):
        episode_from(demo, features[:4], tokens, mask, config())
    with pytest.raises(ValueError, match="features width d_v is 3; config 'toy' expects 2"):
        episode_from(demo, np.zeros((5, 1, 3), dtype=np.float16), tokens, mask, config())
    with pytest.raises(ValueError, match="at least one True token"):
        episode_from(demo, features, tokens, np.array([False, False]), config())


class FakeCache:
    """Stands in for ``FeatureCache``: features whose frame count can disagree with demos.h5."""

    def __init__(self, frames: dict[str, int]) -> None:
        self.frames = frames

    def demo_keys(self) -> list[str]:
        return list(self.frames)

    def vision(self, key: str) -> np.ndarray:
        return np.full((self.frames[key], 1, 2), int(key[5:]), dtype=np.float16)

    def text(self, instruction: str) -> tuple[np.ndarray, np.ndarray]:
        return np.full((len(instruction.split()), 3), 0.5, dtype=np.float16), np.ones(
            len(instruction.split()), dtype=bool
        )


@pytest.fixture
def run_dir(tmp_path):
    from eva_lab.data.demos import Demo, DemoWriter

    with DemoWriter(tmp_path / "demos.h5") as writer:
        for seed, T in enumerate((5, 3)):
            actions = np.arange(T, dtype=np.float32)[:, None] + 10 * seed
            writer.add(Demo("", actions, {}, None, None, np.arange(T) == T - 1, "toy", f"do task {seed}", seed, True))
    return tmp_path


def test_load_episodes_joins_demos_h5_with_the_feature_cache(run_dir, monkeypatch):
    from eva_lab.data.episodes import load_episodes
    from eva_lab.encoders import feature_cache as cache

    opened = []
    monkeypatch.setattr(
        cache.FeatureCache,
        "open",
        classmethod(lambda cls, *args: opened.append(args) or FakeCache({"demo_0": 5, "demo_1": 3})),
    )
    episodes = load_episodes(run_dir, config())
    assert opened == [(run_dir, "efficientnet-lite0", 128, "minilm")]
    assert [e.key for e in episodes] == ["demo_0", "demo_1"] and [e.length for e in episodes] == [5, 3]
    assert episodes[1].actions[:, 0].tolist() == [10, 11, 12] and episodes[1].features.dtype == torch.float16
    assert episodes[1].instruction == "do task 1" and episodes[1].text_tokens.shape == (3, 3)
    assert [e.key for e in load_episodes(run_dir, config(), keys=["demo_1"])] == ["demo_1"]
    with pytest.raises(ValueError, match=r"demo key\(s\) \['demo_7'\] not in"):
        load_episodes(run_dir, config(), keys=["demo_7"])


def test_load_episodes_reports_frame_mismatch_and_missing_features(run_dir, monkeypatch):
    from eva_lab.data.episodes import load_episodes
    from eva_lab.encoders import feature_cache as cache

    monkeypatch.setattr(
        cache.FeatureCache, "open", classmethod(lambda cls, *args: FakeCache({"demo_0": 4, "demo_1": 3}))
    )
    with pytest.raises(ValueError, match="episode 'demo_0': 4 feature frames but 5 actions"):
        load_episodes(run_dir, config())
    monkeypatch.setattr(cache.FeatureCache, "open", classmethod(lambda cls, *args: FakeCache({"demo_0": 5})))
    with pytest.raises(ValueError, match=r"demo key\(s\) \['demo_1'\] have no cached features .* run `eva-lab encode`"):
        load_episodes(run_dir, config())
