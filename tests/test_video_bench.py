"""The video budget's benchmark (``dashboards.video_bench``): its settings, fresh trial runs and the page it writes.

The timings themselves are the benchmark's (docs/video-budget.md); these tests check what it builds
from timings: the pairs' ratios, the verdict against the budget, the phase shares and the page of
every scale measured.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from dashboards import video
from dashboards.video_bench import (
    BUDGET,
    FILMING,
    PHASES,
    budget_page,
    pair_ratios,
    scale_request,
    trial_run,
    write_page,
)
from tests.test_video import VIEWS, fake_decoder, tape


def trial(videos: int, wall_s: float) -> dict:
    return {
        "videos": videos,
        "wall_s": wall_s,
        "cpu_s": 2 * wall_s,
        "load_before": 1.0,
        "load_after": 2.0,
        "episodes": 20,
        "success": 0.5,
    }


def measurement(scale: str, walls: list[tuple[float, float]], preset: str = "tiny") -> dict:
    trials = [t for plain, filmed in walls for t in (trial(0, plain), trial(2, filmed))]
    return {
        "scale": scale,
        "run": "/tmp/run",
        "preset": preset,
        "episodes_per_task": 20,
        "videos": 2,
        "workers": 2,
        "execute": 8,
        "max_steps": 200,
        "trials": trials,
        "phases": {phase: 0.1 * (i + 1) for i, phase in enumerate(PHASES)},
        "commit": "abc1234",
        "cpu": "AMD EPYC, 2 cores",
        "torch_threads": 1,
        "measured": "2026-01-01 00:00 UTC",
    }


def test_the_pairs_ratio_is_each_filmed_wall_over_the_plain_wall_before_it():
    trials = [trial(0, 10.0), trial(2, 12.5), trial(0, 20.0), trial(2, 21.0)]
    assert pair_ratios(trials) == pytest.approx([0.25, 0.05])
    trials[1]["cpu_s"] = 30.0
    assert pair_ratios(trials, "cpu_s") == pytest.approx([0.5, 0.05])
    with pytest.raises(ValueError, match="pairs of trials without and with videos, got 2 and 1"):
        pair_ratios(trials[:3])


def test_the_page_reports_every_pair_the_median_and_the_verdict_per_scale():
    page = budget_page(
        {"quick": measurement("quick", [(10.0, 15.0)]), "demo": measurement("demo", [(10.0, 11.0), (10.0, 13.0)])},
        "python -m dashboards.video_bench --write docs/video-budget.md",
    )
    assert page.index("## demo scale") < page.index("## quick scale")
    demo, quick = page.split("## quick scale")
    assert "| 1 | 10.0 | 11.0 | +10.0 % | 20.0 | 22.0 | +10.0 % |" in demo and "| 2 | 10.0 | 13.0 | +30.0 % |" in demo
    assert (
        "add +20.0 % (median of 2 pairs; +10.0 % to +30.0 %) to the wall time: above the 20 % budget in 1 of 2" in demo
    )
    assert "they add +20.0 % (median of 2 pairs; +10.0 % to +30.0 %): above the 20 % budget in 1 of 2 pairs." in demo
    assert "+50.0 % (median of 1 pairs; +50.0 % to +50.0 %) to the wall time: above the 20 % budget in every" in quick
    assert "The quick and demo scale's run is the `tiny` preset's" in page and "do not edit by hand" in page
    mixed = {"quick": measurement("quick", [(10.0, 15.0)]), "demo": measurement("demo", [(10.0, 11.0)], "small")}
    assert "The quick scale's run is the `tiny` preset's" in budget_page(mixed, "cmd")
    within = budget_page({"demo": measurement("demo", [(10.0, 10.0 * (1 + BUDGET) - 0.1)], "small")}, "cmd")
    assert ": within the 20 % budget in every pair" in within and "conservative" not in within


def test_the_phase_table_gives_each_filming_phase_its_share_of_what_filming_adds():
    page = budget_page({"demo": measurement("demo", [(10.0, 11.0)])}, "cmd")
    phases = measurement("demo", [(1.0, 1.0)])["phases"]
    added = sum(phases[p] for p in FILMING)
    for phase in FILMING:
        assert f"| {phase} | {PHASES[phase]} | {phases[phase]:.3f} | {100 * phases[phase] / added:.0f} % |" in page
    assert f"| play | {PHASES['play']} | {phases['play']:.3f} | - |" in page
    assert f"| filming | everything filming adds to the episode | {added:.3f} | |" in page


def test_writing_one_scale_keeps_the_other_scales_measurement(tmp_path):
    page = tmp_path / "video-budget.md"
    write_page(page, measurement("demo", [(10.0, 11.0)]), "cmd")
    write_page(page, measurement("quick", [(4.0, 6.0)]), "cmd")
    write_page(page, measurement("demo", [(10.0, 12.0)]), "cmd")
    stored = json.loads(page.with_suffix(".json").read_text())
    assert sorted(stored) == ["demo", "quick"] and stored["demo"]["trials"][1]["wall_s"] == 12.0
    assert (
        "## demo scale" in page.read_text() and "+20.0 %" in page.read_text() and "## quick scale" in page.read_text()
    )


def test_the_scales_are_the_demos_stage3_evaluations():
    from eva_lab.demo import FULL, QUICK

    for scale, settings in (("demo", FULL), ("quick", QUICK)):
        request = scale_request(scale, workers=2)
        assert (request.checkpoint, request.mode, request.workers) == ("stage3", "refined", 2)
        assert request.episodes_per_task == settings.eval_episodes_per_task and request.videos == settings.eval_videos
        assert (request.execute, request.max_steps) == (settings.execute, settings.eval_max_steps)
    assert scale_request("demo", 2).videos == 2 and scale_request("quick", 2).videos == 1
    with pytest.raises(ValueError, match="scale.*'full'"):
        scale_request("full", 2)


def test_a_trial_run_holds_the_runs_files_but_not_its_evaluations_or_lock(tmp_path):
    source = tmp_path / "run"
    (source / "checkpoints").mkdir(parents=True)
    (source / "checkpoints" / "stage3.safetensors").write_bytes(b"weights")
    (source / "config.json").write_text("{}")
    (source / "eval").mkdir()
    (source / "eval" / "result.json").write_text("{}")
    (source / ".lock").write_text("")
    copy = trial_run(source, tmp_path / "trial")
    assert sorted(p.relative_to(copy).as_posix() for p in copy.rglob("*")) == [
        "checkpoints",
        "checkpoints/stage3.safetensors",
        "config.json",
    ]
    assert not (copy / "checkpoints").is_symlink() and (copy / "checkpoints" / "stage3.safetensors").read_bytes() == (
        b"weights"
    )
    assert (source / "eval" / "result.json").is_file()


def test_the_imaginations_decoded_in_one_batch_equal_each_decoded_alone():
    from dashboards.futures import decode

    recorded = tape()
    batched = video.imaginations(recorded, fake_decoder)
    assert sorted(batched) == [shot.index for shot in recorded.shots]
    for shot in recorded.shots:
        alone = decode(fake_decoder, {"one": shot.imagined}, VIEWS)["one"]
        assert all(np.array_equal(batched[shot.index][view], alone[view]) for view in VIEWS)
    assert set(video.imaginations(tape(with_future=False), fake_decoder).values()) == {None}
    assert set(video.imaginations(recorded, None).values()) == {None}


def test_a_scale_that_leaves_the_workers_fewer_chunks_says_the_comparison_favours_filming():
    from dashboards.video_bench import workers_busy

    assert [workers_busy(1, n, 2) for n in (0, 1, 2, 18)] == [0, 1, 2, 2] and workers_busy(2, 1, 2) == 2
    one_task = measurement("quick", [(10.0, 8.0)]) | {"episodes_per_task": 2, "videos": 1}
    for t in one_task["trials"]:
        t["episodes"] = 2
    assert "keep 1 of the 2 workers busy (without videos: 2)" in budget_page({"quick": one_task}, "cmd")
    assert "favours filming" not in budget_page({"demo": measurement("demo", [(10.0, 11.0)])}, "cmd")
