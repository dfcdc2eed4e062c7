"""Futures grounded in the simulator for Stage 3 data: ``eva_lab.train.grounded``.

One grounding of the tiny run (two reach-v3 demos, P = 2) is shared by the module; every expected
value is recomputed here without the module's code: a fresh environment replays the demo, the
proposal's chunk is stepped by hand, the noise comes from the documented hash.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from eva_lab.agent import EvaAgent
from eva_lab.data.demos import DemoFile
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.encoders.feature_cache import FeatureCache
from eva_lab.envs import make_env
from eva_lab.model.checkpoint import remove_checkpoint, save_checkpoint
from eva_lab.run import RunDir
from eva_lab.train import grounded
from eva_lab.train.grounded import ensure_grounded, identity, identity_fields
from eva_lab.train.load import load_eva
from tests.fixtures_tiny_run import private_copy

SAMPLES = 2


@pytest.fixture(scope="module")
def run(tiny_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return private_copy(tiny_run, tmp_path_factory.mktemp("grounded") / "run")


@pytest.fixture(scope="module")
def futures(run: Path) -> grounded.GroundedFutures:
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # like every test below (conftest's one_thread): bitwise comparisons need it
    try:
        return ensure_grounded(run, samples=SAMPLES, progress=False)
    finally:
        torch.set_num_threads(before)


def documented_noise(key: str, t: int, p: int, horizon: int, dim: int) -> torch.Tensor:
    """The noise the module docstring documents, rebuilt from its description."""
    digest = hashlib.sha256(f"grounded-v1/{key}|{t}|{p}".encode()).digest()
    generator = torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))
    return torch.randn((1, horizon, dim), generator=generator)[0]


def test_a_grounded_future_is_the_encoded_frame_of_replaying_the_chunk_from_the_demo_state(run, futures):
    agent = EvaAgent.from_run(run, "stage2")
    config, normalizer = agent.config, ActionNormalizer.load(RunDir(run).normalization)
    with DemoFile(RunDir(run).demos) as demos:
        demo = demos.read("demo_1", images=False)
    proposals, stored = futures.for_episode("demo_1")
    assert proposals.shape == (demo.length, SAMPLES, config.action.horizon, config.action.dim)
    assert stored.shape == (demo.length, SAMPLES, config.vision.num_tokens, config.vision.feature_dim)
    assert proposals.dtype == torch.float32 and stored.dtype == torch.float16
    for t in (0, demo.length // 2, demo.length - 1):
        for p in range(SAMPLES):
            chunk = np.clip(normalizer.unnormalize(proposals[t, p].numpy()), -1.0, 1.0)
            with make_env(demo.task, resolution=config.vision.resolution, views=config.vision.views) as env:
                env.reset(demo.seed)
                for action in demo.actions[:t]:
                    env.step(action, observe=False)
                np.testing.assert_array_equal(env.get_state(), demo.states[t])
                for h, action in enumerate(chunk):
                    observation = env.step(action, observe=h == len(chunk) - 1).observation
            expected = agent.encode_observation(observation).features.to(torch.float16)
            assert torch.equal(stored[t, p], expected), (t, p)  # float16 bit for bit
    assert not torch.equal(stored[:, 0], stored[:, 1])  # two samples, two consequences


def test_the_cached_proposals_are_the_stage2_models_from_the_documented_noise(run, futures):
    model, _ = load_eva(run, "stage2")
    config = model.config
    horizon, dim = config.action.horizon, config.action.dim
    cache = FeatureCache.open(run, config.vision.encoder, config.vision.resolution, config.text.encoder)
    for key in futures.keys:
        proposals, _ = futures.for_episode(key)
        with DemoFile(RunDir(run).demos) as demos:
            instruction = demos.read(key, images=False).instruction
        features = torch.from_numpy(cache.vision(key)).float()
        tokens, mask = (torch.from_numpy(x) for x in cache.text(instruction))
        length = features.shape[0]
        noise = torch.stack([documented_noise(key, t, p, horizon, dim) for t in range(length) for p in range(SAMPLES)])
        rows = length * SAMPLES  # one batch of rows (t, p), frame-major, as documented
        decision = model.act(
            features.repeat_interleave(SAMPLES, 0),
            tokens.float()[None].expand(rows, -1, -1),
            mask[None].expand(rows, -1),
            steps=config.policy.euler_steps,
            mode="proposal",
            noise=noise,
        )
        assert torch.equal(proposals.flatten(0, 1), decision.proposal)
        t, p = length - 1, 1  # and frame by frame, up to the CPU's rounding in other batch sizes
        alone = model.act(features[t : t + 1], tokens.float()[None], mask[None], mode="proposal", noise=noise[None, -1])
        torch.testing.assert_close(proposals[t, p], alone.proposal[0], rtol=0, atol=1e-5)


def test_resume_recomputes_only_the_missing_demo_identically(run, futures, monkeypatch):
    before = {key: futures.for_episode(key) for key in futures.keys}
    kept = grounded.demo_path(futures.root, "demo_1")
    kept_stat = kept.stat().st_mtime_ns
    grounded.demo_path(futures.root, "demo_0").unlink()
    grounded_keys = []
    original = grounded._Grounder.ground
    monkeypatch.setattr(
        grounded._Grounder, "ground", lambda self, key, bar: (grounded_keys.append(key), original(self, key, bar))
    )
    again = ensure_grounded(run, samples=SAMPLES, progress=False)
    assert grounded_keys == ["demo_0"]
    assert kept.stat().st_mtime_ns == kept_stat
    assert again.identity == futures.identity and again.meta["complete"]
    for key in futures.keys:
        assert all(torch.equal(a, b) for a, b in zip(again.for_episode(key), before[key]))
    # The same through a worker process.
    grounded.demo_path(futures.root, "demo_0").unlink()
    pooled = ensure_grounded(run, samples=SAMPLES, progress=False, workers=2)
    assert grounded_keys == ["demo_0"] and kept.stat().st_mtime_ns == kept_stat
    assert all(torch.equal(a, b) for a, b in zip(pooled.for_episode("demo_0"), before["demo_0"]))
    meta = pooled.meta
    assert meta["frames"] == sum(p.shape[0] for p, _ in before.values()) and meta["futures"] == 2 * meta["frames"]
    assert meta["seconds_per_future"] == pytest.approx(meta["seconds"] / meta["futures"])
    assert set(meta["seconds_by_phase"]) == {"proposals", "simulation", "encoding"}


def test_the_identity_changes_with_the_samples_and_the_stage2_checkpoint(run, futures, tmp_path):
    assert identity(identity_fields(run, SAMPLES)) == futures.identity
    assert identity(identity_fields(run, 1)) != futures.identity
    retrained = private_copy(run, tmp_path / "retrained")
    model, sidecar = load_eva(retrained, "stage2")
    with torch.no_grad():
        model.policy.head.weight[0, 0] += 1.0
    save_checkpoint(RunDir(retrained).checkpoint("stage2"), model, model.config, sidecar["metadata"])
    fields = identity_fields(retrained, SAMPLES)
    assert fields["stage2_tensors_sha256"] != futures.meta["fields"]["stage2_tensors_sha256"]
    assert identity(fields) != futures.identity


def test_a_demo_that_does_not_replay_and_bad_requests_are_refused(run, tmp_path):
    broken = private_copy(run, tmp_path / "broken")
    with h5py.File(RunDir(broken).demos, "r+") as f:
        f["data/demo_0/states"][3, 5] += 1e-3
    with pytest.raises(ValueError, match=r"'demo_0' .*does not replay.*states\[3\].*another Meta-World"):
        ensure_grounded(broken, samples=1, progress=False)
    with pytest.raises(ValueError, match="samples must be a positive integer"):
        ensure_grounded(run, samples=0)
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        ensure_grounded(run, workers=0)
    untrained = private_copy(run, tmp_path / "untrained")
    remove_checkpoint(RunDir(untrained).checkpoint("stage2"))
    with pytest.raises(ValueError, match=r"Stage 2 checkpoint.*eva-lab train --run .* --stage 2"):
        ensure_grounded(untrained, progress=False)
    unencoded = private_copy(run, tmp_path / "unencoded")
    for path in RunDir(unencoded).features.rglob("vision.h5"):
        path.unlink()
    with pytest.raises(ValueError, match=r"not encoded.*eva-lab encode --run"):
        ensure_grounded(unencoded, progress=False)
