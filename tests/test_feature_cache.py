"""The feature cache: round trip, float16 on disk, skip when valid, resume after an interruption,
rebuild on changed settings, and the `eva-lab encode` entry point."""

from __future__ import annotations

import dataclasses
import logging
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from eva_lab.config import VisionConfig, preset
from eva_lab.encoders import (
    FeatureCache,
    encode,
    encode_features,
    encode_run,
    encode_views,
    registry,
    text_encoder,
    vision,
    vision_encoder,
)
from eva_lab.encoders.cache import heldout_features
from eva_lab.run import RunDir

VIEWS = ("agentview", "eye_in_hand")
LENGTHS = {"demo_0": 5, "demo_1": 7, "demo_2": 3}
INSTRUCTIONS = {"demo_0": "press the button", "demo_1": "open the drawer", "demo_2": "press the button"}
SIZE = 32  # stored image side: EfficientNet-Lite0 gives ceil(32 / 16)^2 = 4 tokens per view


def write_demos(path, lengths=LENGTHS, size=SIZE, seed=0):
    """A demos.h5 in the LIBERO/robomimic layout with random upright images."""
    rng = np.random.default_rng(seed)
    images = {}
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["images_upright"] = True
        for key, length in lengths.items():
            demo = f.create_group(f"data/{key}")
            demo.attrs["instruction"] = INSTRUCTIONS[key]
            demo.attrs["task"] = INSTRUCTIONS[key].replace(" ", "-")
            demo.create_dataset("actions", data=rng.normal(size=(length, 4)).astype(np.float32))
            demo.create_dataset("dones", data=np.eye(1, length, length - 1, dtype=np.uint8)[0])
            for view in VIEWS:
                frames = rng.integers(0, 256, size=(length, size, size, 3), dtype=np.uint8)
                demo.create_dataset(f"obs/{view}_rgb", data=frames)
                images[(key, view)] = frames
    return images


