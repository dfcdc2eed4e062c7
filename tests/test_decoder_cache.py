"""The cached decoder: its key and root, refusals, load order, what a run records, training it on
rendered frames (extend, reuse, resume), the curve, and the demo's decoder step.

Every test points the decoder cache at its own temporary folder (``EVA_LAB_DECODER_CACHE``), never the user's.
Rendering uses tiny settings (two tasks, a few 64 px frames per episode), once for the module: later tests
train on copies of that cache.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

from decoders import DecoderKey, FeatureDecoder, find_decoder, open_decoder, train_cached_decoder  # noqa: E402
from decoders import cli as decoder_cli  # noqa: E402
from decoders import sessions as decoder_sessions  # noqa: E402
from decoders import train as decoder_train  # noqa: E402
from decoders.cache import (  # noqa: E402
    CACHE_ENV,
    TARGET_SSIM,
    CacheEntry,
    cache_root,
    cached_choice,
    record_decoder,
    shortfall,
)
from decoders.fit import FitPlan, fit  # noqa: E402
from decoders.frames import (  # noqa: E402
    DECODER_EVAL_SEED_OFFSET,
    DECODER_SEED_OFFSET,
    FrameSet,
    FrameSettings,
    decoder_seed,
)
from decoders.measure import evaluate_decoder  # noqa: E402
from decoders.model import ARCHITECTURE  # noqa: E402
from eva_lab.config import VisionConfig, preset  # noqa: E402
from eva_lab.envs.base import HELDOUT_SEED_OFFSET, ONPOLICY_SEED_OFFSET  # noqa: E402
from eva_lab.model.checkpoint import (  # noqa: E402
    HASH_KEY,
    load_state_dict,
    read_sidecar,
    remove_checkpoint,
    save_checkpoint,
    sidecar_path,
)
from eva_lab.run import RunDir  # noqa: E402
from tests.fixtures_tiny_run import private_copy  # noqa: E402

TASKS = ("reach-v3", "button-press-topdown-v3")
TINY_FRAMES = FrameSettings(tasks_only=TASKS, stride=5, per_episode=4, episodes_per_shard=1, eval_per_episode=2)
"""Two tasks; a training shard is one episode of four frames, a held-out shard one of two."""

TRAIN = {"width": 16, "depth": 1, "batch_size": 4, "settings": TINY_FRAMES, "progress": False}


@pytest.fixture(autouse=True)
def private_decoder_cache(tmp_path, monkeypatch) -> Path:
    """This test's own decoder cache root (the environment variable every command reads)."""
    root = tmp_path / "decoder-cache"
    monkeypatch.setenv(CACHE_ENV, str(root))
    return root


def tiny_key() -> DecoderKey:
    return DecoderKey.of(preset("tiny"))


def save_cached(root: Path, key: DecoderKey, recorded_key: dict | None = None, ssim: float = 0.1) -> Path:
    """A cached decoder for ``key`` written directly (no training): width 8, its key recorded in the sidecar."""
    config = preset("tiny")
    entry = CacheEntry(root, key)
    metadata = {"architecture": ARCHITECTURE, "width": 8, "depth": 1, "steps": 1, "key": recorded_key or key.to_dict()}
    metadata["held_out"] = {"l1": 0.5, "ssim": ssim, "ssim_per_view": dict.fromkeys(key.views, ssim), "frames": 2}
    metadata.update(seconds=2.0, render_seconds=40.0)
    return save_checkpoint(entry.decoder, FeatureDecoder(config, width=8, depth=1), config, metadata)