@pytest.fixture
def run(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    images = write_demos(run_dir / "demos.h5")
    return run_dir, images


@pytest.fixture(scope="module")
def effnet():
    return vision_encoder("efficientnet-lite0")


def expected_features(effnet, images, key, views=VIEWS, resolution=None):
    frames = {view: images[(key, view)] for view in views}
    return encode_views(effnet, frames, views, resolution=resolution).numpy().astype(np.float16)


class CountingEncodeViews:
    """Wraps ``encode_views`` to count encoded frames; optionally interrupts on the n-th call."""

    def __init__(self, interrupt_on_call: int | None = None):
        self.real = vision.encode_views
        self.calls = 0
        self.frames = 0
        self.interrupt_on_call = interrupt_on_call

    def __call__(self, encoder, images, views, **kwargs):
        self.calls += 1
        if self.calls == self.interrupt_on_call:
            raise KeyboardInterrupt
        self.frames += len(images[views[0]])
        return self.real(encoder, images, views, **kwargs)


def test_round_trip_float16_on_disk(run, effnet):
    run_dir, images = run
    cache = encode_run(run_dir, batch_size=4, progress=False)
    assert cache.demo_keys() == list(LENGTHS)
    assert cache.meta == {
        "encoder": "efficientnet-lite0",
        "resolution": SIZE,
        "views": VIEWS,
        "patches_per_view": 4,
        "feature_dim": 112,
        "num_tokens": 8,
        "text_encoder": "minilm",
        "text_dim": 384,
        "max_tokens": 32,
    }
    for key, length in LENGTHS.items():
        features = cache.vision(key)
        assert features.shape == (length, 8, 112) and features.dtype == np.float16
        np.testing.assert_allclose(
            features.astype(np.float32), expected_features(effnet, images, key).astype(np.float32), rtol=2e-3, atol=2e-3
        )
    with h5py.File(RunDir(run_dir).vision_features("efficientnet-lite0", SIZE), "r") as f:
        assert {f["data"][k].dtype for k in LENGTHS} == {np.dtype(np.float16)}
        assert list(f.attrs["views"]) == list(VIEWS) and all(f["data"][k].attrs["complete"] for k in LENGTHS)
    with h5py.File(RunDir(run_dir).text_features("minilm"), "r") as f:
        assert len(f["instructions"]) == 2 and {g["tokens"].dtype for g in f["instructions"].values()} == {
            np.dtype(np.float16)
        }

    minilm = text_encoder("minilm")
    for instruction in set(INSTRUCTIONS.values()):
        tokens, mask = cache.text(instruction)
        reference, ref_mask = minilm.encode([instruction], max_tokens=32)
        assert tokens.dtype == np.float16 and mask.dtype == bool and mask.all()
        assert tokens.shape == (int(ref_mask.sum()), 384)
        np.testing.assert_allclose(tokens.astype(np.float32), reference[0].numpy(), rtol=1e-2, atol=1e-2)
    with pytest.raises(ValueError, match="'demo_9' has no cached features"):
        cache.vision("demo_9")
    with pytest.raises(ValueError, match="'fly' is not in"):
        cache.text("fly")


def test_valid_cache_is_reused_without_loading_an_encoder(run, monkeypatch):
    run_dir, _ = run
    encode_run(run_dir, progress=False)
    files = [RunDir(run_dir).vision_features("efficientnet-lite0", SIZE), RunDir(run_dir).text_features("minilm")]
    stamps = [p.stat().st_mtime_ns for p in files]

    def refuse(*args, **kwargs):
        raise AssertionError("a valid cache must not load an encoder")

    monkeypatch.setattr(registry, "vision_encoder", refuse)
    monkeypatch.setattr(registry, "text_encoder", refuse)
    cache = encode_run(run_dir, progress=False)
    assert cache.demo_keys() == list(LENGTHS)
    assert [p.stat().st_mtime_ns for p in files] == stamps


def test_interrupted_encode_serves_nothing_and_resumes_without_redoing_finished_demos(
    run, effnet, monkeypatch, tmp_path
):
    run_dir, images = run
    whole = tmp_path / "whole"
    whole.mkdir()
    shutil.copyfile(run_dir / "demos.h5", whole / "demos.h5")
    uninterrupted = encode_run(whole, batch_size=2, progress=False)
    # batch_size=2: demo_0 takes calls 1-3; the 2nd batch of demo_1 (call 5) is interrupted.
    interrupted = CountingEncodeViews(interrupt_on_call=5)
    monkeypatch.setattr(vision, "encode_views", interrupted)
    with pytest.raises(KeyboardInterrupt):
        encode_run(run_dir, batch_size=2, progress=False)
    final = RunDir(run_dir).vision_features("efficientnet-lite0", SIZE)
    partial = final.with_name("vision.h5.partial")
    assert not final.exists() and partial.exists()
    with pytest.raises(FileNotFoundError, match=r"\(encoding was interrupted\); run `eva-lab encode --run"):
        FeatureCache.open(run_dir, "efficientnet-lite0", SIZE, "minilm")
    with h5py.File(partial, "r") as f:
        assert f["data/demo_0"].attrs["complete"]
        assert not f["data/demo_1"].attrs.get("complete", False)

    resumed = CountingEncodeViews()
    monkeypatch.setattr(vision, "encode_views", resumed)
    cache = encode_run(run_dir, batch_size=2, progress=False)
    assert resumed.frames == LENGTHS["demo_1"] + LENGTHS["demo_2"]
    assert not partial.exists() and cache.demo_keys() == list(LENGTHS)
    for key in LENGTHS:
        np.testing.assert_allclose(
            cache.vision(key).astype(np.float32),
            expected_features(effnet, images, key).astype(np.float32),
            rtol=2e-3,
            atol=2e-3,
        )
    assert_same_cache(cache, uninterrupted)


def assert_same_cache(cache: FeatureCache, other: FeatureCache) -> None:
    """Bitwise the same features, instruction tokens and settings."""
    assert cache.meta == other.meta and cache.demo_keys() == other.demo_keys()
    for key in cache.demo_keys():
        np.testing.assert_array_equal(cache.vision(key), other.vision(key))
    for instruction in set(INSTRUCTIONS.values()):
        for mine, theirs in zip(cache.text(instruction), other.text(instruction)):
            np.testing.assert_array_equal(mine, theirs)


def test_new_demos_are_added_and_changed_settings_rebuild(run, monkeypatch):
    run_dir, images = run
    encode_run(run_dir, views=("agentview",), progress=False)
    assert FeatureCache.open(run_dir, "efficientnet-lite0", SIZE, "minilm").meta["num_tokens"] == 4

    counter = CountingEncodeViews()
    monkeypatch.setattr(vision, "encode_views", counter)
    cache = encode_run(run_dir, views=VIEWS, progress=False)
    assert cache.meta["views"] == VIEWS and cache.vision("demo_0").shape == (5, 8, 112)
    assert counter.frames == sum(LENGTHS.values())

    more = {**LENGTHS, "demo_3": 4}
    INSTRUCTIONS["demo_3"] = "close the window"
    try:
        write_demos(run_dir / "demos.h5", lengths=more)
        counter.frames = 0
        cache = encode_run(run_dir, views=VIEWS, progress=False)
    finally:
        del INSTRUCTIONS["demo_3"]
    assert cache.demo_keys() == list(more) and cache.vision("demo_3").shape == (4, 8, 112)
    assert cache.text("close the window")[0].shape[1] == 384
    # demos 0-2 are unchanged (same seed), so only demo_3 is new work.
    assert counter.frames == 4


def test_open_before_encoding_is_a_clear_error(run):
    run_dir, _ = run
    with pytest.raises(FileNotFoundError, match=r"has not been run\); run `eva-lab encode --run .* --encoder dinov3"):
        FeatureCache.open(run_dir, "dinov3", 256, "t5")
    with pytest.raises(FileNotFoundError, match=r"demos.h5 does not exist; collect demonstrations first"):
        encode_run(run_dir / "missing", progress=False)


def test_library_prints_nothing_and_the_command_prints_one_line(run, capsys):
    run_dir, _ = run
    cache = encode_features(run_dir, batch_size=8)
    assert isinstance(cache, FeatureCache) and cache.meta["resolution"] == SIZE
    assert capsys.readouterr().out == ""
    written = sorted(p.relative_to(run_dir).as_posix() for p in (run_dir / "features").rglob("*"))
    assert written == [  # no temporary or partial file is left behind
        "features/efficientnet-lite0-32px",
        "features/efficientnet-lite0-32px/vision.h5",
        "features/text-minilm.h5",
    ]
    assert encode(run_dir) == 0
    assert capsys.readouterr().out == f"features: {cache.vision_path} (3 demos, 8 x 112 tokens per frame)\n"


def test_encode_command_follows_the_run_config(run):
    import tyro

    run_dir, _ = run
    config = preset("tiny")  # 64 px, 16 patches per view, 16 text tokens
    (run_dir / "config.json").write_text(config.to_json())
    assert tyro.cli(encode, args=["--run", str(run_dir), "--batch-size", "8"]) == 0
    cache = FeatureCache.open(run_dir, "efficientnet-lite0", 64, "minilm")
    assert cache.meta["resolution"] == 64 and cache.meta["max_tokens"] == 16
    assert cache.vision("demo_1").shape == (7, config.vision.num_tokens, config.vision.feature_dim)

    (run_dir / "config.json").write_text(
        config.replace(vision=VisionConfig(resolution=64, patches_per_view=64)).to_json()
    )
    with pytest.raises(
        ValueError,
        match="expects patches_per_view=64 but the efficientnet-lite0/minilm features have patches_per_view=16",
    ):
        encode(run_dir)


def test_encoder_kwargs_reach_the_builder(run):
    run_dir, _ = run
    cache = encode_run(
        run_dir,
        vision_encoder="dinov3-random",
        num_hidden_layers=1,
        hidden_size=32,
        intermediate_size=64,
        num_attention_heads=2,
        progress=False,
    )
    assert cache.meta["feature_dim"] == 32
    assert cache.vision("demo_2").shape == (3, 8, 32) and cache.vision("demo_2").dtype == np.float16


@pytest.mark.parametrize("damage", ["truncated", "random bytes"])
def test_a_damaged_cache_is_named_by_its_readers_and_rebuilt_by_encode(run, tmp_path, caplog, damage):
    run_dir, _ = run
    encode_run(run_dir, progress=False)
    reference = Path(shutil.copytree(run_dir / "features", tmp_path / "reference"))
    before = FeatureCache(reference / "efficientnet-lite0-32px" / "vision.h5", reference / "text-minilm.h5")
    rundir = RunDir(run_dir)
    for path in (rundir.vision_features("efficientnet-lite0", SIZE), rundir.text_features("minilm")):
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2] if damage == "truncated" else np.random.bytes(len(data)))
        problem = "truncated" if damage == "truncated" else "corrupt or not HDF5"
        with pytest.raises(
            ValueError,
            match=rf"{path} is not a readable HDF5 file \({problem}: .* -- delete it and run `eva-lab encode --run",
        ):
            FeatureCache.open(run_dir, "efficientnet-lite0", SIZE, "minilm")
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            rebuilt = encode_run(run_dir, progress=False)
        assert f"{path} is not a readable HDF5 file" in caplog.text and "rebuilding it" in caplog.text
        assert_same_cache(rebuilt, before)