# -- the key and the root -------------------------------------------------------------------------------
def test_the_cache_key_changes_with_the_encoder_the_resolution_and_the_views():
    base = DecoderKey("efficientnet-lite0", 128, ("agentview", "eye_in_hand"))
    assert DecoderKey.of(preset("small")) == base
    assert base.folder_name == f"efficientnet-lite0-128px-agentview+eye_in_hand-{base.digest}"
    assert DecoderKey("efficientnet-lite0", 128, ("agentview", "eye_in_hand")).folder_name == base.folder_name
    others = [
        DecoderKey("dinov3", 128, ("agentview", "eye_in_hand")),
        DecoderKey("efficientnet-lite0", 64, ("agentview", "eye_in_hand")),
        DecoderKey("efficientnet-lite0", 128, ("agentview",)),
        DecoderKey("efficientnet-lite0", 128, ("eye_in_hand", "agentview")),
    ]
    names = {key.folder_name for key in others}
    digests = {key.digest for key in others}
    assert len(names) == len(digests) == len(others) and base.folder_name not in names and base.digest not in digests
    with pytest.raises(ValueError, match=r"unknown vision encoder '\.\./x'"):
        DecoderKey("../x", 128, ("agentview",))  # refused before any path is built from it
    with pytest.raises(ValueError, match=r"views must be distinct names from .*, got \('front',\)"):
        DecoderKey("efficientnet-lite0", 128, ("front",))