def test_encoder_names_from_the_config_are_checked_before_anything_is_created(run, tmp_path):
    run_dir, _ = run
    config = preset("tiny")
    for name in ("bogus", "../../../x"):
        bad = config.replace(vision=dataclasses.replace(config.vision, encoder=name))
        (run_dir / "config.json").write_text(bad.to_json())
        message = rf"unknown vision encoder {name!r}; .* \(vision.encoder in .*config.json\)"
        with pytest.raises(ValueError, match=message):
            encode_features(run_dir)
    assert sorted(p.name for p in run_dir.iterdir()) == ["config.json", "demos.h5"], "no folder inside the run"
    assert not (tmp_path.parent / "x-64px").exists(), "nor outside it"


def test_encode_settings_are_checked_before_any_file_is_written(run):
    run_dir, _ = run
    for kwargs, message in [
        ({"views": ("agentview", "top")}, r"demos.h5 stores no \['top'\] images"),
        ({"views": ()}, "views must name at least one camera view"),
        ({"device": "bogus"}, "device must be a torch device"),
        ({"batch_size": 0}, "batch_size must be a positive integer, got 0"),
        ({"text_encoder": "bert"}, "unknown text encoder 'bert'"),
    ]:
        with pytest.raises(ValueError, match=message):
            encode_run(run_dir, progress=False, **kwargs)
    assert not (run_dir / "features").exists()