def test_the_cache_root_comes_from_the_flag_the_variable_or_the_user_cache(tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "from-env"))
    assert cache_root(tmp_path / "flag") == tmp_path / "flag"
    assert cache_root() == tmp_path / "from-env"
    for off in ("off", "OFF", "none", "0", "false", "no", ""):
        monkeypatch.setenv(CACHE_ENV, off)
        assert cache_root() is None, off
    monkeypatch.delenv(CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "eva-lab" / "decoders"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_root() == tmp_path / "home" / ".cache" / "eva-lab" / "decoders"


# -- refusals ---------------------------------------------------------------------------------------
def test_a_cached_decoder_below_the_target_is_named_and_trained_on_when_missing_is_asked(
    private_decoder_cache, monkeypatch
):
    root, key = private_decoder_cache, tiny_key()
    save_cached(root, key)
    metadata = read_sidecar(CacheEntry(root, key).decoder)["metadata"]
    line = shortfall(metadata)
    assert "held-out SSIM 0.100 after 1 steps (2 s training, 40 s rendering)" in line and "\n" not in line
    assert f"below the target {TARGET_SSIM}" in line and "--if-missing" in line
    trained_on = []

    def train_session(entry, target, request, existing, *rest):
        trained_on.append(existing.metadata["steps"])

    monkeypatch.setattr(decoder_sessions, "_train_session", train_session)
    small = {**TRAIN, "width": 8}
    train_cached_decoder(key=key, cache_dir=root, minutes=1.0, if_missing=True, **small)
    assert trained_on == [1], "--if-missing trains on a decoder below the target (from its weights)"
    choice = cached_choice(CacheEntry(root, key))
    found = decoder_train.DecoderTraining(choice.path, choice.metadata, trained=False, source="cache")
    assert json.loads(decoder_cli._summary(found))["below_target"] == line  # the command's one line says so

    save_cached(root, key, ssim=TARGET_SSIM)
    assert shortfall(read_sidecar(CacheEntry(root, key).decoder)["metadata"]) is None
    reused = train_cached_decoder(key=key, cache_dir=root, minutes=1.0, if_missing=True, **small)
    assert not reused.trained and trained_on == [1] and "below_target" not in decoder_cli._summary(reused)


def test_a_cached_decoder_with_a_wrong_hash_or_another_key_is_refused(tiny_run, tmp_path, private_decoder_cache):
    run = private_copy(tiny_run, tmp_path / "run")
    RunDir(run).decoder.unlink()  # the run has no decoder of its own: the cache's is the one it would use
    RunDir(run).decoder_record.unlink(missing_ok=True)  # left by another test's load of the shared tiny run
    key = tiny_key()
    path = save_cached(private_decoder_cache, key)
    folder = CacheEntry(private_decoder_cache, key).folder
    assert find_decoder(run).source == "cache"

    sidecar = json.loads(sidecar_path(path).read_text())
    sidecar[HASH_KEY] = "0" * 64
    sidecar_path(path).write_text(json.dumps(sidecar))
    with pytest.raises(ValueError) as refused:
        open_decoder(run)
    message = str(refused.value)
    assert f"checkpoint {path}: tensors do not match the hash in its sidecar" in message
    assert f"delete {folder} and run `eva-lab decoder train --run {run}`" in message
    assert f"{CACHE_ENV}=off" in message
    assert not RunDir(run).decoder_record.exists(), "a refused decoder is recorded nowhere"

    save_cached(private_decoder_cache, key, recorded_key={**key.to_dict(), "resolution": 128})
    with pytest.raises(ValueError, match=r"was trained for the key .*'resolution': 128.* not for .*'resolution': 64"):
        find_decoder(run)


# -- load order and the record -------------------------------------------------------------------------
def test_a_run_uses_its_own_decoder_first_then_the_cached_one_and_records_which(
    tiny_run, tmp_path, private_decoder_cache, monkeypatch
):
    run = private_copy(tiny_run, tmp_path / "run")
    rundir = RunDir(run)
    save_cached(private_decoder_cache, tiny_key())

    loaded = open_decoder(run)
    own = read_sidecar(rundir.decoder)
    assert loaded.choice.source == "run" and loaded.choice.path == rundir.decoder
    assert loaded.choice.tensors_sha256 == own[HASH_KEY] and loaded.decoder.width == own["metadata"]["width"]
    record = json.loads(rundir.decoder_record.read_text())
    assert record["source"] == "run" and record["tensors_sha256"] == own[HASH_KEY]

    rundir.decoder.unlink()
    loaded = open_decoder(run)
    cached = read_sidecar(CacheEntry(private_decoder_cache, tiny_key()).decoder)
    assert loaded.choice.source == "cache" and loaded.decoder.width == 8
    record = json.loads(rundir.decoder_record.read_text())
    assert record == json.loads(json.dumps(loaded.choice.to_dict()))
    assert record["tensors_sha256"] == cached[HASH_KEY] and record["key"] == tiny_key().to_dict()
    stamp = rundir.decoder_record.stat().st_mtime_ns
    record_decoder(run, loaded.choice)
    assert rundir.decoder_record.stat().st_mtime_ns == stamp, "an unchanged record is not rewritten"

    monkeypatch.setenv(CACHE_ENV, "off")
    assert open_decoder(run) is None


def test_the_fidelity_probe_records_the_decoder_it_decodes_with(tiny_run, tmp_path):
    from probes.fidelity import plan_probe

    run = private_copy(tiny_run, tmp_path / "run")
    plan = plan_probe(run, "stage3", max_frames=4, examples=1, seed=0)
    record = json.loads(RunDir(run).decoder_record.read_text())
    assert plan.decoder_used == record and record["source"] == "run"
    assert record["tensors_sha256"] == read_sidecar(RunDir(run).decoder)[HASH_KEY]


# -- learned behaviour ---------------------------------------------------------------------------------
def test_a_decoder_trained_on_a_tiny_synthetic_set_reconstructs_it():
    vision = VisionConfig(encoder="synthetic", views=("agentview", "eye_in_hand"), resolution=16, patches_per_view=4)
    generator = torch.Generator().manual_seed(0)
    features = torch.randn(6, vision.num_tokens, vision.feature_dim, generator=generator).half()
    fields = torch.rand(12, 3, 4, 4, generator=generator)  # smooth colour fields, one per frame and view
    images = torch.nn.functional.interpolate(fields, size=16, mode="bilinear", align_corners=False)
    frames = FrameSet(features, (images.reshape(6, 2, 3, 16, 16) * 255).round().to(torch.uint8))
    torch.manual_seed(0)
    decoder = FeatureDecoder(vision, width=16, depth=1)
    before = evaluate_decoder(decoder, frames, vision.views)
    state = fit(decoder, frames, FitPlan(150, None, 6, 3e-3, 1.0, False, 0), progress=False)
    after = evaluate_decoder(decoder, frames, vision.views)
    assert state.step == 150 and before["ssim"] < 0.2
    assert after["ssim"] > 0.8 and min(after["ssim_per_view"].values()) > 0.8 and after["l1"] < before["l1"] / 2


# -- training the cached decoder on rendered frames ------------------------------------------------------
@pytest.fixture(scope="module")
def trained_cache(tiny_run, tmp_path_factory):
    """A cached decoder for the tiny run's key, trained for 3 steps on 8 rendered frames, and the run it recorded."""
    root = tmp_path_factory.mktemp("shared-cache")
    run = private_copy(tiny_run, tmp_path_factory.mktemp("cached") / "run")
    RunDir(run).decoder.unlink()
    result = train_cached_decoder(run, cache_dir=root, steps=3, frames=8, **TRAIN)
    return root, run, result


def frames_only(trained_cache, destination: Path) -> Path:
    """A copy of the module's cache root at ``destination`` with its rendered frames but no decoder."""
    root = Path(shutil.copytree(trained_cache[0], destination))
    remove_checkpoint(CacheEntry(root, tiny_key()).decoder)
    return root


def _shards(entry: CacheEntry, split: str) -> list[Path]:
    return sorted(entry.frames.glob(f"{split}-*.safetensors"))


def test_the_cached_decoder_trains_on_rendered_frames_from_its_own_seeds(trained_cache):
    root, run, result = trained_cache
    entry = CacheEntry(root, tiny_key())
    assert result.trained and result.source == "cache" and result.path == entry.decoder
    metadata = read_sidecar(entry.decoder)["metadata"]
    assert metadata["key"] == tiny_key().to_dict() and metadata["steps"] == 3 and metadata["train_frames"] == 8
    assert (metadata["width"], metadata["depth"]) == (16, 1) and len(metadata["sessions"]) == 1
    assert result.held_out["frames"] == len(TASKS) * 2  # one held-out episode of two frames per task
    assert result.run_held_out["frames_from"] == str(RunDir(run).heldout.root) and result.run_held_out["frames"] > 0
    train_seeds, eval_seeds = [], []
    for split, seeds in (("train", train_seeds), ("eval", eval_seeds)):
        for shard in _shards(entry, split):
            seeds += load_state_dict(shard)[1]["seeds"]
    assert len(train_seeds) == 2 and len(eval_seeds) == len(TASKS)
    assert all(DECODER_SEED_OFFSET <= s < DECODER_EVAL_SEED_OFFSET for s in train_seeds)
    assert all(DECODER_EVAL_SEED_OFFSET <= s < ONPOLICY_SEED_OFFSET for s in eval_seeds)
    assert max(train_seeds + eval_seeds) < min(ONPOLICY_SEED_OFFSET, HELDOUT_SEED_OFFSET)
    with pytest.raises(ValueError, match=r"decoder eval episode index must be below 10000 .*\[390000, 400000\)"):
        decoder_seed(10_000, "eval")
    record = json.loads(RunDir(run).decoder_record.read_text())
    assert record["source"] == "cache" and record["tensors_sha256"] == read_sidecar(entry.decoder)[HASH_KEY]
    assert find_decoder(run, cache_dir=root).path == entry.decoder and find_decoder(run) is None


def test_the_cached_decoder_is_reused_then_extended_with_more_steps_and_frames(trained_cache, tmp_path):
    root = Path(shutil.copytree(trained_cache[0], tmp_path / "cache"))
    run = private_copy(trained_cache[1], tmp_path / "run")
    entry = CacheEntry(root, tiny_key())
    stamps = {p: p.stat().st_mtime_ns for p in [entry.decoder, *_shards(entry, "train"), *_shards(entry, "eval")]}
    again = train_cached_decoder(run, cache_dir=root, steps=3, frames=8, **TRAIN)
    assert not again.trained and {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert not train_cached_decoder(run, cache_dir=root, steps=3, if_missing=True, **TRAIN).trained

    with pytest.raises(ValueError, match=r"has width 16 and depth 1, not 32 and 1; pass --restart"):
        train_cached_decoder(run, cache_dir=root, steps=5, frames=8, **{**TRAIN, "width": 32})
    extended = train_cached_decoder(run, cache_dir=root, steps=5, frames=12, **TRAIN)
    metadata = read_sidecar(entry.decoder)["metadata"]
    assert extended.trained and metadata["steps"] == 5 and metadata["train_frames"] == 12
    assert [s["steps"] for s in metadata["sessions"]] == [3, 2]
    assert extended.rendered["train"]["rendered_shards"] == 1 and extended.rendered["eval"]["rendered_shards"] == 0
    assert all(p.stat().st_mtime_ns == stamp for p, stamp in stamps.items() if p != entry.decoder)


def test_an_interrupted_cached_training_resumes_where_it_was_saved(trained_cache, tiny_run, tmp_path, monkeypatch):
    import decoders.fit as fit_module
    import decoders.sessions as sessions_module

    run = private_copy(tiny_run, tmp_path / "run")
    monkeypatch.setenv(CACHE_ENV, str(frames_only(trained_cache, tmp_path / "cache")))
    monkeypatch.setattr(fit_module, "SAVE_EVERY_S", 0.0)  # save after every step
    real_loss, calls = fit_module.reconstruction_loss, []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_loss(*args, **kwargs)

    monkeypatch.setattr(fit_module, "reconstruction_loss", interrupted)
    real_render = sessions_module.render_frames

    def slow_render(*args, **kwargs):
        time.sleep(0.5)
        return real_render(*args, **kwargs)

    monkeypatch.setattr(sessions_module, "render_frames", slow_render)
    with pytest.raises(KeyboardInterrupt):
        train_cached_decoder(run, steps=6, frames=4, **TRAIN)
    entry = CacheEntry(cache_root(), tiny_key())
    assert not entry.decoder.exists() and load_state_dict(entry.resume)[1]["step"] == 2
    with pytest.raises(ValueError, match=r"holds an unfinished training asked with .*; rerun it with the same flags"):
        train_cached_decoder(run, steps=7, frames=4, **TRAIN)

    monkeypatch.setattr(fit_module, "reconstruction_loss", real_loss)
    resumed = train_cached_decoder(run, steps=6, frames=4, **TRAIN)
    assert resumed.trained and resumed.metadata["steps"] == 6 and resumed.metadata["sessions"][0]["steps"] == 6
    assert resumed.metadata["render_seconds"] >= 1.0, "both calls' rendering counted"
    assert not entry.resume.exists()


def test_a_below_target_decoder_is_continued_for_a_training_budget_that_excludes_rendering(
    trained_cache, tmp_path, monkeypatch
):
    import decoders.sessions as sessions_module

    root = Path(shutil.copytree(trained_cache[0], tmp_path / "cache"))
    run = private_copy(trained_cache[1], tmp_path / "run")
    entry = CacheEntry(root, tiny_key())
    before = read_sidecar(entry.decoder)["metadata"]
    assert shortfall(before) is not None and before["steps"] == 3, "3 steps leave the decoder below its target"
    weights_before, _ = load_state_dict(entry.decoder)
    real_render, real_fit, started_from = sessions_module.render_frames, sessions_module.fit, []

    def slow_render(*args, **kwargs):
        time.sleep(1.5)  # a render as long as the training budget: the budget must not shrink by it
        return real_render(*args, **kwargs)

    def fit(decoder, *args, **kwargs):
        started_from.append({k: v.clone() for k, v in decoder.state_dict().items()})
        return real_fit(decoder, *args, **kwargs)

    monkeypatch.setattr(sessions_module, "render_frames", slow_render)
    monkeypatch.setattr(sessions_module, "fit", fit)
    budget = 1.5 / 60
    continued = train_cached_decoder(run, cache_dir=root, minutes=budget, if_missing=True, frames=8, **TRAIN)
    after = read_sidecar(entry.decoder)["metadata"]
    session = after["sessions"][-1]
    assert continued.trained and len(after["sessions"]) == 2 and after["steps"] == 3 + session["steps"]
    assert all(torch.equal(started_from[0][k], v) for k, v in weights_before.items()), "continued, not restarted"
    assert 1.5 <= session["seconds"] < 1.5 + 1.0 and session["render_seconds"] >= 1.5
    assert after["seconds"] == pytest.approx(before["seconds"] + session["seconds"])
    assert after["render_seconds"] == pytest.approx(before["render_seconds"] + session["render_seconds"])

    monkeypatch.setattr(sessions_module, "shortfall", lambda metadata: None)  # as if it had reached the target
    stamp = entry.decoder.stat().st_mtime_ns
    reused = train_cached_decoder(run, cache_dir=root, minutes=budget, if_missing=True, frames=8, **TRAIN)
    assert not reused.trained and entry.decoder.stat().st_mtime_ns == stamp and len(started_from) == 1


def test_without_cache_access_the_command_trains_the_runs_own(tiny_run, tmp_path, monkeypatch, capsys):
    run = private_copy(tiny_run, tmp_path / "run")
    monkeypatch.setenv(CACHE_ENV, "off")
    assert decoder_cli.train(run, train_steps=2, batch_size=4, width=16) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["source"] == "run" and printed["trained"] and "switched off" in printed["note"]
    assert read_sidecar(RunDir(run).decoder)["metadata"]["steps"] == 2
    with pytest.raises(ValueError, match="name the decoder: --run RUN"):
        decoder_cli.train()


# -- the curve ---------------------------------------------------------------------------------------
def test_the_curve_writes_ssim_per_view_against_width_and_steps_and_resumes(trained_cache, tmp_path, monkeypatch):
    import decoders.curve as curve_module
    from decoders.curve import CurveRequest, run_curve

    monkeypatch.setenv(CACHE_ENV, str(frames_only(trained_cache, tmp_path / "cache")))

    request = CurveRequest(widths=(8, 16), steps=(1, 2), frames=4, batch_size=2, depth=1)
    key = tiny_key()
    result = run_curve(None, key, request, settings=TINY_FRAMES, out=tmp_path / "curve")
    written = json.loads(result.json_path.read_text())
    assert result.figure_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted((p["width"], p["steps"]) for p in written["points"]) == [(8, 1), (8, 2), (16, 1), (16, 2)]
    assert all(set(p["ssim_per_view"]) == set(key.views) and p["seconds_per_step"] > 0 for p in written["points"])
    assert written["key"] == key.to_dict() and written["settings"]["depth"] == 1
    assert (written["train_frames"], written["held_out_frames"]) == (4, 2 * len(TASKS))

    monkeypatch.setattr(curve_module, "fit", lambda *a, **k: pytest.fail("a finished point was trained again"))
    again = run_curve(None, key, request, settings=TINY_FRAMES, out=tmp_path / "curve")
    assert again.points == result.points

    monkeypatch.undo()
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    more = run_curve(
        None, key, dataclasses.replace(request, widths=(8,), steps=(3,)), settings=TINY_FRAMES, out=tmp_path / "curve"
    )
    assert [(p["width"], p["steps"]) for p in more.points] == [(8, 1), (8, 2), (8, 3), (16, 1), (16, 2)]
    assert more.points[:2] == result.points[:2], "a later call adds its points to the stored ones"


# -- the demo's decoder step -------------------------------------------------------------------------------
def test_the_demo_reuses_the_cached_decoder_and_its_quick_mode_keeps_its_own(tiny_run, tmp_path, private_decoder_cache):
    from eva_lab.demo import FULL, QUICK, Pipeline

    run = private_copy(tiny_run, tmp_path / "run")
    RunDir(run).decoder.unlink()
    full, quick = Pipeline(RunDir(run), FULL, 1), Pipeline(RunDir(run), QUICK, 1)
    budget = ["--minutes", str(FULL.decoder_minutes), "--render-minutes", str(FULL.decoder_render_minutes)]
    assert full.decoder_args() == ["train", "--run", str(run), *budget, "--if-missing"]
    assert quick.decoder_args() == ["train", "--run", str(run), "--own", "--train-steps", str(QUICK.decoder_steps)]
    flagged = Pipeline(RunDir(run), FULL, 1, tmp_path / "flagged")
    assert flagged.decoder_args()[-2:] == ["--decoder-cache", str(tmp_path / "flagged")]

    quick.step("decoder", "decoder", quick.decoder_args())
    assert quick.results[-1].status == "ok"
    assert read_sidecar(RunDir(run).decoder)["metadata"]["steps"] == QUICK.decoder_steps
    assert not private_decoder_cache.exists(), "the quick demo never touches the decoder cache"
    RunDir(run).decoder.unlink()

    path = save_cached(private_decoder_cache, tiny_key(), ssim=TARGET_SSIM)
    stamp = path.stat().st_mtime_ns
    full.step("decoder", "decoder", full.decoder_args())
    assert full.results[-1].status == "ok" and full.results[-1].seconds < 30
    assert path.stat().st_mtime_ns == stamp and not RunDir(run).decoder.exists()
    assert json.loads(RunDir(run).decoder_record.read_text())["source"] == "cache"


# -- every consumer reads the cache its flag names -------------------------------------------------------
def test_every_consumer_reads_the_cache_named_by_its_decoder_cache_argument(tiny_run, tmp_path, monkeypatch):
    from dashboards.futures import load_run_decoder
    from eva_lab.eval.evaluate import EvalRequest, run_evaluation
    from probes import anatomy, dream, fidelity

    run = private_copy(tiny_run, tmp_path / "run")
    RunDir(run).decoder.unlink()
    monkeypatch.setenv(CACHE_ENV, "off")  # only the argument can find the decoder
    flagged = tmp_path / "flagged-cache"
    save_cached(flagged, tiny_key())

    assert load_run_decoder(run) is None and load_run_decoder(run, flagged).width == 8
    with pytest.raises(ValueError, match="--decoder-cache .*missing.* is not a folder"):
        find_decoder(run, tmp_path / "missing")
    with pytest.raises(ValueError, match="no diagnostic decoder"):
        dream.plan_probe(run, "stage3", 1, 1, 0, 8, 24, 0)
    assert dream.plan_probe(run, "stage3", 1, 1, 0, 8, 24, 0, decoder_cache=flagged).decoder.width == 8
    plan = fidelity.plan_probe(run, "stage3", max_frames=2, examples=1, seed=0, decoder_cache=flagged)
    assert plan.decoder_used["source"] == "cache" and plan.decoder_used["path"].startswith(str(flagged))

    run_evaluation(run, EvalRequest(episodes_per_task=1, max_steps=8, tasks=("reach-v3",)))
    assert not anatomy.trace_rollouts(run, progress=False).decoder
    assert anatomy.trace_rollouts(run, progress=False, decoder_cache=flagged).decoder


@pytest.mark.parametrize(
    "command", [("probe", "fidelity"), ("probe", "dream"), ("probe", "verify"), ("dashboard",), ("record",)]
)
def test_the_decoder_cache_flag_is_on_every_command_that_decodes(command, capsys):
    from eva_lab.cli import run as run_command

    with pytest.raises(SystemExit):
        run_command(command[0], [*command[1:], "--help"])
    assert "--decoder-cache" in capsys.readouterr().out


def test_the_demo_names_a_cached_decoder_below_the_target_in_its_decoder_row(private_decoder_cache, tmp_path):
    from eva_lab.demo import FULL, Pipeline, StepResult

    rundir = RunDir(tmp_path / "run")
    rundir.ensure_config("tiny")
    pipeline = Pipeline(rundir, FULL, workers=1, decoder_cache=private_decoder_cache)
    pipeline.results.append(StepResult("decoder", "ok", 1.0))
    private_decoder_cache.mkdir()
    pipeline.note_decoder_quality()
    assert pipeline.results[-1].detail == "", "no decoder at all: nothing to say"
    save_cached(private_decoder_cache, tiny_key())
    pipeline.note_decoder_quality()
    metadata = read_sidecar(CacheEntry(private_decoder_cache, tiny_key()).decoder)["metadata"]
    assert pipeline.results[-1].detail == shortfall(metadata) and "below the target" in shortfall(metadata)
    save_cached(private_decoder_cache, tiny_key(), ssim=TARGET_SSIM)
    pipeline.results[-1] = StepResult("decoder", "ok", 1.0)
    pipeline.note_decoder_quality()
    assert pipeline.results[-1].detail == ""