HELDOUT_LENGTHS = {"demo_0": 4, "demo_1": 6}


def test_encode_also_encodes_the_held_out_set_with_the_runs_settings(run, effnet, monkeypatch, capsys):
    run_dir, _ = run
    heldout = RunDir(run_dir).heldout
    heldout.root.mkdir()
    (run_dir / "config.json").write_text(preset("tiny").to_json())  # 64 px, 16 text tokens
    heldout_images = write_demos(heldout.demos, lengths=HELDOUT_LENGTHS, seed=1)
    with pytest.raises(FileNotFoundError, match=r"held-out demonstrations .* have no .*; run `eva-lab encode --run"):
        heldout_features(run_dir, encode_run(run_dir, resolution=64, max_tokens=16, progress=False))

    cache = encode_features(run_dir, batch_size=8)
    held = heldout_features(run_dir, cache)
    assert held.vision_path == heldout.vision_features("efficientnet-lite0", 64)
    assert held.text_path == heldout.text_features("minilm")
    assert held.meta == cache.meta and held.demo_keys() == list(HELDOUT_LENGTHS)
    assert cache.demo_keys() == list(LENGTHS), "the training cache holds only the training demonstrations"
    for key in HELDOUT_LENGTHS:
        np.testing.assert_allclose(
            held.vision(key).astype(np.float32),
            expected_features(effnet, heldout_images, key, resolution=64).astype(np.float32),
            rtol=2e-3,
            atol=2e-3,
        )

    # A second encode skips both caches (no encoder is even built) and prints a line for each.
    stamps = {p: p.stat().st_mtime_ns for p in (run_dir / "features").rglob("*.h5")}
    stamps.update({p: p.stat().st_mtime_ns for p in heldout.features.rglob("*.h5")})
    monkeypatch.setattr(registry, "vision_encoder", lambda *a, **k: pytest.fail("a valid cache loads no encoder"))
    monkeypatch.setattr(registry, "text_encoder", lambda *a, **k: pytest.fail("a valid cache loads no encoder"))
    capsys.readouterr()
    assert encode(run_dir) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"features: {cache.vision_path} (3 demos, 32 x 112 tokens per frame)",
        f"held-out features: {held.vision_path} (2 demos, 32 x 112 tokens per frame)",
    ]
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


def test_an_interrupted_held_out_encode_resumes(run, monkeypatch):
    run_dir, _ = run
    heldout = RunDir(run_dir).heldout
    heldout.root.mkdir()
    write_demos(heldout.demos, lengths=HELDOUT_LENGTHS, seed=1)
    encode_run(run_dir, progress=False)  # the training cache is done; the held-out one is interrupted
    monkeypatch.setattr(vision, "encode_views", CountingEncodeViews(interrupt_on_call=2))
    with pytest.raises(KeyboardInterrupt):
        encode_features(run_dir, batch_size=4)
    final = heldout.vision_features("efficientnet-lite0", SIZE)
    assert not final.exists() and final.with_name("vision.h5.partial").exists()
    resumed = CountingEncodeViews()
    monkeypatch.setattr(vision, "encode_views", resumed)
    cache = encode_features(run_dir, batch_size=4)
    assert resumed.frames == HELDOUT_LENGTHS["demo_1"], "demo_0 was finished before the interruption"
    assert heldout_features(run_dir, cache).demo_keys() == list(HELDOUT_LENGTHS)


def test_a_run_without_a_held_out_set_has_no_held_out_features(run):
    run_dir, _ = run
    cache = encode_features(run_dir)
    assert heldout_features(run_dir, cache) is None and not RunDir(run_dir).heldout.root.exists()
